"""One MetaDrive multi-agent env behind fixed agent slots, with the safety features of every
vehicle (runs inside a worker process; numpy in, numpy out).

MetaDrive's agents come and go: a vehicle that terminates is replaced by a new one with a
new id. :class:`SlotWorker` gives the trainer ``n_slots`` fixed slots: a new vehicle takes
the lowest free slot (``new[slot]`` is then true, and the slot's skill state must restart),
``alive[slot]`` says whether the slot holds a vehicle.

**Episodes end as MetaDrive ends them.** ``horizon`` is the env step after which no vehicle
respawns; the episode then goes on until every vehicle has finished (MetaDrive's
``__all__``), each vehicle with its own limit of ``horizon`` steps (``max_step``, a timeout).
Once over, :meth:`SlotWorker.step` returns empty slots without stepping MetaDrive, so that the
envs of a batch can finish at different steps.

**Every vehicle is reported once**, when it finishes (``finished``): MetaDrive's termination
flags, ``episode_length``, ``episode_energy``, ``episode_reward``, and its outcome —
``spawned_at``, ``ended_at`` (env steps), ``result`` (``arrived | crash | out_of_road |
timeout``), ``cause`` and ``place`` (see :func:`outcome`), ``x, y`` [m].

Per step it returns (``N`` slots, ``K`` neighbours, ``O`` obstacles):

- ``obs [N, obs_dim]``: the observation (``observation="features"``: :mod:`.observation`'s
  features over MetaDrive's ego and navigation state, MetaDrive's lidar off; ``"lidar"``:
  MetaDrive's ``LidarStateObservation``); zeros for empty slots;
- ``x [N, 5]``: Frenet state ``(p, d, ψ, v, κ)`` on the current lane (:mod:`.frenet`); ``ψ`` is
  the direction of travel (course) relative to the lane when moving; at rest the course of
  lane following (the body's heading turned by the side slip of a steady turn along the lane),
  blended in between (:data:`COURSE_SPEEDS`); ``heading_offset [N]`` = ``ψ`` minus that
  attitude of lane following (the heading limit's context);
- ``lane [N, 4]``: lane index (0 = leftmost), lanes of the road, lane width [m], road id
  (a checksum of the road's name: the same in every process, unlike ``hash``);
- ``edges [N, 2]``: lateral offsets ``(d_lo, d_hi)`` of the drivable road's right and left edges,
  ``marked [N, 2]`` whether each side has a line of its own (not inside junctions);
- ``others [N, K, 6]`` + ``others_mask``: vehicles within ``sensing_radius`` and not wholly
  behind the ego (crashed ones still standing included), ``(p_j, d_j, ṗ_j, ḋ_j, ℓ, w)`` in
  the ego's lane frame, with ``ℓ, w`` both bodies' summed half extents along and across the
  lane (each rectangle projected with its heading relative to the lane), ``others_beside``
  those alongside in another lane of the ego's road (:func:`~.frenet.object_features`); ``obstacles
  [N, O, 6]`` + mask: the same for tollgate booths;
- ``clearance_*  [N]``: true clearances from the simulator's geometry [m] (``< 0`` unsafe):
  rectangle distance to the nearest vehicle / booth, margin of the body to the road edges;
- ``speed_limit [N]`` [m/s], ``speed_limit_slope [N]`` [1/s], ``lane_end [N]`` [m],
  ``lane_escape [N]``: the route's speed limit (with the stop line of the right of way) and its
  slope along the lane, the distance to the end of the path ahead (``inf``: none) and the side
  to change lanes to out of it (``-1`` left, ``+1`` right), see :mod:`.route`;
  ``change_limit [N]``, ``change_limit_slope [N]``: the limit of a vehicle changing lanes
  towards that side (it may drive on to the lane's end; the others stop earlier);
- ``stop_line [N]`` [m]: the distance to the stop line of a vehicle that gives way at a
  conflict zone (``inf``: none), see :mod:`.conflicts`;
- ``reward``, ``done`` (the slot's vehicle terminated on this step), ``position``,
  ``heading``, ``speed``, ``odometer``, ``episode_over``, and ``timing`` (seconds inside
  MetaDrive's ``step`` and in the whole worker step, for the overhead benchmark).
"""

from __future__ import annotations

import math
import time
import zlib
from typing import Any

import numpy as np

from . import frenet
from .action_map import ActionMap
from .conflicts import STOP_BRAKE, ConflictZones, marked_line
from .observation import OBSERVATIONS, feature_observation, features_dim
from .route import CHANGE_ROOM, CONTINUATION_GAP, RouteProfiles, braking_envelope, closed_lanes
from .scenarios import SCENARIOS, scenario_class

#: MetaDrive's per-vehicle termination flags, in the order of ``finished[...]["flags"]``.
DONE_FLAGS = ("arrive_dest", "crash_vehicle", "crash_object", "crash_building", "out_of_road", "max_step")
VEHICLE_LENGTH, VEHICLE_WIDTH = 4.515, 1.852  # MetaDrive's static_default vehicle [m]
#: How many of the nearest objects the true clearance checks (rectangle distances).
NEAREST_CHECKED = 4
#: Below the first speed the Frenet heading ψ is the body's, above the second the course (direction
#: of travel), linearly blended in between (continuous in the speed) [m/s].
COURSE_SPEEDS = (0.5, 1.5)
#: A vehicle slower than this stands still [m/s]; a timeout after standing this long is "standing".
STANDING_SPEED, STANDING_STEPS = 0.5, 30
#: A standing vehicle ahead within this gap (and this far across) blocks the ego [m].
BLOCKING_GAP, BLOCKING_LATERAL = 8.0, 1.5
#: An out-of-road end within this distance of an ending lane's end happened at the lane end [m].
LANE_END_ZONE = 15.0
#: The vocabulary of :func:`outcome`: results, and the causes / places of failures.
RESULTS = ("arrived", "crash", "out_of_road", "timeout")
OUT_OF_ROAD_CAUSES = ("toll_too_fast", "sidewalk", "yellow_line", "white_line", "off_lane")  # the rule, then physical
OUT_OF_ROAD_PLACES = ("tollgate", "junction_turn", "lane_end", "elsewhere")
TIMEOUT_CAUSES = ("standing_still", "blocked", "moving_off_route", "moving")


def outcome(flags: list[bool], end: dict[str, Any], still_steps: int, blocked: bool) -> dict[str, Any]:
    """``{result, cause, place, still_steps}`` of a finished vehicle from MetaDrive's ``flags``
    (order :data:`DONE_FLAGS`) and its state at the end (``end``, see
    :class:`~.scenarios.EndStates`, plus ``junction``, ``lane_end`` [m], ``on_route``):

    - ``arrived``; ``crash`` (place = what it hit, ``vehicle | object | building``; the cause
      is the recorder's, :data:`~hmarl_cbf.metrics.driving.CRASH_CAUSES`);
    - ``out_of_road``: cause = the MetaDrive test that fired, the tollgate's rule (through its
      booths in under 3 s) or else the most physical first where several did
      (:data:`OUT_OF_ROAD_CAUSES`), place = ``tollgate`` for that rule, ``junction_turn`` (a lane
      without lines of its own: junctions, roundabouts, the bottleneck's merging curves),
      ``lane_end`` (within :data:`LANE_END_ZONE` of the end of an ending lane), or ``elsewhere``;
    - ``timeout`` (MetaDrive's ``max_step``, or the episode's hard end): ``standing_still``
      (for ``still_steps`` ≥ :data:`STANDING_STEPS` steps), ``blocked`` (standing, behind a
      standing vehicle), ``moving_off_route`` or ``moving``.
    """
    arrive, crash_v, crash_o, crash_b, out_of_road, _ = flags
    res = {"result": "timeout", "cause": None, "place": None, "still_steps": int(still_steps)}
    if arrive:
        res["result"] = "arrived"
    elif crash_v or crash_o or crash_b:
        res["result"], res["place"] = "crash", "vehicle" if crash_v else "object" if crash_o else "building"
    elif out_of_road:
        res["result"] = "out_of_road"
        fired = [c for c in OUT_OF_ROAD_CAUSES if end.get(c)]
        res["cause"] = fired[0] if fired else "off_lane"
        res["place"] = ("tollgate" if res["cause"] == "toll_too_fast"
                        else "lane_end" if end.get("lane_end", np.inf) <= LANE_END_ZONE
                        else "junction_turn" if end.get("junction") else "elsewhere")
    elif still_steps >= STANDING_STEPS:
        res["cause"] = "blocked" if blocked else "standing_still"
    else:
        res["cause"] = "moving" if end.get("on_route", True) else "moving_off_route"
    return res


def _wrap_to_pi(angle: np.ndarray) -> np.ndarray:
    """MetaDrive's ``wrap_to_pi`` on arrays (the same arithmetic): into ``(−π, π]``."""
    angle = angle % (2 * np.pi)
    return angle - 2 * np.pi * (angle > np.pi)


class SlotWorker:
    """A MetaDrive env of scenario ``scenario`` with ``n_slots`` agent slots.

    Args:
        scenario: a key of :data:`~.scenarios.SCENARIOS`.
        metadrive_config: extra MetaDrive config (``num_agents`` is set to ``n_slots``).
        sensing_radius: neighbours within this distance [m] are safety features.
        max_neighbors, max_obstacles: ``K`` and ``O`` (nearest first).
        horizon: MetaDrive's ``horizon``: no respawn after it, and each vehicle's step limit.
        action_map: parameters of :class:`~.action_map.ActionMap`.
        observation: ``"features"`` (MetaDrive's lidar off) or ``"lidar"`` (see the module docstring).
        lateral_accel, brake: the route speed limit's parameters (:mod:`.route`) [m/s²].
        driver: ``"qp"`` (the given controls drive) or ``"idm"`` (MetaDrive's ``IDMPolicy``
            drives every vehicle; the controls are ignored).
        right_of_way: stop lines before conflict zones for the vehicles that give way
            (:mod:`.conflicts`), in the route's speed limit.
    """

    def __init__(self, scenario: str, n_slots: int, metadrive_config: dict[str, Any] | None = None,
                 sensing_radius: float = 30.0, max_neighbors: int = 8, max_obstacles: int = 4,
                 horizon: int = 1000, action_map: dict[str, float] | None = None, observation: str = "features",
                 lateral_accel: float = 1.5, brake: float = 3.0, driver: str = "qp", right_of_way: bool = True):
        from .assets import require_assets, require_render_assets

        require_assets()
        extra = metadrive_config or {}
        if extra.get("use_render") or extra.get("image_observation"):
            require_render_assets("MetaDrive's 3D rendering (use_render / image_observation)")
        cfg = {"num_agents": n_slots, "use_render": False, "log_level": 50, "horizon": horizon,
               "force_seed_spawn_manager": True, "num_scenarios": 1_000_000, "start_seed": 0}
        if observation not in OBSERVATIONS:
            raise ValueError(f"unknown observation {observation!r}; choose one of {', '.join(OBSERVATIONS)}")
        if observation == "features":  # MetaDrive's lidar is half of its step: off
            off = {"num_lasers": 0}  # (and its side / lane-line detectors: our road edges stand in)
            cfg["vehicle_config"] = {"lidar": {"num_lasers": 0, "num_others": 0}, "side_detector": off,
                                     "lane_line_detector": off}
        if driver == "idm":
            from metadrive.policy.idm_policy import IDMPolicy

            cfg["agent_policy"] = IDMPolicy
        cfg.update(extra)
        self.observation, self.route_params = observation, (lateral_accel, brake)
        self.right_of_way, self.conflicts = right_of_way, None
        self.scenario, self.n_slots, self.horizon = SCENARIOS[scenario], n_slots, horizon
        self.env = scenario_class(scenario)(cfg)
        self.sensing_radius, self.K, self.O = sensing_radius, max_neighbors, max_obstacles
        self.action_map = ActionMap(**(action_map or {}))
        self.slot_of: dict[str, int] = {}
        self.vehicle_in: list[str | None] = [None] * n_slots
        self.odometer = np.zeros(n_slots)
        self.lane_of: list = [None] * n_slots  # the lane each slot's vehicle drives by (_driven_lane)
        self.spawned_at = np.zeros(n_slots, np.int64)
        self.still_steps = np.zeros(n_slots, np.int64)  # consecutive steps below STANDING_SPEED
        self.blocked = np.zeros(n_slots, bool)  # a standing vehicle right ahead, at the last step
        self.lane_left = np.zeros(n_slots)  # the distance left on the slot's lane [m]
        self.route_of: dict[str, tuple[str, ...]] = {}
        self.over = False
        self.booths = np.zeros((0, 5))
        self.md_obs_dim = 0  # MetaDrive's own observation
        self.obs_dim = 0
        self.speed = np.zeros(n_slots)  # of the last features (the state the next action acts on)
        self._lane_cache: dict[int, tuple[np.ndarray, Any]] = {}  # id(lane) -> (frame, edges or None)
        self._road_codes: dict[tuple[str, str], int] = {}

    # ------------------------------------------------------------------ episode control
    def reset(self, seed: int) -> dict[str, Any]:
        """Start an episode from ``seed`` (spawn places and respawns follow from it)."""
        self.seed = int(seed)
        self.env.seed_respawns(seed)
        obs, info = self.env.reset(seed=int(seed))
        self.slot_of, self.vehicle_in, self.route_of = {}, [None] * self.n_slots, {}
        self.odometer[:] = 0.0
        self.lane_of = [None] * self.n_slots
        self.still_steps[:], self.blocked[:] = 0, False
        self.spawned, self.over = 0, False
        self.env.end_states = {}
        self._lane_cache = {}  # lane objects may be rebuilt with the map
        self.booths = self._booths()
        net = self.env.current_map.road_network
        self.routes = RouteProfiles(net, *self.route_params, closed=closed_lanes(net, self.booths))
        if self.conflicts is None:  # the same map every episode (zones by lane index)
            self.conflicts = ConflictZones(net, self.routes.closed)
        self.conflicts.reset()
        new = self._assign(obs)
        out = self._features(obs, new)
        out.update(reward=np.zeros(self.n_slots), done=np.zeros(self.n_slots, bool), finished=[],
                   episode_over=False, episode_step=0)
        return out

    def raw_step(self, normalized: np.ndarray) -> None:
        """Step MetaDrive with normalized actions ``[N, 2]`` and nothing else (benchmark baseline)."""
        actions = {aid: normalized[s] for aid, s in self.slot_of.items()}
        obs, rew, term, trunc, info = self.env.step(actions)
        if term.get("__all__") or self.env.episode_step >= self.horizon:
            self.reset(self.seed + 1)
        else:
            self._release_done(term, trunc, info)
            self._assign(obs)

    def step(self, controls: np.ndarray) -> dict[str, Any]:
        """Apply QP controls ``[N, 2]`` = ``(tan δ, a)`` (empty slots ignored) for one env step
        (once the episode is over: empty slots, MetaDrive not stepped)."""
        if self.over:
            out = self._features({}, np.zeros(self.n_slots, bool))
            out.update(reward=np.zeros(self.n_slots), done=np.zeros(self.n_slots, bool), finished=[],
                       episode_over=True, episode_step=int(self.env.episode_step),
                       timing={"metadrive_s": 0.0, "worker_s": 0.0})
            return out
        normalized = self.action_map.to_metadrive(controls, self.speed)  # nothing moved since the features
        actions = {aid: normalized[s] for aid, s in self.slot_of.items()}
        start = time.perf_counter()
        obs, rew, term, trunc, info = self.env.step(actions)
        metadrive_s = time.perf_counter() - start
        reward, done = np.zeros(self.n_slots), np.zeros(self.n_slots, bool)
        for aid, s in self.slot_of.items():
            reward[s] = float(rew.get(aid, 0.0))
            self.odometer[s] += float(info.get(aid, {}).get("velocity", 0.0)) * 0.1
        finished = self._release_done(term, trunc, info, done)
        # MetaDrive's own end: every vehicle done (its __all__), respawns stopped at the horizon
        self.over = episode_over = bool(term.get("__all__", False))
        new = self._assign(obs) if not episode_over else np.zeros(self.n_slots, bool)
        self._record_frame()
        out = self._features(obs, new)
        out.update(reward=reward, done=done, finished=finished, episode_over=episode_over,
                   episode_step=int(self.env.episode_step),
                   timing={"metadrive_s": metadrive_s, "worker_s": time.perf_counter() - start})
        return out

    def end_episode(self) -> dict[str, Any]:
        """End the episode now, every slot empty (a worker restarted mid-episode: the env's
        episode is truncated), and return the idle step's result, as after MetaDrive's end."""
        self.slot_of, self.vehicle_in, self.route_of = {}, [None] * self.n_slots, {}
        self.over = True
        return self.step(np.zeros((self.n_slots, 2)))

    def close(self) -> None:
        self.env.close()

    # ------------------------------------------------------------------ top-down video
    def start_recording(self, every: int = 2, max_frames: int = 200, size: int = 400) -> None:
        """Record MetaDrive's top-down view (works in the physics-only mode) every ``every``
        steps, at most ``max_frames`` frames of ``size × size`` pixels, centred on the map."""
        import os

        os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
        pts = self.lane_polylines()
        lo, hi = np.nanmin(pts, 0), np.nanmax(pts, 0)
        scaling = 0.9 * size / max(float((hi - lo).max()), 1.0)
        film = int(max(float((hi - lo).max()), 1.0) * scaling * 1.5) + size
        self._video = {"every": every, "max": max_frames, "frames": [], "kw": dict(
            window=False, screen_size=(size, size), scaling=scaling, film_size=(film, film),
            camera_position=tuple(float(v) for v in (lo + hi) / 2))}
        self._record_frame()

    def _record_frame(self) -> None:
        video = getattr(self, "_video", None)
        if video is None or len(video["frames"]) >= video["max"]:
            return
        if int(self.env.episode_step) % video["every"] == 0:
            video["frames"].append(np.asarray(self.env.render(mode="topdown", **video["kw"]), dtype=np.uint8))

    def recorded_frames(self) -> np.ndarray:
        """``[F, H, W, 3]`` uint8 frames recorded since :meth:`start_recording`."""
        frames = getattr(self, "_video", {"frames": []})["frames"]
        return np.stack(frames) if frames else np.zeros((0, 1, 1, 3), np.uint8)

    def lane_polylines(self, spacing: float = 2.0) -> np.ndarray:
        """``[P, 2]`` both edges of every lane of the map, polylines separated by NaN rows (for plots)."""
        parts = []
        for lanes in (lanes for ends in self.env.current_map.road_network.graph.values() for lanes in ends.values()):
            for lane in lanes:
                s = np.linspace(0.0, lane.length, max(2, int(lane.length / spacing) + 1))
                for side in (-0.5, 0.5):
                    parts.append(np.array([lane.position(x, side * lane.width_at(x)) for x in s], dtype=float))
                    parts.append(np.full((1, 2), np.nan))
        return np.concatenate(parts) if parts else np.zeros((0, 2))

    # ------------------------------------------------------------------ slots
    def _assign(self, obs: dict) -> np.ndarray:
        new = np.zeros(self.n_slots, bool)
        agents = self.env.agents
        for aid in obs:
            if aid in self.slot_of or aid not in agents:
                continue
            free = [s for s, v in enumerate(self.vehicle_in) if v is None]
            if not free:
                raise RuntimeError(f"MetaDrive has more active vehicles than the {self.n_slots} agent slots")
            s = free[0]
            self.slot_of[aid], self.vehicle_in[s] = s, aid
            self.route_of[aid] = tuple(agents[aid].navigation.checkpoints)
            self.odometer[s], self.still_steps[s], self.blocked[s] = 0.0, 0, False
            self.lane_of[s] = None
            self.spawned_at[s] = int(self.env.episode_step)
            self.spawned += 1
            new[s] = True
        return new

    def _record(self, aid: str, info: dict) -> dict[str, Any]:
        """The finished vehicle ``aid``'s record (see the module docstring)."""
        flags = [bool(info.get(f, False)) for f in DONE_FLAGS]
        s = self.slot_of.get(aid, -1)
        end = dict(self.env.end_states.pop(aid, {}))
        lane = end.pop("lane", None)
        if lane is not None:
            net = self.env.current_map.road_network
            lanes = net.graph.get(lane.index[0], {}).get(lane.index[1], [lane])
            marked = self._edges(lane, lanes, end["position"])[2:4]
            route = self.route_of.get(aid, ())
            end["junction"] = not (marked[0] or marked[1])
            end["lane_end"] = self.routes.profile(lane, route)[3] - lane.local_coordinates(end["position"])[0]
            end["on_route"] = any(lane.index[:2] == (route[i], route[i + 1]) for i in range(len(route) - 1))
        x, y = end.get("position", (np.nan, np.nan))
        rec = {"slot": s, "flags": flags, "episode_length": int(info.get("episode_length", 0)),
               "episode_energy": float(info.get("episode_energy", 0.0)),
               "episode_reward": float(info.get("episode_reward", 0.0)),
               "spawned_at": int(self.spawned_at[s]) if s >= 0 else 0, "ended_at": int(self.env.episode_step),
               "x": float(x), "y": float(y)}
        rec.update(outcome(flags, end, int(self.still_steps[s]) if s >= 0 else 0,
                           bool(self.blocked[s]) if s >= 0 else False))
        self.route_of.pop(aid, None)
        return rec

    def _release_done(self, term, trunc, info, done: np.ndarray | None = None) -> list[dict[str, Any]]:
        finished = []
        for aid in list(self.slot_of):
            if term.get(aid, False) or trunc.get(aid, False):
                finished.append(self._record(aid, info.get(aid, {})))
                s = self.slot_of.pop(aid)
                self.vehicle_in[s] = None
                if done is not None:
                    done[s] = True
        return finished

    # ------------------------------------------------------------------ features
    def _booths(self) -> np.ndarray:
        """``[O, 5]`` tollgate booths of the current map: centre, heading, length, width. Read
        from the map's blocks: MetaDrive's engine keeps the booths of earlier resets among its
        objects, detached from the scene (one more set per reset)."""
        rows = []
        for block in self.env.current_map.blocks:
            for obj in getattr(block, "_block_objects", None) or ():
                if type(obj).__name__ == "TollGateBuilding":
                    rows.append([obj.position[0], obj.position[1], obj.heading_theta, obj.BUILDING_LENGTH,
                                 obj.lane_width])
        return np.array(rows, dtype=float).reshape(-1, 5)

    def _scene_vehicles(self):
        """Every vehicle of the scene, with its position, velocity [m/s] and heading [rad]: MetaDrive's
        ``position``, ``velocity`` and ``heading_theta``, read from the scene graph in one pass (the
        same numbers, without three property calls per vehicle), except that a finished vehicle
        frozen in place until MetaDrive removes it stands still (velocity 0)."""
        from metadrive.component.vehicle.base_vehicle import BaseVehicle

        vehicles = [o for o in self.env.engine.get_objects().values() if isinstance(o, BaseVehicle)]
        # a finished vehicle stands frozen (MetaDrive's set_static) until it is removed; its body
        # keeps its last velocity, which would read as a vehicle driving away
        frozen = self.env.agent_manager._dying_objects  # (MetaDrive 0.4.3's, by vehicle name)
        rows = []
        for v in vehicles:
            at, vel = v.origin.getPos(), v.body.get_linear_velocity()
            moving = v.name not in frozen
            rows.append((at[0], at[1], vel[0] * moving, vel[1] * moving, v.origin.getH()))
        state = np.array(rows, dtype=float).reshape(-1, 5)
        # BaseVehicle.heading_theta: the node's heading [deg] wrapped, plus a quarter turn, wrapped
        head = _wrap_to_pi(_wrap_to_pi(state[:, 4] / 180 * math.pi) + np.pi / 2)
        return vehicles, state[:, :2], state[:, 2:4], head

    def _road_code(self, start: str, end: str) -> int:
        """A number for the road ``start → end`` (the observation's road id: a CRC of its name)."""
        code = self._road_codes.get((start, end))
        if code is None:
            code = self._road_codes[(start, end)] = zlib.crc32(f"{start}>{end}".encode()) % 1_000_003
        return code

    def _driven_lane(self, slot: int, lane, position: np.ndarray, route: tuple):
        """The lane slot ``slot``'s vehicle drives by, and ``position`` in its frame
        (``(p, lateral)``, MetaDrive's ``local_coordinates``): MetaDrive's ``vehicle.lane``, except

        - inside a junction (a road without lines of its own) a vehicle keeps the lane it
          entered by. There MetaDrive's lanes overlap (the two U-turns, turns fanning out of one
          lane) and it localises a vehicle off its lane's centre on whichever lane is nearest;
          the frame, the path and the right of way would jump to a lane the vehicle does not
          drive;
        - past the end of its lane (MetaDrive moves a vehicle on up to metres late) it is on
          the next lane of its route: the frame of a circular lane goes on round its circle,
          and a vehicle leaving a right-hand entry curve for a roundabout's ring would steer on
          to the right, out of the ring."""
        held = self.lane_of[slot]
        if held is not None and held.index != lane.index and held.index[:2] == lane.index[:2] and \
                not any(marked_line(t) for t in getattr(lane, "line_types", ()) or ("",)):
            lane = held
        coords = lane.local_coordinates(position)
        if coords[0] > lane.length:
            path = self.routes.path(lane, route)
            if len(path) > 1:
                lane = path[1][0]
                coords = lane.local_coordinates(position)
        self.lane_of[slot] = lane
        return lane, coords

    def _features(self, obs: dict, new: np.ndarray) -> dict[str, Any]:
        N, K, O = self.n_slots, self.K, self.O
        net = self.env.current_map.road_network
        vehicles, pos, vel, head = self._scene_vehicles()
        index_of = {id(v): i for i, v in enumerate(vehicles)}
        md_dim = self.md_obs_dim = len(next(iter(obs.values()))) if obs else self.md_obs_dim
        self.obs_dim = features_dim(md_dim, K, O) if self.observation == "features" else md_dim
        out = {
            "obs": np.zeros((N, md_dim), np.float32), "alive": np.zeros(N, bool), "new": new,
            "x": np.zeros((N, 5)), "lane": np.zeros((N, 4)), "edges": np.zeros((N, 2)),
            "marked": np.zeros((N, 2), bool),
            "position": np.zeros((N, 2)), "heading": np.zeros(N), "speed": np.zeros(N),
            "others": np.zeros((N, K, 6)), "others_mask": np.zeros((N, K), bool),
            "others_beside": np.zeros((N, K), bool),
            "obstacles": np.zeros((N, O, 6)), "obstacles_mask": np.zeros((N, O), bool),
            "clearance_vehicles": np.full(N, np.inf), "clearance_road": np.full(N, np.inf),
            "clearance_obstacles": np.full(N, np.inf), "odometer": self.odometer.copy(),
            "speed_limit": np.full(N, np.inf), "lane_end": np.full(N, np.inf), "lane_escape": np.zeros(N),
            "change_limit": np.full(N, np.inf), "change_limit_slope": np.zeros(N),
            "speed_limit_slope": np.zeros(N), "heading_offset": np.zeros(N), "stop_line": np.full(N, np.inf),
        }
        agents = self.env.agents
        slots = [(s, aid, agents[aid]) for s, aid in enumerate(self.vehicle_in) if aid is not None and aid in agents]
        if not slots:
            if self.observation == "features":
                out["obs"] = np.zeros((N, self.obs_dim), np.float32)
            return out
        idx = np.array([s for s, _, _ in slots])
        self_index = np.array([index_of[id(v)] for _, _, v in slots])
        ego, ego_head = pos[self_index], head[self_index]
        ego_speed = (vel[self_index] * np.stack([np.cos(ego_head), np.sin(ego_head)], -1)).sum(-1)
        frames = np.zeros((len(slots), 8))
        lanes_now, routes, paths = [], [], []  # per vehicle: its lane, route, and path ahead on it
        frenet_rows, lane_rows, edge_rows = [], [], []
        for r, (s, aid, veh) in enumerate(slots):
            where = ego[r]
            route = self.route_of.get(aid, ())
            lane, (p, lat) = self._driven_lane(s, veh.lane, where, route)
            start, end = lane.index[:2]
            lanes = net.graph[start][end] if start in net.graph and end in net.graph[start] else [lane]
            path = self.routes.path(lane, route)
            lanes_now.append(lane)
            routes.append(route)
            paths.append(path)
            frenet_rows.append((p, -lat, ego_head[r] - lane.heading_theta_at(p), lane.length))  # ψ wrapped below
            lane_rows.append((lane.index[2], len(lanes), lane.width, self._road_code(start, end)))
            frames[r], edges = self._lane_geometry(lane, lanes, where, path[1][0] if len(path) > 1 else None, route)
            edge_rows.append(edges)
            if aid in obs:
                out["obs"][s] = obs[aid]
        frenet_rows, edge_rows = np.array(frenet_rows, dtype=float), np.array(edge_rows, dtype=float)
        self.lane_left[idx] = frenet_rows[:, 3] - frenet_rows[:, 0]
        out["x"][idx, :3], out["x"][idx, 3] = frenet_rows[:, :3], ego_speed
        out["lane"][idx] = lane_rows
        out["edges"][idx], out["marked"][idx] = edge_rows[:, :2], edge_rows[:, 2:4] != 0.0
        out["alive"][idx] = True
        out["x"][idx, 2] = frenet.wrap_angle(out["x"][idx, 2])
        out["x"][idx, 4] = frenet.curvature(frames)
        out["position"][idx], out["heading"][idx] = ego, ego_head
        out["speed"][idx] = ego_speed
        self.speed = out["speed"].copy()
        # consecutive standing steps (the right of way's and the timeout causes' count)
        self.still_steps[idx] = np.where(ego_speed < STANDING_SPEED, self.still_steps[idx] + 1, 0)
        x = out["x"][idx]
        limit, slope, out["lane_end"][idx], out["lane_escape"][idx], change, change_slope = self.routes.limits(
            lanes_now, routes, x[:, 0])
        progress = -out["lane_escape"][idx] * x[:, 1] / np.maximum(out["lane"][idx, 2], 1.0)  # d is left-positive
        change, change_slope = self.routes.finish_limits(lanes_now, routes, out["lane_end"][idx],
                                                         out["lane_escape"][idx], progress, change, change_slope)
        # right of way: the keys order the vehicle barriers' right of way too (lower goes first;
        # a vehicle that sees no zone: 10⁶ plus the distance to its lane's end)
        keys, gives_way = np.full(len(idx), np.inf), np.full(len(idx), -1, np.int64)
        if self.right_of_way:
            ids = [aid for _, aid, _ in slots]
            stop, keys = self.conflicts.stop_lines(ids, paths, x[:, 0], x[:, 3], int(self.env.episode_step),
                                                   VEHICLE_LENGTH, self.still_steps[idx])
            row = {aid: r for r, aid in enumerate(ids)}  # who gives way to whom, as rows of idx
            for aid, (_, _, other) in self.conflicts.yields.items():
                gives_way[row[aid]] = row[other]
            # a vehicle that gives way brakes to its stop line (the braking envelope)
            out["stop_line"][idx] = stop
            v_stop, rate = braking_envelope(0.0, stop, STOP_BRAKE)
            stopping = v_stop < limit
            limit, slope = np.where(stopping, v_stop, limit), np.where(stopping, rate, slope)
            stopping = v_stop < change
            change, change_slope = np.where(stopping, v_stop, change), np.where(stopping, rate, change_slope)
        out["speed_limit"][idx], out["speed_limit_slope"][idx] = limit, slope
        out["change_limit"][idx], out["change_limit_slope"][idx] = change, change_slope
        priority = np.where(np.isfinite(keys), keys, 1e6 + self.lane_left[idx])
        # road margin of the body: lateral half-extent of the rotated rectangle, and on a curve the
        # corners' overhang on the side away from its centre
        half = 0.5 * (VEHICLE_WIDTH * np.abs(np.cos(x[:, 2])) + VEHICLE_LENGTH * np.abs(np.sin(x[:, 2])))
        over_lo, over_hi = frenet.corner_overhang(x[:, 4], x[:, 1], VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2)
        road = edge_rows[:, 4:]  # the drivable road's edges (the corridor's, except before the booths)
        out["clearance_road"][idx] = np.minimum(road[:, 1] - x[:, 1] - half - over_hi,
                                                x[:, 1] - road[:, 0] - half - over_lo)
        self._fill_objects(out, "others", "clearance_vehicles", idx, frames, x, ego, ego_head, self_index,
                           pos, vel, head, np.full(len(pos), VEHICLE_LENGTH), np.full(len(pos), VEHICLE_WIDTH),
                           priority, gives_way)
        if len(self.booths):
            b = self.booths
            self._fill_objects(out, "obstacles", "clearance_obstacles", idx, frames, x, ego, ego_head,
                               np.full(len(idx), -1), b[:, :2], np.zeros_like(b[:, :2]), b[:, 2], b[:, 3], b[:, 4],
                               priority, gives_way)
        self._track_blocked(out, idx, x)
        # the planning model's ψ is the course (direction of travel) relative to the lane: the
        # centre of the vehicle moves at the kinematic bicycle's side-slip angle from its body
        # (sin β = l_r κ: ~0.15 rad in a 10 m turn, ~0.3 rad in a 5 m one), and ḋ = v sin ψ holds
        # for the course exactly (the action map was identified on the path's curvature). At rest
        # the course is undefined: the course the vehicle takes when it drives off following its
        # lane stands in (the body turned by the slip β_f of a steady turn along the lane: the
        # steering sets the slip at once, so the body's own heading would mislead the road
        # corridor by β_f in a tight turn), blended into the measured course between
        # COURSE_SPEEDS so that ψ never jumps. The heading limit bounds the body's deviation from
        # the attitude of lane following, body + β_f: its context is ψ − (body + β_f).
        ego_vel = vel[self_index]
        lo, hi = COURSE_SPEEDS
        blend = np.clip((ego_speed - lo) / (hi - lo), 0.0, 1.0)
        course = np.arctan2(ego_vel[:, 1], ego_vel[:, 0])
        follow = self.action_map.follow_slip(x[:, 4] / (1.0 - x[:, 1] * x[:, 4]))
        offset = blend * frenet.wrap_angle(course - ego_head) + (1.0 - blend) * follow
        out["x"][idx, 2] = frenet.wrap_angle(x[:, 2] + offset)
        out["heading_offset"][idx] = offset - follow
        x = out["x"][idx]
        if self.observation == "features":
            state = out["obs"][idx]
            obs = feature_observation(state, x, out["lane"][idx], out["edges"][idx], out["marked"][idx],
                                      out["speed_limit"][idx], out["lane_end"][idx], out["lane_escape"][idx],
                                      out["others"][idx], out["others_mask"][idx], out["obstacles"][idx],
                                      out["obstacles_mask"][idx])
            out["obs"] = np.zeros((N, obs.shape[1]), np.float32)
            out["obs"][idx] = obs
        return out

    def _track_blocked(self, out: dict[str, Any], idx: np.ndarray, x: np.ndarray) -> None:
        """Whether a standing vehicle is right ahead of each standing one in its lane (a timeout
        cause of :func:`outcome`; the standing steps themselves are counted in :meth:`_features`)."""
        standing = out["speed"][idx] < STANDING_SPEED
        y, mask = out["others"][idx], out["others_mask"][idx]
        gap = y[..., 0] - x[:, None, 0] - y[..., 4]
        ahead = mask & (gap > -1.0) & (gap < BLOCKING_GAP) & (np.abs(y[..., 1] - x[:, None, 1]) < BLOCKING_LATERAL)
        still = np.hypot(y[..., 2], y[..., 3]) < STANDING_SPEED
        self.blocked[idx] = standing & (ahead & still).any(-1)

    def _fill_objects(self, out, key, clear_key, idx, frames, x, ego, ego_head, self_index, pos, vel, head, length,
                      width, priority, gives_way):
        """Objects the ego is responsible for into ``out[key]`` (+ mask): within the sensing
        radius and not behind it (an object whose body is wholly behind the ego's, along the
        lane, is the follower's to keep clear of — the rule of the road, and without it a
        queue's leader holds constraints it cannot act on), nearest first, with both bodies'
        half extents along / across the ego's lane (rotated rectangles); and the true
        rectangle clearance to the nearest object, whatever its place, into ``out[clear_key]``
        (:func:`~.frenet.object_features`).

        **Right of way.** Two vehicles on different roads, each ahead of the other in its own
        lane frame (a crossing or merging conflict: in a junction, at a merge), would each hold
        a barrier to the other and could wait for each other for ever. The one with priority
        leaves that barrier to the other while the other is not yet on its path (bodies apart
        across the lane) and can still stop a car length short of it braking at 4 m/s²; never
        on one road, where a lane change would close on the one left out.
        ``priority [n]``: lower goes first (the conflict zones' keys, :mod:`.conflicts`), ties by
        slot; ``gives_way [n]``: the row each ego gives way to at a conflict zone (``−1``: none),
        which the one it gives way to leaves out however near (on another road)."""
        cap, n, M = out[key].shape[1], len(idx), len(pos)
        if M == 0 or cap == 0:
            return
        feats, mask, clearance = np.empty((n, cap, 6)), np.empty((n, cap), np.bool_), np.empty(n)
        beside = np.empty((n, cap), np.bool_)
        f64 = lambda a: np.ascontiguousarray(a, dtype=np.float64)  # noqa: E731
        object_ego = np.full(M, -1, np.int64)
        if (self_index >= 0).any():
            object_ego[self_index] = np.arange(n)
        frenet.object_features(f64(frames), f64(ego), f64(ego_head), f64(x), f64(pos), f64(vel), f64(head),
                               f64(length), f64(width), np.ascontiguousarray(self_index, dtype=np.int64),
                               float(self.sensing_radius), VEHICLE_LENGTH, VEHICLE_WIDTH, NEAREST_CHECKED, feats,
                               mask, clearance, object_ego, f64(out["lane"][idx, 3]), f64(priority), gives_way,
                               beside)
        out[key][idx], out[key + "_mask"][idx], out[clear_key][idx] = feats, mask, clearance
        if key + "_beside" in out:
            out[key + "_beside"][idx] = beside

    def _lane_geometry(self, lane, lanes, position, next_lane=None, route: tuple = ()) -> tuple[np.ndarray, tuple]:
        """``(frame, edges)`` of ``lane`` at ``position`` (:meth:`_edges`), cached per
        (lane, next lane of the route; in the tollgate the route itself) (reset clears it): the
        frame always; the edges where they do not depend on where along the lane the vehicle is
        (parallel straight or concentric circular lanes of the same extent: checked at its start,
        middle and end on first use), else recomputed every time."""
        key = (id(lane), id(next_lane), route if len(self.booths) else ())
        hit = self._lane_cache.get(key)
        if hit is None:
            edges = self._edges(lane, lanes, position, next_lane, route)
            constant = True
            for at in (0.01, 0.5, 0.99):  # (a lane beside may end, or begin, part-way)
                there = self._edges(lane, lanes, lane.position(at * lane.length, 0.0), next_lane, route)
                constant &= (np.allclose(edges[:2], there[:2], rtol=0.0, atol=1e-9) and edges[2:4] == there[2:4]
                             and np.allclose(edges[4:], there[4:], rtol=0.0, atol=1e-9))
            self._lane_cache[key] = (frenet.lane_frame(lane), edges if constant else None)
            return self._lane_cache[key][0], edges
        frame, edges = hit
        return frame, edges if edges is not None else self._edges(lane, lanes, position, next_lane, route)

    def _edges(self, lane, lanes, position, next_lane=None, route: tuple = ()) -> tuple:
        """``(d_lo, d_hi, lo_marked, hi_marked, road_lo, road_hi)``: the right and left edges of
        the vehicle's road corridor around ``lane``, as lateral offsets (left-positive) in
        ``lane``'s frame at the vehicle's position, whether each is a line, and the drivable
        road's own edges (the same, except before the tollgate's booths, where the corridor
        leaves out the lanes into booths: the true road clearance is measured to the road's).
        The corridor runs from ``lane`` outwards across broken lines, up to the first
        continuous line or road edge (crossing either is out of road for MetaDrive; the
        tollgate's booth lanes are walled in by them). A side without a line of its own
        (junction and roundabout lanes: the nearby lines belong to other roads) is reported as
        unmarked and ends at the group's outermost lane edge, except before the tollgate's
        booths (:meth:`_booth_edge`). A lane beside that ends within
        :data:`~.route.CHANGE_ROOM` ahead counts in proportion to the length it has left (its
        part of the road narrows to nothing at its end, so a vehicle straddling into it is
        brought back in time: the road edge past an acceleration lane is a continuous line),
        and one that has not begun yet does not count. A lane beside *ends* where it is a dead
        end, or where the road ends and ``next_lane`` (the ego's next lane on its route) has no
        lane on that side: the bottleneck's lanes that curve into the neck are roads of their
        own, and a vehicle that changed into one just before the road's end stood across the
        neck's edge."""
        if next_lane is not None:  # the ego's next lane: its index and how many lanes its road has
            start, end, k = next_lane.index
            n = len(self.env.current_map.road_network.graph.get(start, {}).get(end, ()))

        def continues(side):  # whether the ego's next lane has a lane beside it on that side (lane 0: leftmost)
            return next_lane is None or (k > 0 if side > 0 else k < n - 1)

        def line(other, side):  # side +1 left line, −1 right line
            return str(other.line_types[0 if side > 0 else 1]) if getattr(other, "line_types", None) else ""

        def offset(other, side):
            kind = line(other, side)
            marked = marked_line(kind)
            long_o, _ = other.local_coordinates(position)
            point = other.position(long_o, -side * other.width_at(long_o) / 2)  # MetaDrive lateral: right-positive
            return -lane.local_coordinates(point)[1], marked

        def ahead(other, side):  # how far the lane goes on past the vehicle (−inf: it has not begun here)
            long_o, _ = other.local_coordinates(position)
            if long_o < -CONTINUATION_GAP:
                return -np.inf
            return other.length - long_o if other.index in self.routes.dead_ends or not continues(side) else np.inf

        def edge(side):  # (corridor edge, marked, the road's edge)
            k = next((i for i, other in enumerate(lanes) if other is lane), 0)
            step = -1 if side > 0 else 1  # lane 0 is the leftmost
            if all("BROKEN" in line(lanes[j], side) or not offset(lanes[j], side)[1] for j in range(len(lanes))):
                road, marked = offset(lanes[0 if side > 0 else len(lanes) - 1], side)  # no line: the group's edge
                if len(self.booths):  # the corridor's edge, the road's own line flag and edge
                    return self._booth_edge(lane, lanes, k, side, route, offset)[0], marked, road
                return road, marked, road
            while 0 <= k + step < len(lanes) and "BROKEN" in line(lanes[k], side):
                room = ahead(lanes[k + step], side)
                if room < CHANGE_ROOM:  # a lane beside that ends (or has not begun): its part drops out
                    inner, (outer, marked) = offset(lanes[k], side)[0], offset(lanes[k + step], side)
                    at = inner + (outer - inner) * float(np.clip(room / CHANGE_ROOM, 0.0, 1.0))
                    return at, marked, at
                k += step
            at, marked = offset(lanes[k], side)
            return at, marked, at

        (lo, lo_marked, road_lo), (hi, hi_marked, road_hi) = edge(-1), edge(+1)
        return lo, hi, lo_marked, hi_marked, road_lo, road_hi

    def _booth_edge(self, lane, lanes, k, side, route, offset) -> tuple[float, bool]:
        """The edge on ``side`` (+1 left) of the unmarked lanes before the tollgate's booths
        (``lanes``, the ego's ``lanes[k]``): the group's lanes outwards up to the first one
        that leads into a booth (its path on ``route`` ends), which is not part of the road
        for a vehicle beside it. A vehicle that swerved into that lane round a slower one
        reached the booth off its own lane's centre, crooked, where the booth's barrier and the
        heading limit held it for good (no control moves a car sideways without moving it on).
        A vehicle whose own lane leads into a booth keeps to its lane on the side away from its
        escape (:meth:`.RouteProfiles.escape`, −1 left): it may leave the lane only towards
        the lane that goes on."""
        step = -1 if side > 0 else 1  # lane 0 is the leftmost
        if math.isfinite(self.routes.profile(lane, route)[3]) and -self.routes.escape(lane, route) != side:
            return offset(lane, side)
        while 0 <= k + step < len(lanes) and not math.isfinite(self.routes.profile(lanes[k + step], route)[3]):
            k += step
        return offset(lanes[k], side)
