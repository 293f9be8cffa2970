"""Crowds with intent (sogm.simulator.intent, .places): the building's routines, dwells, lines and groups; and the
random-goal crowd, which must walk exactly as it did before crowds with intent existed."""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

from sogm.core.errors import SogmError
from sogm.simulator import Simulation, simulate
from sogm.simulator.intent import ARRIVE, LINE_FRONT


def _fingerprint(seed, crowd, session, steps, inattentive=0.0, drive="xy"):
    sim = Simulation(seed, "vlp32", crowd, session, drive=drive, inattentive=inattentive)
    for _ in range(steps):
        sim.step((0.4, 0.1), render=False)
    tr = sim.tracks()
    blob = np.round(np.concatenate([tr["xy"].ravel(), tr["vel"].ravel(), tr["heading"].ravel()]), 6)
    return hashlib.sha256(blob.tobytes()).hexdigest()[:16], tr["xy"][-1, :2].round(4).tolist()


# recorded with the simulator as it was before crowds with intent (commit aaf3b45)
@pytest.mark.parametrize("args,digest,last", [
    ((0, "MEDIUM", 1, 60), "1240a43311306f78", [[10.6263, 0.3413], [9.7584, 0.0369]]),
    ((7, "HIGH", 2, 40, 0.25), "fee832943ae9add1", [[-2.2863, 2.6594], [-2.1784, 4.3486]]),
    ((3, "LOW", 1, 40, 0.0, "twist"), "49a134ab154556b9", [[7.156, 12.4958], [11.0455, 9.1571]]),
])
def test_the_random_goal_crowd_walks_exactly_as_before(args, digest, last):
    got, xy = _fingerprint(*args)
    assert np.allclose(xy, last, atol=1e-4), xy
    assert got == digest


def _run(seed, crowd="MEDIUM", session=1, steps=300, layout=None):
    sim = Simulation(seed, "vlp32", crowd, session, drive="xy", crowd_behaviour="intent", layout=layout)
    c, log = sim.crowd, []
    for _ in range(steps):
        sim.step((0.0, 0.0), render=False)
        log.append({"xy": c.state.xy.copy(), "vel": c.state.vel.copy(), "at": c.intent.at.copy(),
                    "goal": c.goal.copy(), "queued": c.intent.queued.copy(), "wait": c.wait_left.copy()})
    return sim, log


def test_a_building_keeps_its_routines_across_sessions_and_another_building_has_its_own():
    one = Simulation(3, crowd="MEDIUM", session_index=1, crowd_behaviour="intent")
    two = Simulation(3, crowd="MEDIUM", session_index=2, crowd_behaviour="intent")
    other = Simulation(5, crowd="MEDIUM", session_index=1, crowd_behaviour="intent")
    r1, r2, r3 = (s.crowd.intent.routines for s in (one, two, other))
    assert np.array_equal(r1.xy, r2.xy) and np.array_equal(r1.transition, r2.transition)
    assert np.array_equal(r1.rate, r2.rate)
    assert r1.xy.shape != r3.xy.shape or not np.allclose(r1.transition, r3.transition)
    assert np.allclose(r1.transition.sum(1), 1) and np.all(np.diag(r1.transition) == 0)
    # each place has favourite successors: the lanes the building's people wear
    assert np.mean(np.sort(r1.transition, 1)[:, -2:].sum(1)) > 0.4
    # while the furniture moves and the people are new
    fp = [sorted((t.uid, t.footprint) for t in s.world.things if t.uid >= 0) for s in (one, two)]
    assert fp[0] != fp[1]
    assert not np.array_equal(one.crowd.state.xy, two.crowd.state.xy)


def test_intent_is_deterministic_and_its_snapshots_exact():
    a, log_a = _run(3, steps=60)
    _, log_b = _run(3, steps=60)
    assert all(np.array_equal(x["xy"], y["xy"]) for x, y in zip(log_a, log_b))
    before = a.crowd.state.xy.copy()
    future = a.future_people(np.tile(a.robot_pose[:2, 3], (30, 1)))
    assert np.array_equal(a.crowd.state.xy, before)  # the look-ahead left the session as it was
    for i in range(30):
        a.step((0.0, 0.0), render=False)
        assert np.allclose(a.crowd.state.xy, future[i])


def test_people_reach_places_of_interest_and_stay_there_a_while():
    sim, log = _run(3, steps=400)  # an atrium: counters, side rooms, doors
    c, places = sim.crowd, sim.crowd.poi
    stays, speeds = 0, []
    for s in log:
        here = np.flatnonzero((s["at"] >= 0) & (s["wait"] > 0.5))
        stays += len(here)
        d = np.hypot(*(s["xy"][here] - places[s["at"][here]]).T)
        assert np.all(d < ARRIVE + 0.6), d  # at the place (people passing may nudge them a little)
        speeds.append(np.hypot(*s["vel"][here].T))
    assert np.mean(np.concatenate(speeds) < 0.2) > 0.9  # standing there
    visited = {int(p) for s in log for p in s["at"][s["at"] >= 0]}
    assert stays > 200 and len(visited) >= 5, (stays, visited)
    assert {c.intent.routines.kind[p] for p in visited} >= {"desk", "counter"}


def test_people_wait_in_line_at_a_taken_place_and_groups_walk_together():
    sim, log = _run(3, crowd="HIGH", steps=400)
    c = sim.crowd
    lines = 0
    for s in log:
        waiting = np.flatnonzero(c.leader & (s["queued"] > 0) & (np.hypot(*s["vel"].T) < 0.2))
        for a in waiting:
            g = s["goal"][a]
            if g >= c.intent.K:
                continue
            taken = np.sum((s["at"] == g) & c.leader)
            if taken >= c.intent.routines.capacity[g]:  # in line because the place is taken, short of it
                lines += 1
                assert np.hypot(*(s["xy"][a] - c.poi[g])) > LINE_FRONT - 0.8
    assert lines > 20, lines
    f = np.flatnonzero(~c.leader)
    assert len(f) >= 3
    gaps = np.array([np.hypot(*(s["xy"][f] - s["xy"][c.group[f]]).T) for s in log[50:]])
    assert np.median(gaps) < 1.5  # beside or behind their leader most of the time


@pytest.mark.parametrize("layout", ["office", "hub", "warehouse"])
def test_people_with_intent_keep_clear_of_walls(layout):
    sim, log = _run(11, crowd="HIGH", steps=150, layout=layout)
    r = sim.crowd.radius
    for s in log:
        assert np.all(sim.world.clearance(s["xy"]) >= 0.8 * r - 1e-9)  # the crowd's own guard against pushing
    step = np.hypot(*np.diff(np.stack([s["xy"] for s in log]), axis=0).transpose(2, 0, 1))
    assert step.max() <= 1.6 * 0.1 + 1e-6  # nobody jumps (through a wall)
    walking = np.mean(np.hypot(*np.stack([s["vel"] for s in log]).transpose(2, 0, 1)) > 0.3)
    assert 0.3 < walking < 0.9, walking


def test_simulate_records_the_behaviour_and_refuses_unknown_ones(tmp_path):
    log = simulate(tmp_path / "i", sessions=2, frames=3, seed=3, crowd="LOW", progress=False,
                   crowd_behaviour="intent")
    meta = json.loads((log.session("s01_run").root / "meta.json").read_text())
    assert meta["simulator"]["crowd_behaviour"] == "intent"
    plain = simulate(tmp_path / "r", sessions=1, frames=2, seed=3, crowd="LOW", progress=False)
    assert "crowd_behaviour" not in json.loads((plain.session("s00_map").root / "meta.json").read_text())["simulator"]
    with pytest.raises(SogmError, match="crowd behaviour"):
        Simulation(3, crowd_behaviour="herd")
    with pytest.raises(SogmError, match="crowd behaviour"):
        simulate(tmp_path / "x", sessions=1, frames=1, progress=False, crowd_behaviour="herd")
    with pytest.raises(SogmError, match="other arguments"):  # a random-goal log is not silently turned into another
        simulate(tmp_path / "r", sessions=1, frames=2, seed=3, crowd="LOW", progress=False, crowd_behaviour="intent")


def test_people_slow_down_through_doors():
    sim, log = _run(0, crowd="HIGH", steps=400, layout="office")  # rooms off a corridor, each behind a door
    doors = sim.crowd.intent.routines.doors
    xy = np.concatenate([s["xy"] for s in log])
    speed = np.hypot(*np.concatenate([s["vel"] for s in log]).T)
    d = np.min(np.hypot(xy[:, None, 0] - doors[None, :, 0], xy[:, None, 1] - doors[None, :, 1]), 1)
    walking = speed > 0.3
    at_door, away = walking & (d < 0.5), walking & (d > 2.5)
    assert at_door.sum() > 30, at_door.sum()
    assert np.median(speed[at_door]) < 0.85 * np.median(speed[away])
