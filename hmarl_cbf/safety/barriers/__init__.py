"""Barrier-function families: what must stay ``≥ 0`` for an agent to be safe.

A :class:`Barrier` is one family of constraints of the same form — e.g. "distance to every
neighbour", "distance to every obstacle", "inside both road edges". Families over other
objects (``needs_other=True``) are evaluated for every (agent, object) pair of a padded
``[B, N, K, ny]`` tensor with a mask; state families return their ``n_values`` barriers
directly from the ego state. Each family has learnable shape parameters (e.g. a safety
margin or the speed-dependent radius ``r(v)`` of paper eq. ``road_boundary``) and one
class-K gain per relative-degree order; the safety layer owns their values.

A family is its barrier ``fn`` (any model: autodiff rows) and, per dynamics model, an optional
:class:`RowForm`: the closed-form torch rows and the compiled kernel, side by side
(:mod:`.base`). The families: :mod:`.planar` (the LiDAR suite), :mod:`.frenet` (the driving
suite), :mod:`.corridor` (both).
"""

from .base import Barrier, RowForm, ShapedBarrierFn
from .corridor import corridor
from .frenet import (
    corner_factors,
    frenet_agent_distance,
    frenet_ellipse_distance,
    frenet_heading_limit,
    frenet_path_corridor,
    speed_limit,
    superellipse_axes,
)
from .planar import agent_distance, bicycle_agent_distance, bicycle_coasting_drift, circle_obstacle, halfspace

__all__ = [
    "Barrier", "RowForm", "ShapedBarrierFn", "agent_distance", "bicycle_agent_distance", "bicycle_coasting_drift",
    "circle_obstacle", "corner_factors", "corridor", "frenet_agent_distance", "frenet_ellipse_distance",
    "frenet_heading_limit", "frenet_path_corridor", "halfspace", "speed_limit", "superellipse_axes",
]
