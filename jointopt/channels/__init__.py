"""Channels: the planning environment (walls, clearance field), validity checks, the curvature-constrained arc
space and the arc-RRT, the seed's layout, the baselines (ring applicator, straight channels) and the CasADi
refinement (``channels.refine``)."""
from .environment import Environment, build_environment
from .validity import ChannelObstacles, ValidityChecker

__all__ = ["Environment", "build_environment", "ChannelObstacles", "ValidityChecker"]
