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

The layer is thin over three parts, one job each:

- :mod:`.assembly` builds the QP once, evaluated by torch (differentiable, any device) or by the
  compiled kernels (rollouts: CPU, no gradient, every part has a kernel);
- :mod:`.infeasibility` is the policy (measured, never NaN): the hard QP; where its rows conflict,
  every relaxable CBF row softened by one shared slack ``σ ≥ 0`` costing ``½ relax_weight σ²``;
  where even that fails, the dynamics model's ``fallback_control``; each flagged per agent in
  :class:`SafetyInfo`;
- :mod:`hmarl_cbf.qp.relaxable` solves, and chooses its path (:func:`~hmarl_cbf.qp.relaxable.solver_path`).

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

from ..qp import QPStatus, solve_qp, solver_path
from .assembly import CompiledBackend, QPAssembly, TorchBackend
from .barriers import Barrier
from .clf import CLF
from .dynamics import ControlAffineDynamics
from .infeasibility import solve_with_policy
from .params import QPParameterSpec
from .slack_elimination import solve_slacks_eliminated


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

    def fields(self, prefix: str = "") -> dict[str, torch.Tensor]:
        """Every tensor by a flat name (``prefix + "x"``, ``"others/agent"``, ..., ``"u_lb"``), bounds
        shared by all agents (``[nu]``) expanded to ``x``'s batch dims: e.g. a replay buffer's fields."""
        batch = self.x.shape[:-1]
        out = {"x": self.x}
        for group in ("others", "masks", "context", "targets"):
            out.update({f"{group}/{k}": v for k, v in getattr(self, group).items()})
        out.update({k: getattr(self, k) for k in ("u_lb", "u_ub", "u_ref") if getattr(self, k) is not None})
        return {prefix + k: (v.expand(*batch, -1) if v.dim() == 1 else v) for k, v in out.items()}

    @staticmethod
    def from_fields(fields: dict[str, torch.Tensor], prefix: str = "") -> SafetyInputs:
        """The inverse of :meth:`fields` (keys without ``prefix`` are ignored)."""
        inputs = SafetyInputs(x=fields[prefix + "x"])
        for key, v in fields.items():
            if not key.startswith(prefix) or key == prefix + "x":
                continue
            name = key[len(prefix):]
            if "/" in name:
                group, k = name.split("/", 1)
                getattr(inputs, group)[k] = v
            else:
                setattr(inputs, name, v)
        return inputs

    def map(self, fn) -> SafetyInputs:
        """The same inputs with ``fn`` applied to every tensor of :meth:`fields` (e.g.
        ``lambda t: t[live]`` to pick agent-steps)."""
        return SafetyInputs.from_fields({k: fn(v) for k, v in self.fields().items()})

    @staticmethod
    def stack(steps: list[SafetyInputs]) -> SafetyInputs:
        """The inputs of consecutive steps (``[B, N, ...]`` each) as one ``[T, B, N, ...]``."""
        per_step = [s.fields() for s in steps]
        return SafetyInputs.from_fields({k: torch.stack([f[k] for f in per_step]) for k in per_step[0]})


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
        h_default: default of every entry of ``φ_H``.
        warm_start: try the previous call's active sets first (see the module docstring).
        eliminate_slacks: two controls only; where the torch methods solve the QP (off the
            CPU, or an explicit torch ``method``), solve the CLF slacks in closed form
            (:mod:`.slack_elimination`) instead of one QP over ``[u, e]``. The same solution;
            faster there with two CLFs (MetaDrive), slower with one (LiDAR), see
            docs/benchmarks.md. On the CPU the compiled solver's joint QP is faster, gradients
            included. Not warm-started.
        relax_by_value: the relaxation of an infeasible QP softens each relaxable row in
            proportion to ``1 + b`` (its barrier value at the current state; the row is divided
            by it, which leaves the hard QP as it was): a row far from its boundary (a vehicle
            20 m away whose quartic barrier asks for a hard swerve) gives way before one near
            it (the vehicle just ahead). ``False``: one shared slack for every relaxable row.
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
        relax_by_value: bool = False,
    ):
        super().__init__()
        if eliminate_slacks and dynamics.control_dim != 2:
            raise ValueError(f"eliminate_slacks needs two controls (two-variable QPs), {type(dynamics).__name__} "
                             f"has {dynamics.control_dim}; use eliminate_slacks=False")
        names = [b.name for b in barriers] + [c.name for c in clfs or []]
        if len(set(names)) != len(names):
            raise ValueError(f"barrier / CLF names must be unique, got {names}")
        self.dynamics, self.barriers, self.clfs = dynamics, list(barriers), list(clfs or [])
        self.assembly = QPAssembly(dynamics, self.barriers, self.clfs, relax_by_value)
        self.phi_max, self.relax_weight, self.method = phi_max, relax_weight, method
        self.warm_start, self.eliminate_slacks, self._last = warm_start, eliminate_slacks, {}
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
        self._slices = spec.slices()

    def constraint_rows(self, inputs: SafetyInputs, phi: dict[str, torch.Tensor], as_bounds: bool = False):
        """CBF rows ``G [B,N,M,nu]``, ``h [B,N,M]`` and barrier values ``{family: [B,N,K]}`` (torch) of the
        families whose ``as_bounds`` flag equals ``as_bounds``; ``phi``: split parameters ``{name: [B,N,size]}``
        (or broadcastable). Masked slots get ``G = 0, h = +inf``."""
        x = inputs.x
        B, N, _ = x.shape
        be = TorchBackend(self.dynamics, B * N, x)
        p = {k: v.to(x.dtype).expand(B, N, -1).reshape(B * N, -1) for k, v in phi.items()}
        blocks, values = self.assembly.barrier_blocks(inputs, p, be)
        picked = [(G, h) for flag, _, G, h in blocks if flag == as_bounds]
        kept = {b.name for b in self.barriers if b.as_bounds == as_bounds}
        values = {k: v.reshape(B, N, -1) for k, v in values.items() if k in kept}
        if not picked:
            return x.new_zeros(B, N, 0, self.dynamics.control_dim), x.new_zeros(B, N, 0), values
        G, h = torch.cat([g for g, _ in picked], 1), torch.cat([h for _, h in picked], 1)
        return G.reshape(B, N, *G.shape[1:]), h.reshape(B, N, -1), values

    def reset_warm_start(self) -> None:
        """Forget the previous solutions (the next call solves from scratch)."""
        self._last = {}

    def forward(self, inputs: SafetyInputs, phi: torch.Tensor):
        """Controls ``u [B, N, nu]`` and :class:`SafetyInfo` for parameters ``φ [B, N, dim]``.

        ``φ`` must already lie in ``(0, φ_max]`` (use ``self.spec.squash`` on network outputs).
        """
        return self._filter(inputs, phi, self.clfs, None)

    def certify(self, inputs: SafetyInputs, u_nominal: torch.Tensor, phi: torch.Tensor | None = None):
        """Stand-alone safety filter: ``argmin ½‖u − u_nominal‖²`` subject to every CBF.

        Args:
            u_nominal: ``[B, N, nu]`` controls of any controller.
            phi: QP parameters (CBF gains and shapes are used); default: ``spec.default()``.
        Returns ``(u_safe [B, N, nu], SafetyInfo)``.
        """
        if phi is None:
            phi = self.spec.default(inputs.x.dtype).to(inputs.x.device)
        return self._filter(inputs, phi, [], u_nominal)

    def control_box(self, inputs: SafetyInputs) -> tuple[torch.Tensor, torch.Tensor]:
        """``(u_lb, u_ub)``, each ``[B, N, nu]``: the controls' bounds (given, else the model's)."""
        x = inputs.x
        shape = (*x.shape[:2], self.dynamics.control_dim)
        defaults = self.dynamics.control_bounds()
        return tuple((given if given is not None else d).to(x).expand(shape)
                     for given, d in ((inputs.u_lb, defaults[0]), (inputs.u_ub, defaults[1])))

    def _backend(self, inputs: SafetyInputs, clfs: list[CLF], *tensors):
        """The compiled backend when the call is a rollout's (the compiled solver, no gradient)
        and every part of the QP has a kernel for this model; else the torch backend."""
        x = inputs.x
        A = x.shape[0] * x.shape[1]
        plan = self.assembly.compiled_plan(len(clfs))
        if plan is not None:
            every = [x, inputs.u_lb, inputs.u_ub, inputs.u_ref, *tensors, *inputs.others.values(),
                     *inputs.context.values(), *inputs.targets.values()]
            if solver_path(self.method, *every) == "compiled":
                return CompiledBackend(plan, A, self.assembly.constants)
        return TorchBackend(self.dynamics, A, x)

    def _flat_phi(self, phi: torch.Tensor, x: torch.Tensor, be) -> dict:
        """``φ`` (anything that broadcasts to ``[B, N, dim]``) as flat entries ``{name: [B·N, size]}``."""
        B, N = x.shape[:2]
        if phi.shape[-1] != self.spec.dim:
            raise ValueError(f"QP parameters have size {phi.shape[-1]}, expected {self.spec.dim}")
        if isinstance(be, TorchBackend):
            flat = phi.to(x.dtype).expand(B, N, -1).reshape(B * N, -1)
        else:
            flat = np.asarray(phi.detach().numpy(), np.float64)
            flat = np.broadcast_to(flat, (B, N, self.spec.dim)).reshape(B * N, self.spec.dim)
        return {k: flat[:, s] for k, s in self._slices.items()}

    def _filter(self, inputs: SafetyInputs, phi: torch.Tensor, clfs: list[CLF], u_nominal: torch.Tensor | None):
        """The QP of :meth:`forward` (``u_nominal`` None) or :meth:`certify`, assembled, solved
        under the infeasibility policy."""
        x = inputs.x
        B, N, _ = x.shape
        be = self._backend(inputs, clfs, phi, u_nominal)
        p = self._flat_phi(phi, x, be)
        if u_nominal is None:
            H_diag, F_u = p["H"], p["F"] - self.phi_max / 2
            if inputs.u_ref is not None:
                F_u = F_u - p["H"] * be.flat(inputs.u_ref.to(x.dtype))
        else:
            H_diag, F_u = be.full((B * N, self.dynamics.control_dim), 1.0), -be.flat(u_nominal.to(x.dtype))
        qp = self.assembly.assemble(inputs, p, H_diag, F_u, clfs, be)
        start = time.perf_counter()
        out = solve_with_policy(qp, self.dynamics, x.reshape(B * N, -1), self.relax_weight, self.method,
                                self._hard_solve("clf" if clfs else "filter", len(clfs)))
        solve_ms = (time.perf_counter() - start) * 1000.0
        as_t = lambda a: torch.from_numpy(a).to(x.dtype) if isinstance(a, np.ndarray) else a  # noqa: E731
        nu = self.dynamics.control_dim
        info = SafetyInfo(
            barrier_values={k: as_t(v).reshape(B, N, -1) for k, v in qp.values.items()},
            min_barrier=as_t(qp.min_barrier).reshape(B, N),
            status=out.status.reshape(B, N),
            infeasible=(out.status == QPStatus.INFEASIBLE).reshape(B, N),
            relaxed=out.relaxed.reshape(B, N),
            relaxation=out.relaxation.reshape(B, N),
            fallback=out.fallback.reshape(B, N),
            clf_slack=out.z[:, nu:].detach().reshape(B, N, -1),
            solve_ms=solve_ms,
        )
        return out.z[:, :nu].reshape(B, N, nu), info

    def _hard_solve(self, key: str, nc: int):
        """The torch paths' solve of the hard QP: with eliminated CLF slacks where the torch
        methods run, else :func:`solve_qp` warm-started from the last solution of the same kind
        (``key``; the torch methods' enumeration only: the compiled solver has no use for a guess)."""
        def solve(H, F, G, h, lb, ub):
            torch_methods = solver_path(self.method, H) == "torch"
            if nc and self.eliminate_slacks and torch_methods:
                return solve_slacks_eliminated(H, F, G, h, lb, ub, self.dynamics.control_dim, nc, self.method)
            warm = self.warm_start and torch_methods
            sol = solve_qp(H, F, G, h, lb, ub, method=self.method, validate=False,
                           warm_start=self._last.get(key) if warm else None)
            if warm:  # keep only what the next guess needs (no autograd graph)
                self._last[key] = replace(sol, x=sol.x.detach(), lam=sol.lam.detach(),
                                         lam_lb=sol.lam_lb.detach(), lam_ub=sol.lam_ub.detach())
            return sol.x, sol.status
        return solve
