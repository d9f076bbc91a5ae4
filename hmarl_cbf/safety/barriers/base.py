"""What a barrier family is: :class:`Barrier`, and its closed-form rows per dynamics model (:class:`RowForm`)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from ..class_k import ClassKName, get_class_k
from ..lie import DriftFn

#: ``fn(x [..., nx], y [..., ny] | None, shape [..., n_shape]) -> b [...]`` (or ``[..., K]``).
ShapedBarrierFn = Callable[[torch.Tensor, torch.Tensor | None, torch.Tensor], torch.Tensor]


@dataclass(frozen=True)
class RowForm:
    """A family's closed-form rows for one dynamics model, both backends side by side.

    Attributes:
        rows: torch ``(x, y, shape, dyn, gains) -> (G, h, b)`` (any leading dims; the autodiff rows
            of the family's ``fn``, in closed form: tested against them).
        kernel: ``dyn -> rows`` giving the same rows as a numpy function for rollouts (contract in
            :mod:`..compiled`; tested against ``rows``), or ``None`` (rollouts keep the torch rows).
    """

    rows: Callable
    kernel: Callable | None = None


@dataclass
class Barrier:
    """One family of barrier constraints.

    Attributes:
        name: unique name (used for parameter names, e.g. ``cbf/agents/alpha``).
        fn: the barrier, see :data:`ShapedBarrierFn`; ``b ≥ 0`` is safe.
        relative_degree: 1 (control appears in ``ḃ``) or 2 (HOCBF, paper eq. ``HOCBF``).
        needs_other: evaluated per (agent, other object) pair; else per agent.
        n_values: barriers per agent of a state family (ignored when ``needs_other``).
        drift: ``ẏ = drift(y)`` of the other object (``None``: static).
        class_k: class-K function name of every order.
        n_shape_params: number of learnable shape parameters.
        alpha_default, shape_default: default parameter values (in ``(0, φ_max]``).
        forms: closed-form rows per dynamics model class (looked up along the model's MRO);
            a model without one gets the autodiff rows of ``fn``.
        requires_form: the family exists only for the models in ``forms`` with the linear class-K
            function (its rows are not the autodiff rows of ``fn``, e.g. a saturated class-K
            term): anything else is a configuration error.
        share: this agent's share of a reciprocal constraint: the row ``G u ≤ h`` becomes
            ``G u ≤ share·h``. With ``0.5`` for agent–agent barriers that *both* agents
            enforce, the two rows add up to the full CBF condition of the pair (each agent
            takes half of the required correction, instead of assuming the other does not
            react).
        learned_orders: the HOCBF orders whose class-K gain the policy sets through ``φ``
            (default: all); the others stay at ``alpha_default``. A first-order gain that
            changes from step to step can make ``ψ₁ = ḃ + k₁b`` jump below zero and break
            forward invariance, while any second-order gain in ``(0, 1/dt]`` keeps it.
        learn_shape: whether ``φ`` sets the shape parameters (else ``shape_default``); a
            radius that changes between steps, or differs between the two agents of a
            reciprocal pair, breaks the same argument.
        as_bounds: every row of the family involves a single control (e.g. a wall under the
            double integrator), so it is folded into that control's bounds instead of adding
            QP rows; the CBF relaxation of infeasible QPs still relaxes it.
        relaxable: whether the CBF relaxation of an infeasible QP may soften this family's
            rows (``False``: they stay hard there too — a road edge that must not be traded for
            a neighbour's clearance; if the hard rows alone admit no control, the fallback acts).
        fuse_key: families with the same key (and adjacent in the layer's list) compute the
            same rows from the same kind of objects, so the layer evaluates them in one call
            on their concatenated objects, each slot with its own family's gains (fewer tensor
            operations; the rows are identical). ``None``: evaluated alone.
    """

    name: str
    fn: ShapedBarrierFn
    relative_degree: int = 1
    needs_other: bool = True
    n_values: int = 1
    drift: DriftFn | None = None
    class_k: ClassKName = "linear"
    n_shape_params: int = 0
    alpha_default: float = 1.0
    shape_default: list[float] = field(default_factory=list)
    forms: dict[type, RowForm] = field(default_factory=dict)
    requires_form: bool = False
    share: float = 1.0
    as_bounds: bool = False
    learned_orders: tuple[int, ...] | None = None
    learn_shape: bool = True
    relaxable: bool = True
    fuse_key: tuple | None = None

    def __post_init__(self):
        if self.learned_orders is None:
            self.learned_orders = tuple(range(self.relative_degree))
        self.learned_orders = tuple(self.learned_orders)
        if any(k not in range(self.relative_degree) for k in self.learned_orders):
            raise ValueError(f"barrier {self.name!r}: learned_orders must be in 0..{self.relative_degree - 1}")
        if not 0.0 < self.share <= 1.0:
            raise ValueError(f"barrier {self.name!r}: share must be in (0, 1]")
        if self.relative_degree not in (1, 2):
            raise ValueError(f"barrier {self.name!r}: relative_degree must be 1 or 2")
        if len(self.shape_default) != self.n_shape_params:
            raise ValueError(f"barrier {self.name!r}: need {self.n_shape_params} shape defaults")
        get_class_k(self.class_k)

    def form(self, dyn) -> RowForm | None:
        """The closed form for ``dyn`` (nearest class of its MRO), else ``None`` (autodiff rows)."""
        if not self.requires_form or self.class_k == "linear":
            for cls in type(dyn).__mro__:
                if cls in self.forms:
                    return self.forms[cls]
        if self.requires_form:
            models = " or ".join(sorted(c.__name__ for c in self.forms)) or "no model"
            raise ValueError(f"barrier {self.name!r} needs {models} dynamics and a linear class-K function, "
                             f"got {type(dyn).__name__} and {self.class_k!r}")
        return None

    def analytic(self, x, y, shape, dyn, gains):
        """Closed-form rows ``(G, h, b)`` for ``dyn``, or ``None`` where there are none."""
        form = self.form(dyn)
        return form.rows(x, y, shape, dyn, gains) if form is not None else None

    def compiled(self, dyn):
        """The numpy rows function for ``dyn`` (rollouts), or ``None``."""
        form = self.form(dyn)
        return form.kernel(dyn) if form is not None and form.kernel is not None else None


def linear_forms(class_k: str, forms: dict[type, RowForm]) -> dict[type, RowForm]:
    """``forms`` where they apply: every closed form here is for the linear class-K function."""
    return forms if class_k == "linear" else {}


def constant_velocity(pos: tuple[int, int], vel: tuple[int, int]) -> DriftFn:
    """``ẏ``: the other object's positions ``pos`` move at its velocities ``vel``."""
    def drift(y):
        d = torch.zeros_like(y)
        d[..., list(pos)] = y[..., list(vel)]
        return d

    return drift


def per_slot(values, mask):
    """``[A]`` per-agent values as ``[A, K]`` (one per slot of ``mask``)."""
    return np.ascontiguousarray(np.broadcast_to(values[:, None], mask.shape))


def hocbf_rhs(lf, bdot, b, gains):
    """``h`` of a linear class-K HOCBF row: ``L_f ψ₁ + k₂ ψ₁`` with ``ψ₁ = ḃ + k₁ b``, ``L_f ψ₁ = lf + k₁ ḃ``."""
    k1, k2 = gains[..., 0], gains[..., 1]
    return lf + k1 * bdot + k2 * (bdot + k1 * b)
