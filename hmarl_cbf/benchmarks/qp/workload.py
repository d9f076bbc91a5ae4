"""The benchmark's workload: seeded batches of CBF-shaped QPs (see :func:`make_cbf_workload`)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch

Tensor = torch.Tensor


def torch_dtype(dtype: Any) -> torch.dtype:
    """Map ``"float32"``/``"float64"``/``torch.float*`` to a torch dtype."""
    if isinstance(dtype, torch.dtype):
        return dtype
    table = {"float32": torch.float32, "float64": torch.float64}
    if str(dtype) not in table:
        raise ValueError(f"unsupported dtype {dtype!r}; use float32 or float64")
    return table[str(dtype)]


def dtype_name(dtype: Any) -> str:
    """``"float32"`` or ``"float64"``."""
    return str(torch_dtype(dtype)).removeprefix("torch.")


def _unit(v: np.ndarray) -> np.ndarray:
    """Normalise the last axis of ``v`` to unit length."""
    return v / np.maximum(np.linalg.norm(v, axis=-1, keepdims=True), 1e-12)


def make_cbf_workload(
    batch: int, n: int, m: int, dtype: Any, seed: int, infeasible_share: float = 0.05
) -> dict:
    """Seeded batch of CBF-shaped QPs ``min ½aᵀHa + Fᵀa s.t. G a ≤ h, -1 ≤ a ≤ 1``.

    ``H = s (A Aᵀ + 0.1 I)`` with random scale ``s ∈ [0.5, 2]``; each row of ``G`` is a random
    direction times a random norm in ``[0.2, 5]`` (a quarter of the rows point from a feasible
    reference action ``a_ref ∈ [-0.8, 0.8]ⁿ`` towards the unconstrained optimum, so constraints
    are active); ``h = G a_ref + margin``. A share of instances is made infeasible by replacing
    rows 0 and 1 by ``g`` and ``-g`` with right-hand sides summing to a negative number.
    The data are rounded to float32 for both dtypes, so the float32 and float64 workloads of a
    seed are the same mathematical problems.

    Returns a dict with ``H [B,n,n]``, ``F [B,n]``, ``G [B,m,n]``, ``h [B,m]``, ``lb [n]``,
    ``ub [n]``, ``w [B,n]`` (loss weights) as tensors of ``dtype``, ``infeasible [B]`` (bool
    tensor), and the metadata ``batch, n, m, dtype, seed, infeasible_share``.
    """
    if m < 2:
        raise ValueError("m must be at least 2 (infeasible instances use two opposing rows)")
    rng = np.random.default_rng([seed, batch, n, m])
    A = rng.standard_normal((batch, n, n)) / math.sqrt(n)
    scale = np.exp(rng.uniform(math.log(0.5), math.log(2.0), (batch, 1, 1)))
    H = scale * (A @ A.transpose(0, 2, 1) + 0.1 * np.eye(n))
    F = rng.normal(0.0, 2.0, (batch, n))
    a_ref = rng.uniform(-0.8, 0.8, (batch, n))
    a_unc = -np.linalg.solve(H, F[..., None])[..., 0]
    dirs = _unit(rng.standard_normal((batch, m, n)))
    k = max(1, m // 4)
    toward = _unit(a_unc - a_ref)[:, None, :] + 0.3 * rng.standard_normal((batch, k, n))
    dirs[:, :k] = _unit(toward)
    norms = np.exp(rng.uniform(math.log(0.2), math.log(5.0), (batch, m)))
    G = dirs * norms[..., None]
    h = np.einsum("bmn,bn->bm", G, a_ref) + rng.uniform(0.05, 0.5, (batch, m)) * norms
    infeasible = np.zeros(batch, dtype=bool)
    n_inf = int(round(infeasible_share * batch))
    if infeasible_share > 0 and batch > 1:
        n_inf = max(1, n_inf)
    if n_inf:
        idx = rng.choice(batch, size=min(n_inf, batch), replace=False)
        infeasible[idx] = True
        G[idx, 1] = -G[idx, 0]
        c = np.einsum("bn,bn->b", G[idx, 0], a_ref[idx])
        gap = rng.uniform(0.05, 0.5, idx.size) * norms[idx, 0]
        h[idx, 0] = c - gap
        h[idx, 1] = -c - gap
    w = rng.standard_normal((batch, n))
    td = torch_dtype(dtype)

    def cast(a: np.ndarray) -> Tensor:
        return torch.from_numpy(a.astype(np.float32).astype(np.float64)).to(td)

    return {
        "H": cast(H), "F": cast(F), "G": cast(G), "h": cast(h),
        "lb": cast(-np.ones(n)), "ub": cast(np.ones(n)), "w": cast(w),
        "infeasible": torch.from_numpy(infeasible),
        "batch": batch, "n": n, "m": m, "dtype": dtype_name(dtype), "seed": seed,
        "infeasible_share": infeasible_share,
    }


def subset(wl: dict, keep: Tensor) -> dict:
    """Workload restricted to the instances where ``keep [B]`` is true."""
    out = dict(wl)
    for key in ("H", "F", "G", "h", "w", "infeasible"):
        out[key] = wl[key][keep]
    out["batch"] = int(keep.sum())
    return out


def stack_box(G: Tensor, h: Tensor, lb: Tensor, ub: Tensor) -> tuple[Tensor, Tensor]:
    """Bounds as rows: ``G [B,m,n], h [B,m], lb/ub [n] or [B,n]`` → ``[B,m+2n,n], [B,m+2n]``."""
    B, _, n = G.shape
    eye = torch.eye(n, dtype=G.dtype).expand(B, n, n)
    Gf = torch.cat([G, eye, -eye], dim=1)
    hf = torch.cat([h, ub.expand(B, n).to(h.dtype), -lb.expand(B, n).to(h.dtype)], dim=1)
    return Gf, hf
