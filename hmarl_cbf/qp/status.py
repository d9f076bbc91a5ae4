"""Per-problem solver status codes."""

from __future__ import annotations

from enum import IntEnum


class QPStatus(IntEnum):
    """Outcome of one QP of a batch (stored as ``int8``).

    ``OPTIMAL``: ``x`` is the solution. ``INFEASIBLE``: the constraints (including the
    bounds) have no common point; ``x`` is the unconstrained minimiser clipped to the
    bounds. ``MAX_ITER``: the interior-point method did not converge; ``x`` as for
    infeasible. ``NUMERICAL``: the problem data were non-finite or ``H`` was not positive
    definite (only reachable with ``validate=False``); ``x`` is zero clipped to the bounds.
    Non-optimal problems get zero gradients and never NaN.
    """

    OPTIMAL = 0
    INFEASIBLE = 1
    MAX_ITER = 2
    NUMERICAL = 3
