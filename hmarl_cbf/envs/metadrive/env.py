"""The MetaDrive driving suite behind the project's batched multi-agent interface.

``MetaDriveEnv`` holds ``num_envs`` MetaDrive envs (one worker process each, see
:mod:`.pool`) with ``n_agents`` fixed slots per env. Tensors are ``[B, N, ...]``;
``alive [B, N]`` masks empty slots and ``respawned [B, N]`` flags slots whose vehicle
changed on the last step (their skills restart). The agent state for the safety layer is the
Frenet state ``x = (p, d, ψ, v, κ)`` of the Frenet kinematic bicycle (paper eq.
``VehicleDynamics``); controls are ``u = (tan δ, a)``, mapped to MetaDrive's normalized action
by :class:`~.action_map.ActionMap`.

The workers are started with ``multiprocessing``'s ``spawn`` method: a script that builds a
MetaDrive env must guard its top level with ``if __name__ == "__main__":``.

Episodes end as MetaDrive's MARL envs end them (see :mod:`.worker`): no respawn after
``max_steps`` (MetaDrive's ``horizon``), then the episode runs until every vehicle has finished;
``episode_limit`` bounds a rollout's loop (MetaDrive's own hard end, ``5 × horizon``).

Safety (paper eqs. ``road_boundary``, ``CBF_Constraint``): a super-elliptic distance HOCBF to
every vehicle within ``sensing_radius`` (its longitudinal radius grows with the ego speed),
the same to tollgate booths, the road boundary ``d_lo ≤ d ≤ d_hi`` (drivable road edges,
HOCBF of relative degree 2), and the route's speed limit ``v ≤ v_lim`` (curves ahead and the
end of an ending lane within braking distance, :mod:`.route`; relative degree 1). CLFs: speed
(eq. ``vclf``) and heading towards the target lane's centre (eq. ``vpsi``).
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch

from ...names import did_you_mean
from ...safety import (
    FrenetBicycle,
    SafetyInputs,
    SafetyLayer,
    frenet_ellipse_distance,
    frenet_heading_limit,
    frenet_path_corridor,
    lateral_heading_tracking,
    speed_limit,
    state_tracking,
    superellipse_axes,
)
from ...skills.driving import VIEWS as SKILL_VIEWS
from ..base import BatchedMultiAgentEnv, EnvArgumentError, StepResult, build_config
from .action_map import ActionMap
from .frenet import corner_overhang
from .observation import OBSERVATIONS
from .pool import WorkerDied
from .route import CHANGE_ROOM, STOP_MARGIN, braking_envelope
from .scenarios import SCENARIOS
from .worker import VEHICLE_LENGTH, VEHICLE_WIDTH

#: The true clearances every rollout measures (barrier families of the driving suite).
CLEARANCES = ("vehicles", "obstacles", "road")
#: What steps the envs (``backend``): worker processes here, or Ray actors.
BACKENDS = ("local", "ray")
#: The worker methods whose arrays come back through the backend's shared arrays.
SHARED_METHODS = ("reset", "step", "end_episode")
#: Heading CLF: desired heading ``ψ_max tanh(k (d_T − d) / ψ_max)`` (gain ``k`` [rad/m], ``ψ_max`` [rad]).
HEADING_GAIN, HEADING_MAX = 0.3, 0.15
#: The heading CLF's gain falls with speed, ``k = min(HEADING_GAIN, 1 / (LATERAL_TIME · v))``: near its
#: target lane a vehicle closes in with a time constant of no less than LATERAL_TIME [s]. With a constant
#: gain the desired heading fell faster at speed than the steering bound turns the vehicle (at 12 m/s,
#: 0.36 rad/s against 0.25): a lane change overshot its lane into the next line.
LATERAL_TIME = 1.0 / (HEADING_GAIN * 5.0)
#: The heading CLF's scale ``σ`` [rad] (the heading error that counts as one): in lane keeping, and
#: while a vehicle changes lanes. In a lane change the looser one left the heading error to the
#: cheap slack (ψ ≈ 0.06 rad of the desired 0.15): ramp vehicles that began their change 20 m
#: before the acceleration lane's end stood there a third of the way across, for good. In lane
#: keeping the tighter one holds a vehicle on the outer U-turn's centre, where the body's corner
#: crosses the exit's edge line (out of road 0.19 at the intersection, traced).
HEADING_SCALE, LANE_CHANGE_HEADING_SCALE = 1.0, 0.3

#: The vehicle barrier's super-ellipse power and corner fit (:func:`~hmarl_cbf.safety.frenet_ellipse_distance`).
VEHICLE_BARRIER_POWER, VEHICLE_ACROSS_SHARE = 4, 0.5
#: The booth barrier's power and corner fit: a vehicle passes a booth alongside, 0.8 m from it
#: in an open booth lane (booths stand in every other lane, 3.5 m apart), so the safe set hugs
#: the booth's sides across the lane (``C = 1.03 c + m_d``; the symmetric q = 4 fit, ``1.19 c +
#: m_d`` ≈ 3.7 m, reached past the open lane's centre and held every vehicle at the booths' entrance).
BOOTH_BARRIER_POWER, BOOTH_ACROSS_SHARE = 8, 0.8


def heading_clf_gain(speed):
    """``[...]`` the heading CLF's gain ``k`` [rad/m] at ``speed`` [m/s] (numpy or torch)."""
    if isinstance(speed, torch.Tensor):
        return (1.0 / (LATERAL_TIME * speed.clamp(min=1e-3))).clamp(max=HEADING_GAIN)
    return np.minimum(HEADING_GAIN, 1.0 / (LATERAL_TIME * np.maximum(speed, 1e-3)))


def episode_seeds(seed: int, envs: list[int]) -> list[int]:
    """MetaDrive's episode seeds of envs ``envs`` reset with ``seed``: env ``k``'s follows from
    ``seed + k`` alone, so env ``k`` of a batch reset with ``seed`` plays the episode a single env
    reset with ``seed + k`` plays, however the episodes are batched."""
    return [int(torch.randint(0, 999_999, (1,), generator=torch.Generator().manual_seed(int(seed) + k)))
            for k in envs]


def body_extent(heading: float) -> float:
    """Half the vehicle body's extent across its lane at relative heading ``heading`` [m]:
    ``½ (W cos ψ + L |sin ψ|)`` (increasing in ``|ψ|`` up to ``atan(L / W)`` ≈ 68°)."""
    return 0.5 * (VEHICLE_WIDTH * abs(math.cos(heading)) + VEHICLE_LENGTH * abs(math.sin(heading)))


@dataclass
class MetaDriveEnvConfig:
    """Arguments of every ``metadrive-*`` env (``--env-arg key=value``).

    Attributes:
        n_agents: agent slots per env, MetaDrive's ``num_agents`` (default: the paper's count).
        lane_width: lane width [m] (MetaDrive's ``map_config.lane_width``; the paper's
            generalization study varies it).
        max_steps: MetaDrive's ``horizon`` [env steps of 0.1 s]: no vehicle respawns after it,
            and each vehicle's own step limit (a timeout); the episode goes on until every
            vehicle has finished.
        observation: ``"features"`` (our Frenet features over MetaDrive's ego and navigation
            state, MetaDrive's lidar off: about twice the env steps per second) or ``"lidar"``
            (MetaDrive's ``LidarStateObservation``, as CoPO's baselines use).
        driver: ``"qp"`` (the safety layer's controls drive) or ``"idm"`` (MetaDrive's
            ``IDMPolicy`` drives every vehicle and the controls are ignored: the rule-based
            reference, ``--policy metadrive-idm``).
        processes: run each env in its own worker process (``False``: in this process; needs
            ``num_envs = 1``, and only one such env may exist per process — MetaDrive's engine
            is a singleton).
        backend: what steps the envs: ``"local"`` (worker processes on this machine,
            :mod:`.pool`) or ``"ray"`` (one Ray actor each, on this machine or a cluster:
            :mod:`.ray_pool`; the optional ``ray`` extra). Both give the same numbers.
        ray_address: with ``backend=ray``, the Ray cluster to join (``auto``: the one this
            machine belongs to); empty: a local Ray with this machine's cores.
        restart_workers: a worker that dies is replaced, re-seeded, and its env's episode
            truncated (training sets it: the run goes on; :attr:`MetaDriveEnv.worker_restarts`
            counts them). ``False``: a dead worker is an error (rollouts and evaluations, whose
            numbers a truncated episode would change).
        sensing_radius: other vehicles / booths within this distance are safety features [m].
        max_neighbors, max_obstacles: how many of them (nearest first).
        headway: time headway ``τ`` [s] of the speed-dependent safety radius.
        longitudinal_margin, lateral_margin: extra clearance of the vehicle barrier [m].
        road_margin: extra clearance of the body to the road edges [m].
        heading_limit: the most the heading may differ from the lane's [rad] (a barrier); the
            road corridor keeps room for the body's extent at this heading.
        cbf_gain: class-K gain of the vehicle/booth barriers [1/s]; ``road_gain`` of the road
            corridor, a second-order barrier along the path [1/m] (see
            :func:`~hmarl_cbf.safety.frenet_path_corridor`).
        heading_gain: class-K gain of the heading limit, per metre travelled [1/m] (see
            :func:`~hmarl_cbf.safety.frenet_heading_limit`).
        lateral_accel: the lateral acceleration the route's speed limit allows in curves [m/s²].
        route_brake: the deceleration it plans before curves and lane ends [m/s²].
        speed_gain: class-K gain of the speed-limit barrier [1/s].
        right_of_way: vehicles give way at conflict zones (junction crossings, merges, a
            roundabout's entries): the one that goes first by a fixed order, the others brake
            to a stop line before the zone through the speed limit (:mod:`.conflicts`);
            ``False``: the vehicle barriers alone decide.
        relax_by_value: the safety layer's relaxation of an infeasible QP softens each vehicle /
            booth row in proportion to ``1 + b`` (:class:`~hmarl_cbf.safety.SafetyLayer`);
            ``False`` (default): one shared slack for all of them.
        torch_threads: torch threads of this (the main) process while the env exists; the
            workers use the other cores, and the per-step tensors are tiny (``0``: leave as is).
        metadrive: extra MetaDrive config entries (advanced; passed through unchecked; 3D
            rendering needs the real assets).
        constraint_dropout: the paper's "random constraint dropout" ablation: each vehicle's
            road-boundary rows are left out of its QP with this probability, per vehicle and
            step (0: never).
    """

    n_agents: int = 0
    lane_width: float = 3.5
    max_steps: int = 1000
    observation: str = "features"
    driver: str = "qp"
    processes: bool = True
    backend: str = "local"
    ray_address: str = ""
    restart_workers: bool = False
    sensing_radius: float = 30.0
    max_neighbors: int = 6
    max_obstacles: int = 2
    headway: float = 0.6
    longitudinal_margin: float = 0.5
    lateral_margin: float = 0.3
    road_margin: float = 0.25
    heading_limit: float = 0.2
    cbf_gain: float = 2.0
    road_gain: float = 0.5
    heading_gain: float = 1.0
    lateral_accel: float = 1.5
    route_brake: float = 3.0
    speed_gain: float = 2.0
    right_of_way: bool = True
    relax_by_value: bool = False
    torch_threads: int = 1
    metadrive: dict[str, Any] = field(default_factory=dict)
    constraint_dropout: float = 0.0

    def validate(self) -> None:
        if not 0.0 <= self.constraint_dropout < 1.0:
            raise EnvArgumentError(f"constraint_dropout must lie in [0, 1), got {self.constraint_dropout}")
        if self.n_agents < 0:
            raise EnvArgumentError(f"n_agents must be >= 1, got {self.n_agents}")
        if not 2.0 <= self.lane_width <= 6.0:
            raise EnvArgumentError(f"lane_width must be in [2, 6] m, got {self.lane_width}")
        if self.max_steps < 1:
            raise EnvArgumentError(f"max_steps must be >= 1, got {self.max_steps}")
        if self.observation not in OBSERVATIONS:
            raise EnvArgumentError(f"unknown observation {self.observation!r}; choose one of {', '.join(OBSERVATIONS)}")
        if self.backend not in BACKENDS:
            raise EnvArgumentError(f"unknown backend {self.backend!r}{did_you_mean(self.backend, BACKENDS)}; "
                                   f"choose one of {', '.join(BACKENDS)}")
        if self.backend == "ray" and not self.processes:
            raise EnvArgumentError("backend=ray runs every env in a Ray actor; processes=false (this process) "
                                   "needs backend=local")
        if self.driver not in ("qp", "idm"):
            raise EnvArgumentError(f"unknown driver {self.driver!r}; choose qp or idm")
        if not HEADING_MAX < self.heading_limit < 1.0:
            raise EnvArgumentError(f"heading_limit must be in ({HEADING_MAX}, 1) rad (above the heading CLF's "
                                   f"{HEADING_MAX}), got {self.heading_limit}")
        if self.lateral_accel <= 0 or self.route_brake <= 0:
            raise EnvArgumentError("lateral_accel and route_brake must be > 0 m/s²")
        if self.max_neighbors < 1:
            raise EnvArgumentError(f"max_neighbors must be >= 1, got {self.max_neighbors}")


class MetaDriveEnv(BatchedMultiAgentEnv):
    """A batch of MetaDrive multi-agent envs of one scenario (see the module docstring)."""

    scenario: str = ""
    dynamics_name = "frenet_bicycle"
    action_dim = 2
    cost_names = CLEARANCES
    boundary_families = ("road",)

    def __init__(self, num_envs: int = 1, device="cpu", seed: int = 0, dtype=torch.float32, **kwargs):
        super().__init__(num_envs, device, dtype)
        self.name = f"metadrive-{self.scenario}"
        self.cfg = c = build_config(MetaDriveEnvConfig, kwargs, self.name)
        self.n_agents = c.n_agents or SCENARIOS[self.scenario].paper_agents
        self.max_steps = c.max_steps
        self.action_map = ActionMap()
        self.model = FrenetBicycle(wheelbase=self.action_map.wheelbase, max_steer=self.action_map.max_steer,
                                   max_accel=self.action_map.accel_gain, max_brake=self.action_map.max_brake)
        md = {"map_config": {"lane_width": c.lane_width}, **c.metadrive}
        worker_kwargs = dict(scenario=self.scenario, n_slots=self.n_agents, metadrive_config=md,
                             sensing_radius=c.sensing_radius, max_neighbors=c.max_neighbors,
                             max_obstacles=c.max_obstacles, horizon=c.max_steps,
                             action_map=vars(self.action_map), observation=c.observation,
                             lateral_accel=c.lateral_accel, brake=c.route_brake, driver=c.driver,
                             right_of_way=c.right_of_way)
        if c.torch_threads > 0:
            torch.set_num_threads(c.torch_threads)
        float_dtype = {torch.float32: "<f4", torch.float64: "<f8"}[dtype]
        if c.backend == "ray":
            from .ray_pool import RayWorkerPool

            self.pool = RayWorkerPool([worker_kwargs] * num_envs, shared=SHARED_METHODS,
                                      shared_float_dtype=float_dtype, address=c.ray_address)
        else:
            from .pool import WorkerPool

            self.pool = WorkerPool([worker_kwargs] * num_envs, processes=c.processes, shared=SHARED_METHODS,
                                   shared_float_dtype=float_dtype)
        self.worker_restarts = 0  # workers replaced after they died (restart_workers)
        self.seed(seed)
        self._episode_seeds = [seed * 1000 + k for k in range(num_envs)]
        self._data: list[dict[str, Any]] = [{}] * num_envs
        self.reset(seed=seed)
        self.obs_dim = self._t["obs"].shape[-1]
        self.global_state_dim = 6 * self.n_agents

    @property
    def episode_limit(self) -> int:
        return 5 * self.max_steps + 1  # MetaDrive force-ends an episode past 5 × horizon

    # ------------------------------------------------------------------ episode control
    def reset(self, seed: int | None = None, env_mask: torch.Tensor | None = None) -> torch.Tensor:
        which = list(range(self.num_envs)) if env_mask is None else torch.nonzero(env_mask).flatten().tolist()
        if seed is not None:
            self.seed(seed)
            seeds = episode_seeds(seed, which)
            torch.randint(0, 999_999, (len(which),), generator=self.generator)  # later resets go on from here
        else:
            seeds = [int(torch.randint(0, 999_999, (1,), generator=self.generator)) for _ in which]
        for k, data in zip(which, self.pool.call("reset", [(s,) for s in seeds], which), strict=True):
            self._data[k] = data
            self._episode_seeds[k] = seeds[which.index(k)]
        self._stack()
        self._respawned = self._t["new"].clone()
        self.finished: list[list[dict[str, Any]]] = [[] for _ in range(self.num_envs)]
        return self.observation()

    def step(self, action: torch.Tensor) -> StepResult:
        u = self.check_action_array(action)
        try:
            results = self.pool.call("step", [(u[k],) for k in range(self.num_envs)])
        except WorkerDied as err:
            if not self.cfg.restart_workers:
                raise
            results = err.results
            for k in err.which:
                results[k] = self._restart_worker(k)
        self._data = results
        self._stack()
        self._respawned = self._t["new"]
        self.finished = [r["finished"] for r in results]
        agent_reward = self._t["reward"]
        done = torch.tensor([r["episode_over"] for r in results], device=self.device)
        return StepResult(self.observation(), agent_reward.sum(-1), self.cost(), done, done.clone(),
                          info={"agent_reward": agent_reward, "agent_done": self._t["done"],
                                "finished": self.finished})

    def _restart_worker(self, k: int) -> dict[str, Any]:
        """Replace env ``k``'s dead worker, re-seeded (from the env's generator), and truncate
        its episode: its step's result is the idle one of an episode that is over (the vehicles
        it had are gone unreported). Counted in :attr:`worker_restarts`, logged."""
        self.pool.restart(k)
        seed = int(torch.randint(0, 999_999, (1,), generator=self.generator))
        self.pool.call("reset", [(seed,)], [k])
        self._episode_seeds[k] = seed
        self.worker_restarts += 1
        logging.getLogger(__name__).warning("%s: the worker of env %d died; restarted (seed %d), its episode truncated",
                                            self.name, k, seed)
        return self.pool.call("end_episode", which=[k])[0]

    def close(self) -> None:
        self.pool.close()

    def start_recording(self, every: int = 2, max_frames: int = 200, size: int = 400) -> None:
        """Record env 0's episode with MetaDrive's top-down renderer (see :meth:`recorded_frames`)."""
        self.pool.call("start_recording", [(every, max_frames, size)], which=[0])

    def recorded_frames(self) -> np.ndarray:
        """``[F, H, W, 3]`` uint8 top-down frames of env 0 since :meth:`start_recording`."""
        return self.pool.call("recorded_frames", which=[0])[0]

    def agent_rewards(self, u: torch.Tensor) -> None:
        """MetaDrive's per-vehicle rewards only exist after the step: see ``StepResult.info["agent_reward"]``."""
        return None

    def intrinsic_pre(self) -> None:
        return None

    def intrinsic_reward(self, u: torch.Tensor, target: torch.Tensor, pre, rc) -> torch.Tensor:
        """``[B, N]`` low-level reward of the paper's appendix, on the post-step state (see
        :class:`~hmarl_cbf.config.RewardConfig`): control effort, speed and heading tracking
        (the heading CLF's desired heading), lane centring."""
        x = self.states
        v_des = target[..., 0]
        d_t = self.lateral_target(target[..., 1])
        psi_des = HEADING_MAX * torch.tanh(heading_clf_gain(x[..., 3]) * (d_t - x[..., 1]) / HEADING_MAX)
        return (-rc.c1 * u.pow(2).sum(-1) - rc.c2 * ((x[..., 3] - v_des) / v_des.clamp(min=1.0)) ** 2
                - rc.c3 * ((x[..., 2] - psi_des) / torch.pi) ** 2 - rc.c4 * x[..., 1] ** 2)

    def group_members(self, group_size: int) -> torch.Tensor:
        """``[B, N, N]`` grouping by the angle of each vehicle around the map centre."""
        from ...rollout.collector import spatial_groups

        p = self.positions()
        centre = torch.where(self.alive.unsqueeze(-1), p, torch.nan).nanmean(1, keepdim=True).nan_to_num(0.0)
        return spatial_groups(p - centre, 0.0, group_size)

    def make_recorder(self):
        from ...metrics import DrivingRecorder

        return DrivingRecorder(self)

    def trajectory_frame(self) -> dict[str, torch.Tensor]:
        return {"positions": self.positions().clone(), "headings": self.headings().clone(), "alive": self.alive.clone()}

    def trajectory_static(self) -> dict[str, Any]:
        lanes = self.pool.call("lane_polylines", which=[0])[0]
        return {"lane_polylines": lanes, "vehicle_length": VEHICLE_LENGTH, "vehicle_width": VEHICLE_WIDTH}

    def _stack(self) -> None:
        """The workers' arrays (``[B, ...]``, floats already in ``self.dtype``) as tensors."""
        self._np = self.pool.arrays()
        self._t = _Tensors(self._np, self.device)
        self.states = self._t["x"]

    # ------------------------------------------------------------------ views
    @property
    def alive(self) -> torch.Tensor:
        return self._t["alive"]

    def observation(self) -> torch.Tensor:
        if not np.isfinite(self._np["obs"]).all():
            raise ValueError(f"{self.name}: MetaDrive returned a non-finite observation")
        return self._t["obs"]

    def global_state(self) -> torch.Tensor:
        """Per slot ``[x/100, y/100, cos θ, sin θ, v/20, alive]``."""
        p, th = self._t["position"] / 100.0, self._t["heading"]
        s = torch.stack([p[..., 0], p[..., 1], torch.cos(th), torch.sin(th), self._t["speed"] / 20.0,
                         self.alive.to(self.dtype)], -1)
        return (s * self.alive.unsqueeze(-1)).flatten(1)

    def speed(self) -> torch.Tensor:
        """``[B, N]`` forward speed [m/s]."""
        return self._t["speed"]

    def lane_index(self) -> torch.Tensor:
        """``[B, N]`` long: the current lane's index on its road (0 = leftmost)."""
        return self._t["lane_index"]

    def lane_count(self) -> torch.Tensor:
        return self._t["lane_count"]

    def lane_width(self) -> torch.Tensor:
        return self._t["lane"][..., 2]

    def on_marked_road(self) -> torch.Tensor:
        """``[B, N]`` bool: both sides of the current road are marked (not inside a junction)."""
        return self._t["on_marked_road"]

    def lane_escape(self) -> torch.Tensor:
        """``[B, N]`` where to change lanes out of a lane whose path ends: ``−1`` left, ``+1``
        right, ``0`` nowhere (the path goes on), see :meth:`~.route.RouteProfiles.escape`."""
        return self._t["lane_escape"]

    def lane_change_room(self) -> torch.Tensor:
        """``[B, N, 2]`` bool: the drivable road goes on for a whole lane to the (left, right) of
        the current lane (no continuous line or road edge on that side)."""
        return self._t["lane_change_room"]

    def odometer(self) -> torch.Tensor:
        """``[B, N]`` distance driven by the slot's vehicle since it spawned [m]."""
        return self._t["odometer"]

    def skill_arrays(self) -> dict[str, np.ndarray]:
        """The driving skills' views (:func:`~hmarl_cbf.skills.driving.skill_views`) as the
        workers' numpy arrays, no tensors made (computed once a step)."""
        out = self._t.arrays
        if not out:
            a = self._np
            out.update({name: _DERIVED[name](a) if name in _DERIVED else a[name] for name in SKILL_VIEWS})
            out["alive"], out["d"] = a["alive"], a["x"][..., 1]
        return out

    def positions(self) -> torch.Tensor:
        return self._t["position"]

    def headings(self) -> torch.Tensor:
        return self._t["heading"]

    def clearances(self) -> dict[str, torch.Tensor]:
        """True clearances ``[B, N]`` [m] from the simulator's geometry (``+inf``: nothing near / empty slot)."""
        return {k: torch.from_numpy(v).to(self.device) for k, v in self._clearances_np().items()}

    def _clearances_np(self) -> dict[str, np.ndarray]:
        alive = self._np["alive"]
        return {k: np.where(alive, self._np[f"clearance_{k}"], np.inf).astype(self._np["x"].dtype) for k in CLEARANCES}

    def cost(self) -> torch.Tensor:
        """``[B, N, 3]`` unsafe iff ``≥ 0``: minus the clearances."""
        c = self._clearances_np()
        return torch.from_numpy(-np.stack([c[k] for k in CLEARANCES], -1)).to(self.device)

    # ------------------------------------------------------------------ safety
    def action_box(self) -> tuple[np.ndarray, np.ndarray]:
        """``(tan δ, a)`` within the steering range at rest and ``[−max_brake, accel_gain]`` m/s²."""
        am = self.action_map
        return (np.array([-am.steer_limit(0.0), -am.max_brake]), np.array([am.steer_limit(0.0), am.accel_gain]))

    def control_bounds(self) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, N, 2]`` bounds of ``(tan δ, a)``: steering within the kinematic regime (see
        :meth:`~.action_map.ActionMap.steer_limit`), no throttle at the speed cap."""
        lb, ub = self._control_bounds_np()
        return torch.from_numpy(lb).to(self.device), torch.from_numpy(ub).to(self.device)

    def _control_bounds_np(self) -> tuple[np.ndarray, np.ndarray]:
        am, speed = self.action_map, self._np["speed"]
        w = am.steer_limit(speed)
        lb = np.stack([-w, np.full_like(speed, -am.max_brake)], -1)
        ub = np.stack([w, am.accel_limit(speed).astype(speed.dtype)], -1)
        return lb, ub

    def make_safety_layer(self, **kwargs) -> SafetyLayer:
        c = self.cfg
        barriers = [  # the features hold both bodies' extents and the headway term (see safety_inputs)
            frenet_ellipse_distance("vehicles", c.longitudinal_margin, c.lateral_margin, VEHICLE_BARRIER_POWER,
                                    VEHICLE_ACROSS_SHARE, alpha_default=c.cbf_gain),
            frenet_ellipse_distance("obstacles", c.longitudinal_margin, c.lateral_margin, BOOTH_BARRIER_POWER,
                                    BOOTH_ACROSS_SHARE, alpha_default=c.cbf_gain),
            # the road and the route's speed limit stay hard when an infeasible QP is relaxed
            frenet_path_corridor("road", alpha_default=c.road_gain, relaxable=False),
            speed_limit("speed_limit", alpha_default=c.speed_gain, relaxable=False),
            frenet_heading_limit("heading_limit", c.heading_limit, alpha_default=c.heading_gain, relaxable=False),
        ]
        clfs = [state_tracking("speed", (3,), rate_default=3.0, slack_weight_default=8.0),
                lateral_heading_tracking("heading", HEADING_GAIN, HEADING_MAX, gain_in_target=True,
                                         scale_in_target=True, rate_default=2.0, slack_weight_default=8.0)]
        # 2 controls + 2 CLF slacks: where the torch methods solve (off the CPU), four two-variable
        # QPs per vehicle beat one four-variable QP; the CPU's compiled solver ignores the flag
        kwargs.setdefault("eliminate_slacks", True)
        kwargs.setdefault("relax_by_value", c.relax_by_value)
        return SafetyLayer(self.model, barriers, clfs, **kwargs)

    def make_skills(self, config=None):
        from ...skills import driving_skills

        return driving_skills(config)

    def lateral_target(self, target_lane: torch.Tensor) -> torch.Tensor:
        """``[B, N]`` lateral offset [m] (left-positive, current lane frame) of the centre of lane
        ``target_lane`` of the current road (clipped to the road's lanes); a negative index
        (:data:`~hmarl_cbf.skills.driving.KEEP_LANE`) is the lane the vehicle is in (offset 0)."""
        offset = self._lateral_offset(target_lane.detach().cpu().numpy())
        return torch.from_numpy(offset).to(self.device)

    def _lateral_offset(self, target_lane: np.ndarray) -> np.ndarray:
        """:meth:`lateral_target` on the workers' arrays (numpy ``[B, N]``)."""
        a = self._np
        index, count = _DERIVED["lane_index"](a), _DERIVED["lane_count"](a)
        tgt = np.minimum(np.maximum(np.rint(target_lane), 0), np.maximum(count - 1, 0))
        tgt = np.where(target_lane < 0, index, tgt)
        return ((index - tgt) * a["lane"][..., 2]).astype(a["x"].dtype)

    def _change_limits(self, changing: np.ndarray, blocked: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(v_lim, dv_lim/dp)`` ``[B, N]``: the route's speed limit, where each vehicle may drive.

        One that keeps an ending lane stops :data:`~.route.CHANGE_ROOM` before its end; one that
        changes lanes towards the side it escapes to (``changing [B, N]``) may drive on to the
        end, unless a vehicle is alongside on that side (``blocked [B, N, K]``): then the change
        cannot go on, and it stops where the room to finish it from a standstill is left (the
        change room in proportion to the lateral distance still to go). Without that, a vehicle
        that began its change and was held halfway drove on to the lane's end, and stood there
        across two lanes for good (it cannot move sideways without moving on)."""
        a = self._np
        limit = np.where(changing, a["change_limit"], a["speed_limit"])
        slope = np.where(changing, a["change_limit_slope"], a["speed_limit_slope"])
        held = changing & blocked.any(-1)
        if held.any():
            width = np.maximum(a["lane"][..., 2], 1.0)
            to_go = width + a["lane_escape"] * a["x"][..., 1]  # to the next lane's centre (d is left-positive)
            room = CHANGE_ROOM * np.clip(to_go / width, 0.0, 1.0)
            early, rate = braking_envelope(0.0, a["lane_end"] - STOP_MARGIN - room, self.cfg.route_brake)
            lower = held & (early < limit)
            limit, slope = np.where(lower, early, limit), np.where(lower, rate, slope)
        return limit, slope

    def safety_inputs(self, targets: dict[str, torch.Tensor] | None = None) -> SafetyInputs:
        """Frenet states, neighbours / booths in each ego's frame, road edges, CLF targets.

        ``targets["drive"] [B, N, 3]`` (the driving skills' ``[v_des, lane, odometer_end]``)
        becomes the ``speed`` and ``heading`` CLF targets. Built in numpy from the workers'
        arrays (a few dozen tiny operations: numpy's per-call cost is a fraction of torch's)."""
        a, c = self._np, self.cfg
        alive, speed, float_type = a["alive"], a["speed"], a["x"].dtype
        psi = a["x"][..., 2]
        # the body's extent across the lane at the heading limit (the heading barrier keeps |ψ| below it),
        # and on a curve its corners' overhang on the outer side
        body = np.full_like(psi, body_extent(c.heading_limit) + c.road_margin)
        over_lo, over_hi = corner_overhang(a["x"][..., 4], a["x"][..., 1], VEHICLE_LENGTH / 2, VEHICLE_WIDTH / 2)
        edges = np.stack([a["edges"][..., 0] + body + over_lo, a["edges"][..., 1] - body - over_hi], -1)
        # a vehicle alongside in another lane of the road is an edge of the corridor, at the vehicle
        # barrier's lateral half axis from it (so that b ≥ 0 holds where it takes over again, once
        # the bodies no longer overlap along the lane); the vehicle barrier leaves it out: with it,
        # two cars side by side, one slightly ahead and heading towards the other, could neither
        # drive on (the rear one would come more alongside, the front one nearer) and stood for good
        beside = a["others_beside"] & a["others_mask"] & alive[..., None]
        d_rel = a["others"][..., 1] - a["x"][..., 1:2]
        _, across = superellipse_axes(0.0, a["others"][..., 5], c.longitudinal_margin, c.lateral_margin,
                                      VEHICLE_BARRIER_POWER, VEHICLE_ACROSS_SHARE)
        reach = np.where(beside, across, np.inf)
        left, right = beside & (d_rel > 0), beside & (d_rel < 0)
        upper = np.min(np.where(left, a["others"][..., 1] - reach, np.inf), -1, initial=np.inf)
        lower = np.max(np.where(right, a["others"][..., 1] + reach, -np.inf), -1, initial=-np.inf)
        # a neighbour already nearer than that holds the ego where it is (no nearer): asked to move
        # away, a car at rest cannot (no control moves it sideways), and the QP would be infeasible
        d = a["x"][..., 1]
        upper, lower = np.maximum(upper, d), np.minimum(lower, d)
        edges = np.stack([np.maximum(edges[..., 0], lower), np.minimum(edges[..., 1], upper)], -1)
        bounded = np.isfinite(edges) & alive[..., None]
        edges = np.where(bounded, edges, 0.0).astype(float_type)
        headway = (c.headway * np.maximum(speed, 0.0))[..., None]

        def with_radius(y):  # the speed-dependent radius r(v) = extents + τ·v along the lane (held over the step)
            y = y.copy()
            y[..., 4] += headway
            return y

        others = {"vehicles": with_radius(a["others"]), "obstacles": with_radius(a["obstacles"])}
        if targets and "drive" in targets:
            drive = targets["drive"].detach().cpu().numpy()
            # changing lanes towards the side an ending lane escapes to: it may drive on to the lane's end
            shift = np.where(drive[..., 1] < 0, 0.0, drive[..., 1] - _DERIVED["lane_index"](a))
            changing = (a["lane_escape"] != 0) & (np.sign(shift) == a["lane_escape"])
        else:
            drive, changing = None, np.zeros_like(alive)
        limit, limit_slope = self._change_limits(changing, beside & (-a["lane_escape"][..., None] * d_rel > 0))
        limit, limit_slope = limit[..., None], limit_slope[..., None]
        limited = np.isfinite(limit) & alive[..., None]
        # the limit, its slope along the lane and where it was taken (see safety.speed_limit)
        limit_ctx = np.where(limited, np.concatenate([limit, limit_slope, a["x"][..., :1]], -1),
                             0.0).astype(float_type)
        masks = {"vehicles": a["others_mask"] & ~beside & alive[..., None],
                 "obstacles": a["obstacles_mask"] & alive[..., None],
                 "road": np.ascontiguousarray(bounded[..., ::-1]),  # corridor rows are (upper, lower)
                 "speed_limit": limited}
        if drive is not None:
            offset = self._lateral_offset(drive[..., 1])
            clf_targets = {"speed": drive[..., :1]}
        else:
            offset, clf_targets = np.zeros_like(speed), {"speed": speed[..., None]}
        scale = np.where(offset != 0.0, LANE_CHANGE_HEADING_SCALE, HEADING_SCALE).astype(float_type)
        clf_targets["heading"] = np.stack([offset, heading_clf_gain(speed).astype(float_type), scale], -1)
        lb, ub = self._control_bounds_np()
        # the heading limit's context: the planning heading's offset from the body's, and the steering bound
        heading_ctx = np.stack([a["heading_offset"], ub[..., 0]], -1).astype(float_type)
        t = lambda v: torch.from_numpy(np.ascontiguousarray(v)).to(self.device)  # noqa: E731
        # the QP's cost is centred on steering with the lane (not on driving straight, which in a
        # curve pulls against the heading CLF: lateral errors of metres in junction turns)
        follow = self.model.lane_following_steer(a["x"])
        u_ref = np.stack([np.clip(follow, lb[..., 0], ub[..., 0]), np.zeros_like(follow)], -1).astype(float_type)
        return self._with_dropout(SafetyInputs(
            self.states, {k: t(v) for k, v in others.items()}, {k: t(v) for k, v in masks.items()},
            context={"road": t(edges), "speed_limit": t(limit_ctx), "heading_limit": t(heading_ctx)},
            targets={k: t(v) for k, v in clf_targets.items()}, u_lb=t(lb), u_ub=t(ub), u_ref=t(u_ref)))


class _Tensors(dict):
    """The workers' numpy arrays as tensors on ``device``, each converted on first use; also
    the per-step views in :data:`_DERIVED` (computed in numpy once a step, however often the
    skills ask)."""

    def __init__(self, arrays: dict[str, np.ndarray], device):
        super().__init__()
        self._arrays, self._device = arrays, device
        self.arrays: dict[str, np.ndarray] = {}  # derived numpy views (MetaDriveEnv.skill_arrays)

    def clear(self) -> None:
        """Forget every conversion (after the arrays were changed in place)."""
        super().clear()
        self.arrays.clear()

    def __missing__(self, key: str) -> torch.Tensor:
        array = _DERIVED[key](self._arrays) if key in _DERIVED else self._arrays[key]
        value = self[key] = torch.from_numpy(np.ascontiguousarray(array)).to(self._device)
        return value


_DERIVED = {
    "lane_index": lambda a: np.rint(a["lane"][..., 0]).astype(np.int64),
    "lane_count": lambda a: np.rint(a["lane"][..., 1]).astype(np.int64),
    "on_marked_road": lambda a: a["marked"].all(-1) & a["alive"],
    "lane_change_room": lambda a: np.stack([a["edges"][..., 1] >= 1.5 * a["lane"][..., 2] - 0.05,
                                            a["edges"][..., 0] <= -1.5 * a["lane"][..., 2] + 0.05], -1)
    & a["alive"][..., None],
}


def _scenario_env(name: str) -> type:
    return type(f"MetaDrive{name.title()}", (MetaDriveEnv,), {"scenario": name})


SCENARIO_ENVS = {name: _scenario_env(name) for name in SCENARIOS}
