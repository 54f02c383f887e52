"""TG-43 dose engine (AAPM TG-43U1 2D line-source formalism) and DVH metrics for HDR Ir-192 plans.

Public API (units: mm for geometry, Gy and seconds for dose/time, U for air-kerma strength):

* :func:`dose_rate_matrix` -- (m, n) Gy/s per second of dwell time;
* :func:`dose_gy` -- (m,) Gy for given dwell times (chunked, never builds the full matrix);
* :func:`along_away` -- dose rate per unit S_K (cGy h^-1 U^-1) on an along-away (z, y) grid in cm;
* :func:`available_sources`, :func:`get_source`, :class:`TG43Source` -- the vendored source data;
* :mod:`jointopt.dose.dvh` -- DVH metrics (V100, D90, D2cc, COIN, cumulative DVH);
* :mod:`jointopt.dose.points` -- the dose points of a case and the one subsampler;
* :mod:`jointopt.dose.optimize` -- dwell-time optimization, one entry ``optimize(problem, method)``;
* :mod:`jointopt.dose.stage` -- the pipeline's dose stage, ``plan_dose(case, channels)``.

Conventions are documented in :mod:`jointopt.dose.tg43`, :mod:`jointopt.dose.sources` and
:mod:`jointopt.dose.dvh`.
"""
from .sources import DEFAULT_SOURCE, R_FLOOR_MARGIN_CM, SOURCE_REGISTRY, TG43Source, available_sources, get_source
from .tg43 import CGY_PER_H_TO_GY_PER_S, MM_PER_CM, along_away, dose_gy, dose_rate_matrix

__all__ = [
    "CGY_PER_H_TO_GY_PER_S",
    "DEFAULT_SOURCE",
    "MM_PER_CM",
    "R_FLOOR_MARGIN_CM",
    "SOURCE_REGISTRY",
    "TG43Source",
    "along_away",
    "available_sources",
    "dose_gy",
    "dose_rate_matrix",
    "get_source",
]
