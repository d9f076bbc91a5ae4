"""The safety layer: learned QP parameters ``φ`` + safety features -> certified controls.

For every agent it builds and solves the QP of paper eq. ``QP_CBF`` over ``[u, e]``
(controls and one slack per CLF):

    min  ½ (u − u_ref)ᵀ diag(φ_H) (u − u_ref) + (φ_F − φ_max/2)ᵀ u + ½ Σ_j φ_e,j e_j²
    s.t. CBF / HOCBF rows of every barrier family        (hard)
         L_f V_j + L_g V_j u + φ_v,j V_j ≤ e_j            (soft, one per CLF)
         u_lb ≤ u ≤ u_ub                                 (hard)

``F`` is centred (``φ_F − φ_max/2``) so that, with every parameter in ``(0, φ_max]``, the linear
cost can still point either way; ``u_ref`` (:attr:`SafetyInputs.u_ref`, default 0) is the
env's nominal control, e.g. the steering that follows the lane (the same QP as the paper's,
with ``F = φ_F − φ_max/2 − diag(φ_H) u_ref``); the slack penalty is quadratic (the paper writes it linear)
to keep the QP strictly convex, which its KKT gradient needs.

**Infeasibility policy** (measured, never NaN): when the hard rows conflict, the agent's QP is
solved again with every CBF row relaxed by one shared slack ``σ ≥ 0`` costing
``½ relax_weight σ²`` (the smallest violation the controls allow); if even that fails
(non-finite features), the dynamics model's emergency ``fallback_control`` is applied. Both
are flagged per agent in :class:`SafetyInfo`.

**Two paths, one answer.** Without gradients on the CPU (rollouts) the joint QP and the
relaxed QP of the infeasible agents are solved in one compiled pass
(:func:`~hmarl_cbf.qp.active_set.solve_relaxable`), its rows built by compiled kernels where every
barrier family and CLF has one (:mod:`.compiled`). Otherwise the differentiable path below
runs :func:`~hmarl_cbf.qp.solve_qp` (on the CPU its compiled forward, with the implicit backward).

**Warm start** (the torch methods' enumeration): consecutive env steps mostly keep each
agent's active set, so the layer passes its previous solution to
:func:`~hmarl_cbf.qp.solve_qp` (``warm_start``): agents whose last active set still satisfies
the KKT conditions are solved by one linear solve, the rest are enumerated. Exact either way;
:meth:`SafetyLayer.reset_warm_start` forgets it (rollouts call it at their start, so an
episode does not depend on what the layer solved before). The compiled solver ignores it.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace

import numpy as np
import torch

from ..qp import QPStatus, active_set, solve_qp
from ..qp.layer import needs_grad, uses_active_set
from . import compiled
from .barriers import Barrier
from .class_k import get_class_k
from .clf import CLF
from .dynamics import ControlAffineDynamics
from .lie import cbf_rows, clf_rows
from .params import QPParameterSpec

#: The configuration error of an as-bounds family whose rows are not bounds.
MULTI_CONTROL_BOUND_ROW = ("a barrier family with as_bounds=True produced a row that involves several controls; "
                           "use as_bounds=False for it")

_NP_FLOAT = {torch.float32: np.float32, torch.float64: np.float64}


def _flat_np(t: torch.Tensor, A: int, kind=np.float64) -> np.ndarray:
    """A ``[B, N, ...]`` CPU tensor as a C-contiguous ``[B·N, ...]`` numpy array of ``kind``."""
    a = t.detach().numpy()
    return np.ascontiguousarray(a.reshape(A, *a.shape[2:]), dtype=kind)


@dataclass
class SafetyInputs:
    """Safety features of a batch of agents (``B`` envs × ``N`` agents).

    Attributes:
        x: ``[B, N, nx]`` ego states in the dynamics model's layout.
        others: per pairwise barrier family, the other objects ``[B, N, K, ny]``.
        masks: per pairwise family, which of the ``K`` slots are real ``[B, N, K]`` (bool).
        context: per state family that needs it, per-agent data ``[B, N, ny]``.
        targets: per CLF, its target ``[B, N, target_dim]`` (set by the active skill).
        u_lb, u_ub: control bounds ``[B, N, nu]`` or ``[nu]``; default: the dynamics model's.
        u_ref: ``[B, N, nu]`` the control the QP's quadratic cost is centred on (the env's
            nominal control); default: 0. :meth:`SafetyLayer.certify` centres on its
            ``u_nominal`` instead.
    """

    x: torch.Tensor
    others: dict[str, torch.Tensor] = field(default_factory=dict)
    masks: dict[str, torch.Tensor] = field(default_factory=dict)
    context: dict[str, torch.Tensor] = field(default_factory=dict)
    targets: dict[str, torch.Tensor] = field(default_factory=dict)
    u_lb: torch.Tensor | None = None
    u_ub: torch.Tensor | None = None
    u_ref: torch.Tensor | None = None


@dataclass
class SafetyInfo:
    """Per-agent diagnostics of one safety-layer call (shapes ``[B, N]`` unless noted).

    Attributes:
        barrier_values: per family, ``b`` at the current state ``[B, N, K]`` (``+inf`` = padding).
        min_barrier: minimum barrier value over all families.
        status: :class:`~hmarl_cbf.qp.QPStatus` of the hard QP.
        infeasible: the hard QP had no solution within the control bounds.
        relaxed: the controls come from the CBF-relaxed QP; ``relaxation`` is its ``σ``.
        fallback: the emergency fallback control was used.
        clf_slack: ``[B, N, n_clf]`` CLF slacks ``e``.
        solve_ms: wall time of the QP solves [ms].
    """

    barrier_values: dict[str, torch.Tensor]
    min_barrier: torch.Tensor
    status: torch.Tensor
    infeasible: torch.Tensor
    relaxed: torch.Tensor
    relaxation: torch.Tensor
    fallback: torch.Tensor
    clf_slack: torch.Tensor
    solve_ms: float

    def summary(self) -> dict[str, float]:
        """Scalar diagnostics (METRICS.md names) over all agents of the batch."""
        finite = self.min_barrier[torch.isfinite(self.min_barrier)]
        return {
            "min_barrier": float(finite.min()) if finite.numel() else float("nan"),
            "violations": int((finite < 0).sum()),
            "qp_infeasible_rate": float(self.infeasible.float().mean()),
            "qp_fallback_rate": float(self.fallback.float().mean()),
            "qp_relaxed_rate": float(self.relaxed.float().mean()),
            "mean_slack": float(self.clf_slack.abs().mean()) if self.clf_slack.numel() else 0.0,
            "qp_solve_ms": self.solve_ms,
        }


class SafetyLayer(torch.nn.Module):
    """Maps QP parameters ``φ`` and :class:`SafetyInputs` to controls that satisfy every CBF.

    Args:
        dynamics: control-affine model of one agent.
        barriers: barrier families (hard constraints).
        clfs: CLFs (soft constraints), tracked targets set by the skills.
        phi_max: upper bound of every QP parameter.
        relax_weight: weight ``ρ`` of the CBF relaxation used only for infeasible QPs.
        method: QP method passed to :func:`~hmarl_cbf.qp.solve_qp`.
        warm_start: try the previous call's active sets first (see the module docstring).
        eliminate_slacks: two controls only; where the torch methods solve the QP (off the
            CPU, or an explicit torch ``method``), solve the CLF slacks in closed form (one
            two-variable QP per CLF activity pattern, :meth:`_solve_slacks_eliminated`) instead
            of one QP over ``[u, e]``. The same solution; faster there with two CLFs
            (MetaDrive), slower with one (LiDAR), see docs/benchmarks.md. On the CPU the
            compiled solver's joint QP is faster, gradients included. Not warm-started.
    """

    def __init__(
        self,
        dynamics: ControlAffineDynamics,
        barriers: list[Barrier],
        clfs: list[CLF] | None = None,
        phi_max: float = 10.0,
        relax_weight: float = 1e4,
        method: str = "auto",
        h_default: float = 1.0,
        warm_start: bool = True,
        eliminate_slacks: bool = False,
    ):
        super().__init__()
        self.warm_start, self._last, self._plans = warm_start, {}, {}
        self._slices, self._default_bounds = None, None
        self._row_relax = {False: np.zeros(0, np.bool_), True: np.zeros(0, np.bool_)}
        if eliminate_slacks and dynamics.control_dim != 2:
            raise ValueError(f"eliminate_slacks needs two controls (two-variable QPs), {type(dynamics).__name__} "
                             f"has {dynamics.control_dim}; use eliminate_slacks=False")
        self.eliminate_slacks = eliminate_slacks
        names = [b.name for b in barriers] + [c.name for c in clfs or []]
        if len(set(names)) != len(names):
            raise ValueError(f"barrier / CLF names must be unique, got {names}")
        self.dynamics, self.barriers, self.clfs = dynamics, list(barriers), list(clfs or [])
        self._groups = self._fuse(self.barriers)
        self.phi_max, self.relax_weight, self.method = phi_max, relax_weight, method
        nu = dynamics.control_dim
        spec = QPParameterSpec(phi_max)
        spec.add("H", [h_default] * nu)
        spec.add("F", [phi_max / 2] * nu)
        for b in self.barriers:
            orders = b.learned_orders
            if orders:
                spec.add(f"cbf/{b.name}/alpha", [b.alpha_default] * len(orders))
            if b.n_shape_params and b.learn_shape:
                spec.add(f"cbf/{b.name}/shape", b.shape_default)
        for c in self.clfs:
            spec.add(f"clf/{c.name}/rate", [c.rate_default])
            spec.add(f"clf/{c.name}/slack", [c.slack_weight_default])
        self.spec = spec

    # ------------------------------------------------------------------ rows
    def constraint_rows(self, inputs: SafetyInputs, phi: dict[str, torch.Tensor], as_bounds: bool = False):
        """CBF rows ``G [B,N,M,nu]``, ``h [B,N,M]`` and barrier values of the families whose
        ``as_bounds`` flag equals ``as_bounds``. Masked slots get ``G = 0, h = +inf``."""
        x, dyn = inputs.x, self.dynamics
        B, N, nx = x.shape
        Gs, hs, values, relax = [], [], {}, []
        for group in self._groups:
            bar = group[0]
            if bar.as_bounds != as_bounds:
                continue
            ck = get_class_k(bar.class_k)
            if bar.needs_other:
                for b in group:
                    if b.name not in inputs.others:
                        raise KeyError(f"SafetyInputs.others lacks {b.name!r} (barrier family)")
                ys = [inputs.others[b.name] for b in group]
                Ks = [y.shape[2] for y in ys]
                masks = [inputs.masks[b.name] for b in group]
                y, mask = (ys[0], masks[0]) if len(group) == 1 else (torch.cat(ys, 2), torch.cat(masks, 2))
                K = y.shape[2]
                xe = x.unsqueeze(2).expand(B, N, K, nx)
                if len(group) == 1:
                    gains = self._gains(bar, phi, x).unsqueeze(2)
                else:  # each slot with its own family's gains
                    gains = torch.cat([self._gains(b, phi, x).unsqueeze(2).expand(B, N, k, -1)
                                       for b, k in zip(group, Ks, strict=True)], 2)
                shape = self._shape(bar, phi, x).unsqueeze(2).expand(B, N, K, -1)
            else:
                gains, shape = self._gains(bar, phi, x).unsqueeze(2), self._shape(bar, phi, x)
                y, xe, Ks = inputs.context.get(bar.name), x, [bar.n_values]
                mask = inputs.masks.get(bar.name)
                if mask is None:
                    mask = torch.ones(B, N, bar.n_values, dtype=torch.bool, device=x.device)

            rows = bar.analytic(xe, y, shape, dyn, gains) if bar.analytic is not None else None
            if rows is None:
                alphas = [(lambda v, k=k, g=gains, c=ck: c(v, g[..., k]))
                          for k in range(bar.relative_degree)]
                rows = cbf_rows(lambda a, o, s=shape, f=bar.fn: f(a, o, s), xe, y, dyn, bar.drift,
                                bar.relative_degree, alphas)
            G, h, b = rows
            if bar.share != 1.0:
                h = bar.share * h
            Gs.append(torch.where(mask.unsqueeze(-1), G, torch.zeros_like(G)))
            hs.append(torch.where(mask, h, torch.full_like(h, torch.inf)))
            relax.extend([bar.relaxable] * G.shape[2])
            b = torch.where(mask, b.detach(), torch.full_like(b, torch.inf))
            values.update(zip((m.name for m in group), b.split(Ks, 2) if len(group) > 1 else [b], strict=True))
        self._row_relax[as_bounds] = np.array(relax, np.bool_)  # the relaxation's rows, in this order
        if not Gs:
            return x.new_zeros(B, N, 0, dyn.control_dim), x.new_zeros(B, N, 0), values
        return torch.cat(Gs, dim=2), torch.cat(hs, dim=2), values

    @staticmethod
    def _shape(bar: Barrier, phi: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """``[B, N, n_shape]`` shape parameters: learned from ``φ`` or the fixed defaults."""
        B, N = x.shape[:2]
        if bar.n_shape_params and not bar.learn_shape:
            return x.new_tensor(bar.shape_default).expand(B, N, -1)
        return phi.get(f"cbf/{bar.name}/shape", x.new_zeros(B, N, 0))

    @staticmethod
    def _fuse(barriers: list[Barrier]) -> list[list[Barrier]]:
        """Adjacent families with the same ``fuse_key`` (pairwise, no learned shape) as groups."""
        groups: list[list[Barrier]] = []
        for b in barriers:
            prev = groups[-1][0] if groups else None
            if (prev is not None and b.fuse_key is not None and b.fuse_key == prev.fuse_key
                    and b.needs_other and prev.needs_other and b.as_bounds == prev.as_bounds
                    and not b.n_shape_params and not prev.n_shape_params):
                groups[-1].append(b)
            else:
                groups.append([b])
        return groups

    @staticmethod
    def _gains(bar: Barrier, phi: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        """``[B, N, relative_degree]`` class-K gains: learned orders from ``φ``, the others fixed."""
        B, N = x.shape[:2]
        learned = phi.get(f"cbf/{bar.name}/alpha")
        cols = []
        for k in range(bar.relative_degree):
            if k in bar.learned_orders:
                cols.append(learned[..., bar.learned_orders.index(k)])
            else:
                cols.append(x.new_full((B, N), bar.alpha_default))
        return torch.stack(cols, -1)

    @staticmethod
    def fold_into_bounds(lb, ub, G, h):
        """Tighten ``lb, ub [B, N, nu]`` by rows ``G u ≤ h`` that involve one control each.

        Returns ``(lb', ub', crossed [B, N])``; ``crossed`` marks agents whose bounds became
        empty, or with a row that no control changes and that is violated (``G = 0``, ``h < 0``):
        their hard QP is infeasible. Differentiable through the min / max.
        """
        if G.shape[2] == 0:
            return lb, ub, torch.zeros(lb.shape[:2], dtype=torch.bool, device=lb.device)
        nonzero = SafetyLayer._check_bound_rows(G)
        ratio = h.unsqueeze(-1) / torch.where(nonzero, G, torch.ones_like(G))  # [B, N, M, nu]
        inf = torch.full_like(ratio, torch.inf)
        ub = torch.minimum(ub, torch.where(G > 0, ratio, inf).amin(2))
        lb = torch.maximum(lb, torch.where(G < 0, ratio, -inf).amax(2))
        # a row no control can change (G = 0) is infeasible when it asks 0 ≤ h < 0
        stuck = (~nonzero.any(-1) & (h < 0)).any(-1)
        return lb, ub, (lb > ub).any(-1) | stuck

    @staticmethod
    def _check_bound_rows(G):
        """``G != 0`` of as-bounds rows ``[..., nu]`` (torch or numpy), after checking each
        involves one control at most."""
        nonzero = G != 0
        if (nonzero.sum(-1) > 1).any():
            raise ValueError(MULTI_CONTROL_BOUND_ROW)
        return nonzero

    # --------------------------------------------------------------- forward
    def reset_warm_start(self) -> None:
        """Forget the previous solutions (the next call solves from scratch)."""
        self._last = {}

    def _solve_warm(self, key: str, *args, **kwargs):
        """:func:`solve_qp` warm-started from the last solution of the same kind (``key``; the
        torch methods' enumeration only: the compiled solver has no use for a guess)."""
        warm = self.warm_start and not uses_active_set(self.method, *args)
        sol = solve_qp(*args, warm_start=self._last.get(key) if warm else None, **kwargs)
        if warm:  # keep only what the next guess needs (no autograd graph)
            self._last[key] = replace(sol, x=sol.x.detach(), lam=sol.lam.detach(),
                                     lam_lb=sol.lam_lb.detach(), lam_ub=sol.lam_ub.detach())
        return sol

    def forward(self, inputs: SafetyInputs, phi: torch.Tensor):
        """Controls ``u [B, N, nu]`` and :class:`SafetyInfo` for parameters ``φ [B, N, dim]``.

        ``φ`` must already lie in ``(0, φ_max]`` (use ``self.spec.squash`` on network outputs).
        """
        plan = self._rollout_plan(inputs, self.clfs, phi)
        if plan is not None:
            pn = self._split_np(phi, inputs.x)
            F_u = pn["F"] - self.phi_max / 2
            if inputs.u_ref is not None:
                F_u = F_u - pn["H"] * _flat_np(inputs.u_ref, F_u.shape[0])
            return self._solve_compiled_rows(inputs, pn, pn["H"], F_u, self.clfs, plan)
        p = self.spec.split(phi.to(inputs.x.dtype).expand(*inputs.x.shape[:2], -1))
        H_u = torch.diag_embed(p["H"])
        F_u = p["F"] - self.phi_max / 2
        if inputs.u_ref is not None:
            F_u = F_u - p["H"] * inputs.u_ref.to(F_u.dtype)
        return self._solve(inputs, p, H_u, F_u, use_clfs=True)

    def certify(self, inputs: SafetyInputs, u_nominal: torch.Tensor, phi: torch.Tensor | None = None):
        """Stand-alone safety filter: ``argmin ½‖u − u_nominal‖²`` subject to every CBF.

        Args:
            u_nominal: ``[B, N, nu]`` controls of any controller.
            phi: QP parameters (CBF gains and shapes are used); default: ``spec.default()``.
        Returns ``(u_safe [B, N, nu], SafetyInfo)``.
        """
        x = inputs.x
        if phi is None:
            phi = self.spec.default(x.dtype).to(x.device)
        plan = self._rollout_plan(inputs, [], phi, u_nominal)
        if plan is not None:
            pn = self._split_np(phi, x)
            A, nu = x.shape[0] * x.shape[1], self.dynamics.control_dim
            return self._solve_compiled_rows(inputs, pn, np.ones((A, nu)), -_flat_np(u_nominal, A), [], plan)
        p = self.spec.split(phi.to(x.dtype).expand(*x.shape[:2], -1))
        eye = torch.eye(self.dynamics.control_dim, dtype=x.dtype, device=x.device)
        return self._solve(inputs, p, eye.expand(*x.shape[:2], -1, -1), -u_nominal, use_clfs=False)

    def _solve(self, inputs, p, H_u, F_u, use_clfs: bool):
        x, dyn = inputs.x, self.dynamics
        B, N, _ = x.shape
        nu = dyn.control_dim
        clfs = self.clfs if use_clfs else []
        Gc, hc, values = self.constraint_rows(inputs, p)
        Gb, hb, values_b = self.constraint_rows(inputs, p, as_bounds=True)
        values.update(values_b)
        nc = len(clfs)
        n = nu + nc
        pad = lambda t: torch.cat([t, x.new_zeros(*t.shape[:3], nc)], dim=-1)  # noqa: E731
        clf_G, clf_h = x.new_zeros(B, N, 0, n), x.new_zeros(B, N, 0)
        if nc:
            rows, rhs = [], []
            for j, clf in enumerate(clfs):
                if clf.name not in inputs.targets:
                    raise KeyError(f"SafetyInputs.targets lacks {clf.name!r} (CLF target)")
                rate = p[f"clf/{clf.name}/rate"]
                lg, r, _ = clf_rows(clf.fn, x, inputs.targets[clf.name], dyn, lambda v, a=rate: a[..., 0] * v,
                                    clf.grad)
                e_col = x.new_zeros(B, N, nc)
                e_col[..., j] = -1.0
                rows.append(torch.cat([lg, e_col], -1))
                rhs.append(r)
            clf_G, clf_h = torch.stack(rows, 2), torch.stack(rhs, 2)
            slack_w = torch.cat([p[f"clf/{c.name}/slack"] for c in clfs], -1)
            H = torch.cat([torch.cat([H_u, x.new_zeros(B, N, nu, nc)], -1),
                           torch.cat([x.new_zeros(B, N, nc, nu), torch.diag_embed(slack_w)], -1)], -2)
            F = torch.cat([F_u, x.new_zeros(B, N, nc)], -1)
        else:
            H, F = H_u, F_u
        lb, ub = self._bounds(inputs, x, nc)
        start = time.perf_counter()
        pieces = (H, F, Gc, hc, Gb, hb, clf_G, clf_h, lb, ub)
        if uses_active_set(self.method, *pieces) and not needs_grad(*pieces):  # rollouts
            z, status, relaxed, fallback, relaxation = self._solve_compiled(x, H, F, clf_G, clf_h, Gc, hc, Gb, hb,
                                                                            lb, ub, pad)
        else:
            z, status, relaxed, fallback, relaxation = self._solve_torch(x, H, F, H_u, F_u, clf_G, clf_h, Gc, hc, Gb,
                                                                         hb, lb, ub, pad, use_clfs,
                                                                         slack_w if nc else None)
        solve_ms = (time.perf_counter() - start) * 1000.0
        mins = [v.amin(-1) for v in values.values() if v.shape[-1]]
        min_b = torch.stack(mins, -1).amin(-1) if mins else x.new_full((B, N), torch.inf)
        return self._result(B, N, z, status, relaxed, fallback, relaxation, values, min_b, solve_ms)

    def _result(self, B, N, z, status, relaxed, fallback, relaxation, values, min_b, solve_ms):
        """``u [B, N, nu]`` and :class:`SafetyInfo` from either path's flat ``[B·N, ...]`` solve
        results, barrier values ``{family: [B, N, K]}`` and their minimum ``[B, N]``."""
        nu = self.dynamics.control_dim
        info = SafetyInfo(
            barrier_values=values,
            min_barrier=min_b,
            status=status.reshape(B, N),
            infeasible=(status == QPStatus.INFEASIBLE).reshape(B, N),
            relaxed=relaxed.reshape(B, N),
            relaxation=relaxation.reshape(B, N),
            fallback=fallback.reshape(B, N),
            clf_slack=z[:, nu:].detach().reshape(B, N, -1),
            solve_ms=solve_ms,
        )
        return z[:, :nu].reshape(B, N, nu), info

    def _rollout_plan(self, inputs: SafetyInputs, clfs: list[CLF], *tensors):
        """The compiled rows of every part of the QP (``(f_g, rows per group, CLF gradients)``,
        see :mod:`.compiled`) when the call is a rollout's (compiled solver, no gradient) and
        every part has them for this dynamics model; else ``None`` (the torch rows)."""
        key = len(clfs)
        if key not in self._plans:
            f_g = self.dynamics.compiled_f_g() if clfs else None
            rows = [g[0].compiled(self.dynamics) if g[0].compiled is not None else None for g in self._groups]
            grads = [c.compiled_grad for c in clfs]
            whole = all(r is not None for r in rows) and all(g is not None for g in grads) and (f_g or not clfs)
            self._plans[key] = (f_g, rows, grads) if whole else None
        plan = self._plans[key]
        if plan is None:
            return None
        every = [inputs.x, inputs.u_lb, inputs.u_ub, inputs.u_ref, *tensors, *inputs.others.values(),
                 *inputs.context.values(), *inputs.targets.values()]
        return plan if uses_active_set(self.method, *every) and not needs_grad(*every) else None

    def _split_np(self, phi: torch.Tensor, x: torch.Tensor) -> dict[str, np.ndarray]:
        """``φ`` (anything that broadcasts to ``[B, N, dim]``, as in :meth:`forward`) as flat
        float64 numpy entries ``[B·N, size]``."""
        B, N = x.shape[:2]
        flat = np.asarray(phi.detach().numpy(), np.float64)
        if flat.shape[-1] != self.spec.dim:
            raise ValueError(f"QP parameters have size {flat.shape[-1]}, expected {self.spec.dim}")
        flat = np.broadcast_to(flat, (B, N, self.spec.dim)).reshape(B * N, self.spec.dim)
        if self._slices is None:
            self._slices = self.spec.slices()
        return {k: flat[:, s] for k, s in self._slices.items()}

    def _solve_compiled_rows(self, inputs: SafetyInputs, pn, H_diag, F_u, clfs, plan):
        """Rollouts (CPU, no gradient) with compiled rows: the whole QP is built in numpy by the
        kernels of :mod:`.compiled` (the torch path's rows, in float64) and solved with its CBF
        relaxation in one compiled pass. ``pn``: :meth:`_split_np`; ``H_diag, F_u [B·N, nu]``.
        Returns ``u, SafetyInfo`` like :meth:`_solve`."""
        x_t = inputs.x
        B, N, _ = x_t.shape
        A, nu, nc, dtype = B * N, self.dynamics.control_dim, len(clfs), x_t.dtype
        n = nu + nc
        f_g, row_fns, grads = plan
        x = _flat_np(x_t, A)
        blocks, values = [], {}
        for group, rows_fn in zip(self._groups, row_fns, strict=True):
            bar = group[0]
            if bar.needs_other:
                for b in group:
                    if b.name not in inputs.others:
                        raise KeyError(f"SafetyInputs.others lacks {b.name!r} (barrier family)")
                ys = [_flat_np(inputs.others[b.name], A) for b in group]
                masks = [_flat_np(inputs.masks[b.name], A, np.bool_) for b in group]
                y, mask = (ys[0], masks[0]) if len(group) == 1 else (np.concatenate(ys, 1), np.concatenate(masks, 1))
                Ks = [y_.shape[1] for y_ in ys]
            else:
                y = _flat_np(inputs.context[bar.name], A) if bar.name in inputs.context else None
                m = inputs.masks.get(bar.name)
                mask = _flat_np(m, A, np.bool_) if m is not None else np.ones((A, bar.n_values), np.bool_)
                Ks = [bar.n_values]
            gains, k0 = np.empty((A, mask.shape[1], bar.relative_degree)), 0
            for b, k in zip(group, Ks, strict=True):  # each slot with its own family's gains
                gains[:, k0:k0 + k] = self._gains_np(b, pn, A)[:, None]
                k0 += k
            G, h, b = rows_fn(x, y, self._shape_np(bar, pn, A), gains, mask)
            if bar.share != 1.0:
                h = bar.share * h
            if bar.as_bounds:
                self._check_bound_rows(G)
            blocks.append((bar.as_bounds, G, h, bar.relaxable))
            k0 = 0
            for m, k in zip(group, Ks, strict=True):
                values[m.name] = b[:, k0:k0 + k]
                k0 += k
        blocks = [blk for flag in (False, True) for blk in blocks if blk[0] == flag]  # the torch path's order
        M = nc + sum(G.shape[1] for _, G, _, _ in blocks)
        relax = np.concatenate([np.zeros(nc, np.bool_)] + [np.full(G.shape[1], soft) for _, G, _, soft in blocks])
        G_all, h_all = np.zeros((A, M, n)), np.empty((A, M))
        H, F = np.zeros((A, n, n)), np.zeros((A, n))
        for i in range(nu):
            H[:, i, i] = H_diag[:, i]
        F[:, :nu] = F_u
        if nc:
            f, g = f_g(x)
            for j, (clf, grad) in enumerate(zip(clfs, grads, strict=True)):
                if clf.name not in inputs.targets:
                    raise KeyError(f"SafetyInputs.targets lacks {clf.name!r} (CLF target)")
                V, dv = grad(x, _flat_np(inputs.targets[clf.name], A))
                rate = np.ascontiguousarray(pn[f"clf/{clf.name}/rate"][:, 0])
                G_all[:, j, :nu], h_all[:, j] = compiled.clf_rows(V, dv, f, g, rate)
                G_all[:, j, nu + j] = -1.0
                H[:, nu + j, nu + j] = pn[f"clf/{clf.name}/slack"][:, 0]
        row = nc
        for _, G, h, _ in blocks:
            G_all[:, row:row + G.shape[1], :nu], h_all[:, row:row + G.shape[1]] = G, h
            row += G.shape[1]
        lb, ub = np.full((A, n), -np.inf), np.full((A, n), np.inf)
        lb[:, :nu], ub[:, :nu] = self._bounds_np(inputs, A)
        start = time.perf_counter()
        z, status, relaxed, fallback, sigma = self._solve_relaxable(x, H, F, G_all, h_all, lb, ub, relax)
        solve_ms = (time.perf_counter() - start) * 1000.0
        b_all = [v for v in values.values() if v.shape[1]]
        min_b = np.concatenate(b_all, 1).min(1) if b_all else np.full(A, np.inf)
        as_t = lambda a: torch.from_numpy(np.ascontiguousarray(a, dtype=_NP_FLOAT[dtype]))  # noqa: E731
        values = {k: as_t(v).reshape(B, N, -1) for k, v in values.items()}
        return self._result(B, N, as_t(z), torch.from_numpy(status), torch.from_numpy(relaxed),
                            torch.from_numpy(fallback), as_t(sigma), values, as_t(min_b).reshape(B, N), solve_ms)

    def _bounds_np(self, inputs: SafetyInputs, A: int) -> tuple[np.ndarray, np.ndarray]:
        """Control bounds ``[A, nu]`` (float64 numpy) of :meth:`_bounds`."""
        if self._default_bounds is None:
            self._default_bounds = tuple(t.double().numpy() for t in self.dynamics.control_bounds())
        out = []
        for given, default in zip((inputs.u_lb, inputs.u_ub), self._default_bounds, strict=True):
            if given is None:
                out.append(default)
            elif given.dim() == 1:
                out.append(np.asarray(given.detach().numpy(), np.float64))
            else:
                out.append(_flat_np(given, A))
        return out[0], out[1]

    @staticmethod
    def _gains_np(bar: Barrier, pn: dict[str, np.ndarray], A: int) -> np.ndarray:
        """:meth:`_gains` on the flat numpy parameters: ``[A, relative_degree]``."""
        gains = np.full((A, bar.relative_degree), bar.alpha_default)
        for j, k in enumerate(bar.learned_orders):
            gains[:, k] = pn[f"cbf/{bar.name}/alpha"][:, j]
        return gains

    @staticmethod
    def _shape_np(bar: Barrier, pn: dict[str, np.ndarray], A: int) -> np.ndarray:
        """:meth:`_shape` on the flat numpy parameters: ``[A, n_shape]``."""
        if bar.n_shape_params and not bar.learn_shape:
            return np.tile(np.asarray(bar.shape_default, np.float64), (A, 1))
        return np.ascontiguousarray(pn.get(f"cbf/{bar.name}/shape", np.zeros((A, 0))))

    def _fallback(self, x, lb, ub, idx):
        """``[len(idx), nu]`` the dynamics model's emergency control for agents ``idx`` of the flat
        batch, within the bounds (a fallback computed from a broken (NaN) state: zero control)."""
        nu = self.dynamics.control_dim
        u_fb = torch.nan_to_num(self.dynamics.fallback_control(x[idx]), nan=0.0, posinf=0.0, neginf=0.0)
        return torch.maximum(torch.minimum(u_fb, ub[idx, :nu]), lb[idx, :nu])

    def _solve_compiled(self, x, H, F, clf_G, clf_h, Gc, hc, Gb, hb, lb, ub, pad):
        """No gradient, CPU, torch rows: the joint QP and its CBF relaxation in one compiled pass
        (:meth:`_solve_relaxable`); the as-bounds families are plain rows. Returns flat
        ``z, status, relaxed, fallback, relaxation`` tensors."""
        B, N, _ = x.shape
        A = B * N
        self._check_bound_rows(Gb)  # the same configuration error as on the folding path
        G, h = torch.cat([clf_G, pad(Gc), pad(Gb)], 2), torch.cat([clf_h, hc, hb], 2)
        arrays = [_flat_np(t, A) for t in (x, H, F, G, h, lb, ub)]
        relax = np.concatenate([np.zeros(clf_G.shape[2], np.bool_), self._row_relax[False], self._row_relax[True]])
        z, status, relaxed, fallback, sigma = self._solve_relaxable(*arrays, relax)
        return (torch.from_numpy(z).to(x.dtype), torch.from_numpy(status), torch.from_numpy(relaxed),
                torch.from_numpy(fallback), torch.from_numpy(sigma).to(x.dtype))

    def _solve_relaxable(self, x, H, F, G, h, lb, ub, relax: np.ndarray):
        """The compiled solve of both rollout paths (flat float64 numpy): the joint QP, the
        CBF-relaxed QP where it fails (:func:`~hmarl_cbf.qp.active_set.solve_relaxable`; ``relax
        [M]`` flags the rows it softens: the relaxable families', never the CLF rows, which have
        slacks of their own), the fallback control where neither solves. Returns numpy ``z,
        status, relaxed, fallback, σ``."""
        nu = self.dynamics.control_dim
        z, status, relaxed, sigma = active_set.solve_relaxable(H, F, G, h, lb, ub, relax, self.relax_weight)
        fallback = (status != QPStatus.OPTIMAL) & ~relaxed
        if fallback.any():
            idx = fallback.nonzero()[0]
            z[idx, :nu] = self._fallback(torch.from_numpy(x), torch.from_numpy(lb), torch.from_numpy(ub),
                                         torch.from_numpy(idx)).numpy()
            z[idx, nu:] = 0.0
        return z, status, relaxed, fallback, sigma

    def _solve_torch(self, x, H, F, H_u, F_u, clf_G, clf_h, Gc, hc, Gb, hb, lb, ub, pad, use_clfs, slack_w):
        """The differentiable path: as-bounds families folded into the bounds, the hard QP by
        :func:`~hmarl_cbf.qp.solve_qp` (or with eliminated slacks), then the CBF-relaxed QP for the
        agents it leaves unsolved. Returns flat ``z, status, relaxed, fallback, relaxation``."""
        B, N, _ = x.shape
        nc, nu = clf_G.shape[2], self.dynamics.control_dim
        n = nu + nc
        lb_t, ub_t, crossed = self.fold_into_bounds(lb[..., :nu], ub[..., :nu], Gb, hb)
        # agents with empty folded bounds are solved with the plain bounds, then relaxed below
        lb_t = torch.where(crossed.unsqueeze(-1), lb[..., :nu], lb_t)
        ub_t = torch.where(crossed.unsqueeze(-1), ub[..., :nu], ub_t)

        flat = lambda t: t.reshape(B * N, *t.shape[2:])  # noqa: E731
        # the compiled solver (CPU) is faster on the joint QP, gradients included
        if nc and self.eliminate_slacks and not uses_active_set(self.method, H):
            u_r, e_r, status = self._solve_slacks_eliminated(
                flat(H_u), flat(F_u), flat(clf_G[..., :nu]), flat(clf_h), flat(slack_w), flat(Gc), flat(hc),
                flat(lb_t), flat(ub_t))
            z = torch.cat([u_r, e_r], -1)
        else:
            # CLF rows first: they are never dropped by the presolve, so they keep their slot
            # in every problem and enumeration can skip structurally singular active sets
            G, h = (torch.cat([clf_G, pad(Gc)], 2), torch.cat([clf_h, hc], 2)) if nc else (Gc, hc)
            lb_h, ub_h = torch.cat([lb_t, lb[..., nu:]], -1), torch.cat([ub_t, ub[..., nu:]], -1)
            sol = self._solve_warm("clf" if use_clfs else "filter", flat(H), flat(F), flat(G), flat(h),
                                   flat(lb_h), flat(ub_h), method=self.method, validate=False)
            z, status = sol.x, sol.status
        status = torch.where(flat(crossed), torch.full_like(status, QPStatus.INFEASIBLE), status)
        unsolved = status != QPStatus.OPTIMAL
        relaxed = torch.zeros_like(unsolved)
        fallback = torch.zeros_like(unsolved)
        relaxation = x.new_zeros(B * N)
        if unsolved.any():
            idx = unsolved.nonzero().squeeze(-1)
            # every relaxable CBF row (folded ones included) relaxed by one shared slack σ ≥ 0
            G_all = torch.cat([clf_G, pad(Gc), pad(Gb)], dim=2)
            h_all = torch.cat([clf_h, hc, hb], dim=2)
            soft = torch.from_numpy(np.concatenate([self._row_relax[False], self._row_relax[True]])).to(x.device)
            col = torch.cat([x.new_zeros(nc), -soft.to(x.dtype)]).expand(idx.numel(), -1)
            Gr = torch.cat([flat(G_all)[idx], col.unsqueeze(-1)], -1)
            Hr = torch.nn.functional.pad(flat(H)[idx], (0, 1, 0, 1))
            Hr[:, -1, -1] = self.relax_weight
            sol_r = solve_qp(Hr, torch.nn.functional.pad(flat(F)[idx], (0, 1)), Gr, flat(h_all)[idx],
                             torch.nn.functional.pad(flat(lb)[idx], (0, 1)),
                             torch.nn.functional.pad(flat(ub)[idx], (0, 1), value=torch.inf),
                             method=self.method, validate=False)
            ok = sol_r.status == QPStatus.OPTIMAL
            u_fb = self._fallback(flat(x), flat(lb), flat(ub), idx)
            u_fix = torch.where(ok.unsqueeze(-1), sol_r.x[:, :nu], u_fb)
            z_fix = torch.cat([u_fix, torch.where(ok.unsqueeze(-1), sol_r.x[:, nu:n],
                                                  torch.zeros_like(sol_r.x[:, nu:n]))], -1)
            z = z.index_put((idx,), z_fix)
            relaxed = relaxed.index_put((idx,), ok)
            fallback = fallback.index_put((idx,), ~ok)
            relaxation = relaxation.index_put((idx,), torch.where(ok, sol_r.x[:, -1].detach(),
                                                                  torch.zeros_like(ok, dtype=x.dtype)))
        return z, status, relaxed, fallback, relaxation

    def _solve_slacks_eliminated(self, H_u, F_u, c, d, w, G, h, lb, ub):
        """The hard QP with its CLF slacks eliminated (exact): controls ``[A, nu]``, slacks
        ``[A, nc]`` and status ``[A]``.

        At the optimum each slack is ``e_j = max(0, c_j·u − d_j)`` (rows ``c_j·u − e_j ≤ d_j``,
        cost ``½ w_j e_j²``, ``e`` free), so the QP over ``[u, e]`` is the convex, piecewise
        quadratic ``min ½uᵀH_u u + F_uᵀu + Σ_j ½ w_j max(0, c_j·u − d_j)²`` over ``u`` with the
        same hard rows. Each activity pattern ``P`` of the CLFs gives one QP over ``u`` alone
        (``H_u + Σ_{j∈P} w_j c_j c_jᵀ``, ``F_u − Σ_{j∈P} w_j d_j c_j``); they are all hard-feasible
        or none is, and the solution of smallest true cost is the optimum. With two controls
        that is ``2^n_clf`` two-variable QPs (closed-form enumeration) instead of one QP with
        ``2 + n_clf`` variables. Gradients flow through the chosen pattern. The patterns' costs
        are formed in float64 (``w c cᵀ`` can dwarf ``H_u``).

        Shapes (``A`` agents): H_u ``[A,nu,nu]``, F_u ``[A,nu]``, c ``[A,nc,nu]``, d, w ``[A,nc]``,
        G ``[A,M,nu]``, h ``[A,M]``, lb, ub ``[A,nu]``.
        """
        A, nc, nu = c.shape
        dtype = H_u.dtype
        H_u, F_u, c, d, w, G, h, lb, ub = (t.double() for t in (H_u, F_u, c, d, w, G, h, lb, ub))
        P = self._patterns(nc, c)  # [K, nc] 0/1
        K = P.shape[0]
        wc = w.unsqueeze(-1) * c  # [A, nc, nu]
        H_P = H_u.unsqueeze(1) + torch.einsum("kj,ajx,ajy->akxy", P, wc, c)
        F_P = F_u.unsqueeze(1) - torch.einsum("kj,ajx->akx", P, wc * d.unsqueeze(-1))
        rep = lambda t: t.unsqueeze(1).expand(A, K, *t.shape[1:])  # noqa: E731
        sol = solve_qp(H_P, F_P, rep(G), rep(h), rep(lb), rep(ub), method=self.method, validate=False)
        u = sol.x  # [A, K, nu]
        excess = (torch.einsum("akx,ajx->akj", u, c) - d.unsqueeze(1)).clamp(min=0.0)
        cost = (0.5 * torch.einsum("akx,axy,aky->ak", u, H_u, u) + torch.einsum("akx,ax->ak", u, F_u)
                + 0.5 * (w.unsqueeze(1) * excess * excess).sum(-1))
        best = torch.where(sol.status == QPStatus.OPTIMAL, cost.detach(), torch.inf).argmin(1)  # none: 0
        pick = lambda t: t.gather(1, best.view(A, 1, 1).expand(A, 1, t.shape[2])).squeeze(1)  # noqa: E731
        return pick(u).to(dtype), pick(excess).to(dtype), sol.status.gather(1, best.unsqueeze(1)).squeeze(1)

    @staticmethod
    def _patterns(nc: int, like: torch.Tensor) -> torch.Tensor:
        """``[2^nc, nc]`` every 0/1 activity pattern of ``nc`` CLFs (dtype / device of ``like``)."""
        bits = torch.arange(1 << nc, device=like.device).unsqueeze(1) >> torch.arange(nc, device=like.device)
        return (bits & 1).to(like.dtype)

    def _bounds(self, inputs: SafetyInputs, x: torch.Tensor, nc: int):
        B, N, _ = x.shape
        lo, hi = self.dynamics.control_bounds()
        lb = (inputs.u_lb if inputs.u_lb is not None else lo).to(x).expand(B, N, -1)
        ub = (inputs.u_ub if inputs.u_ub is not None else hi).to(x).expand(B, N, -1)
        inf = x.new_full((B, N, nc), torch.inf)
        return torch.cat([lb, -inf], -1), torch.cat([ub, inf], -1)
