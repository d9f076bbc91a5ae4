"""The reported numbers against hand counts: tiny hand-made episodes whose every success,
safety, violation and QP-flag count is worked out on paper below each setup (the expected
values are those counts, written as fractions), not recomputed with the metrics' formulas."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from hmarl_cbf.metrics import (
    DrivingRecorder,
    LidarEpisodeMetrics,
    SafetyDiagnostics,
    cause_rates,
    covered_violations,
    driving_rates,
)
from hmarl_cbf.safety import SafetyInfo


def info(B, N, infeasible=(), relaxed=(), fallback=(), relaxation=None, slack=None):
    """A SafetyInfo with the listed ``(env, agent)`` flags set."""
    def flags(pairs):
        t = torch.zeros(B, N, dtype=torch.bool)
        for b, a in pairs:
            t[b, a] = True
        return t
    return SafetyInfo(barrier_values={}, min_barrier=torch.zeros(B, N), status=torch.zeros(B, N, dtype=torch.int8),
                      infeasible=flags(infeasible), relaxed=flags(relaxed),
                      relaxation=torch.zeros(B, N) if relaxation is None else relaxation, fallback=flags(fallback),
                      clf_slack=torch.zeros(B, N, 2) if slack is None else slack, solve_ms=1.0)


def test_lidar_rates_are_counts_of_agents_never_unsafe_and_at_their_goal():
    """Env 0, three agents: agent 0 hits a lidar cost of exactly 0 (the boundary counts as
    unsafe) at step 2, agent 2 overlaps by exact geometry only; agents 0 and 1 end at their
    goals, agent 2 does not. Env 1: nobody is ever unsafe, one of three at its goal.
    Team reward: 1.5 + (−0.5) per env 0, 0.25 + 0.25 per env 1."""
    m = LidarEpisodeMetrics(B=2, N=3)
    cost = torch.full((2, 3, 2), -1.0)
    m.record_step(torch.tensor([1.5, 0.25]), cost)
    cost2 = cost.clone()
    cost2[0, 0, 1] = 0.0
    m.record_step(torch.tensor([-0.5, 0.25]), cost2)
    clear = torch.ones(2, 3)
    m.record_state({"agent": clear})
    clear2 = clear.clone()
    clear2[0, 2] = -0.01
    m.record_state({"agent": clear2, "obstacle": torch.ones(2, 3)})
    r = 0.05
    final = torch.tensor([[0.09, 0.1, 0.5], [0.0, 0.2, 0.3]])  # 2r = 0.1: at goal ≤ 0.1
    out = m.per_env(final, r)
    assert out["safety_rate"].tolist() == pytest.approx([2 / 3, 1.0])
    assert out["safety_rate_exact"].tolist() == pytest.approx([2 / 3, 1.0])
    # env 0: agent 0 at goal but lidar-unsafe, agent 1 at goal and safe -> 1/3; exact: agents 0, 1 -> 2/3
    assert out["success_rate"].tolist() == pytest.approx([1 / 3, 1 / 3])
    assert out["success_rate_exact"].tolist() == pytest.approx([2 / 3, 1 / 3])
    assert out["reward"].tolist() == pytest.approx([1.0, 0.5])


def test_safety_diagnostics_count_only_the_slots_that_hold_an_agent():
    """Two envs × two slots over two steps; slot (1, 1) is empty on both steps. Flags set on
    the empty slot must not count. Env 0: infeasible once (step 1, agent 0), relaxed twice
    (σ = 0.2, 0.4), fallback once; 4 agent-steps. Env 1: 2 agent-steps, nothing."""
    d = SafetyDiagnostics(B=2, N=2)
    alive = torch.tensor([[True, True], [True, False]])
    relax = torch.tensor([[0.2, 0.0], [0.0, 9.0]])
    d.record_qp(info(2, 2, infeasible=[(0, 0), (1, 1)], relaxed=[(0, 0), (1, 1)], relaxation=relax,
                     slack=torch.tensor([[[1.0, -1.0], [0.0, 2.0]], [[0.5, 0.5], [7.0, 7.0]]])), alive)
    relax2 = torch.tensor([[0.0, 0.4], [0.0, 0.0]])
    d.record_qp(info(2, 2, relaxed=[(0, 1)], fallback=[(0, 1), (1, 1)], relaxation=relax2), alive)
    out = d.per_env()
    assert out["qp_infeasible_rate"].tolist() == pytest.approx([1 / 4, 0.0])
    assert out["qp_relaxed_rate"].tolist() == pytest.approx([2 / 4, 0.0])
    assert out["qp_fallback_rate"].tolist() == pytest.approx([1 / 4, 0.0])
    assert out["mean_relaxation"].tolist() == pytest.approx([(0.2 + 0.4) / 2, 0.0])
    # |slack| summed over alive agent-steps and CLFs: env 0 step 1: 1 + 1 + 0 + 2 = 4 over 4 entries,
    # step 2: 0 over 4 -> 4 / 8; env 1: 0.5 + 0.5 over 2 entries, then 0 over 2 -> 1 / 4
    assert out["mean_slack"].tolist() == pytest.approx([4 / 8, 1 / 4])


def test_violations_count_unsafe_states_and_the_covered_ones_among_them():
    """Three visited states of one env with two agents (the first is the initial state,
    covered = None). State 1: agent 1 overlaps a vehicle (−0.2). State 2: agent 0 overlaps an
    obstacle (−0.1) with its QP feasible and safe before (covered), agent 1 still overlaps
    (not covered). Violations: 1 + 2 = 3; covered: 1; min barrier −0.2; fraction 3 / (3·2)."""
    d = SafetyDiagnostics(B=1, N=2)
    d.record_state({"vehicles": torch.tensor([[1.0, 2.0]]), "obstacles": torch.tensor([[3.0, 3.0]])}, None)
    d.record_state({"vehicles": torch.tensor([[1.0, -0.2]]), "obstacles": torch.tensor([[3.0, 3.0]])},
                   torch.tensor([[True, False]]))
    d.record_state({"vehicles": torch.tensor([[1.0, -0.1]]), "obstacles": torch.tensor([[-0.1, 3.0]])},
                   torch.tensor([[True, False]]))
    out = d.per_env()
    assert out["violations"].item() == 3
    assert out["violations_when_feasible"].item() == 1
    assert out["violations_fraction"].item() == pytest.approx(3 / 6)
    assert out["min_barrier"].item() == pytest.approx(-0.2)
    assert out["min_barrier_obstacles"].item() == pytest.approx(-0.1)
    assert out["min_barrier_vehicles"].item() == pytest.approx(-0.2)


def test_a_collision_is_covered_only_when_both_agents_were_feasible_and_safe():
    """Agents 0 and 1 collide (0.05 apart, radius 0.05: closer than 2r); agent 2 overlaps an
    obstacle. Case A: everyone feasible and safe before -> 0, 1 (pair) and 2 (obstacle)
    covered. Case B: agent 1 infeasible -> the pair is not covered for either; agent 2 still is."""
    pos = torch.tensor([[[0.0, 0.0], [0.05, 0.0], [1.0, 1.0]]])
    env = SimpleNamespace(pairwise_distances=lambda: torch.cdist(pos, pos) + torch.eye(3) * 1e9,
                          cfg=SimpleNamespace(agent_radius=0.05))
    clear = {"agent": torch.tensor([[-0.05, -0.05, 1.0]]), "obstacle": torch.tensor([[1.0, 1.0, -0.01]])}
    ok = torch.ones(1, 3, dtype=torch.bool)
    assert covered_violations(env, clear, ok, ok).tolist() == [[True, True, True]]
    feasible = torch.tensor([[True, False, True]])
    assert covered_violations(env, clear, feasible, ok).tolist() == [[False, False, True]]
    unsafe_before = torch.tensor([[False, True, True]])
    assert covered_violations(env, clear, ok, unsafe_before).tolist() == [[False, False, True]]


def record(slot, flags, length, energy=1.0, reward=0.0, **extra):
    """A finished-vehicle record: ``flags`` names the MetaDrive termination flags set."""
    names = ("arrive_dest", "crash_vehicle", "crash_object", "crash_building", "out_of_road", "max_step")
    return {"slot": slot, "flags": [n in flags for n in names], "episode_length": length, "episode_energy": energy,
            "episode_reward": reward, **extra}


def test_driving_rates_of_a_hand_made_episode():
    """Eight vehicles: 5 arrive, 1 crashes into a vehicle and 1 into a building (crash 2/8),
    1 leaves the road (and was unsafe: exact safety 7/8). Mean length over all eight
    (100+200+300+100+300+50+60+390)/8 = 187.5; success 5/8; success-weighted time
    187.5 / (5/8) = 300."""
    recs = [record(0, {"arrive_dest"}, 100), record(1, {"arrive_dest"}, 200), record(2, {"arrive_dest"}, 300),
            record(3, {"arrive_dest"}, 100), record(4, {"arrive_dest"}, 300), record(5, {"crash_vehicle"}, 50),
            record(6, {"crash_building"}, 60), record(7, {"out_of_road"}, 390, unsafe=True)]
    m = driving_rates(recs)
    assert m["success_rate"] == pytest.approx(5 / 8)
    assert m["crash_rate"] == pytest.approx(2 / 8)
    assert m["out_of_road_rate"] == pytest.approx(1 / 8)
    assert m["timeout_rate"] == 0.0
    assert m["time"] == pytest.approx(187.5)
    assert m["success_weighted_time"] == pytest.approx(300.0)
    assert m["safety_rate_exact"] == pytest.approx(7 / 8)
    assert m["spawned"] == 8.0


def test_cause_rates_are_fractions_of_every_vehicle_spawned():
    """Five vehicles: 2 arrive, 2 time out standing still (one also with a place), 1 leaves
    the road at a junction turn. Rates are over all 5 (arrivals are not listed)."""
    outcomes = [{"result": "arrived", "cause": None, "place": None}] * 2 + [
        {"result": "timeout", "cause": "standing_still", "place": None},
        {"result": "timeout", "cause": "standing_still", "place": None},
        {"result": "out_of_road", "cause": None, "place": "junction_turn"}]
    assert cause_rates(outcomes) == {"out_of_road/junction_turn": pytest.approx(1 / 5),
                                     "timeout/standing_still": pytest.approx(2 / 5)}
    assert cause_rates([]) == {}


class _Slots:
    """A stand-in for a driving env as the recorder reads it: one env, ``N`` slots, clearances
    and respawns set by the test step by step (the recorder's own logic is under test)."""

    def __init__(self, N):
        self.num_envs, self.n_agents, self.device = 1, N, "cpu"
        self.alive = torch.ones(1, N, dtype=torch.bool)
        self.respawned = torch.zeros(1, N, dtype=torch.bool)
        self.clear = torch.ones(1, N)

    def clearances(self):
        return {"vehicles": self.clear.clone()}


def test_the_recorder_gives_each_crash_its_cause_and_counts_it_as_a_violation():
    """Three slots, window 3. Slot 0's QP is infeasible at step 2 and it crashes at step 4
    (2 steps later: infeasible_qp). Slot 1 crashes at step 4, feasible all along and 4 steps
    after its start, more than the window: model_mismatch. Slot 2's vehicle respawns at step 3
    and crashes at step 5 (2 steps after spawning: spawn). Every crash is a violation; only
    the model-mismatch one is covered."""
    env = _Slots(3)
    rec = DrivingRecorder(env, cause_window=3)
    finished_at = {4: [record(0, {"crash_vehicle"}, 40), record(1, {"crash_vehicle"}, 41)],
                   5: [record(2, {"crash_object"}, 2)]}
    for step in range(1, 7):
        env.respawned = torch.tensor([[False, False, step == 3]])
        res = SimpleNamespace(info={"finished": [finished_at.get(step, [])]})
        rec.record_step(res, info(1, 3, infeasible=[(0, 0)] if step == 2 else []))
    out = rec.per_env()
    causes = {r["slot"]: r["cause"] for r in rec.records[0]}
    assert causes == {0: "infeasible_qp", 1: "model_mismatch", 2: "spawn"}
    assert out["crashes_infeasible_qp"].item() == 1 and out["crashes_spawn"].item() == 1
    assert out["crashes_model_mismatch"].item() == 1
    assert out["violations"].item() == 3 and out["violations_when_feasible"].item() == 1
    assert out["crash_rate"].item() == pytest.approx(1.0)
    assert out["qp_infeasible_rate"].item() == pytest.approx(1 / 18)  # one of 6 steps × 3 slots


def test_the_recorder_marks_a_vehicle_unsafe_only_for_its_own_life_in_the_slot():
    """Slot 0's first vehicle is unsafe (clearance −0.1) for one state, then finishes and a
    new vehicle respawns in the slot: the first record is unsafe, the second is not."""
    env = _Slots(1)
    rec = DrivingRecorder(env)
    env.clear = torch.tensor([[-0.1]])
    rec.record_step(SimpleNamespace(info={"finished": [[]]}), info(1, 1))
    env.clear = torch.tensor([[1.0]])
    rec.record_step(SimpleNamespace(info={"finished": [[]]}), info(1, 1))  # the unsafe state is the pre-step one
    env.respawned = torch.tensor([[True]])
    rec.record_step(SimpleNamespace(info={"finished": [[record(0, {"arrive_dest"}, 3)]]}), info(1, 1))
    env.respawned = torch.tensor([[False]])
    rec.record_step(SimpleNamespace(info={"finished": [[record(0, {"arrive_dest"}, 1)]]}), info(1, 1))
    assert [r["unsafe"] for r in rec.records[0]] == [True, False]
    assert rec.per_env()["safety_rate_exact"].item() == pytest.approx(1 / 2)
    assert not math.isnan(rec.per_env()["success_rate"].item())
