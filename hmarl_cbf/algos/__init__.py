"""Algorithms by name (objectives and update rules; networks in ``policies``, collection in ``rollout``).

Capability flags: ``on_policy``, ``hierarchical``, ``safety_layer``.
"""

from .hmarl_cbf import HMARLCBF
from .hmarl_cbf_offpolicy import HMARLCBFOffPolicy

ALGORITHMS = {
    "hmarl-cbf": {"cls": HMARLCBF, "on_policy": True, "hierarchical": True, "safety_layer": True},
    "hmarl-cbf-offpolicy": {"cls": HMARLCBFOffPolicy, "on_policy": False, "hierarchical": True,
                            "safety_layer": True},
}


def get_algorithm(name: str):
    import difflib

    if name not in ALGORITHMS:
        close = difflib.get_close_matches(name, ALGORITHMS, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        raise ValueError(f"unknown algorithm {name!r}{hint} (registered: {', '.join(sorted(ALGORITHMS))})")
    return ALGORITHMS[name]


__all__ = ["ALGORITHMS", "HMARLCBF", "HMARLCBFOffPolicy", "get_algorithm"]
