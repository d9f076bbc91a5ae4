"""The driving suite on the real MetaDrive 0.4.3 (physics-only mode in CI): every scenario,
slots across respawns, Frenet features against MetaDrive's own lane geometry, the identified
action map, skill termination, metrics against hand-counted flags, clear errors."""

import math

import numpy as np
import pytest
import torch

from hmarl_cbf.envs import EnvArgumentError, env_names, make_env
from hmarl_cbf.envs.metadrive.assets import MetaDriveMissingError, asset_mode, require_render_assets
from hmarl_cbf.envs.metadrive.frenet import corner_overhang, wrap_angle
from hmarl_cbf.envs.metadrive.worker import DONE_FLAGS, VEHICLE_LENGTH, VEHICLE_WIDTH, SlotWorker
from hmarl_cbf.metrics import driving_rates
from hmarl_cbf.rollout import UniformSkillPolicy

METADRIVE_ENVS = env_names("metadrive")


def test_all_five_scenarios_are_registered():
    assert METADRIVE_ENVS == [f"metadrive-{n}" for n in
                              ("bottleneck", "intersection", "merging", "roundabout", "tollgate")]


def test_assets_are_prepared_and_3d_rendering_fails_clearly_without_them():
    mode = asset_mode()
    assert mode in ("full", "physics-only")
    if mode == "physics-only":
        with pytest.raises(MetaDriveMissingError, match="real assets"):
            require_render_assets()
        with pytest.raises(MetaDriveMissingError, match="real assets"):
            make_env("metadrive-intersection", processes=False, metadrive={"use_render": True})
    else:
        require_render_assets()


def test_unknown_argument_is_rejected_before_metadrive_starts():
    with pytest.raises(EnvArgumentError, match="did you mean 'max_steps'"):
        make_env("metadrive-intersection", max_step=10)


def _uniform_steps(env, steps: int, seed: int = 0, after_step=None):
    """``steps`` env steps under uniform skills through the safety layer; ``after_step(env)``, if
    given, is called after each."""
    skills, layer = env.make_skills(), env.make_safety_layer()
    policy = UniformSkillPolicy(layer.spec.default(env.dtype), torch.Generator().manual_seed(seed))
    obs, ended = env.observation(), torch.ones(env.num_envs, env.n_agents, dtype=torch.bool)
    infos = []
    with torch.no_grad():
        for _ in range(steps):
            skills.start(env, policy.select_skills(obs, skills.availability(env)), ended)
            u, info = layer(env.safety_inputs(skills.clf_targets()), policy.qp_parameters(obs, skills))
            assert torch.isfinite(u).all()
            res = env.step(u)
            obs, ended = res.obs, skills.advance(env) | env.respawned
            infos.append((res, info))
            if after_step is not None:
                after_step(env)
    return skills, infos


@pytest.mark.parametrize("name", METADRIVE_ENVS)
def test_every_scenario_runs_a_short_episode_with_the_safety_layer(name):
    from hmarl_cbf.envs.metadrive.observation import features_dim

    env = make_env(name, processes=False, n_agents=6, max_steps=40)
    try:
        state_dim = 11 if name == "metadrive-tollgate" else 19  # MetaDrive's ego (+ navigation), lidar off
        assert env.obs_dim == features_dim(state_dim, env.cfg.max_neighbors, env.cfg.max_obstacles)
        skills, infos = _uniform_steps(env, 2 * 40 + 30)  # no respawn after 40, each vehicle ≤ 40 steps
        res = infos[-1][0]
        assert res.obs.shape == (1, 6, env.obs_dim) and torch.isfinite(res.obs).all()
        assert bool(res.done.all())  # every vehicle finished: MetaDrive's end of the episode
        assert env.states.shape == (1, 6, 5)
        x = env.states[env.alive]
        assert (x[:, 3] > -1).all() and (x[:, 1].abs() < 20).all()  # sane speeds / lateral offsets
        assert len(skills) == 5
    finally:
        env.close()


def test_slots_follow_vehicles_across_respawns():
    w = SlotWorker("intersection", 10, horizon=400)
    try:
        out = w.reset(3)
        held = {s: a for s, a in enumerate(w.vehicle_in)}
        seen, finished_ids = set(a for a in held.values() if a), 0
        full = np.tile([0.0, 1.0], (10, 1))  # full throttle, no steering: crashes and arrivals
        for _ in range(300):
            before = list(w.vehicle_in)
            out = w.step(full)
            for rec in out["finished"]:
                assert before[rec["slot"]] is not None  # the slot held that vehicle
                finished_ids += 1
            now = list(w.vehicle_in)
            for s in range(10):
                changed = now[s] is not None and now[s] != before[s]
                assert bool(out["new"][s]) == changed
                assert bool(out["alive"][s]) == (now[s] is not None)
                if now[s] is not None:
                    assert now[s] in w.env.agents
            live = [a for a in now if a]
            assert len(live) == len(set(live))  # one slot per vehicle
            seen.update(live)
            if out["episode_over"]:
                break
        assert finished_ids > 0 and w.spawned == len(seen) > 10  # vehicles respawned into slots
    finally:
        w.close()


@pytest.mark.parametrize("scenario", ["roundabout", "intersection"])
def test_frenet_features_match_metadrive_lane_geometry(scenario):
    w = SlotWorker(scenario, 12)
    try:
        w.reset(0)
        for _ in range(60):
            out = w.step(np.tile([0.0, 0.8], (12, 1)))
        agents = w.env.agents
        checked = 0
        for s, aid in enumerate(w.vehicle_in):
            if aid is None or aid not in agents:
                continue
            v = agents[aid]
            lane = v.lane
            p, lat = lane.local_coordinates(v.position)
            assert out["x"][s, 0] == pytest.approx(p, abs=1e-6)
            assert out["x"][s, 1] == pytest.approx(-lat, abs=1e-6)  # left-positive
            speed = float(np.dot(v.velocity, [math.cos(v.heading_theta), math.sin(v.heading_theta)]))
            # ψ: the direction of travel relative to the lane when moving (the vehicle slips); at rest
            # the course of lane following (the body turned by the slip of a steady turn), blended between
            kappa = lane.direction / lane.radius if type(lane).__name__ == "CircularLane" else 0.0
            blend = min(max((speed - 0.5) / 1.0, 0.0), 1.0)
            course = float(wrap_angle(math.atan2(v.velocity[1], v.velocity[0]) - v.heading_theta))
            follow = float(w.action_map.follow_slip(kappa / (1.0 + lat * kappa)))
            travel = v.heading_theta + blend * course + (1.0 - blend) * follow
            assert out["x"][s, 2] == pytest.approx(float(wrap_angle(travel - lane.heading_theta_at(p))), abs=1e-5)
            assert out["heading_offset"][s] == pytest.approx(blend * course + (1.0 - blend) * follow - follow, abs=1e-9)
            assert out["x"][s, 4] == pytest.approx(kappa, abs=1e-9)
            # neighbours: positions in the ego's lane frame as MetaDrive computes them (near the ego)
            by_pos = {tuple(np.round(o.position, 6)): o for o in w.env.engine.get_objects().values()
                      if hasattr(o, "velocity") and o is not v}
            for k in np.flatnonzero(out["others_mask"][s]):
                pj, dj = out["others"][s, k, :2]
                if abs(pj - p) > 15:  # long way round a curved lane: the arc and MetaDrive's projection differ
                    continue
                # the neighbour whose projection matches
                cands = [o for o in by_pos.values() if np.linalg.norm(np.asarray(o.position) - v.position) < 31]
                coords = [lane.local_coordinates(o.position) for o in cands]
                err = min(abs(c[0] - pj) + abs(-c[1] - dj) for c in coords)
                assert err < 0.05 * (1 + abs(pj - p)), (scenario, err)
                checked += 1
            speed = float(np.dot(v.velocity, [math.cos(v.heading_theta), math.sin(v.heading_theta)]))
            assert out["x"][s, 3] == pytest.approx(speed, abs=1e-6)
            lo, hi = out["edges"][s]
            assert lo < out["x"][s, 1] + 1.0 and out["x"][s, 1] - 1.0 < hi
            # the cached road edges equal MetaDrive's geometry at this very place
            start, end, _ = v.lane_index
            lanes = w.env.current_map.road_network.graph[start][end]
            route = w.route_of.get(aid, ())
            path = w.routes.path(lane, route)
            fresh = w._edges(lane, lanes, v.position, path[1][0] if len(path) > 1 else None, route)
            assert out["edges"][s] == pytest.approx(fresh[:2], abs=1e-6)
            assert tuple(out["marked"][s]) == fresh[2:4]
            psi = out["x"][s, 2]
            half = 0.5 * (VEHICLE_WIDTH * abs(math.cos(psi)) + VEHICLE_LENGTH * abs(math.sin(psi)))
            over_lo, over_hi = corner_overhang(out["x"][s, 4], out["x"][s, 1], VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2)
            road = min(fresh[5] - out["x"][s, 1] - over_hi, out["x"][s, 1] - fresh[4] - over_lo) - half  # road edges
            assert out["clearance_road"][s] == pytest.approx(road, abs=1e-6)
        assert checked > 5
    finally:
        w.close()


def test_rectangle_separation_matches_sampled_boundaries():
    """The compiled rectangle distance (true clearances) against dense boundary sampling:
    the distance of disjoint rectangles, and a negative value for overlapping ones, crossing
    ones (no corner inside the other) included."""
    from hmarl_cbf.envs.metadrive.frenet import rect_corners, rect_separation

    rng = np.random.default_rng(0)
    c1, c2 = rng.normal(size=(300, 2)) * 4, rng.normal(size=(300, 2)) * 4
    h1, h2 = rng.uniform(-3, 3, 300), rng.uniform(-3, 3, 300)
    l2, w2 = rng.uniform(2, 6, 300), rng.uniform(1, 3, 300)
    sep = rect_separation(c1, h1, 4.5, 1.8, c2, h2, l2, w2)

    def boundary(c, h, length, width):  # [P, 2] points on the rectangle's edges
        k = rect_corners(c, h, length, width)
        t = np.linspace(0, 1, 400)[:, None]
        return np.concatenate([k[i] + t * (k[(i + 1) % 4] - k[i]) for i in range(4)])

    apart = 0
    for i in range(300):
        a, b = boundary(c1[i], h1[i], 4.5, 1.8), boundary(c2[i], h2[i], l2[i], w2[i])
        sampled = np.linalg.norm(a[:, None] - b[None], axis=-1).min()
        if sep[i] > 0:
            assert sep[i] == pytest.approx(sampled, abs=0.02)
            apart += 1
        else:  # overlapping: the boundaries cross (or one lies inside the other)
            assert sampled < 0.02 or np.linalg.norm(c1[i] - c2[i]) < 3.0
    assert 100 < apart < 300
    cross = rect_separation(np.zeros(2), 0.0, 4.5, 1.8, np.zeros(2), np.pi / 2, 4.5, 1.8)  # a plus sign
    assert cross == pytest.approx(-(2.25 + 0.9))


@pytest.mark.parametrize("road", [("-1X1_0_", "1X1_0_"), ("-1X0_0_", "1X1_0_"), ("-1X2_0_", "1X1_0_")])
def test_road_clearance_counts_the_corners_reaching_out_of_a_junction_turn(road):
    """On the intersection's U-turn (radius 5.25 m), right turn (13.5 m) and left turn (20.5 m):
    a body along its lane's tangent, at several offsets, is as far from its corridor's edges
    as the Frenet clearance with :func:`corner_overhang` says (densely sampled rectangle, in
    MetaDrive's own lane coordinates); without the overhang the outer side is up to 0.4 m short."""
    from hmarl_cbf.envs.metadrive.frenet import curvature, lane_frame, rect_corners

    env = make_env("metadrive-intersection", num_envs=1, n_agents=2, processes=False)
    env.reset(seed=0)
    worker = env.pool._local[0]
    net = worker.env.current_map.road_network
    lanes = net.graph[road[0]][road[1]]
    turning_left = float(curvature(lane_frame(lanes[0])[None])[0]) > 0
    lane = lanes[-1] if turning_left else lanes[0]  # the lane along the turn's outer edge
    kappa = float(curvature(lane_frame(lane)[None])[0])
    t = np.linspace(0, 1, 200)[:, None]
    worst_without = 0.0
    for s in np.linspace(0.35, 0.65, 3) * lane.length:
        for d in (-0.4, 0.0, 0.4):
            centre = np.asarray(lane.position(s, -d))  # MetaDrive's lateral is right-positive
            lo, hi = worker._edges(lane, lanes, centre)[:2]
            k = rect_corners(centre, lane.heading_theta_at(s), VEHICLE_LENGTH, VEHICLE_WIDTH)
            pts = np.concatenate([k[i] + t * (k[(i + 1) % 4] - k[i]) for i in range(4)])
            lat = -np.array([lane.local_coordinates(p)[1] for p in pts])
            sampled = min(hi - lat.max(), lat.min() - lo)
            over_lo, over_hi = corner_overhang(np.array([kappa]), np.array([d]), VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2)
            model = min(hi - d - VEHICLE_WIDTH / 2 - over_hi[0], d - lo - VEHICLE_WIDTH / 2 - over_lo[0])
            assert model == pytest.approx(sampled, abs=0.01)
            worst_without = max(worst_without, min(hi - d, d - lo) - VEHICLE_WIDTH / 2 - sampled)
    assert kappa != 0 and worst_without > (0.3 if lane.radius < 6 else 0.05)
    env.close()


def test_action_map_matches_the_simulator():
    """Commanded vs realised acceleration and yaw rate (the map identified from MetaDrive)."""
    w = SlotWorker("merging", 1, horizon=400)
    try:
        out = w.reset(0)
        am = w.action_map
        for _ in range(40):  # speed up to about 10 m/s
            out = w.step(np.array([[0.0, 2.5]]))
        for a in (1.5, -3.0):
            v0 = out["speed"][0]
            for _ in range(5):
                out = w.step(np.array([[0.0, a]]))
            realised = (out["speed"][0] - v0) / 0.5
            assert realised == pytest.approx(a, rel=0.15), (a, realised)
        omega = 0.02  # tan δ: a gentle curve, inside the kinematic regime
        for _ in range(3):
            out = w.step(np.array([[omega, 0.0]]))
        h0, v = out["heading"][0], out["speed"][0]
        for _ in range(5):
            out = w.step(np.array([[omega, 0.0]]))
        yaw_rate = float(wrap_angle(out["heading"][0] - h0)) / 0.5
        assert yaw_rate == pytest.approx(v * omega / am.wheelbase, rel=0.15), (yaw_rate, v)
        assert am.steer_limit(np.array([20.0]))[0] * 400 / am.wheelbase <= am.max_lateral_accel * 1.001
    finally:
        w.close()


def test_driving_skills_terminate_on_their_sets():
    env = make_env("metadrive-bottleneck", processes=False, n_agents=8, max_steps=200)
    try:
        skills = env.make_skills()
        layer = env.make_safety_layer()
        phi = layer.spec.default(env.dtype)
        avail = skills.availability(env)
        lane = env.lane_index()
        names = skills.names
        assert (avail[..., names.index("left_lane_change")] <= (lane > 0)).all()  # the mask
        assert (avail[..., names.index("right_lane_change")] <= (lane < env.lane_count() - 1)).all()
        accel = torch.full_like(lane, names.index("accelerate"))
        skills.start(env, accel)
        target = skills.target[..., 0].clone()
        done_any = torch.zeros_like(lane, dtype=torch.bool)
        with torch.no_grad():
            for _ in range(3 * skills.t_max):  # from rest accelerate aims at v_min + dv
                u, _ = layer(env.safety_inputs(skills.clf_targets()), phi)
                env.step(u)
                ended = skills.advance(env)
                reached = ended & (skills.elapsed < skills.t_max) & ~env.respawned
                assert (env.speed()[reached] >= target[reached] - 0.5 - 1e-6).all()
                done_any |= reached
                skills.start(env, accel, ended)
                target = torch.where(ended, skills.target[..., 0], target)
        assert done_any.any()  # some vehicle reached v0 + dv before t_max
    finally:
        env.close()


def test_lane_keeping_skills_follow_the_lane_they_are_in_and_lane_changes_one_lane_over():
    """Cruise, accelerate and yield aim at the lane the vehicle is in at every step (lateral
    target 0, whatever the lane index: an index fixed at initiation names another lane on the
    next road); a lane change aims one lane over on its road, and ends off a marked road."""
    from hmarl_cbf.skills.driving import KEEP_LANE

    env = make_env("metadrive-bottleneck", processes=False, n_agents=8, max_steps=200)
    try:
        skills = env.make_skills()
        names, lane = skills.names, env.lane_index()
        for name in ("cruise", "accelerate", "yield"):
            skills.start(env, torch.full_like(lane, names.index(name)))
            assert (skills.target[..., 1] == KEEP_LANE).all()
            assert (env.lateral_target(skills.target[..., 1])[env.alive] == 0).all()
        avail = skills.availability(env)[..., names.index("left_lane_change")]
        assert avail.any()
        skills.start(env, torch.full_like(lane, names.index("left_lane_change")))
        on = avail & env.alive
        assert torch.equal(skills.target[..., 1][on], (lane - 1).to(env.dtype)[on])
        width = env._np["lane"][..., 2]
        assert np.allclose(env.lateral_target(skills.target[..., 1])[on].numpy(), width[on.numpy()])
        left = skills.skills[names.index("left_lane_change")]
        env._np["marked"][...] = False  # as in a junction: no lane change goes on, or starts
        env._t.clear()
        assert left.reached(env, skills.target)[env.alive].all()
        assert not skills.availability(env)[..., names.index("left_lane_change")].any()
        # ... except out of an unmarked lane that ends, towards its escape side (a tollgate's booth lanes)
        env._np["lane_escape"][...] = -1.0
        env._t.clear()
        assert not left.reached(env, skills.target)[on].any()
        assert torch.equal(skills.availability(env)[..., names.index("left_lane_change")], avail)
        assert not skills.availability(env)[..., names.index("right_lane_change")].any()
    finally:
        env.close()


def test_a_vehicle_alongside_is_a_corridor_edge_not_a_vehicle_barrier():
    """On real traffic (the bottleneck's four lanes, spawned side by side): every neighbour the
    worker flags *beside* is out of the vehicle barrier's mask and bounds the ego's road
    corridor at the barrier's lateral half axis from it (``2^{1/4} c + lateral margin``)."""
    env = make_env("metadrive-bottleneck", processes=False, n_agents=20, max_steps=100)
    try:
        _uniform_steps(env, 10)
        a = env._np
        inputs = env.safety_inputs()
        beside = a["others_beside"] & a["others_mask"] & a["alive"][..., None]
        assert beside.any(), "side-by-side vehicles at the bottleneck's spawn"
        assert not (inputs.masks["vehicles"].numpy() & beside).any()
        c = env.cfg
        for b, i, k in zip(*np.nonzero(beside), strict=True):
            d_j, d = a["others"][b, i, k, 1], a["x"][b, i, 1]
            reach = 2.0 ** 0.25 * a["others"][b, i, k, 5] + c.lateral_margin
            lo, hi = inputs.context["road"][b, i].numpy()
            if d_j > d:  # (or where the ego already is, if nearer: the next test)
                assert hi <= max(d_j - reach, d) + 1e-5
            else:
                assert lo >= min(d_j + reach, d) - 1e-5
    finally:
        env.close()


def test_a_neighbour_nearer_than_the_barrier_reach_holds_the_ego_where_it_is():
    """A vehicle beside that is nearer than the vehicle barrier's lateral half axis (after a
    squeeze) bounds the corridor at the ego's own position, not beyond it: the road barrier is
    0 there (no nearer), not negative. A car at rest cannot move sideways: asked to, its QP was
    infeasible, the fallback braked, and it stood for good."""
    from hmarl_cbf.envs.metadrive.env import body_extent

    env = make_env("metadrive-bottleneck", processes=False, n_agents=20, max_steps=100)
    try:
        _uniform_steps(env, 10)
        a, c = env._np, env.cfg
        body = body_extent(c.heading_limit) + c.road_margin
        beside = a["others_beside"] & a["others_mask"] & a["alive"][..., None]
        checked = 0
        for b, i, k in zip(*np.nonzero(beside), strict=True):
            d, d_j = float(a["x"][b, i, 1]), float(a["others"][b, i, k, 1])
            side = 1 if d_j > d else -1
            edge = a["edges"][b, i, 1] - body if side > 0 else a["edges"][b, i, 0] + body
            if side * (edge - d) < 0.5:  # the road's own edge bounds it there: not this case
                continue
            reach = 2.0 ** 0.25 * a["others"][b, i, k, 5] + c.lateral_margin
            kept = a["others"][b, i, k, 1]
            a["others"][b, i, k, 1] = d + side * (reach - 0.3)  # 0.3 m nearer than the reach
            lo, hi = env.safety_inputs().context["road"][b, i].numpy()
            assert (hi if side > 0 else lo) == pytest.approx(d, abs=1e-5)
            a["others"][b, i, k, 1] = kept
            checked += 1
        assert checked, "no vehicle beside another inside its road corridor"
    finally:
        env.close()


@pytest.mark.parametrize("name", METADRIVE_ENVS)
def test_pettingzoo_view_passes_the_parallel_api_test(name):
    """Every MetaDrive scenario as a PettingZoo ``ParallelEnv`` (in this process, safety-
    filtered): PettingZoo's own API test (slots stay agents: none revived)."""
    from pettingzoo.test import parallel_api_test

    from hmarl_cbf.envs.pettingzoo import make_parallel_env

    env = make_parallel_env(name, safety_filter=True, n_agents=4, max_steps=20)
    try:
        parallel_api_test(env, num_cycles=25)
    finally:
        env.close()


def test_pettingzoo_view_slots_carry_vehicles_their_rewards_and_how_they_ended():
    """The merging scenario through the PettingZoo view, full throttle and full left steering
    (vehicles leave the road soon): the last observation entry is the slot's alive flag (the
    env's; an empty slot observes zeros), each agent's reward is its own vehicle's, a slot's
    ``respawned`` is the env's, and every vehicle that finishes is reported once, in its
    slot's ``infos``, with MetaDrive's result."""
    from hmarl_cbf.envs.pettingzoo import make_parallel_env

    env = make_parallel_env("metadrive-merging", n_agents=6, max_steps=60)
    try:
        obs, infos = env.reset(seed=3)
        assert set(obs) == set(env.possible_agents) and all(i["respawned"] for i in infos.values())
        high = env.action_space("agent_0").high
        finished, reported = [], 0
        while env.agents:
            obs, rewards, _, trunc, infos = env.step({a: high for a in env.agents})
            alive, new = env.env.alive[0].numpy(), env.env.respawned[0].numpy()
            per_vehicle = env.env._t["reward"][0].numpy()
            assert set(obs) == set(env.possible_agents)
            for i, a in enumerate(env.possible_agents):
                assert obs[a][-1] == float(alive[i]) and rewards[a] == pytest.approx(float(per_vehicle[i]))
                assert infos[a]["respawned"] == bool(new[i]) and (alive[i] or not obs[a][:-1].any())
                if infos[a]["finished"]:
                    assert infos[a]["finished"]["slot"] == i
                    reported += 1
            finished += env.env.finished[0]
        assert all(trunc.values()) and not env.agents
        assert reported == len(finished) >= 6  # every vehicle of the first wave, at least
        assert {r["result"] for r in finished} <= {"arrived", "crash", "out_of_road", "timeout"}
    finally:
        env.close()


def test_a_finished_vehicle_frozen_in_place_reads_as_standing():
    """MetaDrive keeps a vehicle that has finished (crash, out of road, its own timeout) frozen
    where it stopped for a few steps (``set_static``), and its Bullet body keeps its last
    velocity. The worker's scene reads such a vehicle as standing still: with the stale
    velocity, the vehicle barriers of those behind it took it for one driving away."""
    env = make_env("metadrive-merging", processes=False, n_agents=10, max_steps=100)
    try:
        _uniform_steps(env, 30)
        w = env.pool._local[0]
        manager = w.env.agent_manager
        vehicles, _, vel, _ = w._scene_vehicles()
        moving = [v.name for v, u in zip(vehicles, vel, strict=True) if np.hypot(*u) > 1.0]
        assert len(moving) >= 2
        agent = next(a for a, v in w.env.agents.items() if v.name == moving[0])
        manager._finish(agent)  # MetaDrive's own end of a vehicle, with its delayed removal
        assert moving[0] in manager._dying_objects
        vehicles, _, vel, _ = w._scene_vehicles()
        by_name = {v.name: (v, u) for v, u in zip(vehicles, vel, strict=True)}
        frozen, u = by_name[moving[0]]
        stale = frozen.body.get_linear_velocity()
        assert math.hypot(stale[0], stale[1]) > 1.0  # Bullet's stale velocity
        assert np.hypot(*u) == 0.0
        assert np.hypot(*by_name[moving[1]][1]) > 0.0  # the others as before
    finally:
        env.close()


def test_a_vehicle_changing_lanes_out_of_an_ending_lane_gets_the_later_stop():
    """The speed limit's context is the worker's ``change_limit`` for a vehicle whose skill
    changes lanes towards its lane's escape side, ``speed_limit`` (the earlier stop) for one
    that keeps its lane or changes lanes the other way."""
    from hmarl_cbf.skills.driving import KEEP_LANE

    env = make_env("metadrive-merging", processes=False, n_agents=4, max_steps=50)
    try:
        a = env._np
        s = int(np.nonzero(a["alive"][0])[0][0])
        lane = int(env.lane_index()[0, s])
        a["lane_escape"][0, s], a["speed_limit"][0, s], a["change_limit"][0, s] = 1.0, 2.0, 7.0
        drive = torch.zeros(1, env.n_agents, 3, dtype=env.dtype)
        for target, expected in ((lane + 1, 7.0), (KEEP_LANE, 2.0), (lane - 1, 2.0)):
            drive[0, s, 1] = target
            ctx = env.safety_inputs({"drive": drive}).context["speed_limit"]
            assert float(ctx[0, s, 0]) == pytest.approx(expected)
    finally:
        env.close()


def test_a_lane_change_held_by_a_vehicle_alongside_stops_with_room_to_finish():
    """A vehicle changing lanes out of an ending lane with a vehicle alongside on that side
    (the change cannot go on) gets the braking envelope to the point that leaves it the change
    room for the lateral distance still to go: ``sqrt(2 a (end − STOP_MARGIN − CHANGE_ROOM ·
    to_go / width))``, ``a`` the route's braking; where that is above the change limit, or with
    nothing alongside, the change limit stands."""
    from hmarl_cbf.envs.metadrive.route import CHANGE_ROOM, STOP_MARGIN

    env = make_env("metadrive-merging", processes=False, n_agents=4, max_steps=50)
    try:
        a = env._np
        s = int(np.nonzero(a["alive"][0])[0][0])
        a["lane_escape"][0, s], a["lane_end"][0, s], a["lane"][0, s, 2] = -1.0, 40.0, 3.5
        a["speed_limit"][0, s], a["change_limit"][0, s] = 2.0, 20.0
        a["x"][0, s, 1] = 1.0  # a metre towards the left lane: 2.5 m to go
        changing = np.zeros_like(a["alive"])
        changing[0, s] = True
        blocked = np.zeros_like(a["others_mask"])
        v, slope = env._change_limits(changing, blocked)
        assert v[0, s] == 20.0
        blocked[0, s, 0] = True
        v, slope = env._change_limits(changing, blocked)
        room = 40.0 - STOP_MARGIN - CHANGE_ROOM * 2.5 / 3.5
        assert v[0, s] == pytest.approx(math.sqrt(2 * env.cfg.route_brake * room))
        assert slope[0, s] == pytest.approx(-env.cfg.route_brake / v[0, s])
        a["change_limit"][0, s] = 1.0  # the change limit is lower still: it stands
        assert env._change_limits(changing, blocked)[0][0, s] == 1.0
        changing[0, s] = False  # keeping the lane: the earlier stop
        assert env._change_limits(changing, blocked)[0][0, s] == 2.0
    finally:
        env.close()


def test_heading_clf_closes_in_on_its_lane_no_faster_at_speed():
    """Near its target the heading CLF's desired heading is ``ψ_des ≈ k Δd``, so ``ḋ = v ψ_des =
    v k Δd``: the gain keeps ``v k`` at ``1 / LATERAL_TIME`` above 5 m/s (the constant gain's
    rate below), and the env hands each vehicle its gain with its lateral target."""
    from hmarl_cbf.envs.metadrive.env import (
        HEADING_GAIN,
        HEADING_SCALE,
        LANE_CHANGE_HEADING_SCALE,
        LATERAL_TIME,
        heading_clf_gain,
    )

    v = np.array([0.5, 2.0, 5.0, 8.0, 12.0, 20.0])
    k = heading_clf_gain(v)
    assert k[:3] == pytest.approx([HEADING_GAIN] * 3)
    assert v[2:] * k[2:] == pytest.approx([1.0 / LATERAL_TIME] * 4)
    assert heading_clf_gain(torch.from_numpy(v)).numpy() == pytest.approx(k)
    env = make_env("metadrive-merging", processes=False, n_agents=4, max_steps=50)
    try:
        target = env.safety_inputs().targets["heading"].numpy()
        alive = env._np["alive"]
        assert target[alive][:, 1] == pytest.approx(heading_clf_gain(env._np["speed"][alive]))
        # the heading error is priced tighter while a vehicle changes lanes (σ in the target's third column)
        assert (target[alive][:, 2] == HEADING_SCALE).all()
        index, count = env._np["lane"][..., 0], env._np["lane"][..., 1]
        s = int(np.flatnonzero(alive[0] & (count[0] >= 2))[0])
        drive = torch.zeros(1, env.n_agents, 3, dtype=env.dtype)
        drive[..., 0], drive[..., 1] = 8.0, -1.0  # keep the lane ...
        drive[0, s, 1] = 1.0 - min(float(index[0, s]), 1.0)  # ... but slot s: change to the lane beside
        target = env.safety_inputs({"drive": drive}).targets["heading"].numpy()
        assert target[0, s, 0] != 0 and target[0, s, 2] == LANE_CHANGE_HEADING_SCALE < HEADING_SCALE
        others = alive[0] & (np.arange(env.n_agents) != s)
        assert (target[0, others, 0] == 0).all() and (target[0, others, 2] == HEADING_SCALE).all()
    finally:
        env.close()


def test_driving_rates_match_hand_counts():
    def rec(flags, length, energy):
        return {"flags": [f in flags for f in DONE_FLAGS], "episode_length": length, "episode_energy": energy,
                "slot": 0}

    records = [rec({"arrive_dest"}, 100, 2.0), rec({"arrive_dest"}, 300, 4.0), rec({"crash_vehicle"}, 50, 1.0),
               rec({"out_of_road"}, 150, 1.0), rec(set(), 400, 2.0)]
    m = driving_rates(records)
    assert m["success_rate"] == pytest.approx(2 / 5)
    assert m["crash_rate"] == pytest.approx(1 / 5) and m["out_of_road_rate"] == pytest.approx(1 / 5)
    assert m["time"] == pytest.approx(200.0) and m["energy"] == pytest.approx(2.0)
    assert m["success_weighted_time"] == pytest.approx(500.0)
    assert m["success_weighted_energy"] == pytest.approx(5.0)
    assert math.isnan(driving_rates([])["success_rate"])


def test_recorder_counts_metadrive_flags():
    env = make_env("metadrive-intersection", processes=False, n_agents=10, max_steps=150)
    try:
        recorder = env.make_recorder()
        _, infos = _uniform_steps(env, 150)
        for res, info in infos:
            recorder.record_step(res, info)
        records = [r for res, _ in infos for r in res.info["finished"][0]]
        per_env = recorder.per_env()
        assert per_env["spawned"][0] == len(records) >= 10
        arrived = sum(r["flags"][0] for r in records)
        assert per_env["success_rate"][0] == pytest.approx(arrived / len(records))
        crashes = sum(any(r["flags"][1:4]) for r in records)
        assert sum(per_env[f"crashes_{c}"][0] for c in ("infeasible_qp", "spawn", "model_mismatch")) == crashes
        assert per_env["violations"][0] >= crashes
        assert 0 <= per_env["qp_infeasible_rate"][0] <= 1 and torch.isfinite(per_env["min_barrier"]).all()
    finally:
        env.close()


def test_rollout_render_report_and_bench_commands(tmp_path, capsys):
    import json

    from hmarl_cbf.cli import main

    out = tmp_path / "m.json"
    args = ["rollout", "--env", "metadrive-merging", "--episodes", "1", "--env-arg", "max_steps=30",
            "--env-arg", "n_agents=4", "--env-arg", "processes=false", "--json", str(out),
            "--trajectories", str(tmp_path / "t.npz"), "--gif", str(tmp_path / "top.gif"),
            "--picture", str(tmp_path / "trails.png")]
    assert main(args) == 0
    d = json.loads(out.read_text())
    for key in ("success_rate", "crash_rate", "out_of_road_rate", "timeout_rate", "success_weighted_time",
                "energy", "spawned", "crashes_model_mismatch", "min_barrier", "qp_infeasible_rate", "qp_fallback_rate"):
        assert key in d
    assert d["spawned"] >= 4 and d["config"]["env"] == "metadrive-merging"
    from PIL import Image

    gif = Image.open(tmp_path / "top.gif")
    assert gif.n_frames >= 10  # MetaDrive's top-down frames (every 2nd step)
    assert main(["render", str(tmp_path / "t.npz"), "--picture", str(tmp_path / "again.png")]) == 0
    assert (tmp_path / "again.png").stat().st_size > 1000
    assert main(["report", "--rollouts", str(out), "--out", str(tmp_path / "rep")]) == 0
    assert "metadrive-merging" in (tmp_path / "rep" / "rollouts.md").read_text()
    bench = tmp_path / "bench.json"
    assert main(["bench", "env", "--env", "metadrive-merging", "--steps", "3", "--processes", "1", "--repeats", "2",
                 "--env-arg", "n_agents=4", "--json", str(bench)]) == 0
    b = json.loads(bench.read_text())
    modes = {(r["mode"], r["processes"]) for r in b["records"]}
    assert modes == {("raw", 1), ("safety", 1)} and "raw_over_safety_sps_1_processes" in b["ratios"]
    assert {r["observation"] for r in b["records"]} == {"features"}
    safety = next(r for r in b["records"] if r["mode"] == "safety")
    assert 0 < safety["metadrive_share"] < 1 and safety["overhead"] > 0
    assert len(safety["overhead_per_block"]) == 2 and min(safety["overhead_per_block"]) > 0
    assert b["machine"]["metadrive"] == "0.4.3"


def test_shared_arrays_round_trip_between_processes():
    """The features' shared-memory block: a row written by another process is read back
    exactly (floats cast to the layout's dtype), snapshots are copies, a wrong shape fails."""
    import multiprocessing as mp

    from hmarl_cbf.envs.metadrive.pool import SharedArrays, array_layout

    result = {"x": np.arange(6.0).reshape(3, 2), "alive": np.array([True, False, True]), "n": 3}
    layout = array_layout(result, "<f4")
    assert layout == {"x": ((3, 2), "<f4"), "alive": ((3,), "|b1")}
    block = SharedArrays(layout, 2)
    ctx = mp.get_context("spawn")
    proc = ctx.Process(target=_write_row_one, args=(block.name, layout))
    proc.start()
    proc.join(timeout=60)
    assert proc.exitcode == 0
    block.write(0, dict(result))
    snap = block.snapshot()
    assert snap["x"].dtype == np.float32 and snap["x"].shape == (2, 3, 2)
    assert np.array_equal(snap["x"][0], result["x"]) and np.array_equal(snap["x"][1], -result["x"])
    assert snap["alive"][1].tolist() == [False, True, False]
    block.write(0, {"x": np.zeros((3, 2)), "alive": np.zeros(3, bool)})
    assert snap["x"][0, 1, 1] == 3.0  # the snapshot is a copy
    with pytest.raises(ValueError, match="shape"):
        block.write(0, {"x": np.zeros((4, 2)), "alive": np.zeros(3, bool)})
    with pytest.raises(ValueError, match="'alive' is missing"):
        block.write(0, {"x": np.zeros((3, 2))})
    block.close()


def _write_row_one(name, layout):
    from hmarl_cbf.envs.metadrive.pool import SharedArrays

    block = SharedArrays(layout, 2, name=name, create=False)
    block.write(1, {"x": -np.arange(6.0).reshape(3, 2), "alive": np.array([False, True, False])})
    block.close()


def test_action_map_kernel_matches_its_formula():
    """The compiled map: steering scaled by the speed's effective wheelbase, throttle by its
    two gains (a tiny throttle for a = 0), NaN as zero, everything clipped to [-1, 1]."""
    from hmarl_cbf.envs.metadrive.action_map import ActionMap

    am = ActionMap()
    g = np.random.default_rng(0)
    u, v = g.normal(0, 3, (40, 2)), g.uniform(-2, 25, 40)
    u[0, 0], u[1, 1], u[2, 1], u[3, 0], u[4, 1] = np.nan, np.inf, -np.inf, -np.inf, 0.0
    out = am.to_metadrive(u, v)
    w, a = np.nan_to_num(u[:, 0], posinf=1e300, neginf=-1e300), np.nan_to_num(u[:, 1], posinf=1e300, neginf=-1e300)
    steer = w * (am.wheelbase + am.understeer * np.maximum(v, 0)) / (am.wheelbase * am.max_steer)
    throttle = np.where(a >= 0, np.maximum(a / am.accel_gain, 1e-3), a / am.brake_gain)
    assert np.allclose(out, np.clip(np.stack([steer, throttle], -1), -1, 1), rtol=1e-12, atol=1e-12)
    assert out[0, 0] == 0.0 and out[1, 1] == 1.0 and out[2, 1] == -1.0 and out[3, 0] == -1.0 and out[4, 1] == 1e-3


def _echo(name, conn):
    from hmarl_cbf.envs.metadrive.pool import Mailbox

    box = Mailbox(name)
    while True:
        message = box.receive(conn, lambda: None)
        box.answer(conn, ("ok", message))
        if message is None:
            box.close()
            return


def test_mailbox_carries_small_and_big_messages_and_notices_a_dead_worker():
    """Messages within the shared block and bigger ones (rung through the block, carried by
    the pipe) arrive intact both ways, in order; a waiting pool notices its worker is gone."""
    import multiprocessing as mp

    from hmarl_cbf.envs.metadrive.pool import MAILBOX_BYTES, Mailbox, WorkerError

    ctx = mp.get_context("spawn")
    box = Mailbox()
    parent, child = ctx.Pipe()
    proc = ctx.Process(target=_echo, args=(box.name, child))
    proc.start()
    try:
        for message in (("step", (np.arange(30.0).reshape(15, 2),)), ("big", np.ones(MAILBOX_BYTES // 4)), ("x", 1)):
            box.post(parent, message)
            status, echoed = box.receive_answer(parent, lambda: None)
            assert status == "ok" and echoed[0] == message[0]
            assert np.array_equal(np.asarray(echoed[1] if message[0] != "step" else echoed[1][0]),
                                  np.asarray(message[1] if message[0] != "step" else message[1][0]))
        box.post(parent, None)
        assert box.receive_answer(parent, lambda: None) == ("ok", None)
        proc.join(timeout=30)

        def gone():
            raise WorkerError("worker gone")
        box.post(parent, ("step", ()))  # nobody answers now
        with pytest.raises(WorkerError, match="gone"):
            box.receive_answer(parent, gone)
    finally:
        if proc.is_alive():
            proc.terminate()
        box.close()
        box.close()  # twice is fine
    from multiprocessing import shared_memory

    dropped = Mailbox()
    name = dropped.name
    del dropped  # garbage-collected without close(): released and unlinked, no BufferError
    with pytest.raises(FileNotFoundError):
        shared_memory.SharedMemory(name=name)


def test_worker_pool_gives_the_same_steps_through_mailboxes_and_pipes():
    """The same seed through both channels: identical features, rewards and flags; a worker
    killed while the pool waits is reported, not waited for."""
    import os
    import signal

    from hmarl_cbf.envs.metadrive.pool import WorkerError, WorkerPool

    kw = dict(scenario="roundabout", n_slots=6, horizon=50, max_neighbors=3, max_obstacles=1)
    runs = []
    for mailboxes in (True, False):
        pool = WorkerPool([kw], shared=("reset", "step"), mailboxes=mailboxes)
        try:
            assert (pool._mailboxes[0] is not None) == mailboxes
            pool.call("reset", [(3,)])
            steps = []
            for k in range(15):
                pool.call("step", [(np.tile([0.01 * k, 1.0], (6, 1)),)])
                steps.append(pool.arrays())
            runs.append(steps)
            if mailboxes:
                os.kill(pool._procs[0].pid, signal.SIGKILL)
                with pytest.raises(WorkerError, match="died"):
                    pool.call("step", [(np.zeros((6, 2)),)])
        finally:
            pool.close()
    for a, b in zip(*runs, strict=True):
        assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k], equal_nan=True) for k in a)


@pytest.mark.parametrize("mailboxes", [False, True])
def test_a_failing_worker_leaves_no_stale_answer_behind(mailboxes):
    """One worker's error is raised after every worker's answer is read, so the next call gets
    fresh answers from all of them (through pipes and through mailboxes)."""
    from hmarl_cbf.envs.metadrive.pool import WorkerError, WorkerPool

    kw = dict(scenario="roundabout", n_slots=6, horizon=50, max_neighbors=3, max_obstacles=1)
    pool = WorkerPool([kw, kw], shared=("reset", "step"), spin=mailboxes, mailboxes=mailboxes)
    try:
        good = [(np.zeros((6, 2)),), (np.zeros((6, 2)),)]
        pool.call("reset", [(1,), (2,)])
        before = [r["episode_step"] for r in pool.call("step", good)]
        with pytest.raises(WorkerError, match="IndexError"):
            pool.call("step", [(np.zeros((2, 2)),), (np.zeros((6, 2)),)])  # too few controls for worker 0
        after = [r["episode_step"] for r in pool.call("step", good)]
        assert after == [before[0] + 1, before[1] + 2]  # worker 1 also stepped during the failed call
    finally:
        pool.close()


def test_a_metadrive_episode_is_the_same_however_the_episodes_are_batched():
    """Env ``k`` of a batch reset with seed ``s`` plays the episode of seed ``s + k`` (so
    ``hmarl rollout --seed`` names the same episodes on a machine of any core count), a single
    env reset with ``s`` plays that of ``s``, and resets without a seed go on to new episodes."""
    from hmarl_cbf.envs.metadrive.env import episode_seeds

    assert episode_seeds(30000, [0, 1, 2]) == [episode_seeds(30000 + k, [0])[0] for k in range(3)]
    assert episode_seeds(30000, [1]) == episode_seeds(30001, [0])
    assert len(set(episode_seeds(30000, [0, 1, 2]))) == 3
    env = make_env("metadrive-merging", num_envs=1, seed=5, n_agents=2, processes=False)
    try:
        env.reset(seed=30001)
        assert env._episode_seeds == episode_seeds(30001, [0])
        env.reset()
        assert env._episode_seeds != episode_seeds(30001, [0])
    finally:
        env.close()


def test_the_features_observation_carries_the_escape_side_of_an_ending_lane():
    """The road features end with the side a vehicle's ending lane escapes to (what the rules
    read to change lanes): the merging ramp's vehicles see ``-1`` (left, onto the main road)."""
    from hmarl_cbf.envs.metadrive.observation import EGO_DIM, ROAD_DIM

    env = make_env("metadrive-merging", processes=False, n_agents=15, max_steps=200)
    column, seen = 19 + EGO_DIM + ROAD_DIM - 1, set()

    def check(env):
        escape = env.lane_escape()[env.alive]
        assert torch.equal(env.observation()[..., column][env.alive], escape.to(env.dtype))
        seen.update(escape.tolist())

    try:
        _uniform_steps(env, 200, after_step=check)
        assert -1.0 in seen and 0.0 in seen
    finally:
        env.close()
