"""Networks: the skill actor, the QP-parameter actor, critics."""

from .networks import QPParameterActor, SkillActor, ValueNet, mlp

__all__ = ["QPParameterActor", "SkillActor", "ValueNet", "mlp"]
