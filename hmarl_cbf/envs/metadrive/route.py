"""What lies ahead on a vehicle's route: the speed its lanes allow, and where its lane ends
(runs in the env worker; MetaDrive lane objects in, numpy out).

A vehicle on lane ``L`` follows its route (MetaDrive's ``navigation.checkpoints``): the next
lane is the lane of the route's next road that starts where ``L`` ends (within
:data:`CONTINUATION_GAP`); where none does, ``L`` *ends* (the merging scenario's acceleration
lane; a lane that leads into one of the tollgate's booths, :func:`closed_lanes`; a lane tighter
than the vehicle can turn, :func:`tight_lanes`: the intersection's inner U-turn, radius 1.75 m):
the vehicle must change to the lane beside it that goes on (the *escape* side; for a U-turn, the
outer U-turn's lane, radius 5.25 m). The route's path from ``L``'s start is
summarised once per (lane, route) as a *profile*: points ``S_m`` [m, arc length from ``L``'s
start] with the speed allowed there,

- ``sqrt(a_lat R)`` from the start of every circular lane of radius ``R`` (the lateral
  acceleration of a vehicle following it stays within ``a_lat``),
- ``0`` at :data:`STOP_MARGIN` before the end of an ending lane,
- :data:`TOLL_SPEED` from the start of a tollgate lane (MetaDrive counts a vehicle that
  passes its 10 m in under 3 s as out of road).

At arc length ``p`` the limit is the braking envelope of those points,
``v_lim(p) = min(sqrt(a_lat R_L), min_{S_m ≥ p} sqrt(V_m² + 2 a_brake (S_m − p)))``: a
vehicle at ``v ≤ v_lim`` that brakes at ``a_brake`` reaches every point at or below its
speed. The safety layer keeps ``v ≤ v_lim`` as a CBF (:func:`~hmarl_cbf.safety.speed_limit`).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from .conflicts import marked_line

#: A lane of the next road continues ``L`` when it starts within this distance of ``L``'s end [m].
CONTINUATION_GAP = 1.5
#: Where a vehicle must have stopped before the end of an ending lane (its centre) [m].
STOP_MARGIN = 3.0
#: A vehicle that keeps an ending lane with a lane beside it that goes on stops this much earlier [m],
#: so that it still has room to change lanes from there (at the heading CLF's 0.15 rad, a 3.5 m lane
#: change takes about 23 m): only while it changes lanes towards that side may it drive on to the end.
CHANGE_ROOM = 20.0
#: How far ahead the profile reaches past the current lane's start [m].
LOOKAHEAD = 120.0
#: A vehicle this share of a lane width on its way out of a lane whose path ends at a junction may
#: creep on to FINISH_MARGIN [m] before the lane's end (its change limit), not STOP_MARGIN: most of
#: the way across, a few metres more carry its centre over the line, into the lane that goes on.
FINISH_SHARE, FINISH_MARGIN = 0.3, 0.5
#: The tightest lane a vehicle can follow [m]: at full steering MetaDrive's vehicle turns its centre on a
#: path of curvature ≤ 0.285 /m (measured at 0.4–2.5 m/s: radius 3.5 m), plus half a metre.
MIN_TURN_RADIUS = 4.0


#: A vehicle that keeps a lane that leads into one of the tollgate's booths stops this much earlier
#: still [m]: the booth's barrier (a super-ellipse that hugs the booth's sides, reaching far along the
#: lane) holds a vehicle that reaches it off its lane's centre or at an angle, so a lane change out of
#: that lane, started from a standstill, needs more room than elsewhere.
BOOTH_ROOM = 10.0
#: The speed through the tollgate's booth lanes [m/s] (10 m in at least 30 steps: ≤ 3.3 m/s).
TOLL_SPEED = 2.5


def _is_toll(lane) -> bool:
    """A lane of MetaDrive's TollGate block (``$``; a road belongs to its end node's block)."""
    start, end = lane.index[0], lane.index[1]
    return "$" in (start if start.startswith("-") else end)


def _radius(lane) -> float:
    return float(getattr(lane, "radius", 0.0)) if hasattr(lane, "center") else 0.0


def _curve_speed(lane, lateral_accel: float) -> float:
    """The speed ``lane`` allows everywhere: its curve speed, and :data:`TOLL_SPEED` in a tollgate."""
    radius = _radius(lane)
    curve = math.sqrt(lateral_accel * radius) if radius > 0 else math.inf
    return min(curve, TOLL_SPEED) if _is_toll(lane) else curve


def braking_envelope(speed_at, ahead, brake: float) -> tuple[np.ndarray, np.ndarray]:
    """``(v, dv/dp)`` of the braking envelope ``v = sqrt(V² + 2 a max(Δs, 0))`` to a point ``Δs``
    ahead that must be reached at ``V`` (arrays, broadcast): the fastest a vehicle braking at
    ``a`` may go now, and its slope along the lane (``−a / v``; 0 at or past the point)."""
    ahead = np.asarray(ahead, dtype=float)
    v = np.sqrt(np.asarray(speed_at, dtype=float) ** 2 + 2.0 * brake * np.maximum(ahead, 0.0))
    slope = np.where((ahead > 0.0) & (v > 0.0), -brake / np.where(v > 0.0, v, 1.0), 0.0)
    return v, slope


def closed_lanes(network, boxes: np.ndarray) -> frozenset:
    """Indices of the lanes of ``network`` with an obstacle's centre on them (``boxes [O, ≥2]``,
    centres first: the tollgate's booths stand in every other booth lane)."""
    out = set()
    for lane in (lane for ends in network.graph.values() for group in ends.values() for lane in group):
        for centre in boxes[:, :2]:
            long, lat = lane.local_coordinates(centre)
            if 0.0 <= long <= lane.length and abs(lat) < 0.5 * lane.width_at(long):
                out.add(lane.index)
    return frozenset(out)


def tight_lanes(network) -> frozenset:
    """Indices of the lanes tighter than :data:`MIN_TURN_RADIUS` (no vehicle can follow them)."""
    return frozenset(lane.index for ends in network.graph.values() for group in ends.values() for lane in group
                     if 0.0 < _radius(lane) < MIN_TURN_RADIUS)


def dead_ends(network) -> frozenset:
    """Indices of the lanes that end inside the map: no lane begins where they end (within
    :data:`CONTINUATION_GAP`), though roads leave their end node (the merging scenario's
    acceleration lane). Lanes into a map exit (no road leaves) are not among them."""
    lanes = [lane for ends in network.graph.values() for group in ends.values() for lane in group]
    out = set()
    for lane in lanes:
        after = [c for group in network.graph.get(lane.index[1], {}).values() for c in group]
        if after and min(float(np.linalg.norm(_start(c) - _end(lane))) for c in after) > CONTINUATION_GAP:
            out.add(lane.index)
    return frozenset(out)


def _start(lane) -> np.ndarray:
    return np.asarray(lane.position(0.0, 0.0), dtype=float)


def _end(lane) -> np.ndarray:
    return np.asarray(lane.position(lane.length, 0.0), dtype=float)


class RouteProfiles:
    """Profiles of one map's lanes along routes, cached (a new map needs a new instance).

    Args:
        network: MetaDrive's ``road_network`` (``graph[start][end] -> lanes``).
        lateral_accel: ``a_lat`` [m/s²]; brake: ``a_brake`` [m/s²] (see the module docstring).
        closed: indices of lanes no vehicle can drive through (the tollgate's lanes with a booth
            in them, :func:`closed_lanes`), besides the :func:`tight_lanes`, always closed: no
            path continues into one, so the path before it ends (:data:`BOOTH_ROOM` before a
            booth).
    """

    def __init__(self, network, lateral_accel: float, brake: float, closed: frozenset = frozenset()):
        self.net, self.lateral_accel, self.brake = network, lateral_accel, brake
        self.booth_lanes = frozenset(closed)
        self.closed = self.booth_lanes | tight_lanes(network)
        self._cache: dict[tuple, tuple[np.ndarray, np.ndarray, float, float]] = {}
        self._paths: dict[tuple, list[tuple[object, float]]] = {}
        self._escape: dict[tuple, int] = {}
        self._booth_ends: dict[tuple, bool] = {}
        self._junction_ends: dict[tuple, bool] = {}
        self.dead_ends = dead_ends(network)

    def _continuation(self, lane, road: tuple[str, str]):
        lanes = [c for c in self.net.graph.get(road[0], {}).get(road[1], []) if c.index not in self.closed]
        if not lanes:
            return None
        end = _end(lane)
        gap, best = min((float(np.linalg.norm(_start(c) - end)), k) for k, c in enumerate(lanes))
        return lanes[best] if gap <= CONTINUATION_GAP else None

    def _into_booth(self, lane) -> bool:
        """Whether ``lane`` leads into a booth lane (one begins where it ends), cached per lane."""
        if not self.booth_lanes:
            return False
        if lane.index not in self._booth_ends:
            self._booth_ends[lane.index] = any(c.index in self.booth_lanes for c in self._lanes_after(lane))
        return self._booth_ends[lane.index]

    def _lanes_after(self, lane) -> list:
        """The lanes that begin where ``lane`` ends (within :data:`CONTINUATION_GAP`)."""
        end = _end(lane)
        return [c for group in self.net.graph.get(lane.index[1], {}).values() for c in group
                if float(np.linalg.norm(_start(c) - end)) <= CONTINUATION_GAP]

    def _ends_at_junction(self, lane) -> bool:
        """Whether the lanes that begin where ``lane`` ends are all a junction's (no lines of
        their own), cached per lane: not a dead end, nor a lane into a booth."""
        if lane.index not in self._junction_ends:
            after = self._lanes_after(lane)
            self._junction_ends[lane.index] = bool(after) and not any(
                marked_line(t) for c in after for t in (getattr(c, "line_types", None) or ()))
        return self._junction_ends[lane.index]

    def _next_lanes(self, lane, route: tuple[str, ...], at: int) -> tuple[list, int]:
        """The lanes that continue ``lane`` (whose end node is ``route[at]``; ``at = −1``: off the
        route) towards the route's next node, and the route index they reach: the route's own
        next road, else a parallel way of one or two roads that rejoins the route further on (the
        bottleneck's merging curves: the route runs through the straight lane, the outer lanes
        merge by their own roads). ``([], at)`` where nothing continues ``lane``."""
        node = lane.index[1]
        if 0 <= at < len(route) - 1:
            nxt = self._continuation(lane, (node, route[at + 1]))
            if nxt is not None:
                return [nxt], at + 1
        later = {n: k for k, n in enumerate(route) if k > at} if at >= 0 else {}
        for m in self.net.graph.get(node, {}):
            first = self._continuation(lane, (node, m))
            if first is None:
                continue
            if m in later:
                return [first], later[m]
            for k in self.net.graph.get(m, {}):
                second = self._continuation(first, (m, k))
                if second is not None and k in later:
                    return [first, second], later[k]
        if at < 0:  # off the route: follow the first road that goes on
            for m in self.net.graph.get(node, {}):
                first = self._continuation(lane, (node, m))
                if first is not None:
                    return [first], -1
        return [], at

    def profile(self, lane, route: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray, float, float]:
        """``(S [M], V [M], own_limit, end_at)`` of ``lane`` on ``route``: the points ahead and
        their speeds, ``lane``'s own curve speed, and the arc length of the end of the path
        (``inf``: it goes on to the destination, or past :data:`LOOKAHEAD`)."""
        key = (lane.index, route)
        hit = self._cache.get(key)
        if hit is not None:
            return hit
        S, V, end_at, path = [], [], math.inf, [(lane, 0.0)]
        start, node = lane.index[0], lane.index[1]
        at = next((i + 1 for i in range(len(route) - 1) if route[i] == start and route[i + 1] == node), -1)
        cur, offset = lane, 0.0
        while offset + cur.length <= LOOKAHEAD and at != len(route) - 1:  # the route's last node: arrived
            lanes, at = self._next_lanes(cur, route, at)
            if not lanes:
                if self.net.graph.get(cur.index[1]):  # a dead end inside the map
                    end_at = offset + cur.length
                break
            for nxt in lanes:
                offset += cur.length
                v = _curve_speed(nxt, self.lateral_accel)
                if math.isfinite(v):
                    S.append(offset)
                    V.append(v)
                path.append((nxt, offset))
                cur = nxt
        if math.isfinite(end_at):
            S.append(end_at - STOP_MARGIN)
            V.append(0.0)
        out = (np.array(S, dtype=float), np.array(V, dtype=float), _curve_speed(lane, self.lateral_accel), end_at)
        self._cache[key], self._paths[key] = out, path
        return out

    def path(self, lane, route: tuple[str, ...]) -> list[tuple[object, float]]:
        """The lanes of the route's path from ``lane`` on, ``[(lane, offset)]`` with ``offset`` the
        arc length of each lane's start from ``lane``'s start [m] (``lane`` itself first, at 0;
        as far as :meth:`profile` looks)."""
        key = (lane.index, route)
        if key not in self._paths:
            self.profile(lane, route)
        return self._paths[key]

    def escape(self, lane, route: tuple[str, ...]) -> int:
        """Where to change lanes out of ``lane``, whose path on ``route`` ends: ``-1`` towards
        the lower lane index (left), ``+1`` right, ``0`` where the path goes on (or no lane
        beside it goes further)."""
        key = (lane.index, route)
        if key not in self._escape:
            side, end_at = 0, self.profile(lane, route)[3]
            lanes = self.net.graph.get(lane.index[0], {}).get(lane.index[1], [])
            if math.isfinite(end_at):
                best = end_at
                for step in (-1, 1):
                    k = lane.index[2] + step
                    if 0 <= k < len(lanes) and self.profile(lanes[k], route)[3] > best:
                        side, best = step, self.profile(lanes[k], route)[3]
            self._escape[key] = side
        return self._escape[key]

    def limits(self, lanes: list, routes: list[tuple[str, ...]], p: np.ndarray) -> tuple[np.ndarray, ...]:
        """``(v_lim, slope, lane_end, escape, v_change, slope_change)``, each ``[n]``, of ``n``
        vehicles at arc lengths ``p [n]`` on ``lanes``: the speed limit of the module docstring
        [m/s] and its slope ``dv_lim/dp`` there [1/s] (``−a_brake / v_lim`` on a braking
        envelope, else 0), the distance to the end of the path ahead [m] (``inf`` for both where
        there is none), :meth:`escape`, and the limit of a vehicle changing lanes towards the
        escape side. Where an ending lane has an escape, a vehicle that keeps its lane stops
        :data:`CHANGE_ROOM` before the ending lane's stop point (``v_lim``; :data:`BOOTH_ROOM`
        more before a booth); one that changes lanes may drive on to it (``v_change``: the two
        are the same elsewhere)."""
        n = len(lanes)
        v_lim, slope, lane_end, side = np.full(n, math.inf), np.zeros(n), np.full(n, math.inf), np.zeros(n)
        profiles = [self.profile(lane, route) for lane, route in zip(lanes, routes, strict=True)]
        booth = np.zeros(n)
        for i, (lane, route) in enumerate(zip(lanes, routes, strict=True)):
            _, _, v_lim[i], end_at = profiles[i]
            lane_end[i] = end_at - p[i]
            if math.isfinite(end_at):
                side[i] = self.escape(lane, route)
                booth[i] = BOOTH_ROOM if self._into_booth(self.path(lane, route)[-1][0]) else 0.0
        counts = [len(S) for S, _, _, _ in profiles]
        if sum(counts):  # every vehicle's envelope in one pass; its lowest point is its limit
            owner = np.repeat(np.arange(n), counts)
            S, V = np.concatenate([S for S, _, _, _ in profiles]), np.concatenate([V for _, V, _, _ in profiles])
            _lowest_envelope(owner, S, V, np.ascontiguousarray(p, dtype=float), float(self.brake), v_lim, slope)
        v_change, slope_change = v_lim.copy(), slope.copy()
        early, rate = braking_envelope(0.0, lane_end - STOP_MARGIN - CHANGE_ROOM - booth, self.brake)
        keep = (side != 0) & (early < v_lim)
        v_lim, slope = np.where(keep, early, v_lim), np.where(keep, rate, slope)
        return v_lim, slope, lane_end, side, v_change, slope_change


    def finish_limits(self, lanes: list, routes: list[tuple[str, ...]], lane_end: np.ndarray, escape: np.ndarray,
                      progress: np.ndarray, change: np.ndarray, slope: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v_change, slope_change)`` ``[n]`` of :meth:`limits`, raised for each vehicle that is
        ``progress [n]`` lane widths on its way out of an ending lane (towards ``escape``) and
        within the last ``STOP_MARGIN + 2`` m of it (``lane_end [n]``), where the path ends at a
        junction (every lane that begins there is a junction's: not at a dead end, past which
        the road narrows to nothing, nor before a booth). From :data:`FINISH_SHARE` of the way on it may creep to
        :data:`FINISH_MARGIN` before the end. At :data:`STOP_MARGIN` vehicles stood for good
        centimetres short of the line (the intersection's inner lane before a U-turn or a right
        turn), at the head of their queues: no control moves a car sideways without moving it on."""
        near = (escape != 0) & (lane_end < STOP_MARGIN + 2.0) & (progress >= FINISH_SHARE)
        for i in np.flatnonzero(near):
            near[i] = self._ends_at_junction(self.path(lanes[i], routes[i])[-1][0])
        if not near.any():
            return change, slope
        v, rate = braking_envelope(0.0, lane_end - FINISH_MARGIN, self.brake)
        up = near & (v > change)
        return np.where(up, v, change), np.where(up, rate, slope)


@njit(cache=True)
def _lowest_envelope(owner, S, V, p, brake, v_lim, slope) -> None:
    """Lower ``v_lim [n]`` (and set ``slope``) to each vehicle's lowest braking envelope
    (:func:`braking_envelope`) over its profile points ``S, V`` (point ``k`` belongs to vehicle
    ``owner[k]``, at arc length ``p``); ties keep the first point."""
    n = len(v_lim)
    best, rate = np.full(n, np.inf), np.zeros(n)
    for k in range(len(owner)):
        i = owner[k]
        ahead = S[k] - p[i]
        v = math.sqrt(V[k] ** 2 + 2.0 * brake * max(ahead, 0.0))
        if v < best[i]:
            best[i] = v
            rate[i] = -brake / v if ahead > 0.0 and v > 0.0 else 0.0
    for i in range(n):
        if best[i] < v_lim[i]:
            v_lim[i], slope[i] = best[i], rate[i]
