"""Batched, differentiable, exact quadratic programs for CBF-QP controllers.

Entry points: :func:`solve_qp` solves ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub`` for a
batch of independent problems and differentiates the solution w.r.t. every input;
:func:`solve_relaxable` adds the relaxation of the problems whose hard rows conflict, and
:func:`solver_path` says which solver either takes for given inputs.
"""

from .layer import ENUMERATION_MAX_CANDIDATES, QPSolution, solve_qp
from .problem import QPInputError
from .relaxable import RelaxableSolution, solve_relaxable, solver_path
from .status import QPStatus

__all__ = ["ENUMERATION_MAX_CANDIDATES", "QPInputError", "QPSolution", "QPStatus", "RelaxableSolution", "solve_qp",
           "solve_relaxable", "solver_path"]
