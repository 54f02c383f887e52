"""The clinic's own applicator as a layout: the channels of the case's ``clinical_plan`` block (written by
``jointopt import-dicom --plan RP.dcm`` from the clinical RT Plan), for the methods ``clinical`` (its dwell times
as delivered) and ``clinical_reoptimized`` (its dwell positions, jointopt's dose optimizer).

Each channel keeps the clinic's dwell positions, every activated one (a position the clinic gave no time is still
one the optimizer may load). Its axis is the applicator's source path when the plan has one (connector first, tip
last), else the dwell positions in the order that ends deepest in the patient (farthest from the entry zone,
where applicators come in). Source directions: as the plan gives them (ControlPointOrientation), else the path's
tangent at each dwell, else the dwell positions' own central differences; towards the tip. The channels are the applicator's, not printed: no implant rule applies.
"""
from __future__ import annotations

from datetime import datetime

import numpy as np

from ..dose.sources import decayed_strength_U
from ..geometry import frozen
from ..records import ChannelKind, Layout
from ..records.geometry import Channel


def _unit(v: np.ndarray, fallback: np.ndarray) -> np.ndarray:
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return np.where(n > 1e-9, v / np.maximum(n, 1e-300), fallback)


def path_directions(path_mm: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
    """Unit tangent (towards the path's last point, the tip) of the path segment nearest each point."""
    a, b = path_mm[:-1], path_mm[1:]
    seg = b - a
    L2 = np.maximum(np.einsum("ij,ij->i", seg, seg), 1e-300)
    t = np.clip(np.einsum("psk,sk->ps", points_mm[:, None] - a[None], seg) / L2, 0.0, 1.0)
    d2 = np.sum((points_mm[:, None] - (a[None] + t[..., None] * seg[None])) ** 2, axis=2)
    return _unit(seg[np.argmin(d2, axis=1)], np.array([0.0, 0.0, 1.0]))


def _channel(k: int, spec, inward: np.ndarray) -> tuple[Channel, str]:
    P = np.asarray(spec.dwell_positions_mm, dtype=float).reshape(-1, 3)
    if spec.path_mm is not None:
        axis = np.asarray(spec.path_mm, dtype=float)
        D = path_directions(axis, P)
        how = f"its applicator path ({len(axis)} points)"
    else:
        depth = P @ inward
        order = np.arange(len(P)) if len(P) < 2 or depth[-1] >= depth[0] else np.arange(len(P))[::-1]
        axis = P[order] if len(P) >= 2 else np.vstack([P[0] - inward, P[0]])
        if len(P) >= 2:
            g = np.gradient(axis, axis=0)
            D = _unit(g, inward)[np.argsort(order)]
        else:
            D = inward[None].copy()
        how = "its dwell positions (no applicator path)"
    if spec.dwell_directions is not None:  # as the plan gives them (ControlPointOrientation)
        D = _unit(np.asarray(spec.dwell_directions, dtype=float), inward)
    ch = Channel(k, -100 - k, frozen(axis), frozen(P), frozen(D), (), origin=f"clinical {spec.kind}",
                 kind=ChannelKind.APPLICATOR)
    return ch, f"clinical channel {spec.number} ({spec.kind}{': ' + spec.name if spec.name else ''}): " \
               f"{len(P)} dwell positions, axis from {how}"


def plan_clinical(case) -> Layout:
    """The clinic's channels (module docstring); the layout's notes say how each axis was made."""
    spec = case.spec.clinical_plan
    inward = np.asarray(case.entry.inward, dtype=float)
    built = [_channel(k, c, inward) for k, c in enumerate(spec.channels)]
    return Layout("clinical", tuple(c for c, _ in built), (), (), notes=tuple(n for _, n in built))


def clinical_needles(case) -> list[int]:
    """Indices of the clinical plan's needle channels (``kind: needle``), in the plan's order."""
    return [k for k, c in enumerate(case.spec.clinical_plan.channels) if c.kind == "needle"]


def clinical_times(case) -> list[np.ndarray]:
    """The clinic's dwell times per channel (s), in the order of :func:`plan_clinical`'s channels."""
    return [np.asarray(c.dwell_times_s, dtype=float) for c in case.spec.clinical_plan.channels]


def delivered_source(case) -> tuple[str, float, str | None, str]:
    """``(source, air kerma strength U, its date/time, note)`` the clinic's times were delivered with: the RT
    Plan's source (the case's ``dwell.source`` when its model is not in the registry) and its reference strength
    decayed to the plan's treatment date/time (no decay when either date is unknown: the note says so)."""
    cp = case.spec.clinical_plan
    source = cp.source or case.dwell.source
    s_ref = float(cp.air_kerma_strength_U)
    if cp.reference_datetime is None or cp.treatment_datetime is None:
        missing = "reference_datetime" if cp.reference_datetime is None else "treatment_datetime"
        return source, s_ref, cp.treatment_datetime or cp.reference_datetime, (
            f"clinical plan: {missing} unknown, so the source strength {s_ref:.1f} U is used as given (no decay)")
    ref = datetime.fromisoformat(cp.reference_datetime).replace(tzinfo=None)  # (clock times, as DICOM has them)
    when = datetime.fromisoformat(cp.treatment_datetime).replace(tzinfo=None)
    s = decayed_strength_U(s_ref, ref, when)
    days = (when - ref).total_seconds() / 86400.0
    return source, s, cp.treatment_datetime, (
        f"clinical plan: source {source} {s_ref:.1f} U at {cp.reference_datetime}, decayed {days:.2f} days to "
        f"{s:.1f} U at the treatment date {cp.treatment_datetime}")


__all__ = ["clinical_times", "delivered_source", "path_directions", "plan_clinical"]
