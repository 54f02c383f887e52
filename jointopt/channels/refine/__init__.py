"""Channel refinement with CasADi/IPOPT, seeded from the RRT tree (``refiner="casadi"``).

options.py  :class:`RefineOptions` (frozen; ``RefineOptions.from_spec(case.spec.refine)``) and the named tolerances
grid.py     the clearance interpolant (the planner's grid restricted to a box, as a CasADi function) and its margin
nlp.py      the NLP: per-channel blocks, variables, constraints, separation pairs, the hand-assembled Hessian
rounds.py   the trust-region rounds, the sequential and joint drivers, :class:`RefineResult` and the stats

CasADi is a core dependency, imported when a refinement is built (``pip install casadi`` if it is missing).
"""
from .options import RefineOptions
from .rounds import RefineResult, refine_channel, refine_channels

__all__ = ["RefineOptions", "RefineResult", "refine_channel", "refine_channels"]
