"""Right of way on the real MetaDrive intersection: the conflict zones of its lanes, and who
gives way where (:mod:`hmarl_cbf.envs.metadrive.conflicts`)."""

import math

import numpy as np
import pytest

from hmarl_cbf.envs.metadrive.conflicts import (
    COMMIT_BRAKE,
    CROSSING_DISTANCE,
    KEY_DISTANCE,
    SAME_PLACE,
    STOP_MARGIN,
    STUCK_STEPS,
    ConflictZones,
)
from hmarl_cbf.envs.metadrive.route import RouteProfiles
from hmarl_cbf.envs.metadrive.worker import VEHICLE_LENGTH, SlotWorker


@pytest.fixture(scope="module")
def intersection():
    w = SlotWorker("intersection", 2)
    w.reset(0)
    net = w.env.current_map.road_network
    w.close()
    routes = RouteProfiles(net, lateral_accel=1.5, brake=3.0)
    return net, routes, ConflictZones(net, routes.closed)


def _lanes(net):
    return {lane.index: lane for ends in net.graph.values() for group in ends.values() for lane in group}


def _crossing_pair(net, zones):
    """Two straight-on junction lanes from perpendicular approaches, and their zone."""
    lanes = _lanes(net)
    for a, partners in zones.zones.items():
        la = lanes[a]
        if getattr(la, "radius", 0.0):
            continue
        for b, enter, leave in partners:
            lb = lanes[b]
            if getattr(lb, "radius", 0.0):
                continue
            turn = abs((la.heading_theta_at(0.0) - lb.heading_theta_at(0.0) + math.pi) % (2 * math.pi) - math.pi)
            if abs(turn - math.pi / 2) < 0.1:
                return la, lb, enter, leave
    raise AssertionError("no perpendicular straight crossing found")


def test_zones_are_symmetric_and_never_between_lanes_that_follow_or_fork(intersection):
    net, routes, zones = intersection
    lanes = _lanes(net)
    assert zones.zones, "a four-way junction has crossings"
    for a, partners in zones.zones.items():
        for b, enter, leave in partners:
            assert any(o == a for o, _, _ in zones.zones[b])  # symmetric
            la, lb = lanes[a], lanes[b]
            assert a[:2] != b[:2]  # not two lanes of one road
            ends = [np.asarray(la.position(x, 0.0)) for x in (0.0, la.length)]
            other = [np.asarray(lb.position(x, 0.0)) for x in (0.0, lb.length)]
            assert np.linalg.norm(ends[0] - other[0]) >= SAME_PLACE  # not a fork from one place
            assert 0.0 <= enter <= leave <= la.length + 1e-9
            # the zone's stretch is close to the other lane (within the crossing distance, sampled)
            mid = np.asarray(la.position(0.5 * (enter + leave), 0.0))
            s = np.linspace(0.0, lb.length, 400)
            gap = min(np.linalg.norm(mid - np.asarray(lb.position(x, 0.0))) for x in s)
            assert gap < CROSSING_DISTANCE + 0.5


def test_opposite_lanes_of_a_two_way_road_do_not_conflict(intersection):
    """The inner lanes of the two directions of an approach road, 3.5 m apart and antiparallel."""
    net, _, zones = intersection
    inbound, outbound = net.graph[">>"][">>>"][0], net.graph["->>>"]["->>"][0]
    gap = np.linalg.norm(np.asarray(inbound.position(10.0, 0.0)) - np.asarray(outbound.position(
        outbound.length - 10.0, 0.0)))
    assert gap < CROSSING_DISTANCE  # closer than a crossing's distance, yet no crossing
    assert all(o != outbound.index for o, _, _ in zones.zones.get(inbound.index, ()))


def test_a_perpendicular_crossing_is_a_zone_where_the_lanes_meet(intersection):
    net, _, zones = intersection
    la, lb, enter, leave = _crossing_pair(net, zones)
    # the crossing point of two perpendicular straight lines lies inside both stretches
    pa, pb = np.asarray(la.position(0.0, 0.0)), np.asarray(lb.position(0.0, 0.0))
    da, db = (np.array([math.cos(h), math.sin(h)]) for h in (la.heading_theta_at(0.0), lb.heading_theta_at(0.0)))
    t = np.linalg.solve(np.stack([da, -db], 1), pb - pa)
    assert enter < t[0] < leave
    assert leave - enter == pytest.approx(2 * CROSSING_DISTANCE, abs=1.1)  # ± one sample at each end


def test_the_first_to_key_goes_first_and_the_other_stops_before_its_first_zone(intersection):
    net, _, zones = intersection
    la, lb, _, _ = _crossing_pair(net, zones)
    first_a, first_b = (min(e for _, e, _ in zones.zones[lane.index]) for lane in (la, lb))
    zones.reset()
    paths = [[(la, 0.0)], [(lb, 0.0)]]
    # both at rest, a 5 m before its first zone and b 15 m before its own: a keys first
    p = np.array([first_a - 5.0, first_b - 15.0])
    stop, key = zones.stop_lines(["a", "b"], paths, p, np.zeros(2), 0, VEHICLE_LENGTH)
    assert key[0] < key[1] and math.isinf(stop[0])
    assert stop[1] == pytest.approx(first_b - STOP_MARGIN - p[1])  # before its first zone
    # keys stay: later, b nearer than a, the order holds
    p = np.array([first_a - 10.0, first_b - 4.0])
    stop, key2 = zones.stop_lines(["a", "b"], paths, p, np.zeros(2), 50, VEHICLE_LENGTH)
    assert (key2 == key).all() and math.isinf(stop[0]) and math.isfinite(stop[1])
    # b now too fast to stop short of its zone: committed, a gives way instead
    v_commit = math.sqrt(2 * COMMIT_BRAKE * (4.0 - VEHICLE_LENGTH / 2)) + 0.1
    stop, _ = zones.stop_lines(["a", "b"], paths, p, np.array([0.0, v_commit]), 51, VEHICLE_LENGTH)
    assert math.isinf(stop[1]) and stop[0] == pytest.approx(first_a - STOP_MARGIN - p[0])
    # a vehicle farther than the key distance from every zone makes nobody wait
    zones.reset()
    p = np.array([first_a - 5.0, first_b - KEY_DISTANCE - 5.0])
    stop, key = zones.stop_lines(["a", "b"], paths, p, np.zeros(2), 60, VEHICLE_LENGTH)
    assert math.isinf(key[1]) and np.isinf(stop).all()
    # once a has left its zone with b (its rear past the exit), b has nobody to wait for
    leave_a = next(x for o, _, x in zones.zones[la.index] if o == lb.index)
    p = np.array([leave_a + VEHICLE_LENGTH, first_b - 5.0])
    stop, _ = zones.stop_lines(["a", "b"], paths, p, np.zeros(2), 70, VEHICLE_LENGTH)
    assert math.isinf(stop[1])


def test_a_vehicle_never_goes_before_the_one_queued_ahead_of_it(intersection):
    """a keys first on its lane, then falls back behind c, which keyed later on the same lane,
    while b crosses: with raw keys c would wait for b and b for a, which cannot pass c. Keys
    follow the queue: a's is raised above c's, so b goes first, then c, then a."""
    net, _, zones = intersection
    la, lb, _, _ = _crossing_pair(net, zones)
    first_a, first_b = (min(e for _, e, _ in zones.zones[lane.index]) for lane in (la, lb))
    zones.reset()
    paths = [[(la, 0.0)], [(lb, 0.0)], [(la, 0.0)]]
    v = np.zeros(3)
    _, key = zones.stop_lines(["a", "b"], paths[:2], np.array([first_a - 6.0, first_b - 10.0]), v[:2], 0,
                              VEHICLE_LENGTH)
    assert key[0] < key[1]
    # later: c (new, so keyed last) stands 5 m before the zone, a 12 m behind it on the same lane
    p = np.array([first_a - 17.0, first_b - 10.0, first_a - 5.0])
    stop, key = zones.stop_lines(["a", "b", "c"], paths, p, v, 40, VEHICLE_LENGTH)
    assert zones.keys["a"] < zones.keys["b"] < zones.keys["c"]  # the raw keys persist
    assert key[2] < key[0] and key[1] < key[0]  # a is queued behind c
    assert math.isinf(stop[1]) and zones.yields["c"][2] == "b"  # b waits for nobody, c for b
    assert math.isfinite(stop[0])  # a waits (behind c, and for b)


def test_a_vehicle_that_waits_itself_makes_nobody_wait(intersection):
    """b (first key) gives way to c, committed in the zone of their lanes; a (key after b)
    conflicts with b only: b waits anyway, so a goes, instead of waiting for a vehicle that
    is not going."""
    net, _, zones = intersection
    lanes = _lanes(net)
    partners = lambda idx: {o for o, _, _ in zones.zones.get(idx, ())}  # noqa: E731
    lb, la, lc = next((lanes[b], lanes[a], lanes[c]) for b in zones.zones for a in partners(b) for c in partners(b)
                      if a != c and c not in partners(a) and a[:2] != c[:2])
    enter = lambda lane, other: next(e for o, e, _ in zones.zones[lane.index] if o == other.index)  # noqa: E731
    first = lambda lane: min(e for _, e, _ in zones.zones[lane.index])  # noqa: E731
    zones.reset()
    zones.keys = {"b": 0.0, "c": 1.0, "a": 2.0}
    p = np.array([first(la) - 6.0, first(lb) - 6.0, enter(lc, lb) + 0.5])  # c's front in its zone with b
    v = np.array([0.0, 0.0, 3.0])
    stop, _ = zones.stop_lines(["a", "b", "c"], [[(la, 0.0)], [(lb, 0.0)], [(lc, 0.0)]], p, v, 0, VEHICLE_LENGTH)
    assert zones.yields["b"][2] == "c" and math.isfinite(stop[1])
    assert "a" not in zones.yields and math.isinf(stop[0])


def test_nobody_waits_for_a_vehicle_held_behind_one_that_stands_without_a_key(intersection):
    """f (first key) and b cross at a zone of their connectors, but f is queued behind h, which
    stands at the end of the approach lane they share with no zone on its path (a U-turner
    waiting to change lanes, say): b goes instead of waiting for f; once h drives on, f goes
    first again."""
    net, _, zones = intersection
    lanes = _lanes(net)
    la, lb, _, _ = _crossing_pair(net, zones)
    approach = next(lane for lane in lanes.values() if lane.index not in zones.zones and np.linalg.norm(
        np.asarray(lane.position(lane.length, 0.0)) - np.asarray(la.position(0.0, 0.0))) < 0.5)
    first_a, first_b = (min(e for _, e, _ in zones.zones[lane.index]) for lane in (la, lb))
    paths = [[(approach, 0.0), (la, approach.length)], [(lb, 0.0)], [(approach, 0.0)]]
    p = np.array([approach.length - 12.0, first_b - 6.0, approach.length - 3.0])
    for h_speed, h_stood, f_first in ((0.0, 5, False), (3.0, 0, True)):
        zones.reset()
        zones.keys = {"f": 0.0, "b": 1.0}
        stop, key = zones.stop_lines(["f", "b", "h"], paths, p, np.array([0.0, 0.0, h_speed]), 0, VEHICLE_LENGTH,
                                     standing=np.array([0, 0, h_stood]))
        assert math.isinf(key[2]) and key[0] < key[1]
        assert ("b" in zones.yields) == f_first and math.isinf(stop[1]) != f_first


def test_nobody_waits_for_a_vehicle_that_has_stood_for_long(intersection):
    """b has the first key but stands (held by whatever: a queue across lanes, a neighbour's
    barrier): a gives way to it at first, and no longer once b has stood STUCK_STEPS steps (the
    worker's count of each vehicle's standing steps); as soon as b moves again, a gives way again."""
    net, _, zones = intersection
    la, lb, _, _ = _crossing_pair(net, zones)
    first_a, first_b = (min(e for _, e, _ in zones.zones[lane.index]) for lane in (la, lb))
    zones.reset()
    zones.keys = {"b": 0.0, "a": 1.0}
    paths, p = [[(la, 0.0)], [(lb, 0.0)]], np.array([first_a - 6.0, first_b - 6.0])
    yields = []
    for step in range(STUCK_STEPS + 1):  # both stand; the worker counts the steps each has stood
        stop, _ = zones.stop_lines(["a", "b"], paths, p, np.zeros(2), step, VEHICLE_LENGTH,
                                   standing=np.array([step, step]))
        yields.append(math.isfinite(stop[0]))
    assert all(yields[:STUCK_STEPS]) and not yields[STUCK_STEPS]
    stop, _ = zones.stop_lines(["a", "b"], paths, p, np.array([0.0, 2.0]), STUCK_STEPS + 1, VEHICLE_LENGTH,
                               standing=np.array([STUCK_STEPS + 1, 0]))
    assert math.isfinite(stop[0])


def test_on_a_roundabout_the_ring_goes_first_whatever_the_keys():
    """A vehicle on the ring (main lanes all the way to the zone) goes before one on an entry
    curve, even when the entering one keyed first; a vehicle whose path only later reaches a
    main lane has no such rank."""
    w = SlotWorker("roundabout", 2)
    w.reset(0)
    net = w.env.current_map.road_network
    w.close()
    routes = RouteProfiles(net, lateral_accel=1.5, brake=3.0)
    zones = ConflictZones(net, routes.closed)
    entry, ring = net.graph[">>>"]["1O0_0_"][0], net.graph["1O3_1_"]["1O0_0_"][0]
    assert zones.main[ring.index] and not zones.main[entry.index]
    first_entry, first_ring = (min(e for _, e, _ in zones.zones[lane.index]) for lane in (entry, ring))
    # both at rest 4 m before their first zones; the entering one keyed first, yet it gives way
    zones.keys = {"in": 0.0, "ring": 100.0}
    p = np.array([first_entry - 4.0, first_ring - 4.0])
    stop, key = zones.stop_lines(["in", "ring"], [[(entry, 0.0)], [(ring, 0.0)]], p, np.zeros(2), 0, VEHICLE_LENGTH)
    assert key[0] < key[1]
    assert math.isinf(stop[1]) and stop[0] == pytest.approx(first_entry - STOP_MARGIN - p[0])
    assert zones.yields == {"in": (entry.index, ring.index, "ring")}


def test_a_main_lane_reached_through_a_connector_gives_no_rank():
    """A zone between a roundabout's ring lane (main) and an entry curve: a vehicle already on
    the ring lane goes first whatever the keys; one whose path reaches it through another
    unmarked lane (the nearest one ending by the ring lane's start) has no such rank, and the
    keys decide."""
    w = SlotWorker("roundabout", 2)
    w.reset(0)
    net = w.env.current_map.road_network
    w.close()
    zones = ConflictZones(net, RouteProfiles(net, lateral_accel=1.5, brake=3.0).closed)
    lanes = _lanes(net)
    pair = next((e, j) for e, partners in zones.zones.items() for j, _, _ in partners
                if zones.main[e] and not zones.main[j])
    exit_lane, conn = lanes[pair[0]], lanes[pair[1]]
    start = np.asarray(exit_lane.position(0.0, 0.0))
    feeder = min((lane for lane in lanes.values() if not zones.main[lane.index] and lane.index != conn.index),
                 key=lambda lane: float(np.linalg.norm(np.asarray(lane.position(lane.length, 0.0)) - start)))
    first = lambda path: min(off + e for lane, off in path for _, e, _ in zones.zones.get(lane.index, ()))  # noqa: E731
    on_conn, on_exit, via_feeder = [(conn, 0.0)], [(exit_lane, 0.0)], [(feeder, 0.0), (exit_lane, feeder.length)]
    # both at rest 4 m before their first zones, the connector's vehicle keyed first; the
    # other is on the exit lane itself: it goes first
    zones.keys = {"c": 0.0, "e": 100.0}
    p = np.array([first(on_conn) - 4.0, first(on_exit) - 4.0])
    stop, _ = zones.stop_lines(["c", "e"], [on_conn, on_exit], p, np.zeros(2), 0, VEHICLE_LENGTH)
    assert math.isinf(stop[1]) and zones.yields.get("c", (None,) * 3)[2] == "e"
    # now it comes through the feeder connector: the keys decide, the connector's vehicle goes first
    zones.keys = {"c": 0.0, "e": 100.0}
    p = np.array([first(on_conn) - 4.0, first(via_feeder) - 4.0])
    stop, _ = zones.stop_lines(["c", "e"], [on_conn, via_feeder], p, np.zeros(2), 0, VEHICLE_LENGTH)
    assert math.isinf(stop[0]) and zones.yields.get("e", (None,) * 3)[2] == "c"


def test_the_worker_turns_stop_lines_into_the_speed_limit_on_real_traffic():
    """Real MetaDrive traffic at the intersection: vehicles get stop lines, each stop line caps
    the speed limit by its braking envelope (with the envelope's slope), the vehicles given
    way to are alive vehicles other than the one that waits, and the planning heading is the
    body's at rest."""
    from hmarl_cbf.envs.metadrive.conflicts import STOP_BRAKE
    from hmarl_cbf.envs.metadrive.worker import COURSE_SPEEDS

    w = SlotWorker("intersection", 16)
    try:
        out = w.reset(5)
        controls = np.tile([0.0, 1.0], (16, 1))
        waited = 0
        for _ in range(120):
            out = w.step(controls)
            alive = out["alive"]
            stop = out["stop_line"][alive]
            limited = np.isfinite(stop)
            waited += int(limited.sum())
            envelope = np.sqrt(2 * STOP_BRAKE * np.maximum(stop[limited], 0.0))
            assert (out["speed_limit"][alive][limited] <= envelope + 1e-9).all()
            assert (out["speed_limit_slope"][alive] <= 0).all()
            for aid, (_, _, other) in w.conflicts.yields.items():
                assert other != aid and other in w.slot_of
            slow = alive & (out["speed"] < COURSE_SPEEDS[0])
            assert (out["heading_offset"][slow] == 0).all()
        assert waited > 0  # someone gave way
    finally:
        w.close()
    off = SlotWorker("intersection", 16, right_of_way=False)  # off: no stop lines at all
    try:
        off.reset(5)
        for _ in range(40):
            out = off.step(np.tile([0.0, 1.0], (16, 1)))
            assert np.isinf(out["stop_line"]).all()
    finally:
        off.close()
