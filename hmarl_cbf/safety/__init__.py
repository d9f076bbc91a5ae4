"""Safety layer: control-affine dynamics, barriers (HOCBF), CLFs and the CBF-QP controller."""

from .barriers import (
    Barrier,
    agent_distance,
    bicycle_agent_distance,
    circle_obstacle,
    corridor,
    frenet_agent_distance,
    frenet_ellipse_distance,
    frenet_heading_limit,
    frenet_path_corridor,
    halfspace,
    speed_limit,
    superellipse_axes,
)
from .class_k import CLASS_K, get_class_k
from .clf import CLF, lateral_heading_tracking, state_tracking, velocity_vector_tracking_bicycle
from .dynamics import ControlAffineDynamics, DoubleIntegrator, FrenetBicycle, UnicycleBicycle
from .layer import SafetyInfo, SafetyInputs, SafetyLayer
from .neighbors import nearest_neighbors
from .params import QPParameterSpec

__all__ = [
    "CLASS_K", "CLF", "Barrier", "ControlAffineDynamics", "DoubleIntegrator", "FrenetBicycle",
    "QPParameterSpec", "SafetyInfo", "SafetyInputs", "SafetyLayer", "UnicycleBicycle",
    "agent_distance", "bicycle_agent_distance", "circle_obstacle", "corridor", "frenet_agent_distance",
    "frenet_ellipse_distance", "frenet_heading_limit", "frenet_path_corridor", "get_class_k", "halfspace",
    "lateral_heading_tracking",
    "nearest_neighbors", "speed_limit", "state_tracking", "superellipse_axes", "velocity_vector_tracking_bicycle",
]
