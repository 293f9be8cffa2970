"""Perception, predictors, closed-loop navigation episodes and their replay (quick settings)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import types
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import pytest
import torch

from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.core.settings import settings_from_args
from sogm.data.log import Frame
from sogm.navigation import predictors
from sogm.navigation.config import NavConfig
from sogm.navigation.episode import ContactLog, EpisodeResult, EpisodeTrace, Navigator, run_episode
from sogm.navigation.predictors import (
    DeepFlowSOGM,
    DeepLinSOGM,
    DeepSOGM,
    GtSOGM,
    LinSOGM,
    NoPreds,
    Observation,
    Perceiver,
    carried_forward,
    fit_grid,
)
from sogm.navigation.runner import episode_plan, read_episodes, run_many
from sogm.navigation.simenv import NavSim
from sogm.navigation.stats import (
    bootstrap_mean_ci,
    compare_table,
    contact_summary,
    crowd_table,
    paired_ratio,
    paired_time_ratio,
    pooled,
    summarise,
)
from sogm.planning.astar import cost_to_go
from sogm.tracking.perception import (
    PerceptionConfig,
    StaticMap,
    Tracker,
    cell_centres_world,
    cluster,
    new_points,
    split_merged,
    track_clusters,
)
from sogm.viz.nav_view import load_trace, write_recording

G = GridConfig()
# The robot that knows its world exactly (the simulator's map and pose): the tests of the loop itself, fast and exact;
# the robot's own map and pose are tests/test_localisation.py's
EXACT = {"map_source": "true", "pose_source": "true"}
EXACT_ARGS = ["--map-source", "true", "--pose-source", "true"]


def _blob(centre, n=40, r=0.2, seed=0):
    a = np.random.default_rng(seed).uniform(0, 2 * np.pi, n)
    return np.asarray(centre) + r * np.stack([np.cos(a), np.sin(a)], 1)


def _empty_map():
    occ = np.zeros((200, 200), bool)
    occ[:, 0] = True  # a wall at x = -12
    return StaticMap(occ, np.array([-12.0, -12.0]), 0.12)


def test_map_points_are_removed_and_clusters_found():
    m = _empty_map()
    wall = np.stack([np.full(50, -12.0), np.linspace(-5, 5, 50)], 1)
    pts = np.concatenate([wall, _blob([1, 1]), _blob([4, -2], seed=1)])
    new = new_points(pts, m, PerceptionConfig())
    assert len(new) == 80
    labels, cent = cluster(new, PerceptionConfig())
    assert len(cent) == 2 and len(np.unique(labels)) == 2
    assert np.allclose(np.sort(cent[:, 0]), [1, 4], atol=0.05)


def test_tracker_estimates_constant_velocities():
    tr = Tracker()
    v_true = np.array([[1.0, 0.0], [0.0, -0.8]])
    for k in range(8):
        cent = np.array([[0.0, 0.0], [3.0, 3.0]]) + v_true * k * 0.3
        idx = tr.update(cent, 0.3)
    assert np.allclose(tr.velocities(idx), v_true, atol=0.05)
    assert np.allclose(tr.velocities(tr.update(np.array([[9.0, 9.0]]), 0.3)), 0)  # a newcomer has no velocity


def _standing_speed(dt: float, seconds: float = 30.0, sigma: float = 0.03) -> float:
    """Median speed a tracker reads for someone standing still, centroid noise sigma m, one sweep per dt s."""
    rng, tr, speeds = np.random.default_rng(0), Tracker(), []
    for _ in range(int(seconds / dt)):
        idx = tr.update(rng.normal(0.0, sigma, (1, 2)), dt)
        speeds.append(np.hypot(*tr.tracks[idx[0]].velocity))
    return float(np.median(speeds[int(1.0 / dt):]))


def test_the_tracker_smooths_per_second_whatever_the_lidar_rate():
    # per sweep, a 20 Hz lidar read a standing person twice as fast as a 10 Hz one (0.32 against 0.16 m/s)
    assert _standing_speed(0.05) < 1.25 * _standing_speed(0.1)
    # a track lives max_unseen seconds unseen, at any rate: 6 sweeps at 20 Hz, 3 at 10 Hz
    for dt, sweeps in ((0.05, 6), (0.1, 3)):
        tr = Tracker()
        tr.update(np.zeros((1, 2)), dt)
        for _ in range(sweeps):
            tr.update(np.zeros((0, 2)), dt)
        assert len(tr.tracks) == 1
        tr.update(np.zeros((0, 2)), dt)
        assert not tr.tracks


def test_a_cluster_that_merges_with_a_neighbour_does_not_read_as_speed():
    # a standing person's cluster merges with a passer-by's: the centroid jumps 0.3 m in 0.1 s
    tr = Tracker()
    for _ in range(5):
        idx = tr.update(np.array([[0.0, 0.0]]), 0.1)
    idx = tr.update(np.array([[0.3, 0.0]]), 0.1)
    assert np.allclose(tr.velocities(idx), 0)
    for k in range(1, 6):  # then the merged cluster drifts at 0.5 m/s: that is motion again
        idx = tr.update(np.array([[0.3 + 0.05 * k, 0.0]]), 0.1)
    assert np.allclose(tr.velocities(idx), [[0.5, 0.0]], atol=0.05)


def _person(centre, seed, n=30, r=0.22):
    """Lidar returns on the near half of a person's outline, as a robot far off at -y sees it (evenly spread
    across the body's width)."""
    u = np.random.default_rng(seed).uniform(-r, r, n)
    return np.asarray(centre) + np.stack([u, -np.sqrt(r * r - u * u)], 1)


@pytest.mark.parametrize("split", [True, False])
def test_people_who_pass_within_the_cluster_gap_keep_their_own_velocities(split):
    # two people walk past each other 0.45 m apart (centres): their returns form one cluster for ~1 s
    cfg = PerceptionConfig() if split else PerceptionConfig(split_claim=0.0, max_person_reach=np.inf)
    tr, errors = Tracker(cfg), []
    v_true = np.array([[1.2, 0.0], [-1.2, 0.0]])
    for k in range(40):
        t = 0.1 * k
        centres = np.array([[-2.4, 0.0], [2.4, 0.45]]) + v_true * t
        xy = np.concatenate([_person(c, seed=2 * k + i) for i, c in enumerate(centres)])
        labels, _, tracks = track_clusters(xy, tr, 0.1)
        if k >= 10:
            v = tr.velocities(tracks)[labels]
            errors.append(np.hypot(*(v - np.repeat(v_true, 30, 0)).T).mean())
    assert (max(errors) < 0.3) == split  # without splitting the merged cluster reads neither walker


def test_a_group_wider_than_anyone_is_cut_into_people_and_one_person_never_is():
    cfg = PerceptionConfig()
    group = np.concatenate([_person([0.6 * i, 0.0], seed=i) for i in range(3)])  # three abreast, arrived together
    labels, cent = cluster(group, cfg)
    assert len(cent) == 1
    labels, cent = split_merged(group, labels, np.zeros((0, 2)), cfg)
    assert len(cent) == 3 and np.allclose(np.sort(cent[:, 0]), [0.0, 0.6, 1.2], atol=0.1)
    assert (np.bincount(labels) == 30).all()  # each part is exactly one person's returns
    for seed in range(20):  # a single person, whatever the returns, stays whole
        one = _blob([1.0, 2.0], n=60, r=0.28, seed=seed)
        assert len(split_merged(one, *cluster(one, cfg)[:1], np.zeros((0, 2)), cfg)[1]) == 1
    assert split_merged(np.zeros((0, 2)), np.zeros(0, int), np.zeros((3, 2)), cfg)[1].shape == (0, 2)


def test_linsogm_shifts_moving_clusters_and_nopreds_repeats_the_present():
    m = _empty_map()
    p = Perceiver(m)
    pose = np.array([0.0, 0.0, 0.0])
    T = np.eye(4)
    T[2, 3] = 0.6
    ring = 0.2 * np.stack([np.cos(np.arange(40) * np.pi / 20), np.sin(np.arange(40) * np.pi / 20)], 1)
    for k in range(6):  # a person walking along +x at 1 m/s, seen every 0.3 s (a ring: no centroid noise)
        xy = np.array([-2.0 + 0.3 * k, 1.0]) + ring
        p.update(np.column_stack([xy, np.full(len(xy), 0.4)]), T, 0.3)
    obs = Observation(0.0, pose, [], 0.3)
    lin, no = LinSOGM(m).predict(obs, p), NoPreds(m).predict(obs, p)
    assert lin.shape == (41, 3, G.size, G.size)
    cols_now = np.nonzero(lin[0, 2].any(0))[0]
    cols_4s = np.nonzero(lin[40, 2].any(0))[0]
    assert abs((cols_4s.mean() - cols_now.mean()) * G.dl - 4.0) < 0.3  # 1 m/s for 4 s
    assert np.array_equal(no[0, 2], no[40, 2]) and np.array_equal(no[0, 2], lin[0, 2])
    assert lin[0, 0].sum() == 0  # the wall at x = -12 is outside the 95 x 95 grid


def test_linsogm_still_draws_a_walker_that_one_sweep_missed_until_the_track_is_dropped():
    m = _empty_map()
    T = np.eye(4)
    ring = 0.2 * np.stack([np.cos(np.arange(40) * np.pi / 20), np.sin(np.arange(40) * np.pi / 20)], 1)
    obs = Observation(0.0, np.zeros(3), [], 0.1)

    def walked(coast: bool, missed: int) -> tuple[np.ndarray, np.ndarray]:
        """Dynamic layers after 6 sweeps of a walker (+x, 1 m/s, 10 Hz), then after `missed` empty sweeps."""
        p = Perceiver(m, PerceptionConfig(coast=coast))
        for k in range(6):
            p.update(np.column_stack([np.array([-2.0 + 0.1 * k, 1.0]) + ring, np.full(40, 0.4)]), T, 0.1)
        seen = LinSOGM(m).predict(obs, p)[:, 2]
        for _ in range(missed):
            p.update(np.zeros((0, 3)), T, 0.1)
        return seen, LinSOGM(m).predict(obs, p)[:, 2]

    assert not walked(False, 1)[1].any()  # the last sweep's points only: the walker is gone
    seen, coasted = walked(True, 1)
    cols = lambda layer: np.nonzero(layer.any(0))[0].mean()  # noqa: E731
    for t in (0, 10, 40):  # drawn where the walker is now: one step (0.1 m) on from the last sight
        assert abs((cols(coasted[t]) - cols(seen[t])) * G.dl - 0.1) < 0.07
    assert walked(True, 3)[1].any() and not walked(True, 4)[1].any()  # until the track dies (max_unseen 0.3 s)


def test_gtsogm_rasterises_the_given_future():
    m = _empty_map()
    fut = lambda n, dt: (np.array([[[1.0 + k * dt, 0.0]] for k in range(n)]), np.array([0.25]))  # noqa: E731
    s = GtSOGM(m, fut).predict(Observation(0.0, np.array([0.0, 0.0, np.pi / 2]), [], 0.1), None)
    # robot yawed +90 deg: world +x is robot -y, so the person moves down the rows
    rows0, rows4 = np.nonzero(s[0, 2].any(1))[0], np.nonzero(s[40, 2].any(1))[0]
    assert abs((rows0.mean() - rows4.mean()) * G.dl - 4.0) < 0.15
    assert abs(s[0, 2].sum() * G.dl**2 - np.pi * (0.25 + G.dl / 2) ** 2) < 0.03  # disc grown by half a cell


def test_true_future_is_the_future_and_the_rollout_leaves_no_trace():
    a = NavSim(2, "MEDIUM")
    v = np.array([0.4, -0.2])
    path = a.xy + np.outer(np.arange(11) * 0.1, v)
    future, radius = a.true_future(11, path)
    assert future.shape == (11, a.sim.n_people, 2) and radius.shape == (a.sim.n_people,)
    for _ in range(10):
        a.step(v, render=False)
    # stepping after the rollout reproduces it exactly: the crowd (ORCA agents, rng, goals) was restored
    assert np.allclose(future[10], a.people()[0], atol=1e-9)


def test_the_goal_is_its_distance_away_along_paths_the_robot_fits_through():
    """Episode 105 HIGH: measured through gaps narrower than the robot, a goal 9 m away would be 11.6 m for the
    robot (and 24 m along the route that keeps clear of the shelves)."""
    env = NavSim(105, "HIGH", goal_distance=9.0)
    m = env.static_map
    start = np.rint((env.xy - m.origin) / m.resolution).astype(int)[::-1]
    goal = np.rint((env.goal - m.origin) / m.resolution).astype(int)[::-1]
    field = cost_to_go(np.zeros(m.occupied.shape), start, env.robot_blocked, m.resolution, weight=0.0)
    assert abs(field[tuple(goal)] - 9.0) < 0.5
    assert not env.robot_blocked[tuple(goal)]


def test_a_crowd_that_does_not_fit_near_the_robot_still_gets_everyone():
    """Episode 294 HIGH: only 5 of the 6 people meant to start near the robot fit there; the sixth starts
    elsewhere (this crashed a 102-episode benchmark with "world too small for 25 people")."""
    env = NavSim(294, "HIGH")
    xy = env.people()[0]
    assert len(xy) == 25 and np.isfinite(xy).all()
    assert np.hypot(*(xy - env.xy).T).min() > 2.0  # nobody starts on the robot


def test_inattentive_people_walk_into_a_standing_robot_and_the_others_step_aside():
    overlaps = {}
    for frac in (0.0, 1.0):
        env = NavSim(3, "HIGH", inattentive=frac)
        clearances = []
        for _ in range(300):
            env.step(np.zeros(2), render=False)
            clearances.append(env.person_clearance())
        overlaps[frac] = int((np.array(clearances) < 0).sum())
    assert overlaps[0.0] == 0 and overlaps[1.0] > 5
    # the rollout the GtSOGM oracle uses still leaves no trace with inattentive people
    env = NavSim(2, "HIGH", inattentive=0.5)
    future, _ = env.true_future(6, np.repeat(env.xy[None], 6, 0))
    for _ in range(5):
        env.step(np.zeros(2), render=False)
    assert np.allclose(future[5], env.people()[0], atol=1e-9)


def test_the_coarse_oracle_rollout_moves_inattentive_people_as_fast_as_the_exact_one():
    """A coarse rollout (ORCA at 2 sim steps a step) steps the inattentive people's own simulator at the coarse
    step too: at the fine one they would walk half as far in the oracle's future as in the episode."""
    env = NavSim(384, "HIGH", inattentive=1.0)
    still = np.repeat(env.xy[None], 21, 0)
    exact, _ = env.true_future(21, still, stride=1)
    coarse, _ = env.true_future(21, still, stride=2)
    walked = np.hypot(*(exact[-1] - exact[0]).T)
    assert walked.max() > 1.0  # someone walks over the 2 s
    assert np.abs(coarse - exact).max() < 0.25 * walked.max()


def test_short_episode_and_its_replay(tmp_path):
    tr = EpisodeTrace()
    r = run_episode(4, "HIGH", "linsogm", NavConfig(time_limit=1.5, replan_period=0.4, **EXACT), trace=tr)
    assert r.replans == 3 and not r.success and r.time_to_finish == 1.5  # every 0.4 s
    assert 0 <= r.collision_ratio <= r.risk_ratio <= 100 and r.path_length > 0.1
    assert len(tr.plan_xy) == 3 and tr.dynamic_cost[0].shape == (9, G.size, G.size)
    tr.save(tmp_path / "t.npz")
    out = write_recording(load_trace(tmp_path / "t.npz"), tmp_path / "ep.rrd")
    assert out.stat().st_size > 10_000 and out.read_bytes()[:4] == b"RRF2"
    # the same recording from the command line; a file that is no trace is bad input
    assert main(["nav-view", str(tmp_path / "t.npz"), "--out", str(tmp_path / "cli.rrd")]) == 0
    assert (tmp_path / "cli.rrd").read_bytes()[:4] == b"RRF2"
    (tmp_path / "x.npz").write_bytes(b"not an npz")
    assert main(["nav-view", str(tmp_path / "x.npz"), "--out", str(tmp_path / "x.rrd")]) == 2


def test_the_navigator_renders_and_hands_a_network_the_sweeps_of_its_window(monkeypatch):
    calls = []

    class FakePredictor:  # a run with 3 input sweeps and occupancy history 0.5 and 1.0 s back
        config = types.SimpleNamespace(grid=GridConfig(history_steps=(10, 5)))

        @classmethod
        def from_run(cls, run):
            return cls()

        def predict_frames(self, frames, poses, tracks=None):
            calls.append(([None if f is None else round(f.stamp, 6) for f in frames], poses))
            return np.zeros((41, 3, G.size, G.size), np.float32)

        def for_risk(self, probs):
            return probs

    monkeypatch.setattr(predictors, "Predictor", FakePredictor)
    r = run_episode(4, "LOW", "deepsogm", NavConfig(time_limit=2.0, replan_period=0.4, **EXACT), run="run")
    assert r.replans == 5 and len(calls) == 5  # every 0.4 s, each with the run's 3 sweeps in place
    for k, (stamps, poses) in enumerate(calls):
        step = 4 * (k + 1) - 1  # the sim step the replan follows
        ago = [None if t is None else round(stamps[-1] - t, 3) for t in stamps]
        assert ago == [round(s * 0.1, 3) if step >= s else None for s in (10, 5, 2, 1, 0)]
        assert poses.shape == (5, 4, 4)  # a sweep from before the start is None (its pose any)
    assert calls[-1][0][0] is not None and calls[0][0][:2] == [None, None]


def test_the_tracker_reads_every_lidar_sweep_whatever_the_replan_period(monkeypatch):
    update = Perceiver.update
    for every_sweep, step in ((True, 0.1), (False, 0.4)):
        dts = []
        monkeypatch.setattr(Perceiver, "update", lambda self, p, T, dt: (dts.append(dt), update(self, p, T, dt)))
        r = run_episode(4, "LOW", "linsogm", NavConfig(time_limit=2.0, replan_period=0.4,
                                                              track_every_sweep=every_sweep, **EXACT))
        assert r.replans == 5
        assert len(dts) == (20 if every_sweep else 5)
        assert np.allclose(dts[1:], step)  # the first sweep has no track to move on


def test_the_robot_drives_a_plan_only_once_its_latency_has_passed(monkeypatch):
    driven = []  # (sim time, time of the sweep the driven plan was made from)
    command = Navigator.command

    def logged(self, v):
        out = command(self, v)
        driven.append((self.env.time, None if self.driven is None else self.driven[2]))
        return out

    monkeypatch.setattr(Navigator, "command", logged)
    r = run_episode(4, "LOW", "linsogm", NavConfig(time_limit=1.6, replan_period=0.2, latency=0.3, **EXACT))
    assert r.replans == 8
    for t, t_plan in driven:
        if t < 0.2 + 0.3 - 1e-9:  # the first plan (from the sweep at 0.2 s) is not driven yet: the robot stands
            assert t_plan is None
        else:  # the newest plan whose latency has passed, never a newer one
            assert t - 0.3 - 0.2 < t_plan + 1e-9 <= t - 0.3 + 2e-9
    assert driven[-1][1] is not None
    with pytest.raises(SogmError, match="latency"):
        run_episode(4, "LOW", "nopreds", NavConfig(time_limit=0.5, latency=0.15, **EXACT))
    with pytest.raises(SogmError, match="network_latency"):
        run_episode(4, "LOW", "nopreds", NavConfig(time_limit=0.5, network_latency=-0.1, **EXACT))


def test_episodes_run_before_a_new_setting_existed_resume(tmp_path):
    args = ["nav", "--episodes", "1", "--predictor", "nopreds", "--time-limit", "0.5", "--crowd", "LOW",
            "--out", str(tmp_path)] + EXACT_ARGS
    assert main(args) == 0
    recorded = tmp_path / "nopreds" / "config.json"
    settings = json.loads(recorded.read_text())
    del settings["nav"]["latency"]  # as written before NavConfig.latency was added
    recorded.write_text(json.dumps(settings))
    assert main(args) == 0  # the new field's default is the old behaviour
    assert main(args + ["--latency", "0.1"]) == 2  # but another value is another experiment
    # a field whose default changed the episodes reads as the behaviour before it: the route saw walls only
    del settings["nav"]["crowd_route"]
    recorded.write_text(json.dumps(settings))
    assert main(args) == 2
    assert main(args + ["--set", "crowd_route=0"]) == 0


def test_nav_cli_quick_run_resumes_and_rejects_bad_requests(tmp_path):
    args = ["nav", "--episodes", "1", "--predictor", "nopreds", "--time-limit", "0.9", "--crowd", "LOW",
            *EXACT_ARGS, "--out", str(tmp_path)]
    assert main(args) == 0
    ep = json.loads((tmp_path / "nopreds" / "0000_LOW.json").read_text())
    assert ep["replans"] == 4 and ep["predictor"] == "nopreds" and ep["contacts"] == []
    assert (tmp_path / "table.md").read_text().startswith("| predictor")
    assert (tmp_path / "metrics.png").read_bytes()[:4] == b"\x89PNG"
    assert main(args) == 0  # resumes from the json without rerunning
    # two episodes in two processes: the same results as one process, episode for episode
    two = ["nav", "--episodes", "2", "--predictor", "nopreds", "--time-limit", "0.9", "--crowd", "LOW", *EXACT_ARGS]
    assert main(two + ["--out", str(tmp_path / "one")]) == 0
    assert main(two + ["--out", str(tmp_path / "two"), "--workers", "2"]) == 0
    same = [[replace(r, plan_ms=0.0) for r in read_episodes(tmp_path / d / "nopreds")] for d in ("one", "two")]
    assert len(same[0]) == 2 and same[0] == same[1]  # all but the planner's wall time
    assert main(args + ["--inattentive", "0.5"]) == 2  # other settings would mix two experiments in one table
    recorded = tmp_path / "nopreds" / "config.json"
    old = json.loads(recorded.read_text())
    del old["episode_version"]  # a folder from before the episodes' goals changed
    recorded.write_text(json.dumps(old))
    with pytest.raises(SogmError, match="episode version 1"):
        run_many("nopreds", [(0, "LOW")], NavConfig(time_limit=0.9, **EXACT), tmp_path)
    assert main(["nav", "--episodes", "1", "--predictor", "deepsogm", "--out", str(tmp_path / "d")]) == 2
    assert main(["nav", "--episodes", "0", "--out", str(tmp_path / "z")]) == 2
    # a run that is not one is refused before a folder is made or a worker starts
    with pytest.raises(SogmError, match="not a run folder"):
        run_many("deeplinsogm", [(0, "LOW")], NavConfig(), tmp_path / "r", run=str(tmp_path / "nothing"), workers=2)
    assert not (tmp_path / "r").exists()
    # settings no episode can run with are named, all at once
    with pytest.raises(SogmError, match="replan_period must be > 0.*latency must be >= 0"):
        NavConfig(replan_period=-0.2, latency=-0.1)
    assert main(args[:-2] + ["--out", str(tmp_path / "n"), "--replan-period", "0"]) == 2


QUICK = ["nav", "--episodes", "1", "--predictor", "nopreds", "--time-limit", "0.5", "--crowd", "LOW", *EXACT_ARGS]


def test_nav_settings_from_a_file_and_set_reach_the_episodes(tmp_path):
    out = tmp_path / "o"
    assert main(QUICK + ["--out", str(out), "--set", "planner.w_time=2", "--set", "perception.coast=false",
                         "--set", "replan_period=0.4"]) == 0
    nav = json.loads((out / "nopreds" / "config.json").read_text())["nav"]
    assert nav["planner"]["w_time"] == 2.0 and nav["perception"]["coast"] is False and nav["replan_period"] == 0.4
    assert nav["planner"]["v_max"] == NavConfig().planner.v_max  # the fields not named keep their defaults
    assert json.loads((out / "nopreds" / "0000_LOW.json").read_text())["replans"] == 1  # one in 0.5 s at 0.4 s
    # a file applies after the flags (--time-limit 0.5), --set after the file
    settings = {"time_limit": 0.9, "replan_period": 0.3, "risk": {"kernel_power": 2}}
    (tmp_path / "nav.json").write_text(json.dumps(settings))
    file_out = tmp_path / "f"
    assert main(QUICK + ["--out", str(file_out), "--config", str(tmp_path / "nav.json"),
                         "--set", "replan_period=0.1"]) == 0
    nav = json.loads((file_out / "nopreds" / "config.json").read_text())["nav"]
    assert (nav["time_limit"], nav["replan_period"], nav["risk"]["kernel_power"]) == (0.9, 0.1, 2.0)
    assert json.loads((file_out / "nopreds" / "0000_LOW.json").read_text())["replans"] == 9


def test_configs_nav_json_is_the_default_navigation_config():
    path = Path(__file__).resolve().parents[1] / "configs" / "nav.json"
    assert json.loads(path.read_text()) == json.loads(json.dumps(asdict(NavConfig())))
    assert settings_from_args(NavConfig(time_limit=1.0), path, None) == NavConfig()


@pytest.mark.parametrize("bad, named", [(["--set", "planner.w_tme=2"], "planner.w_tme"),
                                        (["--set", "replan_perod=0.4"], "replan_perod"),
                                        (["--set", "planner.w_time"], "planner.w_time"),
                                        (["--set", "replan_period=0"], "replan_period"),
                                        (["--config", "missing.json"], "missing.json")])
def test_an_unknown_or_bad_setting_is_named_before_any_folder_is_made(tmp_path, capsys, bad, named):
    out = tmp_path / "o"
    assert main(QUICK + ["--out", str(out)] + bad) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("sogm nav: error:") and named in err
    assert not out.exists()


def test_nav_workers_end_with_a_killed_parent(tmp_path):
    """`sogm nav --workers 2` killed outright (SIGKILL, as by a job scheduler) leaves no worker running."""
    out = tmp_path / "o"
    cmd = [sys.executable, "-m", "sogm.cli", "nav", "--episodes", "6", "--predictor", "nopreds", "--crowd", "LOW",
           "--workers", "2", *EXACT_ARGS, "--out", str(out)]
    parent = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    children = []
    while time.time() < deadline and len(children) < 2:  # the two workers have started
        time.sleep(0.5)
        listed = Path(f"/proc/{parent.pid}/task/{parent.pid}/children").read_text().split()
        children = [int(c) for c in listed if "spawn_main" in Path(f"/proc/{c}/cmdline").read_text()]
    assert len(children) == 2
    parent.send_signal(signal.SIGKILL)
    parent.wait()
    time.sleep(3)
    alive = []
    for c in children:
        try:
            os.kill(c, 0)
            alive.append(c)
        except ProcessLookupError:
            pass
    for c in alive:
        os.kill(c, signal.SIGKILL)
    assert not alive


def test_fit_grid_centres_other_grid_sizes():
    small = np.zeros((21, 3, 51, 51), np.float32)
    small[:, 2, 25, 25] = 1.0
    big = fit_grid(small, G)
    assert big.shape == (41, 3, G.size, G.size) and big[40, 2, 47, 47] == 1.0 and big.sum() == 41
    assert fit_grid(np.ones((41, 3, 121, 121), np.float32), G).shape == (41, 3, G.size, G.size)


def test_deepsogm_feeds_the_sweeps_its_run_was_trained_on_and_keeps_the_map(monkeypatch):
    seen = {}

    class FakePredictor:
        window = 3  # the run's grid.n_input_frames
        history = ()  # and its grid.history_steps
        tracked = False  # and its grid.track_velocity

        @classmethod
        def from_run(cls, run):
            return cls()

        @property
        def config(self):
            return types.SimpleNamespace(grid=GridConfig(n_input_frames=self.window, history_steps=self.history,
                                                         track_velocity=self.tracked))

        def predict_frames(self, frames, poses, tracks=None):
            seen["stamps"], seen["poses"] = [None if f is None else f.stamp for f in frames], poses.shape
            seen["tracks"] = tracks
            out = np.zeros((41, 3, G.size, G.size), np.float32)
            out[:, 2, 10, 10] = 0.9
            return out

        def for_risk(self, probs):  # the risk maps' scale (a calibration) is the predictor's to apply
            seen["for_risk"] = True
            return probs * 0.5

    monkeypatch.setattr(predictors, "Predictor", FakePredictor)
    occ = np.zeros((200, 200), bool)
    occ[100, 100] = True  # an obstacle at world (0, 0)
    m = StaticMap(occ, np.array([-12.0, -12.0]), 0.12)
    net = DeepSOGM(m, "run")
    frames = [Frame(float(i), np.zeros((5, 3), np.float32)) for i in range(4)]
    pose = np.array([0.0, 0.0, 0.0])
    obs = Observation(3.0, pose, [np.eye(4)] * 3, 0.1, frames[1:])
    s = net.predict(obs, Perceiver(m))
    assert seen["stamps"] == [1.0, 2.0, 3.0] and seen["poses"] == (3, 4, 4)
    assert s[5, 2, 10, 10] == pytest.approx(0.45) and s[0, 0, 47, 47] == 1.0  # network dynamic (on the risk
    assert seen["for_risk"]  # scale) + map static
    early = net.predict(Observation(0.0, pose, [None, None, np.eye(4)], 0.1, [None, None, frames[0]]), Perceiver(m))
    assert early[:, 2].sum() == 0  # before 3 sweeps exist it falls back to NoPreds (nothing perceived here)

    # a person the lidar sees 1 m ahead and the network misses: occupied at t = 0, the future is the network's
    seen_by_lidar = Perceiver(m)
    xy = _blob([1.0, 0.0])
    T = np.eye(4)
    T[2, 3] = 0.6
    seen_by_lidar.update(np.column_stack([xy, np.full(len(xy), 0.4)]), T, 0.1)
    person = (G.size // 2, G.size // 2 + round(1.0 / G.dl))  # (row, col) of robot-frame (1, 0)
    s = net.predict(obs, seen_by_lidar)
    assert s[0, 2][person] == 1.0 and s[1:, 2][:, person[0], person[1]].max() == 0.0
    assert s[5, 2, 10, 10] == pytest.approx(0.45)
    s = DeepSOGM(m, "run", observed_present=False).predict(obs, seen_by_lidar)
    assert s[0, 2][person] == 0.0

    # a run trained on 0.4 s of lidar and 2 s of occupancy history asks the navigator for those sweeps; one from
    # before the episode began reaches it as None
    FakePredictor.window, FakePredictor.history = 5, (20, 10)
    longer = DeepSOGM(m, "run")
    assert longer.frame_steps == (20, 10, 4, 3, 2, 1, 0) and NoPreds(m).frame_steps == (0,)
    frames = [None] + [Frame(float(i), np.zeros((5, 3), np.float32)) for i in range(6)]
    longer.predict(Observation(5.0, pose, [None] + [np.eye(4)] * 6, 0.1, frames), Perceiver(m))
    assert seen["stamps"] == [None, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0] and seen["poses"] == (7, 4, 4)
    assert seen["tracks"] is None

    # a run trained on tracked velocities reads the perceiver's: a walker tracked over three sweeps at 1 m/s
    FakePredictor.window, FakePredictor.history, FakePredictor.tracked = 3, (), True
    tracking, walker = DeepSOGM(m, "run"), Perceiver(m)
    for k in range(3):
        xy = _blob([1.0 + 0.1 * k, 0.0])
        walker.update(np.column_stack([xy, np.full(len(xy), 0.4)]), T, 0.1)
    tracking.predict(obs, walker)
    xy, v = seen["tracks"]
    assert np.array_equal(xy, walker.last_new) and len(xy) > 0
    assert np.allclose(v, [1.0, 0.0], atol=0.05)

    # DeepLinSOGM: the tracker's walker, 2 s ahead, stays fully occupied beside what the network forecasts
    both, lin = DeepLinSOGM(m, "run").predict(obs, walker), LinSOGM(m).predict(obs, walker)
    assert lin[20, 2].sum() > 0 and both[20, 2][lin[20, 2] > 0].min() == 1.0
    assert np.array_equal(both[:, 2], np.maximum(lin[:, 2], tracking.predict(obs, walker)[:, 2]))
    assert both[5, 2, 10, 10] == pytest.approx(0.45) and both[0, 0, 47, 47] == 1.0


def test_a_forecast_carried_forward_keeps_its_people_where_they_were_in_the_world():
    h = G.size // 2
    then = np.zeros((G.n_steps, G.size, G.size), np.float32)
    then[:, h, h + 10] = np.arange(G.n_steps)  # world (1.2, 0) from the robot at the origin, layer k holds k
    # 0.3 s later the robot has turned left by 90 degrees: the cell is 1.2 m to its right, 3 layers on
    now = carried_forward(then, np.zeros(3), np.array([0.0, 0.0, np.pi / 2]), 3, G)
    assert now[:, h - 10, h].tolist() == [min(k + 3, G.n_steps - 1) for k in range(G.n_steps)]
    assert np.count_nonzero(now[5]) == 1
    # and 0.6 m on along x: 5 cells nearer; what the old grid did not cover is empty
    now = carried_forward(then, np.zeros(3), np.array([0.6, 0.0, 0.0]), 0, G)
    assert now[7, h, h + 5] == 7 and now[:, :, -5:].max() == 0
    assert np.array_equal(carried_forward(then, np.zeros(3), np.zeros(3), 0, G), then)


def test_a_network_beside_the_planner_hands_each_replan_the_newest_forecast_old_enough(monkeypatch):
    class StampedForecast:  # layer k of the forecast of the sweep at time s holds s + k / 100 at world (1.2, 0)
        @classmethod
        def from_run(cls, run):
            return cls()

        config = types.SimpleNamespace(grid=GridConfig())

        def predict_frames(self, frames, poses, tracks=None):
            out = np.zeros((41, 3, G.size, G.size), np.float32)
            out[:, 2, G.size // 2, G.size // 2 + 10] = frames[-1].stamp + np.arange(41) / 100
            return out

        def for_risk(self, probs):
            return probs

    monkeypatch.setattr(predictors, "Predictor", StampedForecast)
    m = StaticMap(np.zeros((200, 200), bool), np.array([-12.0, -12.0]), 0.12)
    n = len(G.window_steps)

    def obs(t, x):  # the robot at (x, 0) at time t, with its sweeps
        frames = [Frame(t, np.zeros((5, 3), np.float32))] * n
        return Observation(t, np.array([x, 0.0, 0.0]), [np.eye(4)] * n, 0.1, frames)

    h = G.size // 2
    beside, inline = DeepSOGM(m, "run", network_latency=0.2), DeepSOGM(m, "run")
    assert beside.predict(obs(1.0, 0.0), Perceiver(m))[:, 2].max() == 0  # nothing has reached the planner yet
    now = beside.predict(obs(1.2, 0.6), Perceiver(m))[:, 2]
    # the forecast of the sweep at 1.0 s, two steps on, where that person is from the robot 0.6 m further on
    assert now[:, h, h + 5] == pytest.approx(1.0 + np.minimum(np.arange(41) + 2, 40) / 100)
    assert np.count_nonzero(now) == 41
    assert inline.predict(obs(1.2, 0.6), Perceiver(m))[:, 2][:, h, h + 10] == pytest.approx(1.2 + np.arange(41) / 100)
    assert len(beside.forecasts) == 2  # the newest that reached the planner, and the one not yet arrived
    assert beside.network_s > 0
    same = DeepSOGM(m, "run", network_latency=0.0)  # one that arrives at once is the network in the replan
    assert np.array_equal(same.predict(obs(1.2, 0.6), Perceiver(m)), inline.predict(obs(1.2, 0.6), Perceiver(m)))


def test_deepflowsogm_moves_what_the_lidar_sees_along_the_network_s_own_motion_field(monkeypatch):
    class FlowNet:  # every cell moves at 1 m/s along the robot's x; the occupancy forecast is empty
        model = types.SimpleNamespace(flow_head=object())
        config = types.SimpleNamespace(grid=GridConfig())

        @classmethod
        def from_run(cls, run):
            return cls()

        def predict_frames(self, frames, poses, tracks=None):
            g = self.config.grid
            self.last_flow = torch.zeros(1, 2, g.size, g.size)
            self.last_flow[:, 0] = 1.0 * g.dt / g.dl  # cells per step
            return np.zeros((41, 3, g.size, g.size), np.float32)

        def for_risk(self, probs):
            return probs

    monkeypatch.setattr(predictors, "Predictor", FlowNet)
    m = StaticMap(np.zeros((200, 200), bool), np.array([-12.0, -12.0]), 0.12)
    pose = np.array([0.0, 0.0, np.pi / 2])  # the robot looks along world +y
    n = len(G.window_steps)
    obs = Observation(1.0, pose, [np.eye(4)] * n, 0.1, [Frame(1.0, np.zeros((5, 3), np.float32))] * n)
    seen = Perceiver(m)
    xy = _blob([0.0, 1.0])  # a person 1 m ahead of the robot
    T = np.eye(4)
    T[2, 3] = 0.6
    seen.update(np.column_stack([xy, np.full(len(xy), 0.4)]), T, 0.1)
    s = DeepFlowSOGM(m, "run").predict(obs, seen)[:, 2]
    h, cells = G.size // 2, round(1.0 / G.dl)
    # 2 s on, the person is 3 m ahead of the robot (robot-frame x), where the lidar saw them at t = 0
    assert s[0, h, h + cells] == 1.0 and s[20, h, h + 3 * cells] == 1.0 and s[20, h, h + cells] == 0.0
    # beside the planner: the perceived present alone until the first flow arrives, then that flow moves the
    # newest sweep's points
    beside = DeepFlowSOGM(m, "run", network_latency=0.2)
    assert np.array_equal(beside.predict(obs, seen), NoPreds(m).predict(obs, seen))
    later = Observation(1.2, pose, obs.sensor_poses, 0.1, obs.raw_frames)
    assert np.array_equal(beside.predict(later, seen)[:, 2], s)
    FlowNet.model = types.SimpleNamespace(flow_head=None)
    with pytest.raises(SogmError, match="flow head"):
        DeepFlowSOGM(m, "run")


def test_contact_log_tells_a_walker_from_behind_from_a_robot_cutting_across():
    log, dt = ContactLog(0.1), 0.1
    radius = np.array([0.25, 0.25])
    for k in range(40):  # robot at 0.5 m/s along +x; person 0 overtakes it from behind at 1.5 m/s, looking ahead
        t = k * dt
        robot = np.array([0.5 * t, 0.0])
        people = np.array([[-1.5 + 1.5 * t, 0.0], [0.5 * t + 0.1, 5.0]])  # person 1 walks beside, never touches
        gaps = np.hypot(*(people - robot).T) - radius - 0.3
        log.update(t, gaps, robot, 0.0, 0.5, people, np.array([[1.5, 0.0], [0.5, 0.0]]), np.zeros(2),
                   np.array([True, False]))
    assert len(log.events) == 1 and not log.touching
    e = log.events[0]
    # gap < 0 while the person is within 0.55 m of the robot: 1.1 m of relative travel at 1 m/s
    assert e["approach_deg"] == pytest.approx(180.0) and e["in_view_deg"] == pytest.approx(0.0)
    assert e["inattentive"] and e["person_speed"] == pytest.approx(1.5)
    assert e["duration"] == pytest.approx(1.1, abs=0.11)
    # a standing person the robot drives into from their side: ahead of the robot, beside the person's gaze
    log2 = ContactLog(0.1)
    log2.update(0.0, np.array([-0.1]), np.zeros(2), 0.0, 0.8, np.array([[0.45, 0.0]]), np.zeros((1, 2)),
                np.array([np.pi / 2]), np.array([False]))
    assert log2.events[0]["approach_deg"] == pytest.approx(0.0) and log2.events[0]["in_view_deg"] == pytest.approx(90.0)
    eps = [EpisodeResult(0, "HIGH", "a", 2, True, 9.0, 1.0, 1.0, 0.0, 0.0, 9.0, 20, 1.0, log.events + log2.events)]
    s = contact_summary(eps)
    assert s["contacts"] == 2 and s["contacts_from_behind"] == pytest.approx(50.0)


def test_a_seed_range_split_across_processes_runs_the_same_episodes():
    whole = episode_plan(51, 151)
    assert episode_plan(26, 151) + episode_plan(25, 177) == whole
    assert [c for _, c in whole[:3]] == ["LOW", "MEDIUM", "HIGH"]  # the crowd levels still cycle
    assert episode_plan(4, 7, ("LOW",)) == [(s, "LOW") for s in range(7, 11)]


def test_collision_intervals_cover_the_mean_and_pair_the_same_episodes():
    def ep(seed, collision, predictor="a"):
        return EpisodeResult(seed, "HIGH", predictor, 5, True, 10.0, collision, collision, 0.0, 0.0, 9.0, 20, 1.0)

    rare = [0.0] * 45 + [10.0] * 5  # collisions come in a few long contacts
    lo, hi = bootstrap_mean_ci(rare)
    assert lo < 1.0 < hi and hi - lo > 0.8  # the mean of 1 % is uncertain by a large factor
    assert bootstrap_mean_ci([2.0] * 10) == (2.0, 2.0)
    s = summarise([ep(i, v) for i, v in enumerate(rare)])
    assert s["collision_ratio"] == pytest.approx(1.0) and s["collision_ratio_ci95"] == (lo, hi)
    # half the collisions of b on every one of the same worlds: the ratio is 0.5, whatever the resampling
    b = [ep(i, v, "b") for i, v in enumerate(rare)]
    a = [ep(i, v / 2) for i, v in enumerate(rare)] + [ep(99, 50.0)]  # an episode b never ran does not count
    assert paired_ratio(a, b, "collision_ratio") == pytest.approx((0.5, 0.5, 0.5))
    assert np.isnan(paired_ratio(a, [ep(0, 0.0, "b")], "collision_ratio")[0])  # nothing to divide by


def test_runs_written_apart_compare_on_their_common_episodes(tmp_path):
    def write(folder, seeds, collision):
        folder.mkdir(parents=True)
        (folder / "config.json").write_text("{}")  # run_many's settings record is not an episode
        for s in seeds:
            r = EpisodeResult(s, "LOW", folder.name, 5, True, 10.0, collision, collision, 0.0, 0.0, 9.0, 20, 1.0)
            (folder / f"{s:04d}_LOW.json").write_text(json.dumps(asdict(r)))
        return folder

    # one run split into two seed ranges, the other in one process with an extra episode
    a = read_episodes(write(tmp_path / "a1" / "nopreds", [1, 2], 2.0)) + read_episodes(
        write(tmp_path / "a2" / "nopreds", [3], 2.0))
    b = read_episodes(write(tmp_path / "b" / "deepsogm", [1, 2, 3, 4], 1.0))
    text = compare_table({"a": a, "b": b}, ["a"])
    assert "3 common episodes" in text
    # episode 4 does not count
    assert "| b | 100.0 | 1.00 | 3 | 0.50x (0.50-0.50) | 10.00 | 1.00x (1.00-1.00, 3) |" in text
    # time to finish pairs the episodes both reached: b's failure and its slow episode 4 are left out
    b_times = [EpisodeResult(s, "LOW", "b", 5, ok, t, 0.0, 0.0, 0.0, 0.0, 9.0, 20, 1.0)
               for s, ok, t in [(1, True, 12.0), (2, False, 35.0), (4, True, 30.0)]]
    assert paired_time_ratio(b_times, a) == (pytest.approx(1.2),) * 3 + (1,)
    # the interval resamples the episodes both reached: one 10 % slower, one 30 % slower
    two = [EpisodeResult(s, "LOW", "b", 5, True, t, 0.0, 0.0, 0.0, 0.0, 9.0, 20, 1.0)
           for s, t in [(1, 11.0), (2, 13.0)]]
    ratio, lo, hi, count = paired_time_ratio(two, a)
    assert (ratio, lo, hi, count) == (pytest.approx(1.2), pytest.approx(1.1), pytest.approx(1.3), 2)
    # per crowd level: a MEDIUM episode that only b failed shows in b's MEDIUM cell alone
    medium = EpisodeResult(1, "MEDIUM", "b", 5, False, 35.0, 3.0, 0.0, 40.0, 0.0, 9.0, 20, 1.0)
    per_crowd = crowd_table({"a": a + [EpisodeResult(1, "MEDIUM", "a", 5, True, 10.0, 0.0, 0.0, 0.0, 0.0, 9.0,
                                                     20, 1.0)], "b": b + [medium]})
    assert "| LOW (3) | MEDIUM (1) |" in per_crowd
    assert "| b | 100 / 1.00 / 0.0 | 0 / 3.00 / 40.0 |" in per_crowd
    # replicates (the same episodes by policies of two training seeds) pair position by position
    reps = {n: pooled([read_episodes(write(tmp_path / f"{n}{k}" / "p", [1, 2], v)) for k, v in enumerate(vals)])
            for n, vals in (("r", (2.0, 4.0)), ("q", (1.0, 4.0)))}
    assert "| r | 100.0 | 3.00 | 4 | 1.20x (1.00-2.00) |" in compare_table(reps, ["q"])
    with pytest.raises(SogmError, match="share no episode"):
        compare_table({"a": a, "c": read_episodes(write(tmp_path / "c" / "x", [7], 1.0))}, ["a"])
    with pytest.raises(SogmError, match="no episodes"):
        read_episodes(tmp_path / "empty")
    (tmp_path / "b" / "deepsogm" / "0005_LOW.json").write_text('{"seed": 5')  # cut short
    with pytest.raises(SogmError, match="0005_LOW.json"):
        read_episodes(tmp_path / "b" / "deepsogm")


def test_the_constant_velocity_oracle_moves_everyone_on_at_their_true_velocity():
    env = NavSim(5, "HIGH", inattentive=0.5)
    for _ in range(10):  # let people get walking
        env.step(np.zeros(2), render=False)
    nav = Navigator(env, "gtlinsogm", NavConfig(**EXACT))
    xy, radius = nav.future_at_constant_velocity(21, 0.1)
    now = env.sim.agents()
    assert xy.shape == (21, env.sim.n_people, 2) and np.array_equal(radius, now["radius"])
    assert np.allclose(xy[0], now["xy"]) and np.allclose(xy[20] - xy[0], 2.0 * now["vel"])
    assert np.hypot(*now["vel"].T).max() > 0.3  # somebody walks
    env.step(np.zeros(2), render=False)
    assert np.abs(env.people()[0] - xy[1]).max() < 0.1  # one 0.1 s step ahead, nearly the truth (people turn)



def test_the_robot_blind_oracle_is_the_crowd_s_own_future_without_the_robot():
    env = NavSim(5, "HIGH", inattentive=0.25)
    for _ in range(10):
        env.step(np.zeros(2), render=False)
    nav = Navigator(env, "gtblindsogm", NavConfig(**EXACT))
    blind, radius = nav.future_without_robot(41, 0.1)
    assert blind.shape == (41, env.sim.n_people, 2) and np.allclose(blind[0], env.people()[0])
    with_robot, _ = env.true_future(41, np.repeat(env.xy[None], 41, 0))
    far, _ = env.true_future(41, np.repeat(env.xy[None] + 500.0, 41, 0))
    # people make way for a robot standing among them, and for no robot at all the same as for one far away
    assert np.abs(with_robot - blind).max() > 0.05 and np.abs(far - blind).max() < 1e-9


def test_episodes_can_run_among_people_with_routines():
    from sogm.navigation.simenv import NavSim

    random_crowd, intent = NavSim(7, "MEDIUM"), NavSim(7, "MEDIUM", crowd_behaviour="intent")
    assert np.allclose(random_crowd.people()[0], intent.people()[0])  # the same people, starts and robot
    assert np.allclose(random_crowd.xy, intent.xy) and np.allclose(random_crowd.goal, intent.goal)
    for _ in range(30):
        random_crowd.step(np.zeros(2), render=False)
        intent.step(np.zeros(2), render=False)
    assert not np.allclose(random_crowd.people()[0], intent.people()[0])  # they head for other places
    with pytest.raises(SogmError, match="crowd_behaviour"):
        NavConfig(crowd_behaviour="herd")


def test_the_route_counts_people_who_stay_and_forgets_them_slowly():
    env = NavSim(3, "LOW")
    nav = Navigator(env, "nopreds", NavConfig(crowd_route=10.0, crowd_memory=5.0, **EXACT))
    here = tuple(np.rint((env.xy - nav.map.origin) / nav.map.resolution).astype(int)[::-1])
    walls_only = nav.global_ctg[here]
    size = G.size
    centres = cell_centres_world(env.pose, G)
    ij = np.rint((centres - nav.map.origin) / nav.map.resolution).astype(int)
    h, w = nav.crowd.shape
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < w) & (ij[..., 1] >= 0) & (ij[..., 1] < h)
    passing = np.zeros((41, size, size), np.float32)
    passing[0] = 1.0  # everyone around the robot now, nobody a tenth of a second later
    nav.remember_crowd(passing, ij, inside)
    passed_by = nav.cost_to_go()[here]
    staying = np.ones((41, size, size), np.float32)
    nav.remember_crowd(staying, ij, inside)
    jammed = nav.cost_to_go()[here]
    assert walls_only < passed_by < walls_only + 0.1 * (jammed - walls_only)
    for _ in range(50):  # 5 s looking elsewhere: the jam fades to 1/e
        env.step(np.zeros(2), render=False)
    nav.remember_crowd(staying, ij, np.zeros_like(inside))
    seen = ij[inside]
    assert np.isclose(nav.crowd[seen[:, 1], seen[:, 0]].max(), np.exp(-1.0), rtol=1e-3)
    assert walls_only < nav.cost_to_go()[here] < jammed
    with pytest.raises(SogmError, match="crowd_route must be >= 0"):
        NavConfig(crowd_route=-1.0)
    with pytest.raises(SogmError, match="crowd_memory must be > 0"):
        NavConfig(crowd_memory=0.0)
