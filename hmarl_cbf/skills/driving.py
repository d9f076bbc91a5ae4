"""The five driving skills of the MetaDrive suite (paper appendix "Skills description").

Every skill's target, fixed at initiation, is ``[v_des, lane, odometer_end]``: the desired
speed [m/s] (velocity CLF, eq. ``vclf``), the lane to drive in (its centre is the heading
CLF's lateral target, eq. ``vpsi``) and, for cruising, the odometer reading [m] at which it
ends. The lane is :data:`KEEP_LANE` (``−1``) for the three skills that keep their lane: the
lane the vehicle is in, whichever it is, step by step (an index fixed at initiation names
another lane once the vehicle enters the next road: a junction's U-turn connector has its
own lanes 0 and 1, and a vehicle from lane 0 of the approach would swerve across the U-turn
into the inner one). A lane change's lane is an index of the road it started on. With ``v₀``
the speed and ``ℓ₀`` the lane at initiation:

- cruise:      ``v_des = max(v₀, v_min)`` (keep the speed, or drive off at ``v_min`` from
  rest), its lane, ends after ``cruise_distance`` m (the paper writes ``v_des = 0`` for a
  *change* of zero: it keeps the speed);
- accelerate:  ``v_des = min(max(v₀, v_min) + Δv, v_max)``, ends when ``v ≥ v_des − tol``;
- yield:       ``v_des = max(v₀ − Δv, 0)``, ends when ``v ≤ v_des + tol`` (only available
  above ``tol``: it slows down, it never holds a vehicle at rest);
- left / right lane change: lane ``ℓ₀ ∓ 1`` (lane 0 is the leftmost), ``v_des = max(v₀, v_min)``;
  ends when the vehicle is in the target lane within ``lane_tolerance`` of its centre, or
  when it leaves the marked road (its lane indices mean nothing on the next one); only
  available when that lane exists, no continuous line lies between (``env.lane_change_room``),
  and not inside junctions (the mask), except towards the side a lane that ends escapes to
  (``env.lane_escape``: the tollgate's unmarked lanes into a closed booth).

No skill keeps a vehicle at rest: whether it waits (behind a vehicle, before a curve or the
end of its lane) is the barriers' decision, which the QP takes every step. Every skill also
ends after ``t_max`` steps, and when the slot's vehicle changes (respawn).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from .base import Skill, SkillSet

#: The lane target of the skills that keep their lane: the lane the vehicle is in, at every step.
KEEP_LANE = -1.0


@dataclass
class DrivingSkillConfig:
    """Driving skill parameters (speeds in m/s, distances in m, durations in env steps of 0.1 s).

    Attributes:
        delta_v: speed change ``dv`` of accelerate / yield.
        v_max: speed cap of accelerate (MetaDrive's vehicles top out at 80 km/h ≈ 22 m/s).
        v_min: the least speed of cruise and the lane changes (drive off from rest).
        cruise_distance: distance a cruise lasts.
        tolerance: speed tolerance of the termination sets.
        lane_tolerance: lateral tolerance of a finished lane change.
        t_max: timeout of every skill.
    """

    delta_v: float = 3.0
    v_max: float = 16.0
    v_min: float = 5.0
    cruise_distance: float = 15.0
    tolerance: float = 0.5
    lane_tolerance: float = 0.5
    t_max: int = 30


#: The views the skills read (the env's methods of these names, and ``alive``), plus ``d``, the
#: lateral offset from the lane centre (``states[..., 1]``).
VIEWS = ("speed", "lane_index", "lane_count", "odometer", "on_marked_road", "lane_escape", "lane_change_room")


def _np(t) -> np.ndarray:
    return t.detach().cpu().numpy() if isinstance(t, torch.Tensor) else np.asarray(t)


def skill_views(env) -> dict[str, np.ndarray]:
    """The env's views the skills read, as numpy arrays ``[B, N]`` (``lane_change_room``
    ``[B, N, 2]``): the env's own ``skill_arrays()`` where it has them (no tensors made),
    else its view methods."""
    if hasattr(env, "skill_arrays"):
        return env.skill_arrays()
    out = {name: _np(getattr(env, name)()) for name in VIEWS}
    out["alive"], out["d"] = _np(env.alive), _np(env.states)[..., 1]
    return out


class DrivingSkills:
    """The five skills' sets and targets for all skills at once, on numpy views (see the
    module docstring): ``[B, N, 5]`` per call, indexed like :data:`NAMES`."""

    NAMES = ("cruise", "accelerate", "yield", "left_lane_change", "right_lane_change")

    def __init__(self, config: DrivingSkillConfig):
        self.c = config

    def available(self, v: dict[str, np.ndarray]) -> np.ndarray:
        c, alive, speed, lane, escape = self.c, v["alive"], v["speed"], v["lane_index"], v["lane_escape"]
        marked, room = v["on_marked_road"], v["lane_change_room"]
        return np.stack([
            alive,
            alive & (speed < c.v_max - c.tolerance),
            alive & (speed > c.tolerance),  # it slows down, it never holds a vehicle at rest
            (marked | (escape < 0)) & (lane > 0) & room[..., 0],
            (marked | (escape > 0)) & (lane < v["lane_count"] - 1) & room[..., 1],
        ], -1)

    def targets(self, v: dict[str, np.ndarray]) -> np.ndarray:
        """``[B, N, 5, 3]``: each skill's target ``[v_des, lane, odometer_end]`` if it started now."""
        c, speed, odo = self.c, v["speed"], v["odometer"]
        moving = np.maximum(speed, c.v_min)
        lane = v["lane_index"].astype(speed.dtype)
        keep = np.full_like(speed, KEEP_LANE)
        v_des = np.clip(np.stack([moving, moving + c.delta_v, speed - c.delta_v, moving, moving], -1), 0.0, c.v_max)
        lanes = np.stack([keep, keep, keep, lane - 1.0, lane + 1.0], -1)
        ends = np.stack([odo + c.cruise_distance, odo, odo, odo, odo], -1)
        return np.stack([v_des, lanes, ends], -1).astype(speed.dtype, copy=False)

    def reached(self, v: dict[str, np.ndarray], target: np.ndarray) -> np.ndarray:
        """``[B, N, 5]``: each skill's termination set, for ``target [B, N, 3]``."""
        c, speed = self.c, v["speed"]
        in_lane = v["lane_index"] == target[..., 1]
        off_road = ~v["on_marked_road"] & (v["lane_escape"] == 0)  # a junction, not a lane that ends
        lane_done = (in_lane & (np.abs(v["d"]) <= c.lane_tolerance)) | off_road
        return np.stack([v["odometer"] >= target[..., 2], speed >= target[..., 0] - c.tolerance,
                         speed <= target[..., 0] + c.tolerance, lane_done, lane_done], -1)


class DrivingSkillSet(SkillSet):
    """:class:`SkillSet` whose bookkeeping runs in numpy, all skills in one pass: a MetaDrive
    env's few dozen vehicles live on the CPU, where one torch call costs as much as ten numpy
    ones (the generic per-skill loop cost about 2 ms of a 30-vehicle step on this project's
    VM). Same results as the generic loop over :attr:`skills` (tested)."""

    def __init__(self, skills: list[Skill], clf_name: str, t_max: int, sets: DrivingSkills):
        super().__init__(skills, clf_name, t_max)
        self.sets = sets
        self._state: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # skill, elapsed, target

    def _publish(self, skill: np.ndarray, elapsed: np.ndarray, target: np.ndarray, device) -> None:
        """New arrays each time (tensors handed out before stay as they were)."""
        self._state = skill, elapsed, target
        self.skill, self.elapsed, self.target = (torch.from_numpy(a).to(device) for a in (skill, elapsed, target))

    def availability(self, env) -> torch.Tensor:
        avail = self.sets.available(skill_views(env))
        return torch.from_numpy(avail | ~avail.any(-1, keepdims=True)).to(env.alive.device)

    def start(self, env, skill: torch.Tensor, mask: torch.Tensor | None = None) -> None:
        z = _np(skill).astype(np.int64, copy=False)
        B, N = z.shape
        on = np.ones((B, N), bool) if mask is None else _np(mask).astype(bool, copy=False)
        if z.size and (z.min() < 0 or z.max() >= len(self.skills)):
            raise ValueError(f"skill indices must lie in [0, {len(self.skills) - 1}]")
        fresh = self._state is None or self._state[0].shape != (B, N)
        if not fresh and not on.any():
            return
        new = np.take_along_axis(self.sets.targets(skill_views(env)), z[..., None, None], 2)[..., 0, :]
        if fresh:
            old = (np.zeros((B, N), np.int64), np.zeros((B, N), np.int64), np.zeros_like(new))
        else:
            old = self._state
        self._publish(np.where(on, z, old[0]), np.where(on, 0, old[1]), np.where(on[..., None], new, old[2]),
                      skill.device)

    def advance(self, env) -> torch.Tensor:
        skill, elapsed, target = self._state
        elapsed = elapsed + 1
        self._publish(skill, elapsed, target, self.skill.device)
        reached = np.take_along_axis(self.sets.reached(skill_views(env), target), skill[..., None], -1)[..., 0]
        return torch.from_numpy(reached | (elapsed >= self.t_max)).to(self.skill.device)


def driving_skills(config: DrivingSkillConfig | None = None) -> DrivingSkillSet:
    """The skill set of every MetaDrive env (its CLF targets feed ``speed`` and ``heading``).

    Each :class:`~.base.Skill`'s functions are its column of :class:`DrivingSkills` (tensors
    on the env's device); the set's bookkeeping evaluates all of them at once."""
    sets = DrivingSkills(config or DrivingSkillConfig())

    def column(fn, k, *extra):
        def call(env, *args):
            out = fn(skill_views(env), *(_np(a) for a in args))[..., k, *extra]
            return torch.from_numpy(np.ascontiguousarray(out)).to(env.alive.device)
        return call

    skills = [Skill(name, column(sets.available, k), column(sets.targets, k, slice(None)), column(sets.reached, k))
              for k, name in enumerate(DrivingSkills.NAMES)]
    return DrivingSkillSet(skills, "drive", sets.c.t_max, sets)
