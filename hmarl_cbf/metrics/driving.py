"""Driving-suite metrics (METRICS.md "Driving suite"), from MetaDrive's own per-vehicle flags.

An episode spawns many more vehicles than there are slots (respawn) and runs until every
vehicle has finished (MetaDrive's episodes: no respawn after the horizon, each vehicle with
its own step limit). Every vehicle counts once, when it finishes (its termination flags,
``episode_length``, ``episode_energy``):

- ``success_rate`` = vehicles with ``arrive_dest`` / vehicles spawned; ``crash_rate`` (any of
  ``crash_vehicle``, ``crash_object``, ``crash_building``), ``out_of_road_rate``,
  ``timeout_rate`` (``max_step``) likewise; ``time`` = mean ``episode_length`` [env steps],
  ``energy`` = mean ``episode_energy``; ``success_weighted_time = time / success_rate`` and
  ``success_weighted_energy = energy / success_rate`` (the paper's Table 1 columns);
``reward`` = mean MetaDrive ``episode_reward`` per vehicle; ``safety_rate_exact`` = fraction of
vehicles whose true clearances (simulator geometry) never went negative while they drove
(the LiDAR suite's definition, per vehicle).

Every crash is also given a cause (``crashes_<cause>``): ``infeasible_qp`` — the vehicle's
CBF-QP was infeasible (relaxed or fallback control) within ``cause_window`` steps before it;
``spawn`` — the vehicle crashed within ``cause_window`` steps of spawning (MetaDrive respawns
into gaps the safety layer had no say about); ``model_mismatch`` — every QP was feasible, so
the certificate held for the planning model (kinematic bicycle, constant-velocity neighbours)
but not for the Bullet vehicle and the other vehicles' actual motion. Every crash also counts
as a safety violation (``violations``; ``violations_when_feasible`` when its cause is
``model_mismatch``), next to the agent-steps whose true clearances are negative.

**Why each vehicle fails.** :meth:`DrivingRecorder.outcomes` lists every vehicle as
``{episode, slot, spawned_at, ended_at, result, cause, place, x, y}`` (``result`` ``arrived |
crash | out_of_road | timeout``; causes and places in :func:`~hmarl_cbf.envs.metadrive.worker.outcome`,
crashes with the causes above), and :func:`cause_rates` turns such a list into rates over
the vehicles spawned (``out_of_road/junction_turn``, ``timeout/standing_still``, ...).
"""

from __future__ import annotations

import torch

from ..safety import SafetyInfo
from .safety import SafetyDiagnostics, all_safe

#: Index of each MetaDrive flag in a finished record's ``flags`` (see the env worker).
FLAG_INDEX = {"arrive_dest": 0, "crash_vehicle": 1, "crash_object": 2, "crash_building": 3, "out_of_road": 4,
              "max_step": 5}
CRASH_CAUSES = ("infeasible_qp", "spawn", "model_mismatch")
OUTCOME_KEYS = ("episode", "slot", "spawned_at", "ended_at", "result", "cause", "place", "x", "y")


def cause_rates(outcomes: list[dict]) -> dict[str, float]:
    """Fraction of the vehicles in ``outcomes`` per ``result/cause`` and ``result/place``
    (failures only; keys sorted)."""
    n = len(outcomes)
    counts: dict[str, int] = {}
    for o in outcomes:
        if o["result"] == "arrived":
            continue
        for part in ("cause", "place"):
            if o.get(part) is not None:
                key = f"{o['result']}/{o[part]}"
                counts[key] = counts.get(key, 0) + 1
    return {k: counts[k] / n for k in sorted(counts)} if n else {}


def driving_rates(records: list[dict]) -> dict[str, float]:
    """METRICS.md's per-episode driving metrics of the finished-vehicle ``records``."""
    n = len(records)
    if n == 0:
        return {k: float("nan") for k in ("success_rate", "crash_rate", "out_of_road_rate", "timeout_rate", "time",
                                          "energy", "success_weighted_time", "success_weighted_energy", "reward",
                                          "safety_rate_exact")} | {"spawned": 0.0}

    def frac(pred):
        return sum(1 for r in records if pred(r["flags"])) / n

    success = frac(lambda f: f[0])
    time = sum(r["episode_length"] for r in records) / n
    energy = sum(r["episode_energy"] for r in records) / n
    return {
        "success_rate": success,
        "crash_rate": frac(lambda f: f[1] or f[2] or f[3]),
        "out_of_road_rate": frac(lambda f: f[4]),
        "timeout_rate": frac(lambda f: f[5]),
        "time": time,
        "energy": energy,
        "success_weighted_time": time / success if success > 0 else float("inf"),
        "success_weighted_energy": energy / success if success > 0 else float("inf"),
        "reward": sum(r.get("episode_reward", 0.0) for r in records) / n,
        "safety_rate_exact": sum(1 for r in records if not r.get("unsafe", False)) / n,
        "spawned": float(n),
    }


class DrivingRecorder:
    """The driving suite's :class:`~hmarl_cbf.metrics.EpisodeRecorder`: call :meth:`record_step`
    after every ``env.step`` with its result and the safety layer's info (taken before the step)."""

    def __init__(self, env, cause_window: int = 10):
        B, N = env.num_envs, env.n_agents
        self.env, self.window = env, cause_window
        self.diag = SafetyDiagnostics(B, N, env.device)
        self.records: list[list[dict]] = [[] for _ in range(B)]
        self.causes = torch.zeros(B, len(CRASH_CAUSES), dtype=torch.float64)
        self.age = torch.zeros(B, N, dtype=torch.long)  # steps since the slot's vehicle spawned
        self.since_infeasible = torch.full((B, N), 10**6, dtype=torch.long)
        self.unsafe = torch.zeros(B, N, dtype=torch.bool)  # the slot's vehicle was ever unsafe
        self.clearances = env.clearances()
        self.diag.record_state(self.clearances, None)
        self._alive = env.alive.clone()

    def record_step(self, res, info: SafetyInfo) -> None:
        env = self.env
        alive = self._alive  # the slots the safety layer certified (pre-step)
        safe_before = all_safe(self.clearances)
        self.unsafe |= (~safe_before).cpu() & alive.cpu()
        self.diag.record_qp(info, alive)
        bad = (info.infeasible | info.fallback).cpu() & alive.cpu()
        self.since_infeasible = torch.where(bad, 0, self.since_infeasible + 1)
        self.age += 1
        for k, finished in enumerate(res.info["finished"]):
            for rec in finished:
                s = rec["slot"]
                self.records[k].append({**rec, "unsafe": bool(self.unsafe[k, s])})
                if any(rec["flags"][1:4]):
                    if int(self.since_infeasible[k, s]) < self.window:
                        cause = 0
                    elif int(self.age[k, s]) <= self.window:
                        cause = 1
                    else:
                        cause = 2
                    self.causes[k, cause] += 1
                    self.records[k][-1]["cause"] = CRASH_CAUSES[cause]
                    # MetaDrive's contact test is the ground truth of a collision: an unsafe state
                    # (the crashed vehicle leaves its slot before its state is measured)
                    self.diag.violations[k] += 1
                    if cause == 2:
                        self.diag.violations_when_feasible[k] += 1
        self.clearances = env.clearances()
        unsafe_covered = (~info.infeasible) & safe_before & alive
        self.diag.record_state(self.clearances, unsafe_covered)
        new = env.respawned.cpu()
        self.age = torch.where(new, 0, self.age)
        self.since_infeasible = torch.where(new, 10**6, self.since_infeasible)
        self.unsafe = self.unsafe & ~new
        self._alive = env.alive.clone()

    def outcomes(self, first_episode: int = 0) -> list[dict]:
        """Every finished vehicle of every env, env ``k`` as episode ``first_episode + k``
        (keys :data:`OUTCOME_KEYS`)."""
        return [{"episode": first_episode + k, **{key: rec.get(key) for key in OUTCOME_KEYS[1:]}}
                for k, records in enumerate(self.records) for rec in records]

    def per_env(self) -> dict[str, torch.Tensor]:
        """``[B]`` metrics of the episode at its end (METRICS.md names, plus crash causes)."""
        rows = [driving_rates(r) for r in self.records]
        out = {k: torch.tensor([row[k] for row in rows], dtype=torch.float64) for k in rows[0]}
        for j, cause in enumerate(CRASH_CAUSES):
            out[f"crashes_{cause}"] = self.causes[:, j].clone()
        out.update(self.diag.per_env())
        return out
