"""The safety QP (paper eq. ``QP_CBF``), described once and evaluated by one of two backends.

Variables ``[u, e]`` (controls, one slack per CLF). Rows, in this order:

1. one CLF row per CLF, ``L_g V u − e_j ≤ −(L_f V + φ_v V)``;
2. the CBF / HOCBF rows of every barrier family that is not ``as_bounds``;
3. the rows of the ``as_bounds`` families (one control each; the torch path folds them into the
   bounds, :func:`~hmarl_cbf.qp.relaxable.fold_bound_rows`).

Cost ``½ uᵀ diag(H) u + F_uᵀ u + ½ Σ_j φ_e,j e_j²``; bounds the controls' (slacks free). Masked
slots of a pairwise family get ``G = 0, h = +inf`` (the row is unused) and barrier value ``+inf``.

:meth:`QPAssembly.assemble` writes that description once. A backend evaluates its parts:

- :class:`TorchBackend`: torch tensors on any device, differentiable (a family's closed-form
  ``analytic`` rows, else autodiff of its ``fn``; CLF rows by :func:`.lie.clf_rows`);
- :class:`CompiledBackend`: float64 numpy, every part by its compiled kernel (:mod:`.compiled`),
  for rollouts (CPU, no gradient) where every part has one.

Parameters ``p``, features and results are flat: ``A = B·N`` agents.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from . import compiled
from .barriers import Barrier
from .class_k import get_class_k
from .clf import CLF
from .dynamics import ControlAffineDynamics
from .lie import cbf_rows, clf_rows

#: The configuration error of an as-bounds family whose rows are not bounds.
MULTI_CONTROL_BOUND_ROW = ("a barrier family with as_bounds=True produced a row that involves several controls; "
                           "use as_bounds=False for it")


@dataclass
class AssembledQP:
    """One batch of safety QPs (torch tensors or float64 numpy arrays, ``A`` agents).

    Attributes:
        H ``[A, n, n]``, F ``[A, n]``, G ``[A, M, n]``, h ``[A, M]``, lb, ub ``[A, n]``.
        relax: ``[M]`` bool (numpy), the rows the CBF relaxation of an infeasible QP softens.
        bound_rows: how many of the last rows are the as-bounds families'.
        values: per family, its barrier values ``[A, K]`` at the current state (``+inf``: padding).
        min_barrier: ``[A]`` the minimum over every family.
    """

    H: torch.Tensor | np.ndarray
    F: torch.Tensor | np.ndarray
    G: torch.Tensor | np.ndarray
    h: torch.Tensor | np.ndarray
    lb: torch.Tensor | np.ndarray
    ub: torch.Tensor | np.ndarray
    relax: np.ndarray
    bound_rows: int
    values: dict
    min_barrier: torch.Tensor | np.ndarray


def check_bound_rows(G) -> None:
    """Raise :data:`MULTI_CONTROL_BOUND_ROW` when an as-bounds row ``[..., nu]`` (torch or numpy)
    involves several controls."""
    if ((G != 0).sum(-1) > 1).any():
        raise ValueError(MULTI_CONTROL_BOUND_ROW)


def fuse(barriers: list[Barrier]) -> list[list[Barrier]]:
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


class TorchBackend:
    """Torch evaluation (autograd, any device) of ``A`` agents' QPs, in the dtype of ``like``."""

    def __init__(self, dynamics: ControlAffineDynamics, A: int, like: torch.Tensor):
        self.dynamics, self.A, self.like = dynamics, A, like

    # array operations of the assembly
    def flat(self, t: torch.Tensor, boolean: bool = False) -> torch.Tensor:
        """``[B, N, ...]`` -> ``[A, ...]``."""
        return t.reshape(self.A, *t.shape[2:])

    def full(self, shape, value) -> torch.Tensor:
        return self.like.new_full(shape, value)

    def const(self, values) -> torch.Tensor:
        return self.like.new_tensor(values)

    def vector(self, t: torch.Tensor) -> torch.Tensor:
        return t.to(self.like)

    @staticmethod
    def copy(a: torch.Tensor) -> torch.Tensor:
        return a.clone()

    def tile(self, a: torch.Tensor) -> torch.Tensor:
        """``[...]`` -> ``[A, ...]``."""
        return a.expand(self.A, *a.shape)

    def mask(self, K: int) -> torch.Tensor:
        return torch.ones(self.A, K, dtype=torch.bool, device=self.like.device)

    @staticmethod
    def constant(key, make):
        """A structural constant of the QP (``make()``; the torch backend builds it each call)."""
        return make()

    stack, cat = staticmethod(torch.stack), staticmethod(torch.cat)

    @staticmethod
    def repeat(a: torch.Tensor, k: int) -> torch.Tensor:
        """``[A, ...]`` -> ``[A, k, ...]``."""
        return a.unsqueeze(1).expand(a.shape[0], k, *a.shape[1:])

    @staticmethod
    def diag(d: torch.Tensor) -> torch.Tensor:
        return torch.diag_embed(d)

    @staticmethod
    def amin(a: torch.Tensor) -> torch.Tensor:
        return a.amin(1)

    @staticmethod
    def scale_by_value(G: torch.Tensor, h: torch.Tensor, b: torch.Tensor):
        """Rows ``G [A, K, n], h [A, K]`` divided by ``1 + max(b, 0)`` (``b`` detached; padding: 1)."""
        b = b.detach()
        w = 1.0 + torch.where(torch.isfinite(b), b.clamp(min=0.0), torch.zeros_like(b))
        return G / w.unsqueeze(-1), h / w

    # the parts
    def barrier_rows(self, index: int, group: list[Barrier], x, y, shape, gains, mask):
        """``G [A, K, nu], h [A, K], b [A, K]`` of a group, masked."""
        bar = group[0]
        if bar.needs_other:
            K = y.shape[1]
            x, shape = self.repeat(x, K), self.repeat(shape, K)
        rows = bar.analytic(x, y, shape, self.dynamics, gains)  # None: no closed form for this model
        if rows is None:
            ck = get_class_k(bar.class_k)
            alphas = [(lambda v, k=k, c=ck: c(v, gains[..., k])) for k in range(bar.relative_degree)]
            rows = cbf_rows(lambda a, o: bar.fn(a, o, shape), x, y, self.dynamics, bar.drift, bar.relative_degree,
                            alphas)
        G, h, b = rows
        inf = torch.full_like(h, torch.inf)
        return (torch.where(mask.unsqueeze(-1), G, torch.zeros_like(G)), torch.where(mask, h, inf),
                torch.where(mask, b.detach(), inf))

    def clf_row(self, index: int, clf: CLF, x, target, rate):
        """``lg [A, nu]``, ``rhs [A]`` of the CLF row ``lg·u − e ≤ rhs``."""
        lg, rhs, _ = clf_rows(clf.fn, x, target, self.dynamics, lambda v: rate * v, clf.grad)
        return lg, rhs


class CompiledBackend:
    """Float64 numpy evaluation by the compiled kernels of ``plan`` (:meth:`QPAssembly.compiled_plan`)."""

    def __init__(self, plan, A: int, constants: dict | None = None):
        self.f_g, self.rows, self.grads = plan
        self.A, self._fg = A, None
        self._constants = {} if constants is None else constants

    def flat(self, t: torch.Tensor, boolean: bool = False) -> np.ndarray:
        """A ``[B, N, ...]`` CPU tensor as a C-contiguous ``[A, ...]`` float64 (or bool) array."""
        a = t.detach().numpy()
        return np.ascontiguousarray(a.reshape(self.A, *a.shape[2:]), dtype=np.bool_ if boolean else np.float64)

    def full(self, shape, value) -> np.ndarray:
        return np.full(shape, value, np.float64)

    def const(self, values) -> np.ndarray:
        return np.asarray(values, np.float64)

    @staticmethod
    def vector(t: torch.Tensor) -> np.ndarray:
        return np.asarray(t.detach().numpy(), np.float64)

    @staticmethod
    def copy(a: np.ndarray) -> np.ndarray:
        return a.copy()

    def tile(self, a: np.ndarray) -> np.ndarray:
        return np.repeat(a[None], self.A, axis=0)

    def mask(self, K: int) -> np.ndarray:
        return np.ones((self.A, K), np.bool_)

    def constant(self, key, make):
        """A structural constant of the QP (slack columns, paddings, fixed gains), built once per
        ``key`` and kept by the assembly: only ever read (copied into the QP's arrays)."""
        if key not in self._constants:
            self._constants[key] = make()
        return self._constants[key]

    @staticmethod
    def stack(arrays, axis):
        if axis != 1:
            return np.stack(arrays, axis)
        first = arrays[0]  # (np.stack's own checks cost more than the copy at these sizes)
        out = np.empty((first.shape[0], len(arrays), *first.shape[1:]), np.result_type(*arrays))
        for i, a in enumerate(arrays):
            out[:, i] = a
        return out

    @staticmethod
    def cat(arrays, axis):
        return np.concatenate(arrays, axis)

    @staticmethod
    def repeat(a: np.ndarray, k: int) -> np.ndarray:
        return np.repeat(a[:, None], k, axis=1)

    @staticmethod
    def diag(d: np.ndarray) -> np.ndarray:
        A, n = d.shape
        out = np.zeros((A, n, n))
        out[:, np.arange(n), np.arange(n)] = d
        return out

    @staticmethod
    def amin(a: np.ndarray) -> np.ndarray:
        return a.min(1)

    @staticmethod
    def scale_by_value(G: np.ndarray, h: np.ndarray, b: np.ndarray):
        w = 1.0 + np.where(np.isfinite(b), np.maximum(b, 0.0), 0.0)
        return G / w[..., None], h / w

    def barrier_rows(self, index: int, group: list[Barrier], x, y, shape, gains, mask):
        return self.rows[index](x, y, np.ascontiguousarray(shape), gains, mask)

    def clf_row(self, index: int, clf: CLF, x, target, rate):
        if self._fg is None:
            self._fg = self.f_g(x)
        V, dv = self.grads[index](x, target)
        return compiled.clf_rows(V, dv, *self._fg, np.ascontiguousarray(rate))


class QPAssembly:
    """Builds the safety QPs of one dynamics model, barrier families and CLFs (see the module docstring)."""

    def __init__(self, dynamics: ControlAffineDynamics, barriers: list[Barrier], clfs: list[CLF],
                 relax_by_value: bool = False):
        self.dynamics, self.barriers, self.clfs = dynamics, barriers, clfs
        self.relax_by_value = relax_by_value
        self.groups = fuse(barriers)
        self._plans: dict[int, tuple | None] = {}
        self._default_bounds: dict[tuple[int, int], tuple] = {}  # compiled backend
        self._relax: dict[tuple, np.ndarray] = {}  # the relaxation's row flags per row layout
        self.constants: dict = {}  # the compiled backend's structural constants

    def compiled_plan(self, n_clfs: int):
        """``(f_g, rows per group, CLF gradients)``: the compiled kernels of every part of the QP
        with ``n_clfs`` CLFs (0 or all), or ``None`` when some part has none for this model."""
        if n_clfs not in self._plans:
            f_g = self.dynamics.compiled_f_g() if n_clfs else None
            rows = [g[0].compiled(self.dynamics) for g in self.groups]
            grads = [c.compiled_grad for c in self.clfs[:n_clfs]]
            whole = all(r is not None for r in rows) and all(g is not None for g in grads) and (f_g or not n_clfs)
            self._plans[n_clfs] = (f_g, rows, grads) if whole else None
        return self._plans[n_clfs]

    # ------------------------------------------------------------------ parts
    @staticmethod
    def gains(bar: Barrier, p: dict, be) -> object:
        """``[A, relative_degree]`` class-K gains: learned orders from ``p``, the others fixed."""
        learned = p.get(f"cbf/{bar.name}/alpha")
        if bar.learned_orders == tuple(range(bar.relative_degree)):
            return learned
        fixed = be.constant(("gains", bar.name, be.A),
                            lambda: be.tile(be.const([bar.alpha_default] * bar.relative_degree)))
        if not bar.learned_orders:
            return fixed
        gains = be.copy(fixed)
        gains[:, list(bar.learned_orders)] = learned
        return gains

    @staticmethod
    def shape(bar: Barrier, p: dict, be) -> object:
        """``[A, n_shape]`` shape parameters: learned from ``p`` or the fixed defaults."""
        if bar.n_shape_params and not bar.learn_shape:
            return be.constant(("shape", bar.name, be.A), lambda: be.tile(be.const(bar.shape_default)))
        return p.get(f"cbf/{bar.name}/shape", be.constant(("empty", be.A), lambda: be.full((be.A, 0), 0.0)))

    def barrier_blocks(self, inputs, p: dict, be, x=None):
        """Per group ``(as_bounds, relaxable, G [A, K, nu], h [A, K])`` and the values ``{family: [A, K]}``
        (``x``: the flat states, if already at hand)."""
        x = be.flat(inputs.x) if x is None else x
        blocks, values = [], {}
        for index, group in enumerate(self.groups):
            bar = group[0]
            if bar.needs_other:
                for b in group:
                    if b.name not in inputs.others:
                        raise KeyError(f"SafetyInputs.others lacks {b.name!r} (barrier family)")
                ys = [be.flat(inputs.others[b.name]) for b in group]
                masks = [be.flat(inputs.masks[b.name], boolean=True) for b in group]
                y, mask = (ys[0], masks[0]) if len(group) == 1 else (be.cat(ys, 1), be.cat(masks, 1))
                Ks = [y_.shape[1] for y_ in ys]
            else:
                y = be.flat(inputs.context[bar.name]) if bar.name in inputs.context else None
                m = inputs.masks.get(bar.name)
                mask = be.flat(m, boolean=True) if m is not None else be.mask(bar.n_values)
                Ks = [bar.n_values]
            # each slot with its own family's gains
            gains = [be.repeat(self.gains(b, p, be), k) for b, k in zip(group, Ks, strict=True)]
            gains = gains[0] if len(gains) == 1 else be.cat(gains, 1)
            G, h, b = be.barrier_rows(index, group, x, y, self.shape(bar, p, be), gains, mask)
            if bar.share != 1.0:
                h = bar.share * h
            if self.relax_by_value and bar.relaxable and not bar.as_bounds:
                G, h = be.scale_by_value(G, h, b)  # the same hard rows; relaxed in proportion to 1 + b
            if bar.as_bounds:
                check_bound_rows(G)
            blocks.append((bar.as_bounds, bar.relaxable, G, h))
            k0 = 0
            for member, k in zip(group, Ks, strict=True):
                values[member.name] = b[:, k0:k0 + k]
                k0 += k
        return blocks, values

    def assemble(self, inputs, p: dict, H_diag, F_u, clfs: list[CLF], be) -> AssembledQP:
        """The QPs of ``inputs`` for flat parameters ``p`` (``{name: [A, size]}``), control cost
        ``H_diag, F_u [A, nu]`` and the CLFs ``clfs`` (all or none), evaluated by ``be``."""
        A, nu, nc = be.A, self.dynamics.control_dim, len(clfs)
        n = nu + nc
        x = be.flat(inputs.x)
        blocks, values = self.barrier_blocks(inputs, p, be, x)
        blocks = [blk for flag in (False, True) for blk in blocks if blk[0] == flag]  # the row order above
        rows = []
        if nc:
            lgs, rhss = [], []
            for j, clf in enumerate(clfs):
                if clf.name not in inputs.targets:
                    raise KeyError(f"SafetyInputs.targets lacks {clf.name!r} (CLF target)")
                lg, rhs = be.clf_row(j, clf, x, be.flat(inputs.targets[clf.name]), p[f"clf/{clf.name}/rate"][:, 0])
                lgs.append(lg)
                rhss.append(rhs)
            slack_cols = be.constant(("slack", A, nc), lambda: be.tile(-be.diag(be.full((1, nc), 1.0))[0]))  # −e_j
            rows.append((be.cat([be.stack(lgs, 1), slack_cols], 2), be.stack(rhss, 1)))
            slack_w = be.stack([p[f"clf/{c.name}/slack"][:, 0] for c in clfs], 1)
            zeros = be.constant(("zeros", A, nc), lambda: be.full((A, nc), 0.0))
            H, F = be.diag(be.cat([H_diag, slack_w], 1)), be.cat([F_u, zeros], 1)
        else:
            H, F = be.diag(H_diag), F_u
        for _, _, G, h in blocks:
            K = G.shape[1]
            pad = be.constant(("pad", A, K, nc), lambda: be.full((A, K, nc), 0.0)) if nc else None  # noqa: B023
            rows.append((be.cat([G, pad], 2) if nc else G, h))
        layout = (nc, tuple((G.shape[1], soft) for _, soft, G, _ in blocks))
        if layout not in self._relax:
            self._relax[layout] = np.concatenate([np.zeros(nc, np.bool_)]
                                                 + [np.full(k, soft, np.bool_) for k, soft in layout[1]])
        relax = self._relax[layout]
        if rows:
            G, h = be.cat([r[0] for r in rows], 1), be.cat([r[1] for r in rows], 1)
        else:
            G, h = be.full((A, 0, n), 0.0), be.full((A, 0), 0.0)
        lb, ub = self.bounds(inputs, be, nc)
        finite = [v for v in values.values() if v.shape[1]]
        min_b = be.amin(be.cat(finite, 1)) if finite else be.full((A,), np.inf)
        return AssembledQP(H, F, G, h, lb, ub, relax, sum(G_.shape[1] for f, _, G_, _ in blocks if f),
                           values, min_b)

    def bounds(self, inputs, be, nc: int):
        """``lb, ub [A, nu + nc]``: the controls' bounds (given, else the model's), free slacks."""
        if isinstance(be, CompiledBackend) and inputs.u_lb is None and inputs.u_ub is None:  # the model's
            key = (be.A, nc)
            if key not in self._default_bounds:  # (read-only arrays: the solver never writes them)
                self._default_bounds[key] = self._bounds(inputs, be, nc)
            return self._default_bounds[key]
        return self._bounds(inputs, be, nc)

    def _bounds(self, inputs, be, nc: int):
        defaults, out = None, []
        for i, (given, free) in enumerate(((inputs.u_lb, -np.inf), (inputs.u_ub, np.inf))):
            if given is None and defaults is None:
                defaults = self.dynamics.control_bounds()
            t = given if given is not None else defaults[i]
            b = be.tile(be.vector(t)) if t.dim() == 1 else be.flat(t)
            if nc:
                b = be.cat([b, be.constant(("free", be.A, nc, free), lambda: be.full((be.A, nc), free))], 1)  # noqa: B023
            out.append(b)
        return out[0], out[1]
