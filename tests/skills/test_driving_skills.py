"""The five driving skills on constructed states: each one's target at initiation, its
termination set, its timeout and its availability, against the definitions in the paper's
appendix and :mod:`hmarl_cbf.skills.driving` (numbers worked out by hand in each test)."""

from __future__ import annotations

import torch

from hmarl_cbf.skills import DrivingSkillConfig, driving_skills
from hmarl_cbf.skills.driving import KEEP_LANE

CRUISE, ACCELERATE, YIELD, LEFT, RIGHT = range(5)


class Road:
    """A stand-in for the driving env's views (what the skills read), one env of ``N`` vehicles;
    the test sets every quantity directly."""

    dtype = torch.float32

    def __init__(self, speed, lane, lanes=3, d=0.0, odometer=0.0, marked=True, escape=0, room=(True, True)):
        N = len(speed)
        full = lambda v, dt=torch.float32: torch.as_tensor(v, dtype=dt).expand(N).reshape(1, N).clone()  # noqa: E731
        self.v, self.lane, self.lanes = full(speed), full(lane, torch.long), full(lanes, torch.long)
        self.odo, self.marked, self.escape = full(odometer), full(marked, torch.bool), full(escape, torch.long)
        self.room = torch.tensor(room, dtype=torch.bool).expand(1, N, 2).clone()
        self.states = torch.zeros(1, N, 5)
        self.states[..., 1] = torch.as_tensor(d, dtype=torch.float32)
        self.alive = torch.ones(1, N, dtype=torch.bool)

    #: the env's view methods the skills call, and the attribute each one returns here
    VIEWS = {"speed": "v", "lane_index": "lane", "lane_count": "lanes", "odometer": "odo",
             "on_marked_road": "marked", "lane_escape": "escape", "lane_change_room": "room"}

    def __getattr__(self, name):
        if name in Road.VIEWS:
            return lambda: getattr(self, Road.VIEWS[name])
        raise AttributeError(name)


def started(skill, road, config=None):
    skills = driving_skills(config)
    skills.start(road, torch.full_like(road.lane, skill))
    return skills


def test_targets_at_initiation():
    """Defaults: Δv 3, v_max 16, v_min 5, cruise 15 m. Vehicles at 0, 8 and 15 m/s in lane 1,
    odometer 100 m.
    cruise: max(v, 5) = 5, 8, 15 in its own lane, ending at 115 m;
    accelerate: min(max(v, 5) + 3, 16) = 8, 11, 16;
    yield: max(v − 3, 0) = 0, 5, 12;
    left / right: lane 0 / 2 at max(v, 5)."""
    road = Road([0.0, 8.0, 15.0], lane=1, odometer=100.0)
    expect = {CRUISE: ([5.0, 8.0, 15.0], KEEP_LANE, 115.0), ACCELERATE: ([8.0, 11.0, 16.0], KEEP_LANE, 100.0),
              YIELD: ([0.0, 5.0, 12.0], KEEP_LANE, 100.0), LEFT: ([5.0, 8.0, 15.0], 0.0, 100.0),
              RIGHT: ([5.0, 8.0, 15.0], 2.0, 100.0)}
    for skill, (v_des, lane, odo_end) in expect.items():
        t = started(skill, road).clf_targets()["drive"][0]
        assert t[:, 0].tolist() == v_des, skill
        assert t[:, 1].tolist() == [lane] * 3, skill
        assert t[:, 2].tolist() == [odo_end] * 3, skill


def test_each_skill_ends_on_its_own_set():
    """Tolerances 0.5 m/s and 0.5 m.
    cruise from 100 m: not at 114.9 m, ended at 115 m;
    accelerate 8 → 11: not at 10.4, ended at 10.5;
    yield 8 → 5: not at 5.6, ended at 5.5;
    left lane change 1 → 0: not in lane 1, not in lane 0 0.6 m off centre, ended 0.4 m off
    centre; also ended when the vehicle leaves the marked road (a junction: lane indices
    mean nothing there), but not on an unmarked lane that ends (it must still change out)."""
    road = Road([8.0], lane=1, odometer=100.0)
    cruise = started(CRUISE, road)
    for odo, done in ((114.9, False), (115.0, True)):
        road.odo[:] = odo
        assert cruise.advance(road).item() is done
    for skill, speeds in ((ACCELERATE, ((10.4, False), (10.5, True))), (YIELD, ((5.6, False), (5.5, True)))):
        road = Road([8.0], lane=1)
        skills = started(skill, road)
        for v, done in speeds:
            road.v[:] = v
            assert skills.advance(road).item() is done, (skill, v)
    road = Road([8.0], lane=1)
    left = started(LEFT, road)
    for lane, d, marked, escape, done in ((1, 0.0, True, 0, False), (0, 0.6, True, 0, False), (0, -0.4, True, 0, True),
                                          (1, 0.0, False, 0, True), (1, 0.0, False, -1, False)):
        road.lane[:], road.states[..., 1], road.marked[:], road.escape[:] = lane, d, marked, escape
        assert left.advance(road).item() is done, (lane, d, marked, escape)


def test_every_skill_times_out_after_t_max_steps():
    """t_max = 4: a cruise that never reaches its distance ends on the 4th step, not before."""
    road = Road([8.0], lane=1)
    skills = started(CRUISE, road, DrivingSkillConfig(t_max=4))
    assert [skills.advance(road).item() for _ in range(4)] == [False, False, False, True]


def test_availability_masks():
    """Three lanes (0 leftmost). Lane 0: no left change; lane 2: no right change; a continuous
    line on the left (no room): no left change; in a junction (unmarked): no lane change,
    except towards the side an ending lane escapes to. Yield only above 0.5 m/s (it never
    holds a vehicle at rest); accelerate only below v_max − 0.5."""
    skills = driving_skills()
    road = Road([8.0, 8.0, 8.0, 8.0, 8.0, 0.3, 15.6], lane=[0, 2, 1, 1, 1, 1, 1],
                marked=[True, True, True, False, False, True, True], escape=[0, 0, 0, 0, 1, 0, 0])
    road.room[0, 2, 0] = False
    avail = skills.availability(road)[0]
    assert avail[:, LEFT].tolist() == [False, True, False, False, False, True, True]
    assert avail[:, RIGHT].tolist() == [True, False, True, False, True, True, True]
    assert avail[:, YIELD].tolist() == [True] * 5 + [False, True]
    assert avail[:, ACCELERATE].tolist() == [True] * 6 + [False]
    assert avail[:, CRUISE].all()


def test_the_numpy_bookkeeping_matches_the_generic_skill_loop():
    """The driving set's one-pass numpy bookkeeping against :class:`SkillSet`'s generic loop over
    the same five skills: 40 steps of 12 vehicles with random speeds, lanes, offsets, odometers,
    markings, escapes and lane-change room, random skills started on random masks; availability,
    the started skill / elapsed / target and the ended flags agree at every step (every skill
    ends at least once, so all five termination sets are compared)."""
    from hmarl_cbf.skills import SkillSet

    gen = torch.Generator().manual_seed(3)
    fast = driving_skills(DrivingSkillConfig(t_max=6))
    slow = SkillSet(fast.skills, "drive", 6)
    road = Road([0.0] * 12, lane=0)

    def shuffle():
        r = lambda *shape: torch.rand(*shape, generator=gen)  # noqa: E731
        road.v[:] = 18 * r(1, 12)
        road.lanes[:] = torch.randint(1, 4, (1, 12), generator=gen)
        road.lane[:] = (r(1, 12) * road.lanes).long()
        road.states[..., 1] = r(1, 12) - 0.5
        road.odo[:] = road.odo + 8 * r(1, 12)
        road.marked[:], road.room[:] = r(1, 12) < 0.7, r(1, 12, 2) < 0.8
        road.escape[:] = torch.randint(-1, 2, (1, 12), generator=gen)

    shuffle()
    ends = torch.zeros(5, dtype=torch.long)
    mask = None
    for _ in range(40):
        avail = fast.availability(road)
        assert torch.equal(avail, slow.availability(road))
        z = torch.randint(0, 5, (1, 12), generator=gen)
        fast.start(road, z, mask)
        slow.start(road, z, mask)
        for a, b in ((fast.skill, slow.skill), (fast.elapsed, slow.elapsed), (fast.target, slow.target)):
            assert torch.equal(a, b)
        shuffle()
        done = fast.advance(road)
        assert torch.equal(done, slow.advance(road))
        ends += torch.bincount(fast.skill[done & (fast.elapsed < 6)], minlength=5)
        mask = done | (torch.rand(1, 12, generator=gen) < 0.2)
    assert (ends > 0).all(), ends
