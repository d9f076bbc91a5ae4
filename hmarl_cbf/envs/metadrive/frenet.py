"""Frenet geometry of MetaDrive lanes, vectorised with numpy (runs in the env worker).

Conventions (ours, paper eq. ``VehicleDynamics``): ``p`` arc length along the ego's current
lane [m], ``d`` lateral offset, **positive to the left** [m] (MetaDrive's ``lateral`` is
positive to the right, so ``d = −lateral``), ``ψ`` heading relative to the lane,
counter-clockwise positive [rad], ``κ`` curvature, positive for lanes turning left [1/m].

A lane is summarised by a frame vector ``[kind, a_x, a_y, b_x, b_y, radius, start_phase,
direction]``: straight lanes (``kind = 0``) store their start ``a`` and unit direction ``b``;
circular lanes (``kind = 1``) their centre ``a``, radius, start phase and direction (``+1``
counter-clockwise). Every other function takes ``frames [N, 8]`` and works on whole batches.
"""

from __future__ import annotations

import math

import numpy as np

STRAIGHT, CIRCULAR = 0.0, 1.0


def wrap_angle(a):
    """Angles wrapped to ``[−π, π)``."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def lane_frame(lane) -> np.ndarray:
    """The frame vector of a MetaDrive lane (``StraightLane`` or ``CircularLane``; other lane
    types are approximated by their tangent line at the start)."""
    if hasattr(lane, "radius") and hasattr(lane, "center"):
        c = lane.center
        return np.array([CIRCULAR, c[0], c[1], 0.0, 0.0, lane.radius, lane.start_phase, lane.direction])
    start = np.asarray(lane.position(0.0, 0.0), dtype=float)
    theta = lane.heading_theta_at(0.0)
    return np.array([STRAIGHT, start[0], start[1], math.cos(theta), math.sin(theta), 0.0, 0.0, 1.0])


def curvature(frames: np.ndarray) -> np.ndarray:
    """``[N]`` signed curvature κ of each lane (0 for straight lanes)."""
    circ = frames[:, 0] == CIRCULAR
    return np.where(circ, frames[:, 7] / np.where(circ, frames[:, 5], 1.0), 0.0)


def relative_frenet(frames: np.ndarray, ego_pos: np.ndarray, points: np.ndarray, velocities: np.ndarray):
    """Positions and velocities of other objects in each ego's lane frame.

    Args:
        frames: ``[N, 8]`` the egos' lanes.
        ego_pos: ``[N, 2]`` ego positions (world, m).
        points, velocities: ``[N, K, 2]`` the objects' world positions [m] and velocities [m/s].

    Returns:
        ``(dp, d, p_dot, d_dot)`` each ``[N, K]``: arc length ahead of the ego (``p_j − p_ego``),
        lateral offset ``d_j`` from the lane centre, and their rates (constant-velocity objects).
    """
    kind = frames[:, 0][:, None]
    a, b = frames[:, None, 1:3], frames[:, None, 3:5]
    radius, direction = frames[:, 5][:, None], frames[:, 7][:, None]
    # straight lane: project on the direction and its left normal
    left = np.stack([-b[..., 1], b[..., 0]], -1)
    rel = points - ego_pos[:, None]
    dp_s = (rel * b).sum(-1)
    d_s = ((points - a) * left).sum(-1)
    pd_s, dd_s = (velocities * b).sum(-1), (velocities * left).sum(-1)
    # circular lane: polar coordinates about the centre
    q, e = points - a, ego_pos[:, None] - a
    phi_j, phi_e = np.arctan2(q[..., 1], q[..., 0]), np.arctan2(e[..., 1], e[..., 0])
    rho = np.maximum(np.linalg.norm(q, axis=-1), 1e-6)
    r_safe = np.where(radius > 0, radius, 1.0)
    dp_c = direction * wrap_angle(phi_j - phi_e) * r_safe
    d_c = (r_safe - rho) * direction
    radial = np.stack([np.cos(phi_j), np.sin(phi_j)], -1)
    tangent = direction[..., None] * np.stack([-np.sin(phi_j), np.cos(phi_j)], -1)
    pd_c = (velocities * tangent).sum(-1) * r_safe / rho
    dd_c = -direction * (velocities * radial).sum(-1)
    circ = kind == CIRCULAR
    return (np.where(circ, dp_c, dp_s), np.where(circ, d_c, d_s), np.where(circ, pd_c, pd_s),
            np.where(circ, dd_c, dd_s))


def rect_corners(center: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
    """``[..., 4, 2]`` corners of rectangles ``center [..., 2]``, ``heading [...]``, sizes [m]."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    hl, hw = np.asarray(length)[..., None] / 2, np.asarray(width)[..., None] / 2
    sx = np.array([1.0, 1.0, -1.0, -1.0]) * hl
    sy = np.array([1.0, -1.0, -1.0, 1.0]) * hw
    return np.stack([center[..., None, 0] + c * sx - s * sy, center[..., None, 1] + s * sx + c * sy], -1)


def point_rect_sdf(points: np.ndarray, center: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
    """Signed distance [m] of ``points [..., P, 2]`` to rectangles ``[..., 2]`` / ``[...]`` (negative inside)."""
    rel = points - center[..., None, :]
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    lx = np.abs(rel[..., 0] * c + rel[..., 1] * s) - np.asarray(length)[..., None] / 2
    ly = np.abs(-rel[..., 0] * s + rel[..., 1] * c) - np.asarray(width)[..., None] / 2
    outside = np.linalg.norm(np.stack([np.maximum(lx, 0), np.maximum(ly, 0)], -1), axis=-1)
    return outside + np.minimum(np.maximum(lx, ly), 0.0)


def rect_separation(c1, h1, l1, w1, c2, h2, l2, w2) -> np.ndarray:
    """Distance [m] between pairs of rectangles (broadcast shapes ``[...]``), negative when they
    overlap (then: the deepest corner penetration). Exact for disjoint convex rectangles: the
    closest points of two convex polygons include a vertex of one of them."""
    k1 = rect_corners(c1, h1, l1, w1)
    k2 = rect_corners(c2, h2, l2, w2)
    d12 = point_rect_sdf(k1, c2, h2, l2, w2).min(-1)
    d21 = point_rect_sdf(k2, c1, h1, l1, w1).min(-1)
    return np.minimum(d12, d21)
