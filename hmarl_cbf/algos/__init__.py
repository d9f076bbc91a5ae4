"""Algorithms by name (objectives and update rules; networks in ``networks``, collection in ``rollout``).

Capability flags: ``on_policy``, ``hierarchical``, ``safety_layer``.
"""

from ..names import did_you_mean
from .hmarl_cbf import HMARLCBF
from .hmarl_cbf_offpolicy import HMARLCBFOffPolicy
from .uniform_high import UniformHighHMARLCBF

ALGORITHMS = {
    "hmarl-cbf": {"cls": HMARLCBF, "on_policy": True, "hierarchical": True, "safety_layer": True},
    "hmarl-cbf-offpolicy": {"cls": HMARLCBFOffPolicy, "on_policy": False, "hierarchical": True,
                            "safety_layer": True},
    # ablation (paper): the low level trained under uniformly random skills
    "uniform-high": {"cls": UniformHighHMARLCBF, "on_policy": True, "hierarchical": True, "safety_layer": True},
}


def get_algorithm(name: str):
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}{did_you_mean(name, ALGORITHMS)} "
                         f"(registered: {', '.join(sorted(ALGORITHMS))})")
    return ALGORITHMS[name]


__all__ = ["ALGORITHMS", "HMARLCBF", "HMARLCBFOffPolicy", "UniformHighHMARLCBF", "get_algorithm"]
