"""Input checking, broadcasting and the augmented constraint form of a batch of QPs.

A batch of problems ``min ½ aᵀHa + Fᵀa  s.t.  G a ≤ h,  lb ≤ a ≤ ub`` is brought to
one flat batch dimension ``B`` and one stacked inequality form ``Ḡ a ≤ h̄`` with
``Ḡ = [G; I; −I]`` and ``h̄ = [h; ub; −lb]`` (bound rows only where a bound is given).
The stacking uses differentiable torch ops, so gradients w.r.t. ``lb``/``ub`` and the
summing of gradients of parameters shared across the batch come from autograd.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .enumeration import is_diagonal, sym3_cofactors


class QPInputError(ValueError):
    """A QP batch has wrong shapes, dtypes, non-finite data or a non-PD ``H``."""


@dataclass(frozen=True)
class QPLayout:
    """Where the rows of the stacked constraint matrix come from.

    Attributes:
        batch_shape: leading batch shape of the caller's tensors.
        n: number of decision variables.
        m: number of general inequality rows (rows of ``G``).
        ub_cols / lb_cols: variables that got a bound row (``ub`` rows first, then ``lb``);
            a variable whose bound is infinite in every problem gets none.
    """

    batch_shape: torch.Size
    n: int
    m: int
    ub_cols: tuple[int, ...]
    lb_cols: tuple[int, ...]

    @property
    def n_rows(self) -> int:
        """Number of rows of the stacked ``Ḡ``."""
        return self.m + len(self.ub_cols) + len(self.lb_cols)


def _as_batched(name: str, t: torch.Tensor, batch_shape: torch.Size, tail: tuple[int, ...]):
    if t.shape[len(t.shape) - len(tail):] != torch.Size(tail) or t.dim() < len(tail):
        raise QPInputError(
            f"{name} has shape {tuple(t.shape)}, expected [..., {', '.join(map(str, tail))}]"
        )
    if t.shape == (*batch_shape, *tail):
        return t
    try:
        return t.expand(*batch_shape, *tail)
    except RuntimeError as err:
        raise QPInputError(
            f"{name} with batch shape {tuple(t.shape[: t.dim() - len(tail)])} does not "
            f"broadcast to the batch shape {tuple(batch_shape)}"
        ) from err


def prepare(
    H: torch.Tensor,
    F: torch.Tensor,
    G: torch.Tensor | None,
    h: torch.Tensor | None,
    lb: torch.Tensor | float | None,
    ub: torch.Tensor | float | None,
    validate: bool,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor, QPLayout]:
    """Broadcast, flatten and stack a QP batch.

    Args:
        H: ``[..., n, n]`` cost Hessian (its symmetric part is used; must be PD).
        F: ``[..., n]`` linear cost.
        G: ``[..., m, n]`` inequality rows, or ``None`` for none.
        h: ``[..., m]`` right-hand sides; ``+inf`` marks a row that is never binding.
        lb, ub: ``[..., n]`` bounds (or scalars), ``±inf`` entries mean unbounded, or ``None``.
        validate: raise :class:`QPInputError` on NaN / ``-inf`` data (``True`` outside rollouts).

    Returns:
        ``(H [B,n,n], F [B,n], Gbar [B,M,n], hbar [B,M], layout)`` with ``M = layout.n_rows``.
    """
    if not isinstance(H, torch.Tensor) or not isinstance(F, torch.Tensor):
        raise QPInputError("H and F must be torch tensors")
    if H.dim() < 2 or H.shape[-1] != H.shape[-2]:
        raise QPInputError(f"H must be [..., n, n], got shape {tuple(H.shape)}")
    n = H.shape[-1]
    if not H.is_floating_point() or H.dtype not in (torch.float32, torch.float64):
        raise QPInputError(f"H must be float32 or float64, got {H.dtype}")
    dtype, device = H.dtype, H.device
    if G is None:
        G = H.new_zeros(0, n)
        h = H.new_zeros(0)
    if h is None:
        raise QPInputError("G was given without h")
    tensors = {"F": F, "G": G, "h": h}

    def to_tensor(v):
        if v is None:
            return None
        v = torch.as_tensor(v, dtype=dtype, device=device)
        return v.expand(n) if v.dim() == 0 else v

    lb_t, ub_t = to_tensor(lb), to_tensor(ub)
    for name, t in (*tensors.items(), ("lb", lb_t), ("ub", ub_t)):
        if t is None:
            continue
        if t.dtype != dtype:
            raise QPInputError(f"{name} has dtype {t.dtype} but H has {dtype}; use one dtype")
        if t.device != device:
            raise QPInputError(f"{name} is on {t.device} but H is on {device}")
    if G.dim() < 2 or G.shape[-1] != n:
        raise QPInputError(f"G must be [..., m, {n}], got shape {tuple(G.shape)}")
    m = G.shape[-2]
    shapes = [H.shape[:-2], F.shape[:-1], G.shape[:-2], h.shape[:-1]]
    shapes += [t.shape[:-1] for t in (lb_t, ub_t) if t is not None]
    widest = max(shapes, key=len)
    try:  # the common cases (one batch shape, shared [n] bounds) without torch's slower general rule
        batch_shape = widest if all(t == widest or not t for t in shapes) else torch.broadcast_shapes(*shapes)
    except RuntimeError as err:
        raise QPInputError(
            f"batch shapes do not broadcast: H{tuple(H.shape)} F{tuple(F.shape)} "
            f"G{tuple(G.shape)} h{tuple(h.shape)}"
        ) from err
    B = batch_shape.numel()
    flat = lambda t, *tail: t if t.shape == (B, *tail) else t.reshape(B, *tail)  # noqa: E731 (no view node)
    Hb = flat(_as_batched("H", H, batch_shape, (n, n)), n, n)
    Fb = flat(_as_batched("F", F, batch_shape, (n,)), n)
    Gb = flat(_as_batched("G", G, batch_shape, (m, n)), m, n)
    hb = flat(_as_batched("h", h, batch_shape, (m,)), m)
    eye = torch.eye(n, dtype=dtype, device=device)
    rows, rhs, cols = [Gb], [hb], {}
    for name, t, sign in (("ub", ub_t, 1.0), ("lb", lb_t, -1.0)):
        cols[name] = ()
        if t is None:
            continue
        tb = flat(_as_batched(name, t, batch_shape, (n,)), n)
        # which columns are bounded in some problem (on the caller's tensor: often just [n])
        small = t.reshape(-1, n)
        finite = torch.isfinite(small).any(0) if small.shape[0] and B else torch.zeros(n, dtype=torch.bool)
        keep = tuple(int(i) for i in finite.nonzero().flatten().tolist())
        if len(keep) == n:
            rows.append((eye if sign > 0 else -eye).expand(B, n, n))
            rhs.append(tb if sign > 0 else -tb)
        elif keep:
            sel = torch.tensor(keep, device=device)
            rows.append((sign * eye[sel]).expand(B, len(keep), n))
            rhs.append(sign * tb.index_select(1, sel))
        cols[name] = keep
    Gbar, hbar = torch.cat(rows, dim=1), torch.cat(rhs, dim=1)
    layout = QPLayout(batch_shape, n, m, cols["ub"], cols["lb"])
    if validate:
        _check_values(Hb, Fb, Gbar, hbar, lb_t, ub_t)
    return Hb, Fb, Gbar, hbar, layout


def _check_values(H, F, Gbar, hbar, lb, ub) -> None:
    with torch.no_grad():
        for name, t in (("H", H), ("F", F), ("G", Gbar)):
            # max |t| is non-finite iff some entry is (NaN propagates); cheaper than a bool reduction
            if t.numel() and not bool(torch.isfinite(t.abs().amax())):
                raise QPInputError(f"{name} contains NaN or inf; QP data must be finite")
        if not bool((hbar > -torch.inf).all()):  # NaN compares False too
            raise QPInputError(
                "h, lb or ub contains NaN, or h/ub is -inf / lb is +inf; only +inf "
                "(no constraint) is allowed in h and ub, -inf in lb"
            )
        if lb is not None and ub is not None and (lb > ub).any():
            raise QPInputError("lb > ub for some variable; the bounds must satisfy lb <= ub")
        pd = positive_definite((H if is_symmetric(H) else 0.5 * (H + H.transpose(-1, -2))).double())
        if not pd.all():
            bad = int((~pd).nonzero()[0, 0])
            raise QPInputError(
                f"H is not positive definite (problem {bad} of the flattened batch); "
                "HMARL-CBF QPs need a strictly convex cost"
            )


def is_symmetric(H: torch.Tensor) -> bool:
    """Every ``H [B, n, n]`` of the batch is exactly symmetric."""
    return H.numel() == 0 or bool(torch.equal(H, H.transpose(-1, -2)))


def positive_definite(H: torch.Tensor) -> torch.Tensor:
    """``[B]`` bool: symmetric ``H [B, n, n]`` is positive definite (leading minors for n ≤ 3,
    diagonal batches by their diagonal, else Cholesky)."""
    n = H.shape[-1]
    if n > 3:
        if is_diagonal(H):
            return (H.diagonal(dim1=-2, dim2=-1) > 0).all(-1)
        return torch.linalg.cholesky_ex(H)[1] == 0
    a = H[:, 0, 0]
    if n == 1:
        return a > 0
    m2 = a * H[:, 1, 1] - H[:, 0, 1] ** 2
    if n == 2:
        return (a > 0) & (m2 > 0)
    _, det = sym3_cofactors(a, H[:, 0, 1], H[:, 0, 2], H[:, 1, 1], H[:, 1, 2], H[:, 2, 2])
    return (a > 0) & (m2 > 0) & (det > 0)


def column_index(cols: tuple[int, ...]):
    """``cols`` as a slice when they are consecutive (cheap indexing), else as a list."""
    if cols and cols == tuple(range(cols[0], cols[-1] + 1)):
        return slice(cols[0], cols[-1] + 1)
    return list(cols)


def bound_values(hbar: torch.Tensor, layout: QPLayout) -> tuple[torch.Tensor, torch.Tensor]:
    """The bounds ``(lb, ub) [B, n]`` read back from the stacked ``h̄`` (``∓inf`` where none)."""
    m, n, n_ub = layout.m, layout.n, len(layout.ub_cols)
    B = hbar.shape[0]
    if n_ub == n and len(layout.lb_cols) == n:  # every variable bounded on both sides
        return -hbar[:, m + n :], hbar[:, m : m + n]
    ub = hbar.new_full((B, n), torch.inf)
    lb = hbar.new_full((B, n), -torch.inf)
    if n_ub:
        ub[:, column_index(layout.ub_cols)] = hbar[:, m : m + n_ub]
    if layout.lb_cols:
        lb[:, column_index(layout.lb_cols)] = -hbar[:, m + n_ub :]
    return lb, ub


def live_rows(Gbar: torch.Tensor, hbar: torch.Tensor, layout: QPLayout) -> torch.Tensor:
    """``[B, m]`` bool: rows of ``G`` that can bind somewhere inside the bounds.

    A row is dead when ``h = +inf`` or when ``h`` exceeds ``max_{lb ≤ a ≤ ub} g·a`` (the row
    holds strictly for every admissible point, so it is inactive at the optimum and has zero
    multiplier and zero gradient). Non-finite data keeps its rows (problems are sanitised later).
    """
    m = layout.m
    with torch.no_grad():
        lb, ub = bound_values(hbar, layout)
        G, h = Gbar[:, :m], hbar[:, :m]
        if bool(torch.isfinite(lb).all() & torch.isfinite(ub).all()):
            # max over the box of g·a = g·c + |g|·w (centre c, half-widths w), column by column:
            # a reduction over a dimension of 2–6 elements is slow on CPU
            c, w = (0.5 * (ub + lb)).unsqueeze(1), (0.5 * (ub - lb)).unsqueeze(1)
            absG = G.abs()
            reach = G[..., 0] * c[..., 0]
            for k in range(G.shape[-1]):
                if k:
                    reach.addcmul_(G[..., k], c[..., k])
                reach.addcmul_(absG[..., k], w[..., k])
        else:  # 0 · inf must count as 0
            zero = torch.zeros((), dtype=G.dtype, device=G.device)
            reach = torch.where(G > 0, G * ub.unsqueeze(1), torch.where(G < 0, G * lb.unsqueeze(1), zero)).sum(-1)
        dead = (h - reach > 1e-9 * (1.0 + h.abs())) | (h == torch.inf)
    return ~dead


def padding_free_rows(hbar: torch.Tensor, layout: QPLayout) -> torch.Tensor | None:
    """``[B, m]`` bool: rows of ``G`` with a finite ``h`` (``None`` when every row has one)."""
    h = hbar[:, : layout.m]
    if not bool(torch.isinf(h).any()):
        return None
    return h < torch.inf


def compact_rows(Gbar: torch.Tensor, hbar: torch.Tensor, layout: QPLayout, live: torch.Tensor | None = None):
    """Drop the rows of ``G`` that cannot bind (:func:`live_rows`), keeping the bound rows.

    Returns ``(Gbar', hbar', sel)`` with each problem's live rows first and the others
    padded with ``h = +inf``; ``sel [B, m']`` maps the kept rows back to the rows of ``G``.
    ``None`` when nothing can be dropped. Differentiable (gathers). ``live``: precomputed
    :func:`live_rows`.
    """
    m = layout.m
    if m == 0 or Gbar.shape[0] == 0:
        return None
    if live is None:
        live = live_rows(Gbar, hbar, layout)
    m_live = int(live.sum(1).max())
    if m_live == m:
        return None
    order = torch.argsort((~live).to(torch.int8), dim=1, stable=True)
    sel = order[:, :m_live]
    n = Gbar.shape[-1]
    G = torch.gather(Gbar[:, :m], 1, sel.unsqueeze(-1).expand(-1, -1, n))
    h = torch.gather(hbar[:, :m], 1, sel)
    h = torch.where(torch.gather(live, 1, sel), h, torch.full_like(h, torch.inf))
    return torch.cat([G, Gbar[:, m:]], 1), torch.cat([h, hbar[:, m:]], 1), sel
