"""Right of way where paths cross or merge: which vehicle goes first through each conflict
zone, and where the others stop (runs in the env worker; MetaDrive lanes in, numpy out).

**Conflict zones.** Two lanes of different roads *conflict* where their centrelines come
closer than :data:`CONFLICT_DISTANCE` (two bodies side by side would touch), or closer than
:data:`CROSSING_DISTANCE` where they cross, at more than :data:`CROSSING_ANGLE` from parallel
or antiparallel (a body standing across the other lane reaches half its length into it;
opposite lanes of a two-way road, 3.5 m apart, are no crossing): junction crossings, the
merge of two turns into one exit, a roundabout's entry into its ring, the bottleneck's
merging curves. Lanes that follow each other, or that leave from the same
place (one lane forking into turns: its vehicles are queued, the vehicle barrier orders
them), do not conflict. For each such pair the zone is the stretch of each lane, ``[enter,
exit]`` in arc length, within that distance of the other lane (computed once per map from
sampled centrelines).

**Who goes first.** Each vehicle looks :data:`HORIZON` metres along its route
(:meth:`~.route.RouteProfiles.path`) for zones it has not yet left (its rear past ``exit``).
Two vehicles whose paths reach the two sides of one zone are in conflict; one of them yields:

- a vehicle whose front is already in its zone, or that can no longer stop its front before
  the zone braking at :data:`COMMIT_BRAKE`, is *committed*: it never yields to one that is
  not (both committed: neither yields, their vehicle barriers keep them apart);
- a vehicle on a *main road* (every lane from where it is to the zone has a line of its own
  on both sides: a roundabout's ring) goes before one whose path runs on a lane without (an
  entry curve, a junction connector): the roundabout's rule, and no waiting round the ring;
- otherwise the vehicle with the lower *priority key* goes first. A vehicle's key is fixed
  the first time it comes within :data:`KEY_DISTANCE` of any zone: the env step plus its
  time to reach that zone (at no less than :data:`ETA_SPEED`), in steps; it is dropped once
  the vehicle sees no zone. One fixed key per vehicle orders all of them at once, so waiting
  never goes round in a circle (with keys per pair, A may wait for B, B for C and C for A).
  A vehicle without a key (farther out, or queued far back) makes nobody wait, and waits
  for nobody: it can still stop before its zone once it has one;
- keys follow the queues: a vehicle's key is raised to just above that of the vehicle ahead
  of it on its own path (it cannot pass it), so no vehicle waits for one stuck behind it.

The vehicles are decided in key order, and a vehicle gives way only to one that goes: one
that itself waits makes nobody wait (a waiting chain would let a junction pass its vehicles
one at a time), and neither does one held in a queue behind a vehicle that waits or stands
without a key (at the end of its lane, for a lane change: the vehicle giving way to its
queue could be the one it waits to merge beside), nor one that has stood for
:data:`STUCK_STEPS` (whatever holds it: a queue across lanes, a neighbour's barrier, it is
not going; once the other is committed, it gives way in turn). A vehicle committed to one
of its zones is committed to all of them (it never stops inside a junction to give way). A
yielding vehicle gets a *stop line*: its centre :data:`STOP_MARGIN` short of the ``enter``
of its first zone ahead, whichever zone it yields at. The worker turns the stop line into
the route's speed limit (the braking envelope ``sqrt(2 a s)``), so the
speed-limit CBF holds it there, and the vehicle it gives way to leaves it out of its vehicle
barrier while it is off its path (:func:`~.frenet.object_features`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numba import njit

#: Lanes whose centrelines come closer than this conflict [m] (two 1.85 m bodies plus 0.6 m).
CONFLICT_DISTANCE = 2.5
#: Lanes crossing at more than CROSSING_ANGLE [rad] conflict within CROSSING_DISTANCE [m]: the other's
#: half width, half a body length across, and the barrier's 0.3 m margin.
CROSSING_ANGLE, CROSSING_DISTANCE = 0.35, 3.6
#: Centreline sampling of the zone computation [m].
SAMPLE_SPACING = 0.5
#: Lane ends closer than this are the same place (lanes that follow or fork) [m].
SAME_PLACE = 1.5
#: How far ahead along its route a vehicle looks for zones [m].
HORIZON = 40.0
#: Where a yielding vehicle's centre stops before its zone [m] (half a body, plus 1 m).
STOP_MARGIN = 3.3
#: A vehicle this close to a zone takes its priority key [m]: beyond the braking distance
#: (plus :data:`STOP_MARGIN`) at the junctions' approach speeds (≲ 8 m/s: the curve speeds).
KEY_DISTANCE = 25.0
#: The deceleration a vehicle is counted on to stop before a zone [m/s²]; slower than the route's.
STOP_BRAKE = 3.0
#: The hardest braking a vehicle that must yield is counted on for (MetaDrive's brake: 6 m/s², less a margin) [m/s²].
COMMIT_BRAKE = 5.0
#: A vehicle that has stood this many steps makes nobody wait: whatever holds it (a queue across
#: lanes, a neighbour's barrier), it is not going [env steps].
STUCK_STEPS = 30
#: The speed floor of the time to a zone in the priority key [m/s].
ETA_SPEED = 2.0


def marked_line(line_type) -> bool:
    """A real line (not MetaDrive's ``UNKNOWN`` / ``NONE`` placeholder of junction sides)."""
    kind = str(line_type).upper()
    return bool(kind) and "UNKNOWN" not in kind and "NONE" not in kind


def _centreline(lane) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Arc lengths, points and headings of ``lane``'s centreline, every :data:`SAMPLE_SPACING` m."""
    s = np.linspace(0.0, lane.length, max(2, int(math.ceil(lane.length / SAMPLE_SPACING)) + 1))
    return (s, np.array([lane.position(float(x), 0.0) for x in s], dtype=float),
            np.array([lane.heading_theta_at(float(x)) for x in s], dtype=float))


class ConflictZones:
    """The conflict zones of one map (see the module docstring).

    Args:
        network: MetaDrive's ``road_network``.
        closed: indices of lanes no vehicle drives (:attr:`~.route.RouteProfiles.closed`): no zones.

    ``zones[lane_index]`` is a list of ``(other_lane_index, enter, exit)``: the other lane, and
    this lane's stretch ``[enter, exit]`` [m] in conflict with it.
    """

    def __init__(self, network, closed: frozenset = frozenset()):
        lanes = [lane for ends in network.graph.values() for group in ends.values() for lane in group
                 if lane.index not in closed]
        lines = [_centreline(lane) for lane in lanes]
        boxes = np.array([[*pts.min(0), *pts.max(0)] for _, pts, _ in lines])
        self.zones: dict[tuple, list[tuple[tuple, float, float]]] = {}
        for a in range(len(lanes)):
            for b in range(a + 1, len(lanes)):
                la, lb = lanes[a], lanes[b]
                if la.index[:2] == lb.index[:2]:
                    continue  # lanes of one road: lane changes, not crossings
                if (boxes[a, :2] > boxes[b, 2:] + CROSSING_DISTANCE).any() or \
                        (boxes[b, :2] > boxes[a, 2:] + CROSSING_DISTANCE).any():
                    continue
                (sa, pa, ha), (sb, pb, hb) = lines[a], lines[b]
                if self._same_place(pa[-1], pb[0]) or self._same_place(pb[-1], pa[0]) or \
                        self._same_place(pa[0], pb[0]):
                    continue  # one follows the other, or both fork from one place
                dist = np.linalg.norm(pa[:, None] - pb[None], axis=-1)
                angle = np.abs((ha[:, None] - hb[None] + np.pi) % (2 * np.pi) - np.pi)
                crossing = (angle > CROSSING_ANGLE) & (angle < np.pi - CROSSING_ANGLE)
                close = (dist < CONFLICT_DISTANCE) | ((dist < CROSSING_DISTANCE) & crossing)
                # not where one lane's end meets the start of the other beside it (adjacent lanes
                # of consecutive roads): that is no crossing
                end_a, start_a = sa >= sa[-1] - CROSSING_DISTANCE, sa <= CROSSING_DISTANCE
                end_b, start_b = sb >= sb[-1] - CROSSING_DISTANCE, sb <= CROSSING_DISTANCE
                close &= ~((end_a[:, None] & start_b[None]) | (start_a[:, None] & end_b[None]))
                if not close.any():
                    continue
                rows, cols = close.any(1).nonzero()[0], close.any(0).nonzero()[0]
                self.zones.setdefault(la.index, []).append((lb.index, float(sa[rows[0]]), float(sa[rows[-1]])))
                self.zones.setdefault(lb.index, []).append((la.index, float(sb[cols[0]]), float(sb[cols[-1]])))
        # main lanes: a line of their own on both sides
        self.main = {lane.index: all(marked_line(t) for t in getattr(lane, "line_types", ()) or ("",))
                     for lane in lanes}
        # each directed zone pair (lane, other) as a code, and each lane index as one
        self._pairs = [(lane, other) for lane, zones in self.zones.items() for other, _, _ in zones]
        self._pair_code = {pair: c for c, pair in enumerate(self._pairs)}
        self._lane_code: dict[tuple, int] = {}
        self.keys: dict[str, float] = {}  # vehicle id -> priority key
        self.yields: dict[str, tuple] = {}
        self._paths: dict[int, tuple] = {}  # id(path) -> (path, its zone entries)
        self._path_lanes: dict[int, tuple] = {}  # id(path) -> (path, its lanes' codes and offsets)

    @staticmethod
    def _same_place(p, q) -> bool:
        return float(np.hypot(*(p - q))) < SAME_PLACE

    def reset(self) -> None:
        self.keys, self.yields, self._paths, self._path_lanes = {}, {}, {}, {}

    def stop_lines(self, ids: list[str], paths: list[list[tuple[Any, float]]], p: np.ndarray, v: np.ndarray,
                   step: int, body_length: float,
                   standing: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(stop [n], key [n])`` for ``n`` vehicles: the distance ahead to each one's stop line
        [m] (``inf``: it need not yield; ``≤ 0``: stop now) and its priority key (``inf``: it
        sees no zone).

        Args:
            ids: the vehicles' MetaDrive ids (the keys persist by id).
            paths: each vehicle's route ahead, ``[(lane, offset)]`` with ``offset`` the arc
                length of the lane's start from the start of the vehicle's current lane
                (:meth:`~.route.RouteProfiles.path`).
            p, v: arc length on the current lane [m] and speed [m/s].
            step: the env step (the keys' clock); body_length: vehicle length [m].
            standing: how many steps each vehicle has stood (the worker's count; default 0).

        The keys persist in a dict by vehicle id; the rest (the zones ahead, the queues, who
        yields) are compiled passes over the vehicles' zone entries (:func:`_yield_pass`).
        """
        n = len(ids)
        p, v = np.asarray(p, dtype=float), np.asarray(v, dtype=float)
        standing = np.zeros(n, np.int64) if standing is None else np.asarray(standing, dtype=np.int64)
        entries = [self._entries(path) for path in paths]
        lanes = [self._lanes(path) for path in paths]
        cat = np.concatenate
        if n:
            owner = np.repeat(np.arange(n), [len(e[2]) for e in entries])
            enter, leave = cat([e[2] for e in entries]), cat([e[3] for e in entries])
            code, rev, main = cat([e[5] for e in entries]), cat([e[6] for e in entries]), cat([e[4] for e in entries])
            lane_owner = np.repeat(np.arange(n), [len(c) for c, _ in lanes])
            lane_code, lane_offset = cat([c for c, _ in lanes]), cat([o for _, o in lanes])
        else:
            owner = code = rev = lane_owner = lane_code = np.zeros(0, np.int64)
            enter = leave = lane_offset = np.zeros(0)
            main = np.zeros(0, bool)
        # the zones ahead that each vehicle has not left, within HORIZON; its nearest entry
        sel, first = _zones_ahead(owner, enter, leave, p, 0.5 * body_length, n)
        near = np.maximum(first, 0.0)
        key = np.full(n, math.inf)
        for i in range(n):
            if ids[i] not in self.keys and near[i] <= KEY_DISTANCE:
                self.keys[ids[i]] = step + 10.0 * near[i] / max(v[i], ETA_SPEED)
            if math.isfinite(near[i]) and ids[i] in self.keys:
                key[i] = self.keys[ids[i]]
        self.keys = {ids[i]: key[i] for i in range(n) if math.isfinite(key[i])}
        stop, key, to, via = _yield_pass(owner, sel, code, rev, main, lane_owner, lane_code, lane_offset, key, p, v,
                                         first, standing, body_length)
        self.yields = {ids[i]: (*self._pairs[via[i]], ids[to[i]]) for i in np.flatnonzero(to >= 0)}
        return stop, key

    def _lanes(self, path: list[tuple[Any, float]]) -> tuple[np.ndarray, np.ndarray]:
        """The codes of ``path``'s lanes and their offsets [m] (cached per path object until :meth:`reset`)."""
        hit = self._path_lanes.get(id(path))
        if hit is not None and hit[0] is path:
            return hit[1]
        codes = np.array([self._lane_code.setdefault(lane.index, len(self._lane_code)) for lane, _ in path],
                         dtype=np.int64)
        out = (codes, np.array([offset for _, offset in path], dtype=float))
        self._path_lanes[id(path)] = (path, out)  # the path is held, so its id is not reused
        return out

    def _entries(self, path: list[tuple[Any, float]]):
        """The zones along ``path`` (cached per path object until :meth:`reset`): lane and other
        lane indices, ``enter`` / ``leave`` in arc length from the path's start [m], whether
        the path runs on main lanes up to there, and the codes of the zone pairs ``(lane,
        other)`` and ``(other, lane)``."""
        hit = self._paths.get(id(path))
        if hit is not None and hit[0] is path:
            return hit[1]
        lanes, others, enter, leave, main, on_main = [], [], [], [], [], True
        for lane, offset in path:
            on_main = on_main and self.main.get(lane.index, False)
            for other, a, b in self.zones.get(lane.index, ()):
                lanes.append(lane.index)
                others.append(other)
                enter.append(offset + a)
                leave.append(offset + b)
                main.append(on_main)
        code = np.array([self._pair_code[pair] for pair in zip(lanes, others, strict=True)], dtype=np.int64)
        rev = np.array([self._pair_code[pair] for pair in zip(others, lanes, strict=True)], dtype=np.int64)
        out = (lanes, others, np.array(enter, dtype=float), np.array(leave, dtype=float), np.array(main, dtype=bool),
               code, rev)
        self._paths[id(path)] = (path, out)  # the path is held, so its id is not reused
        return out


@njit(cache=True)
def _zones_ahead(owner, enter, leave, p, half_length, n):
    """Which zone entries lie ahead of their vehicle (its rear not past ``leave``, ``enter``
    within :data:`HORIZON`), and each vehicle's nearest ``enter`` ahead [m] (``inf``: none)."""
    sel = np.zeros(len(owner), np.bool_)
    first = np.full(n, np.inf)
    for k in range(len(owner)):
        i = owner[k]
        s_in = enter[k] - p[i]
        if leave[k] - p[i] + half_length >= 0.0 and s_in <= HORIZON:
            sel[k] = True
            first[i] = min(first[i], s_in)
    return sel, first


@njit(cache=True)
def _leaders(key, lane_owner, lane_code, lane_offset, p):
    """Each keyed vehicle's *leader*, which it cannot pass: the nearest vehicle ahead (``0 < s
    ≤ HORIZON``) on the first lane of its path (within :data:`HORIZON`) that has one (ties: the
    lower index); ``−1``: none. A vehicle is on the first lane of its own path."""
    n = len(key)
    current = np.full(n, -1)
    start = np.full(n + 1, len(lane_owner))  # vehicle i's path lanes: start[i] .. start[i + 1]
    for e in range(len(lane_owner) - 1, -1, -1):
        start[lane_owner[e]] = e
        current[lane_owner[e]] = lane_code[e]
    for i in range(n - 1, -1, -1):  # a vehicle without a path: an empty range
        start[i] = min(start[i], start[i + 1])
    leader = np.full(n, -1)
    for j in range(n):
        if not np.isfinite(key[j]):
            continue
        for e in range(start[j], start[j + 1]):
            if lane_offset[e] - p[j] > HORIZON:
                break
            best, best_s = -1, np.inf
            for i in range(n):
                if i != j and current[i] == lane_code[e]:
                    s = lane_offset[e] + p[i] - p[j]
                    if 0.0 < s <= HORIZON and s < best_s:
                        best, best_s = i, s
            if best >= 0:
                leader[j] = best
                break
    return leader


@njit(cache=True)
def _settled(key, leader):
    """The keys raised to just above the leader's (``max(k_j, k_leader + ε)``), down each queue
    from its head (a ring of leaders: stop where it closes)."""
    n = len(key)
    out, done, chain = key.copy(), np.zeros(n, np.bool_), np.empty(n, np.int64)
    for j in range(n):
        m, i = 0, j
        while i >= 0 and not done[i]:  # walk up to a settled vehicle
            ring = False
            for c in range(m):
                ring = ring or chain[c] == i
            if ring:
                break
            chain[m] = i
            m += 1
            i = leader[i]
        above = out[i] if i >= 0 and done[i] else -np.inf
        for c in range(m - 1, -1, -1):  # settle down the queue, from its head
            i = chain[c]
            if np.isfinite(out[i]) and np.isfinite(above):
                out[i] = max(out[i], above + 1e-3)
            if np.isfinite(out[i]):
                above = out[i]
            done[i] = True
    return out


@njit(cache=True)
def _yield_pass(owner, sel, code, rev, main, lane_owner, lane_code, lane_offset, key, p, v, first, standing,
                body_length):
    """Who yields to whom, by the rules of the module docstring.

    Args: the vehicles' zone entries (per entry: its vehicle ``owner``, whether it lies ahead
    ``sel``, the codes of its zone pair ``(lane, other)`` and ``(other, lane)``, whether the path
    runs on main lanes up to it), their path lanes (``lane_owner``, ``lane_code``,
    ``lane_offset``), and per vehicle its key, ``p``, ``v``, nearest zone ``first`` and
    standing steps.

    Returns ``(stop, key, to, via)``: the stop lines [m], the keys raised along the queues
    (:func:`_leaders`, :func:`_settled`), and for each yielding vehicle the one it gives way
    to and the code of its zone pair (``−1``: it goes)."""
    n = len(key)
    leader = _leaders(key, lane_owner, lane_code, lane_offset, p)
    key = _settled(key, leader)
    commit = v * np.maximum(v, 0.0) >= 2.0 * COMMIT_BRAKE * (first - 0.5 * body_length)
    stop, to, via = np.full(n, np.inf), np.full(n, -1), np.full(n, -1)
    ahead = np.flatnonzero(sel)
    m = len(ahead)
    # a vehicle's conflicts are tried in the order of their zone pair's first appearance
    # among the entries ahead, then by entry
    appear = np.arange(m)
    for x in range(m):
        for y in range(x):
            if code[ahead[y]] == code[ahead[x]]:
                appear[x] = y
                break
    rank = appear * (m + 1) + np.arange(m)
    waiting = np.zeros(n, np.bool_)
    for i in np.argsort(key, kind="mergesort"):  # in key order (ties: the lower index)
        if commit[i] or not np.isfinite(key[i]):
            continue
        lead = leader[i]
        if lead >= 0 and (waiting[lead] or (standing[lead] > 0 and not np.isfinite(key[lead]))):
            waiting[i] = True  # held behind a vehicle that waits (or stands for its own reasons)
        mine = np.array([x for x in range(m) if owner[ahead[x]] == i], np.int64)
        for x in mine[np.argsort(rank[mine], kind="mergesort")]:
            a = ahead[x]
            for y in range(m):
                b = ahead[y]
                j = owner[b]
                if j == i or rev[a] != code[b] or not np.isfinite(key[j]):
                    continue
                # j goes before i: committed, or on the main road, or the lower key (then index)
                first_j = commit[j] or main[b] > main[a] or (main[b] == main[a] and (
                    key[j] < key[i] or (key[j] == key[i] and j < i)))
                if first_j and not waiting[j] and standing[j] < STUCK_STEPS:  # j goes (or goes first)
                    stop[i] = first[i] - STOP_MARGIN  # i yields: before its first zone
                    to[i], via[i] = j, code[a]
                    waiting[i] = True
                    break
            if to[i] >= 0:
                break
    return stop, key, to, via
