"""Networks: skill actors and utilities, the QP-parameter actors, critics, the QMIX mixer."""

from .networks import (
    MonotonicMixer,
    QPParameterActor,
    SkillActor,
    SkillQNet,
    SquashedGaussianQPActor,
    TwinQ,
    ValueNet,
    gaussian_sample,
    mlp,
)

__all__ = ["MonotonicMixer", "QPParameterActor", "SkillActor", "SkillQNet", "SquashedGaussianQPActor", "TwinQ",
           "ValueNet", "gaussian_sample", "mlp"]
