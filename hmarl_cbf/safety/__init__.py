"""Safety layer: control-affine dynamics, barriers (HOCBF), CLFs and the CBF-QP controller."""

from . import barriers
from .barriers import *  # noqa: F403 (the families: barriers.__all__)
from .class_k import CLASS_K, get_class_k
from .clf import CLF, lateral_heading_tracking, state_tracking, velocity_vector_tracking_bicycle
from .dynamics import ControlAffineDynamics, DoubleIntegrator, FrenetBicycle, UnicycleBicycle
from .layer import SafetyInfo, SafetyInputs, SafetyLayer
from .neighbors import nearest_neighbors
from .params import QPParameterSpec

__all__ = [
    "CLASS_K", "CLF", "ControlAffineDynamics", "DoubleIntegrator", "FrenetBicycle", "QPParameterSpec", "SafetyInfo",
    "SafetyInputs", "SafetyLayer", "UnicycleBicycle", "get_class_k", "lateral_heading_tracking", "nearest_neighbors",
    "state_tracking", "velocity_vector_tracking_bicycle", *barriers.__all__,
]
