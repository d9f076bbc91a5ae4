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


def driving_skills(config: DrivingSkillConfig | None = None) -> SkillSet:
    """The skill set of every MetaDrive env (its CLF targets feed ``speed`` and ``heading``)."""
    c = config or DrivingSkillConfig()

    def target(v_des, lane_shift, distance):
        def fn(env):
            v, lane, odo = env.speed(), env.lane_index().to(env.dtype), env.odometer()
            lane = lane + lane_shift if lane_shift else torch.full_like(lane, KEEP_LANE)
            return torch.stack([v_des(v).clamp(0.0, c.v_max), lane, odo + distance], -1)
        return fn

    def moving(v):
        return v.clamp(min=c.v_min)

    keep = target(moving, 0.0, c.cruise_distance)
    faster = target(lambda v: moving(v) + c.delta_v, 0.0, 0.0)
    slower = target(lambda v: v - c.delta_v, 0.0, 0.0)
    left, right = target(moving, -1.0, 0.0), target(moving, 1.0, 0.0)

    def lane_reached(env, tgt):
        in_lane = env.lane_index().to(env.dtype) == tgt[..., 1]
        off_road = ~env.on_marked_road() & (env.lane_escape() == 0)  # a junction, not a lane that ends
        return (in_lane & (env.states[..., 1].abs() <= c.lane_tolerance)) | off_road

    always = lambda env: env.alive  # noqa: E731
    skills = [
        Skill("cruise", always, keep, lambda env, t: env.odometer() >= t[..., 2]),
        Skill("accelerate", lambda env: env.alive & (env.speed() < c.v_max - c.tolerance), faster,
              lambda env, t: env.speed() >= t[..., 0] - c.tolerance),
        Skill("yield", lambda env: env.alive & (env.speed() > c.tolerance), slower,
              lambda env, t: env.speed() <= t[..., 0] + c.tolerance),
        Skill("left_lane_change", lambda env: (env.on_marked_road() | (env.lane_escape() < 0)) & (env.lane_index() > 0)
              & env.lane_change_room()[..., 0], left, lane_reached),
        Skill("right_lane_change", lambda env: (env.on_marked_road() | (env.lane_escape() > 0))
              & (env.lane_index() < env.lane_count() - 1) & env.lane_change_room()[..., 1], right, lane_reached),
    ]
    return SkillSet(skills, "drive", c.t_max)
