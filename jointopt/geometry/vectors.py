"""Vectors and frames: unit vectors, rotations, perpendiculars, read-only arrays."""
from __future__ import annotations

import numpy as np


def normalize(v: np.ndarray, *, axis: int = -1) -> np.ndarray:
    """Unit vectors along ``axis``; raises ValueError on a zero vector."""
    v = np.asarray(v, dtype=float)
    n = np.linalg.norm(v, axis=axis, keepdims=True)
    if np.any(n == 0) or not np.all(np.isfinite(n)):
        raise ValueError("cannot normalize a zero or non-finite vector")
    return v / n


def rotation_between(u: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3) taking unit vector ``u`` to unit vector ``v``."""
    u = normalize(u)
    v = normalize(v)
    c = float(np.dot(u, v))
    w = np.cross(u, v)
    s = np.linalg.norm(w)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = any_perpendicular(u[None])[0]
        return 2.0 * np.outer(axis, axis) - np.eye(3)
    k = w / s
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    ang = np.arctan2(s, c)
    return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K


def perpendicular(d: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to the vector ``d`` (3,) (the same choice as :func:`any_perpendicular`)."""
    d = np.asarray(d, dtype=float)
    h = np.array([1.0, 0, 0]) if abs(d[0]) < 0.9 else np.array([0, 1.0, 0])
    v = np.cross(d, h)
    return v / np.linalg.norm(v)


def any_perpendicular(t: np.ndarray) -> np.ndarray:
    """A unit vector perpendicular to each row of ``t`` (n, 3)."""
    t = np.atleast_2d(t)
    helper = np.where(np.abs(t[:, [0]]) < 0.9, np.array([[1.0, 0, 0]]), np.array([[0, 1.0, 0]]))
    v = np.cross(t, helper)
    return v / np.linalg.norm(v, axis=1, keepdims=True)


def frozen(a, dtype=float) -> np.ndarray:
    """A read-only copy of ``a``."""
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr
