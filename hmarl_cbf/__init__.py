"""hmarl-cbf: safe hierarchical multi-agent RL with differentiable CBF-QP skills."""

__version__ = "0.1.0"
