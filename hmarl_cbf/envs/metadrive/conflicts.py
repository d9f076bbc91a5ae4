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
        self.keys: dict[str, float] = {}  # vehicle id -> priority key
        self.yields: dict[str, tuple] = {}
        self._paths: dict[int, tuple] = {}  # id(path) -> (path, its zone entries)

    @staticmethod
    def _same_place(p, q) -> bool:
        return float(np.hypot(*(p - q))) < SAME_PLACE

    def reset(self) -> None:
        self.keys, self.yields, self._paths = {}, {}, {}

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
        """
        n = len(ids)
        stop, key = np.full(n, math.inf), np.full(n, math.inf)
        # every vehicle's zones ahead: (lane, other lane) -> [(i, on a main road)]; on a main
        # road: every lane of its path from where it is up to this one is a main lane
        seen: dict[tuple, list[tuple[int, bool]]] = {}
        first = np.full(n, math.inf)  # the nearest zone entry ahead
        entries = [self._entries(path) for path in paths]
        counts = [len(e[0]) for e in entries]
        if sum(counts):  # one vectorised pass over every vehicle's entries
            owner = np.repeat(np.arange(n), counts)
            s_in = np.concatenate([e[2] for e in entries]) - p[owner]
            s_out = np.concatenate([e[3] for e in entries]) - p[owner] + 0.5 * body_length
            flat = [(lane, other, main) for e in entries for lane, other, main in zip(e[0], e[1], e[4], strict=True)]
            for k in np.flatnonzero((s_out >= 0.0) & (s_in <= HORIZON)):
                i = owner[k]
                first[i] = min(first[i], s_in[k])
                lane, other, main = flat[k]
                seen.setdefault((lane, other), []).append((int(i), main))
        near = np.maximum(first, 0.0)
        for i in range(n):
            if ids[i] not in self.keys and near[i] <= KEY_DISTANCE:
                self.keys[ids[i]] = step + 10.0 * near[i] / max(v[i], ETA_SPEED)
            if math.isfinite(near[i]) and ids[i] in self.keys:
                key[i] = self.keys[ids[i]]
        self.keys = {ids[i]: key[i] for i in range(n) if math.isfinite(key[i])}
        key, leader = self._queued(key, paths, p)
        standing = np.zeros(n, np.int64) if standing is None else np.asarray(standing)
        stuck = set(np.flatnonzero(standing >= STUCK_STEPS).tolist())
        # committed (its front in a zone, or unable to stop short of it) to its nearest zone is
        # committed to all of them: a vehicle never stops inside the junction
        commit = v * np.maximum(v, 0.0) >= 2.0 * COMMIT_BRAKE * (first - 0.5 * body_length)
        conflicts: dict[int, list] = {}  # i -> [(j, i's lane, j's lane, main_i, main_j)]
        for (lane, other), mine in seen.items():
            theirs = seen.get((other, lane), ())
            for i, main_i in mine:
                for j, main_j in theirs:
                    if i != j and math.isfinite(key[j]):
                        conflicts.setdefault(i, []).append((j, lane, other, main_i, main_j))
        # decided in key order: a vehicle goes unless a conflicting one that goes before it
        # (committed, then the main road, then the keys) goes too; one that itself waits makes
        # nobody wait (with every vehicle waiting for every lower key, a junction passed its
        # vehicles one at a time)
        self.yields = {}  # vehicle id -> (its lane, the other lane, the vehicle it gives way to)
        waiting: set[int] = set()
        for i in sorted((i for i in range(n) if not commit[i] and math.isfinite(key[i])), key=lambda i: (key[i], i)):
            ahead = leader[i]
            if ahead >= 0 and (ahead in waiting or (standing[ahead] > 0 and not math.isfinite(key[ahead]))):
                waiting.add(i)  # held behind a vehicle that waits (or stands for its own reasons)
            for j, lane, other, main_i, main_j in conflicts.get(i, ()):
                first_j = commit[j] or (main_j, -key[j], -j) > (main_i, -key[i], -i)
                if first_j and j not in waiting and j not in stuck:  # j goes, or is undecided and goes first
                    stop[i] = first[i] - STOP_MARGIN  # it yields: before its first zone
                    self.yields[ids[i]] = (lane, other, ids[j])
                    waiting.add(i)
                    break
        return stop, key

    @staticmethod
    def _queued(key: np.ndarray, paths: list[list[tuple[Any, float]]],
                p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keys that respect the queues: a vehicle never goes before the vehicle ahead of it on
        its own path (its *leader*, within :data:`HORIZON`), which it cannot pass; its key is
        raised to just above its leader's (``max(k_j, k_leader + ε)``, down each queue). With
        the raw keys a vehicle that took its key early, queued behind one that took it late,
        could make its leader yield to it: the leader waits at its stop line, the follower
        behind the leader, for good. Returns the keys and each vehicle's leader (``−1``: none)."""
        n = len(key)
        on_lane: dict[tuple, list[int]] = {}
        for i in range(n):
            if paths[i]:
                on_lane.setdefault(paths[i][0][0].index, []).append(i)
        leader = np.full(n, -1)
        for j in range(n):
            if not math.isfinite(key[j]):
                continue
            for lane, offset in paths[j]:
                if offset - p[j] > HORIZON:
                    break
                ahead = [(offset + p[i] - p[j], i) for i in on_lane.get(lane.index, ()) if i != j]
                ahead = [(s, i) for s, i in ahead if 0.0 < s <= HORIZON]
                if ahead:
                    leader[j] = min(ahead)[1]
                    break
        out = key.copy()  # (leaders decided first: keys rise down each queue)
        done = np.zeros(n, dtype=bool)
        for j in range(n):
            chain, i = [], j
            while i >= 0 and not done[i] and i not in chain:  # walk up to a settled vehicle (a ring: stop)
                chain.append(i)
                i = leader[i]
            above = out[i] if i >= 0 and done[i] else -math.inf
            for i in reversed(chain):  # settle down the queue, from its head
                if math.isfinite(out[i]) and math.isfinite(above):
                    out[i] = max(out[i], above + 1e-3)
                above = out[i] if math.isfinite(out[i]) else above
                done[i] = True
        return out, leader

    def _entries(self, path: list[tuple[Any, float]]):
        """The zones along ``path`` (cached per path object until :meth:`reset`): lane and other
        lane indices, ``enter`` / ``leave`` in arc length from the path's start [m], and whether
        the path runs on main lanes up to there."""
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
        out = (lanes, others, np.array(enter), np.array(leave), main)
        self._paths[id(path)] = (path, out)  # the path is held, so its id is not reused
        return out
