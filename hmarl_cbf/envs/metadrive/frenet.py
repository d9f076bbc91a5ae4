"""Frenet geometry of MetaDrive lanes (runs in the env worker): numpy, with the per-pair
loops over egos × objects compiled by numba.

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
from numba import njit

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
    """Positions and velocities of objects in each ego's lane frame (compiled loop).

    Args:
        frames: ``[N, 8]`` the egos' lanes.
        ego_pos: ``[N, 2]`` ego positions (world, m).
        points, velocities: ``[K, 2]`` the objects' world positions [m] and velocities [m/s]
            (the same objects for every ego).

    Returns:
        ``(dp, d, p_dot, d_dot)`` each ``[N, K]``: arc length ahead of the ego (``p_j − p_ego``),
        lateral offset ``d_j`` from the lane centre, and their rates (constant-velocity objects).
        Straight lanes project on the direction and its left normal; circular lanes use polar
        coordinates about the centre (arc length at the lane's radius).
    """
    N, K = len(frames), len(points)
    out = np.empty((4, N, K))
    _relative_frenet(np.ascontiguousarray(frames, dtype=float), np.ascontiguousarray(ego_pos, dtype=float),
                     np.ascontiguousarray(points, dtype=float), np.ascontiguousarray(velocities, dtype=float), out)
    return out[0], out[1], out[2], out[3]


@njit(cache=True)
def _relative_frenet(frames, ego, pos, vel, out) -> None:
    for i in range(frames.shape[0]):
        ax, ay, bx, by = frames[i, 1], frames[i, 2], frames[i, 3], frames[i, 4]
        radius, direction = frames[i, 5], frames[i, 7]
        if frames[i, 0] == CIRCULAR:
            r = radius if radius > 0 else 1.0
            phi_e = math.atan2(ego[i, 1] - ay, ego[i, 0] - ax)
            for j in range(pos.shape[0]):
                qx, qy = pos[j, 0] - ax, pos[j, 1] - ay
                phi = math.atan2(qy, qx)
                rho = max(math.sqrt(qx * qx + qy * qy), 1e-6)
                c, s = math.cos(phi), math.sin(phi)
                out[0, i, j] = direction * ((phi - phi_e + math.pi) % (2 * math.pi) - math.pi) * r
                out[1, i, j] = (r - rho) * direction
                out[2, i, j] = direction * (-vel[j, 0] * s + vel[j, 1] * c) * r / rho
                out[3, i, j] = -direction * (vel[j, 0] * c + vel[j, 1] * s)
        else:
            lx, ly = -by, bx  # left normal
            for j in range(pos.shape[0]):
                out[0, i, j] = (pos[j, 0] - ego[i, 0]) * bx + (pos[j, 1] - ego[i, 1]) * by
                out[1, i, j] = (pos[j, 0] - ax) * lx + (pos[j, 1] - ay) * ly
                out[2, i, j] = vel[j, 0] * bx + vel[j, 1] * by
                out[3, i, j] = vel[j, 0] * lx + vel[j, 1] * ly


def rect_corners(center: np.ndarray, heading: np.ndarray, length, width) -> np.ndarray:
    """``[..., 4, 2]`` corners of rectangles ``center [..., 2]``, ``heading [...]``, sizes [m]."""
    c, s = np.cos(heading)[..., None], np.sin(heading)[..., None]
    hl, hw = np.asarray(length)[..., None] / 2, np.asarray(width)[..., None] / 2
    sx = np.array([1.0, 1.0, -1.0, -1.0]) * hl
    sy = np.array([1.0, -1.0, -1.0, 1.0]) * hw
    return np.stack([center[..., None, 0] + c * sx - s * sy, center[..., None, 1] + s * sx + c * sy], -1)


def rect_separation(c1, h1, l1, w1, c2, h2, l2, w2) -> np.ndarray:
    """Signed distance [m] between pairs of rectangles (centres ``[..., 2]``, headings, lengths
    and widths broadcast to one shape ``[...]``). Disjoint: the exact distance (the closest
    points of two convex polygons include a vertex of one of them). Overlapping (no separating
    axis among the four edge normals): minus the penetration depth, the smallest overlap of
    their projections on those axes — also when they cross without a corner inside the other."""
    shape = np.broadcast_shapes(np.shape(c1)[:-1], np.shape(c2)[:-1], np.shape(h1), np.shape(h2), np.shape(l1),
                                np.shape(w1), np.shape(l2), np.shape(w2))
    flat = lambda a, tail=(): np.ascontiguousarray(np.broadcast_to(a, shape + tail), dtype=float).reshape(-1, *tail)  # noqa: E731
    out = np.empty(int(np.prod(shape, dtype=np.int64)))
    _rect_separation(flat(c1, (2,)), flat(h1), flat(l1), flat(w1), flat(c2, (2,)), flat(h2), flat(l2), flat(w2), out)
    return out.reshape(shape)


@njit(cache=True)
def _corner_sdf(cx, cy, h, length, width, ox, oy, oh, ol, ow) -> float:
    """Smallest signed distance of the corners of rectangle 1 to rectangle 2 (negative inside)."""
    c, s = math.cos(h), math.sin(h)
    oc, os_ = math.cos(oh), math.sin(oh)
    best = math.inf
    for sx, sy in ((1.0, 1.0), (1.0, -1.0), (-1.0, -1.0), (-1.0, 1.0)):
        px = cx + c * sx * length / 2 - s * sy * width / 2 - ox
        py = cy + s * sx * length / 2 + c * sy * width / 2 - oy
        lx = abs(px * oc + py * os_) - ol / 2
        ly = abs(-px * os_ + py * oc) - ow / 2
        outside = math.sqrt(max(lx, 0.0) ** 2 + max(ly, 0.0) ** 2)
        best = min(best, outside + min(max(lx, ly), 0.0))
    return best


@njit(cache=True)
def _penetration(dx, dy, h1, l1, w1, h2, l2, w2) -> float:
    """Smallest overlap of the projections of two rectangles (centre offset ``dx, dy``) on
    their four edge normals; ``≤ 0`` when one of them separates them."""
    depth = math.inf
    for axis in (h1, h1 + math.pi / 2, h2, h2 + math.pi / 2):
        ax, ay = math.cos(axis), math.sin(axis)
        r1 = 0.5 * (l1 * abs(math.cos(h1 - axis)) + w1 * abs(math.sin(h1 - axis)))
        r2 = 0.5 * (l2 * abs(math.cos(h2 - axis)) + w2 * abs(math.sin(h2 - axis)))
        depth = min(depth, r1 + r2 - abs(dx * ax + dy * ay))
    return depth


@njit(cache=True)
def _rect_separation(c1, h1, l1, w1, c2, h2, l2, w2, out) -> None:
    for k in range(out.shape[0]):
        depth = _penetration(c2[k, 0] - c1[k, 0], c2[k, 1] - c1[k, 1], h1[k], l1[k], w1[k], h2[k], l2[k], w2[k])
        if depth > 0.0:
            out[k] = -depth
            continue
        a = _corner_sdf(c1[k, 0], c1[k, 1], h1[k], l1[k], w1[k], c2[k, 0], c2[k, 1], h2[k], l2[k], w2[k])
        b = _corner_sdf(c2[k, 0], c2[k, 1], h2[k], l2[k], w2[k], c1[k, 0], c1[k, 1], h1[k], l1[k], w1[k])
        out[k] = max(min(a, b), 0.0)
