"""Channel refinement with CasADi/IPOPT, seeded from the RRT tree (``refiner="casadi"``).

options.py  :class:`RefineOptions` (frozen; ``RefineOptions.from_spec(case.spec.refine)``) and the named tolerances
grid.py     the clearance interpolant (the planner's grid restricted to a box; numpy B-spline with its derivatives,
            called from CasADi) and its margin
nlp.py      the NLP: per-channel blocks, variables, constraints, objective and their derivative functions
pairs.py    the separation pairs: search, values, and a round's constraints with their derivatives
kernels.py  compiled (numba) kernels: the B-spline with its derivatives, the pairs' values and derivatives
rounds.py   one program: the trust-region rounds, acceptance, :class:`RefineResult`
drivers.py  all channels: sequential (parallel.py: on several processes, the same results) and joint, the stats

CasADi is a core dependency, imported when a refinement is built (``pip install casadi`` if it is missing).
"""
from .options import RefineOptions
from .drivers import refine_channels
from .rounds import RefineResult, refine_channel

__all__ = ["RefineOptions", "RefineResult", "refine_channel", "refine_channels"]
