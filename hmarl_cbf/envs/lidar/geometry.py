"""Exact 2-D geometry of the LiDAR suite: rotated rectangles, ray casting, distances.

A batch of rectangles is ``centers [B, O, 2]``, ``sizes [B, O, 2]`` (width along the
rectangle's own x axis, height along its y axis) and ``angles [B, O]`` [rad]. Points are
``[B, N, 2]``. Everything is vectorised over the batch, agents, obstacles and rays; the
work is done in each rectangle's own frame, so a rotated rectangle costs what an
axis-aligned one does.
"""

from __future__ import annotations

import math

import torch

#: DGPPO's convention for a ray that hits nothing: the "hit" lies 1e6 ray lengths away.
MISS_FRACTION = 1e6


def rectangle_corners(centers: torch.Tensor, sizes: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """``[B, O, 4, 2]`` corners, counter-clockwise from the (+w/2, +h/2) corner."""
    half = 0.5 * sizes
    signs = centers.new_tensor([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])
    local = signs * half.unsqueeze(-2)  # [B, O, 4, 2]
    c, s = torch.cos(angles)[..., None], torch.sin(angles)[..., None]
    x = c * local[..., 0] - s * local[..., 1]
    y = s * local[..., 0] + c * local[..., 1]
    return torch.stack([x, y], -1) + centers.unsqueeze(-2)


def to_local(points: torch.Tensor, centers: torch.Tensor, angles: torch.Tensor) -> torch.Tensor:
    """Points ``[B, N, 2]`` in every rectangle's frame: ``[B, N, O, 2]``."""
    d = points.unsqueeze(2) - centers.unsqueeze(1)  # [B, N, O, 2]
    c, s = torch.cos(angles).unsqueeze(1), torch.sin(angles).unsqueeze(1)  # [B, 1, O]
    return torch.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)


def rectangle_distance(points: torch.Tensor, centers, sizes, angles):
    """Exact signed distance from points to rectangles and its outward unit normal.

    Returns ``sdf [B, N, O]`` (negative inside) and ``normal [B, N, O, 2]`` in the world
    frame: the gradient of the distance, so that ``normal · (p − p_closest) = sdf`` outside.
    ``n · q ≥ n · p_closest`` for every point ``q`` of the rectangle (a supporting half-plane).
    """
    local = to_local(points, centers, angles)
    half = 0.5 * sizes.unsqueeze(1)  # [B, 1, O, 2]
    q = local.abs() - half
    outside = q.clamp(min=0.0)
    out_norm = outside.norm(dim=-1)
    inside = q.amax(-1).clamp(max=0.0)
    sdf = out_norm + inside
    sign = torch.where(local >= 0, 1.0, -1.0).to(local.dtype)
    # outside: direction to the point from its closest point; inside: the nearest face
    n_out = outside / out_norm.clamp(min=1e-12).unsqueeze(-1)
    face_x = (q[..., 0] >= q[..., 1]).unsqueeze(-1)
    n_in = torch.where(face_x, local.new_tensor([1.0, 0.0]), local.new_tensor([0.0, 1.0]))
    n_local = torch.where((out_norm > 0).unsqueeze(-1), n_out, n_in) * sign
    c, s = torch.cos(angles).unsqueeze(1), torch.sin(angles).unsqueeze(1)
    normal = torch.stack([c * n_local[..., 0] - s * n_local[..., 1], s * n_local[..., 0] + c * n_local[..., 1]], -1)
    return sdf, normal


def ray_angles(n_rays: int, dtype=torch.float32, device=None) -> torch.Tensor:
    """DGPPO's ray angles ``linspace(−π, π − 2π/n, n)`` ``[n_rays]``."""
    return torch.linspace(-math.pi, math.pi - 2 * math.pi / n_rays, n_rays, dtype=dtype, device=device)


def ray_rectangle_fraction(points, centers, sizes, angles, ray_dirs, sense_range: float):
    """Fraction ``α`` of each ray ``p + α·range·dir`` at its first hit of any rectangle.

    Args:
        points: ``[B, N, 2]`` ray origins; ray_dirs: ``[R, 2]`` unit directions (world frame).
    Returns:
        ``[B, N, R]``: ``α ∈ [0, 1]`` of the nearest hit, ``MISS_FRACTION`` if the segment
        misses every rectangle, ``0`` for every ray of an origin inside a rectangle
        (DGPPO's conventions).

    Slab method in each rectangle's frame: along axis ``k`` the ray is inside the slab for
    ``t ∈ −o_k/d_k ∓ h_k/|d_k|``; the per-direction factors ``1/d_k`` are ``[B, O, R]``, so
    the per-(agent, obstacle, ray) work is a handful of multiply-adds.
    """
    local = to_local(points, centers, angles)  # [B, N, O, 2]
    c, s = torch.cos(angles).unsqueeze(-1), torch.sin(angles).unsqueeze(-1)  # [B, O, 1]
    dx, dy = ray_dirs[:, 0] * sense_range, ray_dirs[:, 1] * sense_range
    half = 0.5 * sizes  # [B, O, 2]
    t_near = t_far = None
    for k, d in enumerate((c * dx + s * dy, -s * dx + c * dy)):  # [B, O, R] local directions
        d = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
        inv = 1.0 / d
        width = (half[..., k : k + 1] * inv.abs()).unsqueeze(1)  # [B, 1, O, R]
        centre = local[..., k : k + 1] * (-inv).unsqueeze(1)  # [B, N, O, R]
        lo, hi = centre - width, centre + width
        t_near = lo if t_near is None else torch.maximum(t_near, lo)
        t_far = hi if t_far is None else torch.minimum(t_far, hi)
    hit = (t_near <= t_far) & (t_near >= 0)
    frac = torch.where(hit, t_near, torch.full_like(t_near, MISS_FRACTION)).amin(2)  # [B, N, R]
    frac = torch.where(frac > 1, torch.full_like(frac, MISS_FRACTION), frac)
    inside = (local.abs() < half.unsqueeze(1)).all(-1).any(-1)  # [B, N]
    return torch.where(inside.unsqueeze(-1), torch.zeros_like(frac), frac)


def lidar_scan(points, centers, sizes, angles, n_rays: int, sense_range: float, top_k: int):
    """DGPPO's lidar: ``n_rays`` rays, the ``top_k`` nearest returns per agent.

    Returns ``hits [B, N, top_k, 2]`` (world positions; a miss lies ``MISS_FRACTION`` ranges
    away along its ray) and ``dist [B, N, top_k]`` (``MISS_FRACTION·range`` for a miss),
    nearest first. With no obstacles every return is a miss.
    """
    B, N, _ = points.shape
    theta = ray_angles(n_rays, points.dtype, points.device)
    dirs = torch.stack([torch.cos(theta), torch.sin(theta)], -1)  # [R, 2]
    if centers.shape[1] == 0:
        frac = points.new_full((B, N, n_rays), MISS_FRACTION)
    else:
        frac = ray_rectangle_fraction(points, centers, sizes, angles, dirs, sense_range)
    frac, idx = frac.topk(top_k, dim=-1, largest=False)
    d = dirs[idx]  # [B, N, top_k, 2]
    hits = points.unsqueeze(2) + d * (frac * sense_range).unsqueeze(-1)
    return hits, frac * sense_range


def inside_inflated(points, centers, sizes, angles, margin: float) -> torch.Tensor:
    """``[B, N]`` bool: the point is inside some rectangle inflated by ``margin``."""
    if centers.shape[1] == 0:
        return torch.zeros(points.shape[:2], dtype=torch.bool, device=points.device)
    sdf, _ = rectangle_distance(points, centers, sizes, angles)
    return (sdf < margin).any(-1)
