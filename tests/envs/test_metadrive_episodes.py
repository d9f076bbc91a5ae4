"""Driving on the real MetaDrive 0.4.3: episodes that end as MetaDrive ends them, every
vehicle's outcome and its cause, the route's speed limit and lane ends on real maps, the
observation modes, and the rule-based and IDM policies."""

import json
import math

import numpy as np
import pytest
import torch

from hmarl_cbf.envs import EnvArgumentError, make_env
from hmarl_cbf.envs.metadrive.route import (
    BOOTH_ROOM,
    CHANGE_ROOM,
    FINISH_MARGIN,
    FINISH_SHARE,
    STOP_MARGIN,
    RouteProfiles,
)
from hmarl_cbf.envs.metadrive.worker import (
    DONE_FLAGS,
    OUT_OF_ROAD_CAUSES,
    OUT_OF_ROAD_PLACES,
    RESULTS,
    TIMEOUT_CAUSES,
    SlotWorker,
    outcome,
)
from hmarl_cbf.metrics import cause_rates


def test_episode_runs_past_the_horizon_until_every_vehicle_has_finished():
    """Respawns stop at the horizon; the episode then runs on, each vehicle limited to the
    horizon's steps of its own; every spawned vehicle is reported exactly once, then the
    worker idles without stepping MetaDrive."""
    horizon = 300
    w = SlotWorker("intersection", 10, horizon=horizon)
    try:
        w.reset(3)
        records, held = [], {}
        spawned_ids = {a for a in w.vehicle_in if a}
        full = np.tile([0.0, 1.0], (10, 1))  # full throttle, no steering: early ends, respawns
        for _ in range(5 * horizon):
            before = list(w.vehicle_in)
            out = w.step(full)
            step = out["episode_step"]
            for rec in out["finished"]:
                records.append(rec)
                aid = before[rec["slot"]]
                assert aid is not None and aid not in held  # reported once, from the slot that held it
                held[aid] = rec
                assert rec["episode_length"] <= horizon
                assert rec["ended_at"] - rec["spawned_at"] == rec["episode_length"]
                if rec["flags"][DONE_FLAGS.index("max_step")]:
                    assert rec["result"] == "timeout" and rec["episode_length"] == horizon
            new = {a for a in w.vehicle_in if a} - spawned_ids
            if step > horizon:
                assert not new  # no respawn after the horizon
            spawned_ids |= new
            if out["episode_over"]:
                break
        assert out["episode_over"] and step > horizon  # the episode outlived its horizon
        assert len(records) == w.spawned == len(spawned_ids) > 10
        idle = w.step(full)  # over: nothing moves, nothing is reported again
        assert idle["episode_over"] and not idle["alive"].any() and idle["finished"] == []
        assert w.env.episode_step == step
    finally:
        w.close()


def _end(**kw):
    return {"off_lane": False, "white_line": False, "yellow_line": False, "sidewalk": False, "toll_too_fast": False,
            "junction": False,
            "lane_end": math.inf, "on_route": True, **kw}


def test_outcome_names_each_result_cause_and_place():
    flags = lambda *on: [f in on for f in DONE_FLAGS]  # noqa: E731
    assert outcome(flags("arrive_dest"), _end(), 0, False)["result"] == "arrived"
    crash = outcome(flags("crash_object"), _end(), 0, False)
    assert (crash["result"], crash["place"]) == ("crash", "object")
    off = outcome(flags("out_of_road"), _end(yellow_line=True, junction=True), 0, False)
    assert (off["result"], off["cause"], off["place"]) == ("out_of_road", "yellow_line", "junction_turn")
    assert outcome(flags("out_of_road"), _end(off_lane=True, lane_end=4.0), 0, False)["place"] == "lane_end"
    assert outcome(flags("out_of_road"), _end(white_line=True), 0, False)["place"] == "elsewhere"
    # several tests fired (off every lane and on the sidewalk): the physical one is named
    assert outcome(flags("out_of_road"), _end(off_lane=True, sidewalk=True), 0, False)["cause"] == "sidewalk"
    toll = outcome(flags("out_of_road"), _end(off_lane=True, toll_too_fast=True), 0, False)
    assert (toll["cause"], toll["place"]) == ("toll_too_fast", "tollgate")
    assert outcome(flags("max_step"), _end(), 100, False)["cause"] == "standing_still"
    assert outcome(flags("max_step"), _end(), 100, True)["cause"] == "blocked"
    assert outcome(flags("max_step"), _end(), 3, False)["cause"] == "moving"
    assert outcome(flags("max_step"), _end(on_route=False), 3, False)["cause"] == "moving_off_route"


def test_cause_rates_are_fractions_of_all_vehicles():
    outs = [{"result": "arrived", "cause": None, "place": None},
            {"result": "timeout", "cause": "standing_still", "place": None},
            {"result": "out_of_road", "cause": "white_line", "place": "junction_turn"},
            {"result": "timeout", "cause": "standing_still", "place": None}]
    assert cause_rates(outs) == {"out_of_road/junction_turn": 0.25, "out_of_road/white_line": 0.25,
                                 "timeout/standing_still": 0.5}
    assert cause_rates([]) == {}


@pytest.fixture(scope="module")
def maps():
    """The merging and intersection maps of real MetaDrive (one worker each, in this process)."""
    out = {}
    for scenario in ("merging", "intersection"):
        w = SlotWorker(scenario, 2)
        w.reset(0)
        out[scenario] = w.env.current_map.road_network
        w.close()
    return out


def test_a_lane_change_most_of_the_way_out_of_a_lane_that_ends_at_a_junction_may_creep_to_its_end(maps):
    """On the real intersection: a vehicle in an approach's inner lane whose route leaves from
    the outer lane (its path ends at the junction) that is FINISH_SHARE of a lane width on its
    way out, within the last metres, may drive on to FINISH_MARGIN before the lane's end (the
    braking envelope to there); less far across it stops at STOP_MARGIN. Not so at the merging
    scenario's acceleration lane, a dead end (the road narrows to nothing past it)."""
    net = maps["intersection"]
    routes = RouteProfiles(net, lateral_accel=2.5, brake=3.0)
    cases = []
    for start, ends in net.graph.items():
        for end, lanes in ends.items():
            if len(lanes) != 2:
                continue
            for after in net.graph.get(end, {}):
                route = (start, end, after)
                if math.isfinite(routes.profile(lanes[0], route)[3]) and routes.escape(lanes[0], route) != 0:
                    cases.append((lanes[0], route))
    assert cases, "no inner approach lane whose path ends at the junction"
    lane, route = cases[0]
    p = np.full(3, lane.length - STOP_MARGIN - 1.0)
    _, _, lane_end, escape, change, slope = routes.limits([lane] * 3, [route] * 3, p)
    assert change == pytest.approx(np.sqrt(2 * 3.0 * (lane_end - STOP_MARGIN)))
    progress = np.array([FINISH_SHARE + 0.05, FINISH_SHARE - 0.05, FINISH_SHARE + 0.05])
    lane_end[2] = STOP_MARGIN + 2.5  # farther from the end: not yet
    v, rate = routes.finish_limits([lane] * 3, [route] * 3, lane_end, escape, progress, change, slope)
    assert v[0] == pytest.approx(np.sqrt(2 * 3.0 * (lane_end[0] - FINISH_MARGIN)))
    assert rate[0] == pytest.approx(-3.0 / v[0])
    assert v[1:] == pytest.approx(change[1:]) and rate[1:] == pytest.approx(slope[1:])
    merging = RouteProfiles(maps["merging"], lateral_accel=2.5, brake=3.0)
    acc = maps["merging"].graph["1r0_0_"]["1r0_1_"][2]
    ramp = ("1r0_0_", "1r0_1_", "1r0_2_", "2S0_0_")
    assert acc.index in merging.dead_ends
    _, _, end, side, change, slope = merging.limits([acc], [ramp], np.array([acc.length - STOP_MARGIN - 1.0]))
    v, _ = merging.finish_limits([acc], [ramp], end, side, np.array([0.9]), change, slope)
    assert v == pytest.approx(change)


def test_the_merging_acceleration_lane_ends_and_a_vehicle_stops_before_its_end(maps):
    net = maps["merging"]
    routes = RouteProfiles(net, lateral_accel=2.5, brake=3.0)
    acc = net.graph["1r0_0_"]["1r0_1_"][2]  # the ramp's acceleration lane (rightmost)
    main = net.graph["1r0_0_"]["1r0_1_"][0]
    route = ("1r0_0_", "1r0_1_", "1r0_2_", "2S0_0_")
    S, V, own, end_at = routes.profile(acc, route)
    assert end_at == pytest.approx(acc.length) and V[-1] == 0.0 and S[-1] == pytest.approx(acc.length - STOP_MARGIN)
    assert math.isinf(routes.profile(main, route)[3])  # the main lane goes on
    p = np.array([0.0, acc.length - 30.0, acc.length - STOP_MARGIN])
    v_keep, slope_keep, lane_end, escape, v_lim, slope = routes.limits([acc] * 3, [route] * 3, p)
    assert (escape == -1).all()  # out of it to the left, into the lane that goes on
    # changing lanes: braking at 3 m/s² from v_lim stops exactly STOP_MARGIN before the lane's end
    assert v_lim == pytest.approx(np.sqrt(2 * 3.0 * (acc.length - STOP_MARGIN - p)))
    # keeping the lane: it stops CHANGE_ROOM earlier, with room left to change lanes from there
    early = acc.length - STOP_MARGIN - CHANGE_ROOM - p
    assert v_keep == pytest.approx(np.sqrt(2 * 3.0 * np.maximum(early, 0.0)))
    assert slope_keep[:2] == pytest.approx(-3.0 / v_keep[:2]) and slope_keep[2] == 0.0
    # the envelope's slope dv/dp = −a / v on it (finite differences), flat once at the stop
    h = 1e-4
    ahead = routes.limits([acc] * 2, [route] * 2, p[:2] + h)[4]
    assert slope[:2] == pytest.approx((ahead - v_lim[:2]) / h, rel=1e-3)
    assert slope[:2] == pytest.approx(-3.0 / v_lim[:2]) and slope[2] == 0.0
    assert lane_end == pytest.approx(acc.length - p)
    # the main lane goes on: both limits are the same there
    keep, _, _, _, change, _ = routes.limits([main], [route], np.array([10.0]))
    assert keep == pytest.approx(change)


def test_the_road_beside_an_ending_lane_narrows_to_nothing_at_its_end():
    """The merging map's acceleration lane is the one lane that ends inside the map (no lane
    begins where it ends: its road goes on with two lanes). Seen from the main lane beside it
    (3.5 m lanes), the drivable road reaches over the acceleration lane, 5.25 m to the right,
    up to CHANGE_ROOM before its end, then narrows linearly to the main lane's own line at
    1.75 m, which it stays at past the end; the right lane change is available only while the
    whole lane is there."""
    w = SlotWorker("merging", 2)
    try:
        w.reset(0)
        lanes = w.env.current_map.road_network.graph["1r0_0_"]["1r0_1_"]
        main, acc = lanes[1], lanes[2]
        assert w.routes.dead_ends == {acc.index}
        for p in np.arange(0.0, main.length, 2.5):
            lo, hi = w._edges(main, lanes, main.position(float(p), 0.0))[:2]
            left = acc.length - p  # both lanes start together
            expected = -5.25 if left >= CHANGE_ROOM else -1.75 - 3.5 * max(left, 0.0) / CHANGE_ROOM
            assert lo == pytest.approx(expected, abs=1e-6), p
            assert hi == pytest.approx(5.25, abs=1e-6)  # lane 0 beside it on the left goes on
            # the acceleration lane's own edges do not change along it
            if p <= acc.length:
                assert w._edges(acc, lanes, acc.position(float(min(p, acc.length)), 0.0))[:2] == \
                    pytest.approx((-1.75, 8.75), abs=1e-6)
    finally:
        w.close()


def test_the_bottleneck_road_narrows_to_the_lane_that_goes_on_into_the_neck():
    """The bottleneck's westbound road has four lanes up to the neck; only lane 0 goes on
    straight into it (one lane), the others curve into it as roads of their own. Seen from lane
    0 with the neck as its next lane, the drivable road reaches over the three lanes beside it
    up to CHANGE_ROOM before the road's end, then over the part of lane 1 left, narrowing
    linearly to lane 0's own line (1.75 m), where the neck's road takes over; with no next
    lane given (no route) it does not narrow. Seen from lane 1, whose next lane (the curve) has
    no lane beside it either, the road narrows so on both sides."""
    w = SlotWorker("bottleneck", 2)
    try:
        w.reset(0)
        net = w.env.current_map.road_network
        lanes = net.graph["-2Y0_1_"]["-2Y0_0_"]
        neck = net.graph["-2Y0_0_"]["-1y0_1_"][0]
        curve = net.graph["-2Y0_0_"]["-2Y1_1_"][0]
        assert len(lanes) == 4 and len(net.graph["-2Y0_0_"]["-1y0_1_"]) == 1
        lane0, lane1 = lanes[0], lanes[1]
        for p in np.arange(0.0, lane0.length + 0.1, 2.5):
            at = lane0.position(float(p), 0.0)
            lo, hi = w._edges(lane0, lanes, at, neck)[:2]
            left = lane0.length - p
            part = 3.5 * max(left, 0.0) / CHANGE_ROOM  # what is left of the lane beside
            assert lo == pytest.approx(-12.25 if left >= CHANGE_ROOM else -1.75 - part, abs=1e-6), p
            assert hi == pytest.approx(1.75, abs=1e-6)  # a continuous line on its left
            assert w._edges(lane0, lanes, at)[0] == pytest.approx(-12.25, abs=1e-6)
            lo1, hi1 = w._edges(lane1, lanes, lane1.position(float(p), 0.0), curve)[:2]
            assert lo1 == pytest.approx(-8.75 if left >= CHANGE_ROOM else -1.75 - part, abs=1e-6), p
            assert hi1 == pytest.approx(5.25 if left >= CHANGE_ROOM else 1.75 + part, abs=1e-6), p
    finally:
        w.close()


def test_the_road_before_a_tollgate_booth_is_the_lanes_that_go_through():
    """The tollgate's eastbound approach has three unmarked lanes; the middle one leads into a
    booth (its path ends 37 m from its start: 35 m here, 2 m to the booth lane), the outer two
    go through. Seen from an outer lane, the drivable road stops at the outer lane's own line
    towards the middle lane (1.75 m), all along the approach; the middle lane escapes to the
    left (lane 0): its road reaches over lane 0 and stops at its own right line; a vehicle that
    keeps it stops BOOTH_ROOM earlier than before other lane ends. The drivable road's own
    edges stay the three lanes'. Elsewhere an unmarked side ends at the group's outermost lane
    (a junction's lanes)."""
    w = SlotWorker("tollgate", 2)
    try:
        w.reset(0)
        lanes = w.env.current_map.road_network.graph[">>>"]["1Y0_0_"]
        route = (">>", ">>>", "1Y0_0_", "1Y0_1_", "2$0_0_", "3y0_0_", "3y0_1_")
        assert route in set(w.route_of.values())  # a route MetaDrive gives its vehicles
        ends = [w.routes.profile(lane, route)[3] for lane in lanes]
        assert ends[0] == ends[2] == math.inf and ends[1] == pytest.approx(37.0)
        assert w.routes.escape(lanes[1], route) == -1
        for p in np.arange(0.0, lanes[0].length, 2.5):
            at = [lane.position(float(p), 0.0) for lane in lanes]
            assert w._edges(lanes[0], lanes, at[0], None, route)[:2] == pytest.approx((-1.75, 1.75), abs=1e-6)
            assert w._edges(lanes[2], lanes, at[2], None, route)[:2] == pytest.approx((-1.75, 1.75), abs=1e-6)
            assert w._edges(lanes[1], lanes, at[1], None, route)[:2] == pytest.approx((-1.75, 5.25), abs=1e-6)
            # the drivable road is all three lanes (the true road clearance is measured to it)
            assert w._edges(lanes[0], lanes, at[0], None, route)[4:] == pytest.approx((-8.75, 1.75), abs=1e-6)
            assert w._edges(lanes[2], lanes, at[2], None, route)[4:] == pytest.approx((-1.75, 8.75), abs=1e-6)
        # the middle lane's stop points: keeping it, CHANGE_ROOM + BOOTH_ROOM before its stop
        # point STOP_MARGIN before the booth lane; changing lanes out of it, at that stop point
        keep_stop = ends[1] - STOP_MARGIN - CHANGE_ROOM - BOOTH_ROOM
        p = np.array([keep_stop - 5.0, keep_stop, ends[1] - STOP_MARGIN])
        v_lim, _, lane_end, side, v_change, _ = w.routes.limits([lanes[1]] * 3, [route] * 3, p)
        assert v_lim[0] > 0.0 and v_lim[1] == pytest.approx(0.0, abs=1e-6) and v_lim[2] == pytest.approx(0.0, abs=1e-6)
        assert v_change[1] > 0.0 and v_change[2] == pytest.approx(0.0, abs=1e-6)
        assert np.allclose(lane_end, ends[1] - p) and (side == -1).all()
        flags = [w._edges(lane, lanes, lane.position(10.0, 0.0), None, route)[2:4] for lane in lanes]
        w.booths = np.zeros((0, 5))  # without booths: the group's edges, as in a junction
        # the line flags are the road's, booths or not (a corridor edge is no painted line)
        assert flags == [w._edges(lane, lanes, lane.position(10.0, 0.0), None, route)[2:4] for lane in lanes]
        assert w._edges(lanes[1], lanes, lanes[1].position(10.0, 0.0), None, route)[:2] == \
            pytest.approx((-5.25, 5.25), abs=1e-6)
    finally:
        w.close()


def test_the_intersection_speed_limit_is_the_curve_speed_within_braking_distance(maps):
    net = maps["intersection"]
    routes = RouteProfiles(net, lateral_accel=2.5, brake=3.0)
    entry = net.graph[">>"][">>>"][1]  # right lane, before the junction
    turn = net.graph[">>>"]["1X0_0_"][1]  # its right turn, radius 10 m
    route = (">", ">>", ">>>", "1X0_0_", "1X0_1_")
    assert routes._continuation(entry, (">>>", "1X0_0_")) is turn
    radius = turn.radius
    for p in (0.0, entry.length - 30.0, entry.length):
        v_lim, slope, lane_end, *_ = routes.limits([entry], [route], np.array([p]))
        ahead = entry.length - p  # the arc begins where the entry lane ends
        assert v_lim[0] == pytest.approx(math.sqrt(2.5 * radius + 2 * 3.0 * ahead))
        assert math.isinf(lane_end[0])
        assert slope[0] == (pytest.approx(-3.0 / v_lim[0]) if ahead > 0 else 0.0)  # on the envelope, or at its point
    inside, slope, *_ = routes.limits([turn], [route], np.array([3.0]))
    assert slope[0] == 0.0
    assert inside[0] == pytest.approx(math.sqrt(2.5 * radius))  # on the arc: its own curve speed
    # lateral acceleration v²/R at the limit is the configured 2.5 m/s²
    assert inside[0] ** 2 / radius == pytest.approx(2.5)


def test_observation_modes_and_bad_names():
    with pytest.raises(EnvArgumentError, match="unknown observation 'radar'"):
        make_env("metadrive-intersection", observation="radar")
    with pytest.raises(EnvArgumentError, match="unknown driver"):
        make_env("metadrive-intersection", driver="human")
    env = make_env("metadrive-tollgate", processes=False, n_agents=4, observation="lidar")
    try:
        assert env.obs_dim == 156  # MetaDrive's LidarStateObservation (72 beams, tollgate)
    finally:
        env.close()


def test_features_observation_holds_the_features_it_documents():
    from hmarl_cbf.envs.metadrive.observation import EGO_DIM, ROAD_DIM

    env = make_env("metadrive-intersection", processes=False, n_agents=8)
    try:
        for _ in range(10):
            env.step(torch.zeros(1, 8, 2))
        a, obs = env._np, env.observation()[0].numpy()
        s = np.flatnonzero(a["alive"][0])[0]
        state = 19  # MetaDrive's ego + navigation values come first
        x = a["x"][0, s]
        assert obs[s, state + 2] == pytest.approx(x[3] / 20.0, rel=1e-5)  # v / 20
        assert obs[s, state + 3] == pytest.approx(10 * x[4], abs=1e-6)  # 10 κ
        assert obs[s, state + 4] == pytest.approx(np.clip(a["edges"][0, s, 0] / 10, -3, 3), rel=1e-5)
        assert obs[s, state + EGO_DIM + ROAD_DIM - 1] == a["lane_escape"][0, s]  # the escape side, last
        first = state + EGO_DIM + ROAD_DIM  # the nearest neighbour, relative
        if a["others_mask"][0, s, 0]:
            assert obs[s, first] == pytest.approx((a["others"][0, s, 0, 0] - x[0]) / 30.0, abs=1e-5)
            assert obs[s, first + 6] == 1.0
        dead = ~a["alive"][0]
        assert (obs[dead] == 0).all()
    finally:
        env.close()


def test_unknown_policy_and_wrong_suite_fail_with_one_clear_line():
    from hmarl_cbf.rollout import run_episodes

    with pytest.raises(ValueError, match="unknown policy 'rule'; available: uniform, rules, metadrive-idm"):
        run_episodes("metadrive-merging", policy="rule")
    with pytest.raises(ValueError, match="drives the metadrive suite, not lidar-target"):
        run_episodes("lidar-target", policy="rules")


def test_the_lane_a_vehicle_drives_by_past_its_lanes_end_and_inside_a_junction():
    """Past the end of a roundabout's right-hand entry curve, where MetaDrive still reports the
    curve, the vehicle drives by the ring lane its route goes on to; inside a junction it keeps
    the lane it entered by when MetaDrive reports the overlapping lane beside it."""
    w = SlotWorker("roundabout", 2)
    try:
        w.reset(0)
        net = w.env.current_map.road_network
        w.routes = RouteProfiles(net, lateral_accel=2.5, brake=3.0)
        entry, ring = net.graph[">>>"]["1O0_0_"][1], net.graph["1O0_0_"]["1O0_1_"][1]
        route = (">", ">>", ">>>", "1O0_0_", "1O0_1_")
        w.lane_of[0] = None
        inside = np.asarray(entry.position(entry.length - 2.0, 0.0))
        assert w._driven_lane(0, entry, inside, route)[0] is entry
        past = np.asarray(ring.position(1.5, 0.0))
        assert entry.local_coordinates(past)[0] > entry.length
        lane, (p, _) = w._driven_lane(0, entry, past, route)
        assert lane is ring and p == pytest.approx(1.5, abs=1e-6)  # in the ring lane's frame
        # in the junction: the entry's other lane (no lines of its own) reported, the held one kept
        w.lane_of[0] = entry
        other = net.graph[">>>"]["1O0_0_"][0]
        assert w._driven_lane(0, other, inside, route)[0] is entry
    finally:
        w.close()


def test_rules_change_lanes_out_of_an_ending_lane_when_free_or_once_under_way():
    """Out of a lane that ends, towards its escape side: not while a vehicle is beside the ego
    in that lane, or closes in on the gap within the change's time, unless the change is
    already under way (it could never finish, stopped half-way at the lane's end); with the
    gap free, at once."""
    from hmarl_cbf.rollout.policies import RuleBasedDrivingPolicy

    env = make_env("metadrive-merging", processes=False, n_agents=4, max_steps=50)
    try:
        layer = env.make_safety_layer()
        policy = RuleBasedDrivingPolicy(layer.spec.default(env.dtype), torch.Generator().manual_seed(0))
        policy.bind(env)
        a = env._np
        s = int(np.nonzero(a["alive"][0])[0][0])
        a["lane_end"][0, s], a["lane_escape"][0, s] = 30.0, -1.0
        a["others_mask"][0, s] = False
        a["others"][0, s, 0] = a["x"][0, s, 0] + 1.0, a["x"][0, s, 1] + 3.5, 8.0, 0.0, 4.5, 1.9  # beside, left
        available = torch.ones(1, env.n_agents, 5, dtype=torch.bool)
        picks = {}
        for beside, d in ((False, 0.0), (True, 0.0), (True, 0.8)):
            a["others_mask"][0, s, 0] = beside
            a["x"][0, s, 1] = d
            a["others"][0, s, 0, 1] = 3.5
            picks[(beside, d)] = int(policy.select_skills(env.observation(), available)[0, s])
        assert picks == {(False, 0.0): policy.LEFT, (True, 0.0): policy.ACCELERATE, (True, 0.8): policy.LEFT}
        # the gap: a vehicle in that lane 15 m behind closing in at 8 m/s (2 against 10 m/s) takes
        # it (room 15 − 4.5 m < 4 m + 8 m/s · 3 s), one 40 m behind does not; one 12 m ahead at the
        # ego's speed does not either (room 7.5 m > 4 m)
        a["x"][0, s, 1], a["x"][0, s, 2], a["x"][0, s, 3] = 0.0, 0.0, 2.0
        a["others_mask"][0, s, 0] = True
        gaps = {}
        for dp, speed in ((-15.0, 10.0), (-40.0, 10.0), (12.0, 2.0)):
            a["others"][0, s, 0, 0], a["others"][0, s, 0, 2] = a["x"][0, s, 0] + dp, speed
            gaps[dp] = int(policy.select_skills(env.observation(), available)[0, s])
        assert gaps == {-15.0: policy.ACCELERATE, -40.0: policy.LEFT, 12.0: policy.LEFT}
    finally:
        env.close()


@pytest.mark.parametrize("policy", ["rules", "metadrive-idm"])
def test_rules_and_idm_policies_drive_whole_episodes_with_outcomes(policy, tmp_path):
    from hmarl_cbf.cli import main

    out = tmp_path / "m.json"
    args = ["rollout", "--env", "metadrive-merging", "--policy", policy, "--episodes", "1", "--seed", "3",
            "--env-arg", "max_steps=60", "--env-arg", "n_agents=5", "--env-arg", "processes=false",
            "--json", str(out), "--failures", str(tmp_path / "fail.png")]
    assert main(args) == 0
    d = json.loads(out.read_text())
    outs = d["outcomes"]
    assert len(outs) == d["spawned"] >= 5  # every spawned vehicle, once
    assert {o["result"] for o in outs} <= set(RESULTS)
    for o in outs:  # every cause and place is one of the documented taxonomy's
        if o["result"] == "out_of_road":
            assert o["cause"] in OUT_OF_ROAD_CAUSES and o["place"] in OUT_OF_ROAD_PLACES
        elif o["result"] == "timeout":
            assert o["cause"] in TIMEOUT_CAUSES and o["place"] is None
        elif o["result"] == "crash":
            assert o["place"] in ("vehicle", "object", "building")
    for rate, result in (("success_rate", "arrived"), ("crash_rate", "crash"), ("out_of_road_rate", "out_of_road"),
                         ("timeout_rate", "timeout")):
        assert d[rate] == pytest.approx(sum(o["result"] == result for o in outs) / len(outs))
    assert d["causes"] == pytest.approx(cause_rates(outs))
    assert d["config"]["batch_seeds"] == [3]
    assert (tmp_path / "fail.png").stat().st_size > 1000
    if policy == "metadrive-idm":
        assert d["config"]["env_args"]["driver"] == "idm"


def test_the_inner_u_turn_is_too_tight_so_its_lane_ends_before_it_and_escapes_to_the_outer_one(maps):
    """The intersection's inner U-turn lane (radius 1.75 m) is tighter than MetaDrive's vehicle
    can turn (its centre turns no tighter than about 3.5 m): it is closed, so a U-turner's path
    from the approach's inner lane ends at the junction (stop before it, escape to the right)
    and the outer lane's path goes on through the outer U-turn (5.25 m) at its curve speed."""
    from hmarl_cbf.envs.metadrive.route import MIN_TURN_RADIUS, STOP_MARGIN, tight_lanes

    net = maps["intersection"]
    routes = RouteProfiles(net, lateral_accel=2.5, brake=3.0)
    inner, outer = net.graph[">>"][">>>"]
    u_turn = (">", ">>", ">>>", "->>>", "->>", "->")
    tight, wide_turn = net.graph[">>>"]["->>>"]
    assert tight.radius < MIN_TURN_RADIUS < wide_turn.radius
    closed = tight_lanes(net)
    assert tight.index in closed and wide_turn.index not in closed and len(closed) == 4  # one per approach
    assert tight.index in routes.closed
    S, V, _, end_at = routes.profile(inner, u_turn)
    assert end_at == pytest.approx(inner.length) and routes.escape(inner, u_turn) == 1
    assert V[-1] == 0.0 and S[-1] == pytest.approx(inner.length - STOP_MARGIN)
    path = routes.path(outer, u_turn)
    assert path[1][0] is wide_turn and path[1][1] == pytest.approx(outer.length)
    assert math.isinf(routes.profile(outer, u_turn)[3]) and routes.escape(outer, u_turn) == 0
    v_lim = routes.limits([outer], [u_turn], np.array([outer.length]))[0][0]
    assert v_lim == pytest.approx(math.sqrt(2.5 * wide_turn.radius))


def _crossing(priority, road, gap: float, speed: float = 5.0, gives_way=(-1, -1)):
    """Two egos on straight lanes crossing at right angles, each ``gap`` m before the crossing:
    ego 0 drives +x along y = 0, ego 1 drives +y along x = 0."""
    from hmarl_cbf.envs.metadrive import frenet
    from hmarl_cbf.envs.metadrive.worker import VEHICLE_LENGTH, VEHICLE_WIDTH

    frames = np.array([[frenet.STRAIGHT, -50.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                       [frenet.STRAIGHT, 0.0, -50.0, 0.0, 1.0, 0.0, 0.0, 1.0]])
    ego = np.array([[-gap, 0.0], [0.0, -gap]])
    head = np.array([0.0, np.pi / 2])
    x = np.array([[50.0 - gap, 0.0, 0.0, speed, 0.0], [50.0 - gap, 0.0, 0.0, speed, 0.0]])
    vel = np.array([[speed, 0.0], [0.0, speed]])
    feats, mask, clearance = np.empty((2, 3, 6)), np.empty((2, 3), np.bool_), np.empty(2)
    frenet.object_features(frames, ego, head, x, ego, vel, head, np.full(2, VEHICLE_LENGTH),
                           np.full(2, VEHICLE_WIDTH), np.array([0, 1]), 30.0, VEHICLE_LENGTH, VEHICLE_WIDTH, 4,
                           feats, mask, clearance, np.array([0, 1]), np.asarray(road, float),
                           np.asarray(priority, float), np.asarray(gives_way, np.int64), np.empty((2, 3), np.bool_))
    return mask.any(-1)


def test_a_vehicle_alongside_in_another_lane_of_the_road_is_flagged_beside():
    """Two parallel cars 3.5 m apart across the lane, overlapping along it: each is *beside*
    the other on one road (the env turns that into a corridor edge), not on different roads,
    not once one is a body length ahead, and not when they are not parallel. Alongside on
    another road, one that gives way to the other at a conflict zone is left out of the other's
    barrier set (it is off its path); on one road both keep each other."""
    from hmarl_cbf.envs.metadrive import frenet
    from hmarl_cbf.envs.metadrive.worker import VEHICLE_LENGTH, VEHICLE_WIDTH

    def flags(dp, road, turn=0.0, gives_way=(-1, -1)):
        frames = np.array([[frenet.STRAIGHT, -50.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],  # two lanes, 3.5 m apart
                           [frenet.STRAIGHT, -50.0, 3.5, 1.0, 0.0, 0.0, 0.0, 1.0]])
        ego = np.array([[0.0, 0.0], [dp, 3.5]])
        head = np.array([0.0, turn])
        x = np.array([[50.0, 0.0, 0.0, 3.0, 0.0], [50.0 + dp, 0.0, turn, 3.0, 0.0]])
        vel = np.array([[3.0, 0.0], [3.0 * math.cos(turn), 3.0 * math.sin(turn)]])
        feats, mask, beside = np.empty((2, 3, 6)), np.empty((2, 3), np.bool_), np.empty((2, 3), np.bool_)
        frenet.object_features(frames, ego, head, x, ego, vel, head, np.full(2, VEHICLE_LENGTH),
                               np.full(2, VEHICLE_WIDTH), np.array([0, 1]), 30.0, VEHICLE_LENGTH, VEHICLE_WIDTH, 4,
                               feats, mask, np.empty(2), np.array([0, 1]), np.asarray(road, float),
                               np.zeros(2), np.asarray(gives_way, np.int64), beside)
        return [bool((beside[i] & mask[i]).any()) for i in range(2)], mask.any(-1).tolist()

    assert flags(0.3, [1, 1]) == ([True, True], [True, True])
    assert flags(0.3, [1, 2])[0] == [False, False]
    # alongside on another road, the one it gives way to leaves it out (it is off its path)
    assert flags(0.3, [1, 2], gives_way=(1, -1))[1] == [True, False]
    assert flags(0.3, [1, 1], gives_way=(1, -1))[1] == [True, True]  # on one road both keep it
    assert flags(VEHICLE_LENGTH + 0.5, [1, 1])[0] == [False, False]
    assert flags(0.3, [1, 1], turn=0.6)[0] == [False, False]


def test_right_of_way_leaves_a_crossing_conflict_to_the_vehicle_that_yields():
    """On different roads, each ahead of the other: the vehicle with priority (lower key; a
    tie: the lower index) drops the other from its barrier set, the other keeps it; on the
    same road, or when the other could no longer stop a car length short (4 m/s²), both keep it;
    one on another road that gives way at a conflict zone is left out by the one it gives way to."""
    assert _crossing([0.0, 1.0], [1, 2], 15.0).tolist() == [False, True]  # ego 0 goes first
    assert _crossing([1.0, 0.0], [1, 2], 15.0).tolist() == [True, False]
    assert _crossing([0.0, 0.0], [1, 2], 15.0).tolist() == [False, True]  # a tie: the lower index
    assert _crossing([0.0, 1.0], [1, 1], 15.0).tolist() == [True, True]  # one road: both responsible
    # ... even when one gives way to the other at a conflict zone ahead (a lane change would close on it)
    assert _crossing([0.0, 1.0], [1, 1], 15.0, gives_way=(1, -1)).tolist() == [True, True]
    # on different roads, one that gives way is left out however near (here it could not stop)
    assert _crossing([0.0, 1.0], [1, 2], 5.0, gives_way=(1, -1)).tolist() == [True, False]
    # 7 m apart: at 5 m/s the other needs 4.5 + 3.1 m, at 1 m/s 4.6 m
    assert _crossing([0.0, 1.0], [1, 2], 5.0).tolist() == [True, True]
    assert _crossing([0.0, 1.0], [1, 2], 5.0, speed=1.0).tolist() == [False, True]


def test_every_vehicle_starts_with_a_feasible_road():
    """Spawned off-centre or not (MetaDrive spawns some vehicles outside the corridor that keeps
    the body's room at the heading limit), no QP begins in the fallback because of the road:
    the corridor asks a vehicle outside it to return at a bounded rate."""
    env = make_env("metadrive-intersection", processes=False, n_agents=20)
    try:
        layer = env.make_safety_layer()
        _, info = layer(env.safety_inputs(), layer.spec.default(env.dtype).expand(1, env.n_agents, -1))
        road = info.barrier_values["road"][env.alive]
        assert road.numel() and torch.isfinite(road).all()
        assert not bool(info.fallback[env.alive].any())
    finally:
        env.close()


def test_report_tabulates_the_causes_of_every_rollout(tmp_path):
    from hmarl_cbf.report.tables import cause_table

    paths = []
    for k, causes in enumerate(({"timeout/standing_still": 0.25, "crash/spawn": 0.05}, {"out_of_road/lane_end": 0.1})):
        path = tmp_path / f"r{k}.json"
        path.write_text(json.dumps({"config": {"env": "metadrive-merging", "policy": f"p{k}"}, "spawned": 20.0,
                                    "causes": causes}))
        paths.append(str(path))
    lines = cause_table(paths).strip().splitlines()
    assert lines[0] == "| env | policy | spawned | crash/spawn | out_of_road/lane_end | timeout/standing_still |"
    assert lines[2] == "| metadrive-merging | p0 | 20 | 0.050 | — | 0.250 |"
    assert lines[3] == "| metadrive-merging | p1 | 20 | — | 0.100 | — |"


def test_the_tollgates_booth_lanes_are_closed_so_paths_into_them_end():
    """MetaDrive's tollgate stands a booth in every other booth lane: those lanes are closed,
    a path that would lead into one ends before it (with an escape side to an open lane
    beside), and a path into an open booth lane goes on. The booths are the current map's
    (MetaDrive's engine keeps the detached booths of earlier resets among its objects)."""
    from hmarl_cbf.envs.metadrive.route import closed_lanes

    w = SlotWorker("tollgate", 2)
    try:
        for seed in (1, 0):
            w.reset(seed)
            assert w.booths.shape == (8, 5)
        net = w.env.current_map.road_network
        booth_lanes = net.graph["1Y0_1_"]["2$0_0_"]
        closed = closed_lanes(net, w.booths)
        assert {lane.index for lane in booth_lanes if lane.index in closed} == {
            booth_lanes[k].index for k in (1, 3, 5, 7)}
        # every booth centre lies in a closed lane (and no lane is closed without one)
        assert len(closed) == len(w.booths)
        route = (">>", ">>>", "1Y0_0_", "1Y0_1_", "2$0_0_", "3y0_0_", "3y0_1_")
        before = net.graph["1Y0_0_"]["1Y0_1_"]
        for k, lane in enumerate(before):
            end_at = w.routes.profile(lane, route)[3]
            if k % 2:  # leads into a booth: ends at the booths, escapes to an open neighbour
                assert end_at == pytest.approx(lane.length) and w.routes.escape(lane, route) in (-1, 1)
                side = w.routes.escape(lane, route)
                assert math.isinf(w.routes.profile(before[k + side], route)[3])
            else:
                assert math.isinf(end_at)
    finally:
        w.close()


def test_true_clearances_are_the_nearest_body_distance_over_every_vehicle():
    """On real intersection traffic (30 vehicles, 80 steps at a constant throttle, a snapshot
    every 20 steps), each vehicle's reported ``clearance_vehicles`` is its smallest distance to
    any other vehicle's body, found by brute force: every other vehicle of the scene, MetaDrive's
    own positions, headings, lengths and widths, and the distance between densely sampled body
    outlines (2 cm; negative clearances: the outlines cross). It is ``inf`` for no vehicle."""
    from metadrive.component.vehicle.base_vehicle import BaseVehicle

    def outline(v, n=120):  # [4n, 2] points on the body's edges
        c, s = math.cos(v.heading_theta), math.sin(v.heading_theta)
        hl, hw = v.LENGTH / 2, v.WIDTH / 2
        corners = [np.array(v.position[:2]) + np.array([c * a - s * b, s * a + c * b])
                   for a, b in ((hl, hw), (hl, -hw), (-hl, -hw), (-hl, hw))]
        t = np.linspace(0.0, 1.0, n)[:, None]
        return np.concatenate([corners[k] + t * (corners[(k + 1) % 4] - corners[k]) for k in range(4)])

    w = SlotWorker("intersection", 30)
    try:
        w.reset(11)
        checked = 0
        for step in range(1, 81):
            out = w.step(np.tile([0.0, 1.0], (30, 1)))
            if step % 20:
                continue
            scene = [o for o in w.env.engine.get_objects().values() if isinstance(o, BaseVehicle)]
            for s, aid in enumerate(w.vehicle_in):
                if aid is None or not out["alive"][s]:
                    continue
                ego = w.env.agents[aid]
                others = [v for v in scene if v is not ego]
                centre = np.array([np.hypot(*(np.array(v.position[:2]) - np.array(ego.position[:2]))) for v in others])
                near = [others[k] for k in np.argsort(centre)[:8]]  # (the nearest bodies are among these)
                a = outline(ego)
                sampled = min(float(np.linalg.norm(a[:, None] - outline(v)[None], axis=-1).min()) for v in near)
                got = out["clearance_vehicles"][s]
                assert np.isfinite(got)
                if got > 0:
                    assert got == pytest.approx(sampled, abs=0.02), (step, s)
                else:
                    assert sampled < 0.02, (step, s)
                checked += 1
        assert checked > 60
    finally:
        w.close()


@pytest.mark.parametrize("scenario, n, seed", [("bottleneck", 25, 5), ("intersection", 30, 11)])
def test_neighbour_features_are_the_nearest_vehicles_not_behind_in_the_egos_lane_frame(scenario, n, seed):
    """On real traffic (a snapshot every 15 steps of 60 at a constant throttle), each ego's
    neighbour rows are, recomputed from MetaDrive's own vehicles and lane objects alone: vehicles
    within the sensing radius (centre distance), nearest first, none wholly behind the ego along
    its lane (the follower keeps clear of it), at their positions in the ego's lane frame
    (``lane.local_coordinates``, 1 mm), with both bodies' rotated half extents along and across
    the lane. A nearer vehicle not behind may be missing only by the right of way: it is on
    another road, or it gives way to the ego at a conflict zone."""
    w = SlotWorker(scenario, n)
    try:
        w.reset(seed)
        rows = 0
        for step in range(1, 61):
            out = w.step(np.tile([0.0, 0.6], (n, 1)))
            if step % 15:
                continue
            vehicles = dict(w.env.agents)
            for s, aid in enumerate(w.vehicle_in):
                if aid is None or not out["alive"][s]:
                    continue
                ego, lane = vehicles[aid], w.lane_of[s]
                at = np.array(ego.position[:2])
                p_ego = lane.local_coordinates(at)[0]
                lane_heading = lane.heading_theta_at(p_ego)
                rel_e = ego.heading_theta - lane_heading
                near = []
                for oid, o in vehicles.items():
                    where = np.array(o.position[:2])
                    dist = float(np.linalg.norm(where - at))
                    if oid == aid or dist > w.sensing_radius:
                        continue
                    p, lat = lane.local_coordinates(where)
                    rel = o.heading_theta - lane_heading
                    along = 0.5 * (o.LENGTH * abs(math.cos(rel)) + o.WIDTH * abs(math.sin(rel))
                                   + ego.LENGTH * abs(math.cos(rel_e)) + ego.WIDTH * abs(math.sin(rel_e)))
                    across = 0.5 * (o.LENGTH * abs(math.sin(rel)) + o.WIDTH * abs(math.cos(rel))
                                    + ego.LENGTH * abs(math.sin(rel_e)) + ego.WIDTH * abs(math.cos(rel_e)))
                    near.append({"id": oid, "dist": dist, "p": p, "d": -lat, "along": along, "across": across,
                                 "ahead": p - p_ego > -along, "same_road": o.lane.index[:2] == lane.index[:2]})
                feats, mask = out["others"][s], out["others_mask"][s]
                got = []
                for k in np.flatnonzero(mask):
                    match = min(near, key=lambda c: math.hypot(c["p"] - feats[k, 0], c["d"] - feats[k, 1]))
                    assert math.hypot(match["p"] - feats[k, 0], match["d"] - feats[k, 1]) < 1e-3
                    assert match["ahead"]
                    assert feats[k, 4:] == pytest.approx([match["along"], match["across"]], abs=1e-6)
                    got.append(match)
                assert mask[:len(got)].all()  # masked rows first, nearest first
                assert all(a["dist"] <= b["dist"] + 1e-9 for a, b in zip(got, got[1:], strict=False))
                taken = {g["id"] for g in got}
                reach = got[-1]["dist"] if len(got) == len(mask) else math.inf
                for c in near:
                    if c["ahead"] and c["dist"] < reach and c["id"] not in taken:
                        gives_way = w.conflicts.yields.get(c["id"], (None, None, None))[2] == aid
                        assert gives_way or not c["same_road"], (step, s, c)
                rows += len(got)
        assert rows > 200  # the checks saw real neighbours
    finally:
        w.close()
