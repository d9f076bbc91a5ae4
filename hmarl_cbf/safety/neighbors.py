"""Who is a neighbour: the padded ``[B, N, K, ny]`` "other objects" of pairwise barriers.

The number of CBF rows per agent sets the QP size (and which solver ``auto`` picks), so
environments usually keep the ``K`` nearest other agents within a sensing radius.
"""

from __future__ import annotations

import torch


def nearest_neighbors(
    states: torch.Tensor,
    k: int,
    radius: float = float("inf"),
    alive: torch.Tensor | None = None,
    position: tuple[int, int] = (0, 1),
    distances: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` nearest other agents of every agent.

    Args:
        states: ``[B, N, nx]`` agent states (positions at ``position``).
        k: neighbours kept per agent (``k ≤ N − 1``).
        radius: sensing radius; farther agents are masked out.
        alive: ``[B, N]`` bool, dead agents are never neighbours (default: all alive).
        distances: precomputed ``[B, N, N]`` distances with ``inf`` on the diagonal (optional).

    Returns:
        ``others [B, N, k, nx]`` (nearest first; masked slots hold a copy of the agent
        itself, so every value stays finite) and ``mask [B, N, k]`` (bool).
    """
    B, N, nx = states.shape
    if not 0 <= k <= N - 1:
        raise ValueError(f"k = {k} neighbours requested with only N = {N} agents (need k <= N - 1)")
    if distances is None:
        p = states[..., list(position)]
        dist = torch.cdist(p, p)  # [B, N, N]
        dist = dist + torch.diag_embed(torch.full((B, N), torch.inf, dtype=dist.dtype, device=dist.device))
    else:
        dist = distances
    if alive is not None:
        dist = torch.where(alive.unsqueeze(1), dist, torch.full_like(dist, torch.inf))
    d, idx = dist.topk(k, dim=-1, largest=False)  # [B, N, k]
    mask = d <= radius
    if alive is not None:
        mask = mask & alive.unsqueeze(-1)
    others = torch.gather(states.unsqueeze(1).expand(B, N, N, nx), 2, idx.unsqueeze(-1).expand(B, N, k, nx))
    others = torch.where(mask.unsqueeze(-1), others, states.unsqueeze(2).expand(B, N, k, nx))
    return others, mask
