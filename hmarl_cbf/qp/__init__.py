"""Batched, differentiable, exact quadratic programs for CBF-QP controllers.

Entry point: :func:`solve_qp` solves ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub`` for a
batch of independent problems and differentiates the solution w.r.t. every input.
"""

from .layer import ENUMERATION_MAX_CANDIDATES, QPSolution, solve_qp
from .problem import QPInputError
from .status import QPStatus

__all__ = ["ENUMERATION_MAX_CANDIDATES", "QPInputError", "QPSolution", "QPStatus", "solve_qp"]
