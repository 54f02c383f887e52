"""Small dose-optimization problems the optimizer tests share: structures from arrays, and a synthetic
prostate-like problem of realistic size (units: cm, Gy/s; the optimizers are unit-agnostic)."""
from __future__ import annotations

import numpy as np

from ..dose.optimize.problem import DoseStructure


def T(rates, vols, p, name="ptv") -> DoseStructure:
    """A target from its dose-rate rows (m, n), point volumes (m,) and prescription."""
    return DoseStructure.target(np.atleast_2d(np.asarray(rates, float)), np.asarray(vols, float), p, name=name)


def O(rates, vols, lim, allowance=2.0, name="oar") -> DoseStructure:
    """An OAR from its dose-rate rows, point volumes, limit and allowance (cm^3)."""
    return DoseStructure.oar(np.atleast_2d(np.asarray(rates, float)), np.asarray(vols, float), lim,
                             allowance_cm3=allowance, name=name)


def phantom_case(m_t, m_o, n_seg, per, seed=0):
    """Synthetic prostate-like case: target ball r = 2 cm (33.5 cm3), rectum-like slab
    0.1-0.8 cm below it (11.2 cm3), n_seg straight candidate channels of `per` dwells
    (0.5 cm step) through the target; 1/r^2 point source, 0.3 Gy/s at 1 cm."""
    rng = np.random.default_rng(seed)
    base = rng.uniform(-1.6, 1.6, (n_seg, 3))
    direc = np.c_[rng.normal(0, 0.3, n_seg), np.ones(n_seg), rng.normal(0, 0.3, n_seg)]
    direc /= np.linalg.norm(direc, axis=1, keepdims=True)
    steps = 0.5 * (np.arange(per) - (per - 1) / 2)
    dw = (base[:, None, :] + steps[None, :, None] * direc[:, None, :]).reshape(-1, 3)
    p = rng.normal(size=(m_t, 3))
    pt = 2.0 * p / np.linalg.norm(p, axis=1, keepdims=True) * rng.random((m_t, 1)) ** (1 / 3)
    po = np.c_[rng.uniform(-2, 2, m_o), rng.uniform(-2, 2, m_o), rng.uniform(-2.8, -2.1, m_o)]

    def dose(q):
        return 0.3 / np.maximum(((q[:, None, :] - dw[None]) ** 2).sum(-1), 0.01)

    segs = [np.arange(s * per, (s + 1) * per) for s in range(n_seg)]
    pairs = [(s * per + k, s * per + k + 1) for s in range(n_seg) for k in range(per - 1)]
    return (T(dose(pt), np.full(m_t, 33.5 / m_t), 7.0), O(dose(po), np.full(m_o, 11.2 / m_o), 5.0),
            segs, pairs)
