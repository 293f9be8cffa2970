"""sogm.rl: the fast navigation environment (Gymnasium's checker, termination and truncation, reward terms, the
planar scan against the 3D simulator's lidar), PPO end to end, the policy in the full simulator, and the reward
search's resume."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from sogm.commands import run_command
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.navigation.config import NavConfig
from sogm.navigation.runner import read_episode
from sogm.rl.config import EnvConfig, ForecastConfig, RobotConfig, ScanConfig
from sogm.rl.env import NavEnv
from sogm.rl.evaluate import evaluate, summary
from sogm.rl.full_sim import BAND, deskew, policy_scan, run_policy_many, sweep_scan
from sogm.rl.raycast import cast, static_scene
from sogm.rl.rewards import TERMS
from sogm.rl.search import SearchConfig, run_search
from sogm.rl.train import PPOConfig, load_model, load_policy, train
from sogm.simulator import Simulation
from sogm.viz.nav_view import load_trace

SMALL = EnvConfig(seed=1000, episodes=2, cache=2)
TINY_PPO = PPOConfig(envs=2, n_steps=64, batch_size=64, n_epochs=1, net_arch=(32, 32))


@pytest.mark.parametrize("cfg", [SMALL, dataclasses.replace(SMALL, forecast=ForecastConfig(source="linear"),
                                                            robot=RobotConfig(drive="holonomic"))])
def test_gymnasium_env_checker_passes(cfg):
    check_env(NavEnv(cfg), skip_render_check=True)


def test_time_limit_truncates_and_the_goal_terminates():
    env = NavEnv(dataclasses.replace(SMALL, time_limit=0.5))
    env.reset(seed=0)
    ends = [env.step(np.array([-0.33, 0.0]))[2:4] for _ in range(5)]  # v = 0: standing still
    assert ends[:4] == [(False, False)] * 4 and ends[4] == (False, True)
    env = NavEnv(dataclasses.replace(SMALL, goal_tolerance=100.0))
    env.reset(seed=0)
    _, reward, terminated, truncated, info = env.step(env.action_space.sample())
    assert terminated and not truncated and info["success"] and info["reward_terms"]["goal"] == 10.0


def test_a_collision_terminates_in_training_and_is_counted_in_evaluation():
    for end in (True, False):
        env = NavEnv(dataclasses.replace(SMALL, terminate_on_collision=end))
        env.reset(seed=0, options={"episode": (1002, "HIGH")})
        env.xy = env.ep.nav.sim.crowd.state.xy[0] + 0.05  # the robot inside someone
        _, _, terminated, truncated, info = env.step(np.zeros(2))
        assert info["collided"] and terminated == end and not truncated
        if end:
            assert info["reward_terms"]["collision"] == -10.0 and not info["success"]


def test_reward_terms_are_logged_per_episode_and_sum_to_the_return():
    env = NavEnv(dataclasses.replace(SMALL, time_limit=4.0, reward=dataclasses.replace(
        SMALL.reward, time=0.01, social=0.5)))
    env.reset(seed=3)
    total, info, done = 0.0, {}, False
    rng = np.random.default_rng(0)
    while not done:
        _, r, term, trunc, info = env.step(rng.uniform(-1, 1, 2))
        total += r
        done = term or trunc
    assert set(info["reward_terms"]) == set(TERMS)
    assert sum(info["reward_terms"].values()) == pytest.approx(total, abs=1e-9)
    assert info["reward_terms"]["time"] == pytest.approx(-0.01 * info["measures"]["steps"])


def _sweep_at_rest(seed: int) -> tuple[Simulation, np.ndarray]:
    sim = Simulation(seed=seed, crowd="LOW", session_index=1, drive="xy", vibration_deg=0.0, inattentive=0.25)
    T = sim.robot_pose.copy()
    sim.step((0.0, 0.0), render=True)
    return sim, np.array([T[0, 3], T[1, 3], np.arctan2(T[1, 0], T[0, 0])])


@pytest.mark.parametrize("seed", [10000, 10001])
def test_planar_scan_agrees_with_the_3d_lidar_horizontal_ring(seed):
    """The 'slice' scan against the VLP-32C's 0-degree ring at the same pose and world, one beam per column: the
    static returns agree within 5 cm (the sensor's range noise is 1.5 cm), glass panes aside (the 3D lidar sees
    through most of them)."""
    sim, pose = _sweep_at_rest(seed)
    sw, C = sim.last_sweep, sim.preset.columns
    scene = static_scene(sim.world, "slice", sim.preset.height)
    ranges, hit = cast(pose[:2], pose[2], C, sim.preset.max_range, scene)
    sel = (sw.ring == list(sim.preset.elevations_deg).index(0.0)) & (sw.labels != Label.DYNAMIC)
    beam = (C // 2 - np.rint(sw.time[sel] * C / sim.dt).astype(int)) % C  # column azimuth pi - 2 pi c / C
    glass = (hit[beam] >= 0) & scene.glass[np.maximum(hit[beam], 0)]
    d = np.abs(ranges[beam] - np.hypot(sw.points[sel, 0], sw.points[sel, 1]))[~glass]
    assert len(d) > 0.8 * C
    assert np.median(d) < 0.02 and np.mean(d < 0.05) > 0.99


def test_footprint_scan_matches_the_3d_sweep_seen_in_the_obstacle_band():
    """What `sogm nav --policy` feeds a policy (the sweep's in-band returns per beam) against the fast
    environment's footprint scan with people's discs: most beams within 15 cm (tables read by their tops in 3D and
    their footprint in 2D; people's bodies against their discs)."""
    sim, pose = _sweep_at_rest(10000)
    a = sim.agents()
    planar, _ = cast(pose[:2], pose[2], 360, 8.0, static_scene(sim.world), np.column_stack([a["xy"], a["radius"]]))
    from_3d = sweep_scan(sim.last_sweep.points, sim.preset.height, 360, 8.0)
    assert np.mean(np.abs(planar - from_3d) < 0.15) > 0.85


def test_the_full_simulator_gives_each_scan_geometry_its_own_scan():
    """A 'slice' policy reads the lidar's horizontal ring, a 'footprint' one the obstacle band: each agrees best
    with the planar scan of its own geometry."""
    sim, pose = _sweep_at_rest(10000)
    a = sim.agents()
    people = np.column_stack([a["xy"], a["radius"]])
    agree = {}
    for geo in ("slice", "footprint"):
        got = policy_scan(EnvConfig(scan=ScanConfig(geometry=geo)), sim, sim.last_sweep, np.zeros(2), pose[2])
        for planar in ("slice", "footprint"):
            want, _ = cast(pose[:2], pose[2], 360, 8.0, static_scene(sim.world, planar, sim.preset.height), people)
            agree[geo, planar] = np.mean(np.abs(got - want) < 0.15)
    assert agree["slice", "slice"] > max(0.85, agree["slice", "footprint"])
    assert agree["footprint", "footprint"] > max(0.85, agree["footprint", "slice"])


@pytest.mark.parametrize("drive, cmd", [("diff", (0.5, -3.5)), ("holonomic", (0.6, 0.5))])
def test_a_moving_sweep_deskewed_to_its_end_matches_the_planar_scan_there(drive, cmd):
    """A sweep's points are each in the sensor's frame at their own time: moved by the step's commanded motion to
    its end, they see what the planar scan sees from the end pose (turning at 3.5 rad/s, a third of the raw
    sweep's beams agree)."""
    sim = Simulation(seed=10000, crowd="LOW", session_index=1, drive="twist" if drive == "diff" else "xy",
                     vibration_deg=0.0, inattentive=0.25)
    sim.step((0.0, 0.0), render=True)
    frame = sim.step(cmd, render=True)
    T, a = sim.robot_pose, sim.agents()
    yaw = float(np.arctan2(T[1, 0], T[0, 0]))
    planar, _ = cast(T[:2, 3], yaw, 360, 8.0, static_scene(sim.world), np.column_stack([a["xy"], a["radius"]]))
    z = frame.points[:, 2] + sim.preset.height
    k = (z >= BAND[0]) & (z <= BAND[1])
    moved = deskew(frame.points[k], frame.time[k], RobotConfig(drive=drive), np.array(cmd), yaw, sim.dt)
    assert np.mean(np.abs(planar - sweep_scan(moved, sim.preset.height, 360, 8.0, None)) < 0.15) > 0.85


def test_ppo_trains_saves_loads_evaluates_and_runs_in_the_full_simulator(tmp_path):
    cfg = dataclasses.replace(SMALL, time_limit=3.0)
    policy = train(tmp_path / "run", cfg, 256, TINY_PPO, checkpoint_every=128, progress=False)
    assert policy.is_file() and json.loads(policy.with_suffix(".json").read_text())["steps"] >= 256
    assert len(list((tmp_path / "run" / "checkpoints").glob("ppo_*_steps.zip"))) >= 2
    assert list((tmp_path / "run" / "tb").rglob("events.out.tfevents.*"))
    # a rerun with more steps resumes from the latest checkpoint
    train(tmp_path / "run", cfg, 384, TINY_PPO, checkpoint_every=128, progress=False)
    model, loaded = load_policy(policy)
    assert model.num_timesteps >= 384 and loaded == cfg
    results = evaluate(model, loaded, [(10000, "LOW"), (10001, "MEDIUM")], progress=False)
    s = summary(results)
    assert [r.seed for r in results] == [10000, 10001] and 0 <= s["success_ci95"][0] <= s["success_ci95"][1] <= 100
    nav = NavConfig(time_limit=1.0)
    name, rs = run_policy_many(policy, [(10000, "LOW")], nav, tmp_path / "nav", progress=False)
    assert name == "ppo-run" and rs[0].replans == 10 and (tmp_path / "nav" / name / "10000_LOW.json").is_file()
    # `sogm nav --policy` reads that episode back, runs the next with its trace, and tables them as a planner's row
    assert run_command(["nav", "--policy", str(policy), "--episodes", "2", "--seed", "10000", "--crowd", "LOW",
                        "--time-limit", "1", "--trace", "--out", str(tmp_path / "nav")]) == 0
    again = read_episode(tmp_path / "nav" / name / "10000_LOW.json")
    assert (again.path_length, again.plan_ms) == (rs[0].path_length, rs[0].plan_ms)
    assert "| ppo-run | 2 |" in (tmp_path / "nav" / "table.md").read_text()
    trace = load_trace(tmp_path / "nav" / name / "10001_LOW.trace.npz")  # what sogm nav-view replays
    assert trace["robot_xy"].shape == (10, 2) and len(trace["replan_t"]) == 0
    # a success on the first step takes one step's time in both simulators, as sogm nav counts it
    near = NavConfig(time_limit=1.0, goal_tolerance=50.0)
    _, (full,) = run_policy_many(policy, [(10000, "LOW")], near, None, progress=False)
    fast = evaluate(model, dataclasses.replace(loaded, goal_tolerance=50.0), [(10000, "LOW")], progress=False)
    assert full.success and full.time_to_finish == pytest.approx(0.1) == fast[0].time_to_finish
    _refuses_stale_episodes(tmp_path, policy, cfg, name)


def _refuses_stale_episodes(tmp_path, policy, cfg, name):
    """A policy.zip retrained in place is another policy: its old episodes are not reused; a corrupt config.json
    is named."""
    train(tmp_path / "run", cfg, 512, TINY_PPO, checkpoint_every=128, progress=False)
    with pytest.raises(SogmError, match="another policy file"):
        run_policy_many(policy, [(10000, "LOW")], NavConfig(time_limit=1.0), tmp_path / "nav", progress=False)
    (tmp_path / "nav" / name / "config.json").write_text("{")
    with pytest.raises(SogmError, match="config.json"):
        run_policy_many(policy, [(10000, "LOW")], NavConfig(time_limit=1.0), tmp_path / "nav", progress=False)


def _log_steps(folder):
    return [json.loads(line)["steps"] for line in (folder / "episodes.jsonl").read_text().splitlines()]


def test_a_resumed_training_logs_forward_and_a_finished_one_keeps_its_newest_policy(tmp_path):
    cfg, out = dataclasses.replace(SMALL, time_limit=1.0), tmp_path / "run"
    policy = train(out, cfg, 256, TINY_PPO, checkpoint_every=128, progress=False)
    logged = [json.loads(line)["episode"] for line in (out / "episodes.jsonl").read_text().splitlines()]
    assert all(isinstance(seed, int) and crowd in ("LOW", "MEDIUM", "HIGH") for seed, crowd in logged)
    # as if stopped past its last checkpoint: no policy.zip, and episodes logged after the checkpoint
    policy.unlink()
    policy.with_suffix(".json").unlink()
    with open(out / "episodes.jsonl", "a") as log:
        log.write(json.dumps({"steps": 300, "success": False, "episode": [1000, "LOW"], "terms": {}}) + "\n")
    train(out, cfg, 384, TINY_PPO, checkpoint_every=256, progress=False)
    steps = _log_steps(out)
    assert steps == sorted(steps) and max(steps) > 256 and 300 not in steps
    kept = policy.read_bytes()
    assert json.loads(policy.with_suffix(".json").read_text())["steps"] == 384
    # the latest checkpoint has 256 steps and policy.zip 384: a rerun asking for 256 keeps policy.zip
    train(out, cfg, 256, TINY_PPO, checkpoint_every=256, progress=False)
    assert policy.read_bytes() == kept and json.loads(policy.with_suffix(".json").read_text())["steps"] == 384


def test_a_corrupt_policy_is_refused_with_its_name(tmp_path):
    bad = tmp_path / "policy.zip"
    bad.write_bytes(b"not a zip")
    bad.with_suffix(".json").write_text(json.dumps({"env": {}}))
    with pytest.raises(SogmError, match="policy.zip"):
        load_policy(bad)
    with pytest.raises(SogmError, match="robot.drive"):
        EnvConfig(robot=RobotConfig(drive="tank"))
    bad.with_suffix(".json").write_text(json.dumps({"env": {"robot": {"drive": "tank"}}}))
    with pytest.raises(SogmError, match=r"policy\.json.*robot\.drive"):
        load_policy(bad)
    with pytest.raises(SogmError, match="horizons"):
        EnvConfig(forecast=ForecastConfig(source="linear", horizons=(-1.0, 2.0)))


def test_a_truncated_or_mismatched_policy_is_refused_with_its_name(tmp_path):
    policy = train(tmp_path / "run", dataclasses.replace(SMALL, time_limit=1.0), 128, TINY_PPO,
                   checkpoint_every=128, progress=False)
    cut = tmp_path / "cut" / "ppo_128_steps.zip"
    cut.parent.mkdir()
    cut.write_bytes(policy.read_bytes()[: policy.stat().st_size // 2])
    with pytest.raises(SogmError, match="ppo_128_steps.zip"):
        load_model(cut)
    meta = json.loads(policy.with_suffix(".json").read_text())
    meta["env"]["forecast"]["source"] = "linear"  # another observation than the network reads
    policy.with_suffix(".json").write_text(json.dumps(meta))
    with pytest.raises(SogmError, match="shape"):
        load_policy(policy)


def test_reward_search_records_reflection_and_resumes(tmp_path):
    env = dataclasses.replace(SMALL, time_limit=2.0)
    ppo = dataclasses.replace(TINY_PPO, envs=1, n_steps=32, batch_size=32)
    search = SearchConfig(generations=1, population=2, steps=64, episodes=1)
    best = run_search(tmp_path, search, env, ppo, progress=False)
    state = json.loads((tmp_path / "search.json").read_text())
    first, second = state["candidates"]
    assert first["reward"]["goal"] == env.reward.goal  # the hand reward is measured first
    assert set(first["reflection"]) >= set(TERMS) | {"success"} and best["fitness"] is not None
    log = tmp_path / "candidates" / "000" / "episodes.jsonl"
    kept = log.read_text()
    second["fitness"] = None  # as if interrupted before the second candidate's evaluation
    (tmp_path / "search.json").write_text(json.dumps(state))
    run_search(tmp_path, search, env, ppo, progress=False)
    again = json.loads((tmp_path / "search.json").read_text())["candidates"]
    assert log.read_text() == kept and again[1]["fitness"] is not None and again[1]["reward"] == second["reward"]
    with pytest.raises(SogmError, match="other settings"):
        run_search(tmp_path, dataclasses.replace(search, steps=65), env, ppo, progress=False)


def test_reward_search_side_by_side_gives_the_serial_results(tmp_path):
    env = dataclasses.replace(SMALL, time_limit=2.0)
    ppo = dataclasses.replace(TINY_PPO, envs=1, n_steps=32, batch_size=32)
    search = SearchConfig(generations=1, population=2, steps=64, episodes=1)
    run_search(tmp_path / "serial", search, env, ppo, progress=False)
    run_search(tmp_path / "parallel", search, env, ppo, progress=False, workers=2)
    keys = ("id", "reward", "fitness", "success_rate", "reflection")
    serial, parallel = (json.loads((tmp_path / d / "search.json").read_text())["candidates"]
                        for d in ("serial", "parallel"))
    assert [{k: c[k] for k in keys} for c in serial] == [{k: c[k] for k in keys} for c in parallel]
