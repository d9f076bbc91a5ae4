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
#: A vehicle is on the ego's path when its body overlaps the ego's lane band widened by this [m].
PATH_MARGIN = 0.5
#: Two vehicles of one road whose headings differ by less than this drive side by side [rad].
PARALLEL_HEADING = 0.35
#: The deceleration a yielding vehicle is counted on for stopping short of a conflict [m/s²].
YIELD_BRAKE = 4.0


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


def corner_overhang(kappa: np.ndarray, d: np.ndarray, half_length: float, half_width: float) -> tuple:
    """``(right, left)`` [m]: how far a body's corners reach beyond its side's offset on a curved lane.

    A straight body of half extents ``half_length × half_width`` at offset ``d`` (left-positive)
    from a lane of curvature ``κ`` (positive turning left) has its side away from the centre of
    the curve at radius ``r = 1/|κ| − sign(κ) d + half_width``; its corners there lie at
    ``√(r² + half_length²)``, ``√(r² + half_length²) − r`` beyond it. The side towards the
    centre gains nothing (its middle is nearest the centre). Lanes turning left reach out on
    the right, lanes turning right on the left; 0 on straight lanes."""
    kappa, d = np.asarray(kappa, dtype=float), np.asarray(d, dtype=float)
    with np.errstate(divide="ignore"):  # a straight lane: r = inf
        r = np.maximum(1.0 / np.abs(kappa) - np.sign(kappa) * d + half_width, half_width)
    out = half_length**2 / (np.hypot(r, half_length) + r)  # = √(r² + l²) − r, 0 at r = inf
    return np.where(kappa > 0, out, 0.0), np.where(kappa < 0, out, 0.0)


@njit(cache=True)
def _frenet_point(frame, ex, ey, px, py, vx, vy):
    """``(dp, d, p_dot, d_dot)`` of one object in one ego's lane frame: arc length ahead of the
    ego (``p_j − p_ego``), lateral offset ``d_j`` from the lane centre, and their rates
    (constant-velocity objects). Straight lanes project on the direction and its left normal;
    circular lanes use polar coordinates about the centre (arc length at the lane's radius)."""
    ax, ay, bx, by, radius, direction = frame[1], frame[2], frame[3], frame[4], frame[5], frame[7]
    if frame[0] == CIRCULAR:
        r = radius if radius > 0 else 1.0
        phi_e = math.atan2(ey - ay, ex - ax)
        qx, qy = px - ax, py - ay
        phi = math.atan2(qy, qx)
        rho = max(math.sqrt(qx * qx + qy * qy), 1e-6)
        c, s = math.cos(phi), math.sin(phi)
        return (direction * ((phi - phi_e + math.pi) % (2 * math.pi) - math.pi) * r, (r - rho) * direction,
                direction * (-vx * s + vy * c) * r / rho, -direction * (vx * c + vy * s))
    lx, ly = -by, bx  # left normal
    return (px - ex) * bx + (py - ey) * by, (px - ax) * lx + (py - ay) * ly, vx * bx + vy * by, vx * lx + vy * ly


@njit(cache=True)
def _extents(x_psi, lane_heading, head_j, length_j, width_j, ego_length, ego_width):
    """Both bodies' summed half extents along and across a lane of heading ``lane_heading``."""
    c_e, s_e = abs(math.cos(x_psi)), abs(math.sin(x_psi))
    c_o, s_o = abs(math.cos(head_j - lane_heading)), abs(math.sin(head_j - lane_heading))
    return (0.5 * (c_o * length_j + s_o * width_j + c_e * ego_length + s_e * ego_width),
            0.5 * (s_o * length_j + c_o * width_j + s_e * ego_length + c_e * ego_width))


@njit(cache=True)
def _behind(frames, ego, ego_head, x, r, px, py, head_j, ego_length, ego_width) -> bool:
    """Whether a body at ``(px, py)`` heading ``head_j`` is wholly behind ego ``r`` along its lane."""
    dp = _frenet_point(frames[r], ego[r, 0], ego[r, 1], px, py, 0.0, 0.0)[0]
    return dp <= -_extents(x[r, 2], ego_head[r] - x[r, 2], head_j, ego_length, ego_width, ego_length, ego_width)[0]


@njit(cache=True)
def object_features(frames, ego, ego_head, x, pos, vel, head, length, width, self_index, radius, ego_length,
                    ego_width, n_near, feats, mask, clearance, object_ego, road, priority, gives_way,
                    beside) -> None:
    """The objects each ego is responsible for, and its true clearance to the nearest ones
    (one compiled pass; the worker's ``_fill_objects`` documents the rules).

    Args:
        frames ``[n, 8]``, ego ``[n, 2]``, ego_head ``[n]``, x ``[n, 5]`` the egos' lane
        frames, positions, headings and Frenet states; pos, vel ``[M, 2]``, head, length, width
        ``[M]`` the objects; self_index ``[n]`` each ego's own index among them (``−1``: none);
        radius: sensing radius [m]; ego_length, ego_width: the ego body [m]; n_near: how many of
        the nearest objects the clearance checks; object_ego ``[M]`` the ego each object is
        (``−1``: not an ego); road, priority ``[n]`` each ego's road id and right-of-way key
        (lower goes first); gives_way ``[n]`` the ego each ego gives way to at a conflict zone
        (:mod:`.conflicts`; ``−1``: none; it counts between vehicles on different roads).
    Writes ``feats [n, K, 6]`` (``(p_j, d_j, ṗ_j, ḋ_j, ℓ, w)``, zero where unmasked), ``mask
    [n, K]`` (nearest eligible first), ``beside [n, K]`` (a vehicle alongside in another lane of
    the ego's road: bodies overlapping along the lane, apart across it, headings within
    :data:`PARALLEL_HEADING`) and ``clearance [n]``.
    """
    n, M, K = frames.shape[0], pos.shape[0], feats.shape[1]
    dist, key = np.empty(M), np.empty(M)
    rel = np.empty((M, 6))  # dp, d, pd, dd, ext_p, ext_d
    for i in range(n):
        lane_heading = ego_head[i] - x[i, 2]
        for j in range(M):
            dx, dy = ego[i, 0] - pos[j, 0], ego[i, 1] - pos[j, 1]
            dist[j] = math.inf if j == self_index[i] else math.sqrt(dx * dx + dy * dy)
            if dist[j] > radius:  # out of sensing range: only its clearance (from dist) is read
                key[j] = math.inf
                continue
            rel[j, 0], rel[j, 1], rel[j, 2], rel[j, 3] = _frenet_point(frames[i], ego[i, 0], ego[i, 1], pos[j, 0],
                                                                       pos[j, 1], vel[j, 0], vel[j, 1])
            rel[j, 4], rel[j, 5] = _extents(x[i, 2], lane_heading, head[j], length[j], width[j], ego_length,
                                            ego_width)
            eligible = rel[j, 0] > -rel[j, 4]
            r = object_ego[j]
            first = priority[i] < priority[r] or (priority[i] == priority[r] and i < r)
            off_path = abs(rel[j, 1]) > rel[j, 5] + PATH_MARGIN
            v_r = max(x[r, 3], 0.0) if r >= 0 else 0.0
            can_stop = dist[j] >= ego_length + v_r * v_r / (2.0 * YIELD_BRAKE)
            # (one that gives way at a conflict zone brakes to its stop line: however near)
            yields = r >= 0 and (gives_way[r] == i or (first and can_stop))
            apart = r >= 0 and road[r] != road[i]
            if eligible and r != i and yields and off_path and apart:
                # right of way between vehicles on different roads: the one it gives way to at a
                # conflict zone, or, each ahead of the other (a crossing or merging conflict), the
                # one with priority (ties: the lower index) leaves the barrier to the one that
                # yields — while that one is not yet on its path and can still stop a car length
                # short of it (else both keep it). Never on one road: a lane change
                # would close on it
                if not _behind(frames, ego, ego_head, x, r, ego[i, 0], ego[i, 1], ego_head[i], ego_length, ego_width):
                    eligible = False
            key[j] = dist[j] if eligible else math.inf
        order = np.argsort(key)
        for k in range(K):
            mask[i, k] = k < M and key[order[k]] < math.inf
            beside[i, k] = False
            for c in range(6):
                feats[i, k, c] = 0.0
            if mask[i, k]:
                j = order[k]
                feats[i, k, 0] = x[i, 0] + rel[j, 0]
                for c in range(1, 6):
                    feats[i, k, c] = rel[j, c]
                r = object_ego[j]
                turn = abs((head[j] - ego_head[i] + math.pi) % (2.0 * math.pi) - math.pi)
                beside[i, k] = (r >= 0 and road[r] == road[i] and abs(rel[j, 0]) < rel[j, 4]
                                and abs(rel[j, 1] - x[i, 1]) >= rel[j, 5] and turn < PARALLEL_HEADING)
        near = np.argsort(dist)
        best = math.inf
        for k in range(min(n_near, M)):
            j = near[k]
            sep = dist[j]
            if dist[j] < ego_length + length[j] + 1.0:  # far: the centre distance bounds it
                sep = _separation_one(ego[i, 0], ego[i, 1], ego_head[i], ego_length, ego_width, pos[j, 0], pos[j, 1],
                                      head[j], length[j], width[j])
            best = min(best, sep)
        clearance[i] = best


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
def _separation_one(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2) -> float:
    depth = _penetration(x2 - x1, y2 - y1, h1, l1, w1, h2, l2, w2)
    if depth > 0.0:
        return -depth
    a = _corner_sdf(x1, y1, h1, l1, w1, x2, y2, h2, l2, w2)
    b = _corner_sdf(x2, y2, h2, l2, w2, x1, y1, h1, l1, w1)
    return max(min(a, b), 0.0)


@njit(cache=True)
def _rect_separation(c1, h1, l1, w1, c2, h2, l2, w2, out) -> None:
    for k in range(out.shape[0]):
        out[k] = _separation_one(c1[k, 0], c1[k, 1], h1[k], l1[k], w1[k], c2[k, 0], c2[k, 1], h2[k], l2[k], w2[k])
