"""Learned costs from demonstrations (sogm.learch): features, the per-state planner, dynamic LEARCH and its
extensions, the demonstration and cost files, and `sogm learch`."""

from __future__ import annotations

import dataclasses
import json
import shutil

import numpy as np
import pytest

from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.data.annotation import poses_path
from sogm.data.log import Log
from sogm.data.poses import write_tum
from sogm.learch.config import LearchConfig
from sogm.learch.cost import LearnedCost, LearnedPlanner, state_cost
from sogm.learch.demos import Demonstration, load_demo
from sogm.learch.experts import DEFAULT_HIDDEN, ExpertConfig, expert_demo
from sogm.learch.features import DEFAULT_FEATURES, state_space
from sogm.learch.planner import StateCostPlanner, local_terminal
from sogm.learch.train import (
    corridor_example,
    filter_examples,
    learn,
    outliers,
    path_cost,
    prepare,
    sample_weights,
    update,
    weight_correlation,
)
from sogm.planning.astar import cost_to_go
from sogm.planning.spatiotemporal import PlannerConfig

H = 95  # the SOGM grid
C = H // 2


def empty_sogm(t: int = 41) -> np.ndarray:
    return np.zeros((t, 3, H, H), np.float32)


# ---- features -----------------------------------------------------------------------------------
def test_features_have_the_lattice_shape_and_their_meaning():
    s = empty_sogm()
    s[:, 0, :, C + 20] = 1.0  # a wall 2.4 m ahead (x = +20 cells)
    s[7, 2, C - 1:C + 2, C + 5:C + 8] = 1.0  # a person at x = 0.72 m, only in layer 7 (t = 0.7 s)
    cfg = PlannerConfig()
    space = state_space(s, DEFAULT_FEATURES, cfg)
    k, half = cfg.n_steps, space.half
    assert space.features.shape == (k, 2 * half + 1, 2 * half + 1, len(DEFAULT_FEATURES))
    assert half == int(np.ceil(cfg.v_max * cfg.horizon / 0.12)) + 1  # what the horizon can reach
    f = {n: space.features[..., i] for i, n in enumerate(DEFAULT_FEATURES)}
    at = (half, half + 6)  # the person's cell on the lattice
    # planner step 3 reads layers 7, 8, 9 (((3 - 1) * 0.3, 3 * 0.3] s): the person is there, and nowhere else
    assert f["dynamic"][2][at] == pytest.approx(1 / 3, abs=0.01)
    assert np.flatnonzero(f["dynamic"].reshape(k, -1).max(1)) .tolist() == [2]
    assert f["person_distance"][2][at] == 0.0 and (f["person_distance"][[0, 1, 3]] == 1.0).all()
    assert f["person_distance"][2][half, half] == pytest.approx(5 * 0.12 / 2.0)  # their nearest cell: 0.6 m of 2
    assert f["dynamic_risk"].reshape(k, -1).max(1).argmax() == 2  # the risk peaks at the person's step
    assert (f["constant"] == 1).all()
    # the wall: permanent 1 on it, distance growing away from it, static risk highest next to it
    assert f["permanent"][0][half, half + 20] == 1.0 and f["structure_distance"][0][half, half + 20] == 0.0
    assert f["structure_distance"][0][half, half + 15] == pytest.approx(5 * 0.12 / 2.0)
    assert f["static_risk"][0][half, half + 19] > f["static_risk"][0][half, half + 15] > f["static_risk"][0][half, half]
    assert space.blocked[half, half + 20] and not space.blocked[half, half]


def test_visibility_follows_the_range_and_the_valid_layers():
    cfg = PlannerConfig()
    valid = np.ones(41, bool)
    valid[20:] = False  # a session's end: no forecast after 2 s
    space = state_space(empty_sogm(), ("constant",), cfg, valid=valid, visible_range=2.0)
    h = space.half
    assert space.visible[0, h, h] and not space.visible[0, h, h + 20]  # 2.4 m away
    assert space.visible[:6, h, h].all() and not space.visible[6:, h, h].any()  # step 7 reads layer 19..21


def test_unknown_feature_is_refused():
    with pytest.raises(SogmError, match="unknown feature"):
        LearchConfig(features=("constant", "no_such_feature"))


# ---- the planner with a per-state cost ------------------------------------------------------------
def test_state_cost_planner_goes_around_what_costs_and_refuses_nonpositive_costs():
    cfg = PlannerConfig()
    planner = StateCostPlanner(cfg)
    n = 2 * 33 + 1
    terminal = local_terminal(np.zeros((n, n)), np.zeros((n, n), bool), np.array([6.0, 0.0]), 0.12, 0.0)
    assert terminal[n // 2, n // 2] == pytest.approx(6.0, abs=0.01)  # the straight line beyond the lattice
    cost = np.full((cfg.n_steps, n, n), 0.3, np.float32)
    straight = planner.plan_states(cost, terminal)
    assert np.abs(straight.xy[:, 1]).max() < 0.13 and straight.xy[-1, 0] > 3.0  # 2 cells (0.24 m) a step
    cost[:, n // 2 - 6:n // 2 + 7, n // 2 + 8:n // 2 + 14] = 30.0  # an expensive block ahead
    around = planner.plan_states(cost, terminal)
    assert np.abs(around.xy[:, 1]).max() > 0.6
    with pytest.raises(SogmError, match="positive"):
        planner.plan_states(np.zeros_like(cost), terminal)


def test_local_terminal_equals_the_projects_cost_to_go_with_the_goal_on_the_grid():
    rng = np.random.default_rng(0)
    risk = rng.random((31, 31)) * 0.5
    blocked = np.zeros((31, 31), bool)
    blocked[10:20, 12] = True
    ours = local_terminal(risk, blocked, np.array([1.2, -0.6]), 0.12, 4.0)
    theirs = cost_to_go(risk, (15 - 5, 15 + 10), blocked, 0.12, weight=4.0)
    fine = np.isfinite(theirs)
    assert np.allclose(ours[fine], theirs[fine], atol=1e-4)


# ---- synthetic experts and dynamic LEARCH -----------------------------------------------------------
HIDDEN = LearnedCost.linear(DEFAULT_HIDDEN)


@pytest.fixture(scope="module")
def expert_demos():
    """Five short episodes of a noise-free synthetic expert with the default hidden cost (tracks as the oracle)."""
    cfg = ExpertConfig(goal_distance=5.0, predictor="gtlinsogm", noise=0.0, cost_noise=0.0)
    return [expert_demo(seed, ("MEDIUM", "HIGH")[seed % 2], HIDDEN, cfg) for seed in range(300, 305)]


@pytest.fixture(scope="module")
def examples(expert_demos):
    return prepare(expert_demos[:4], LearchConfig(), progress=False)


def test_learch_lowers_the_training_loss_and_recovers_the_hidden_weights(examples):
    cfg = LearchConfig(iterations=6)
    model = learn(examples, cfg, progress=False)
    loss = model.history["train_loss"]
    assert len(loss) == cfg.iterations + 1
    assert loss[-1] < loss[0] - 0.03
    hidden = LearnedCost.linear(DEFAULT_HIDDEN, features=cfg.features)
    assert weight_correlation(model, hidden) > 0.8
    w = model.weight_dict()
    assert w["dynamic_risk"] > 0 and w["person_distance"] < 0  # people cost, distance from them pays


def test_the_expert_records_what_it_saw_and_planned(expert_demos):
    d = expert_demos[0]
    n = len(d)
    assert d.sogm.shape == (n, 41, 3, H, H) and d.sogm.dtype == np.uint8
    assert d.terminal.shape == (n, H, H) and d.expert_plans.shape == (n, PlannerConfig().n_steps + 1, 2)
    assert np.allclose(d.expert_plans[:, 0], d.poses[:, :2])  # each plan starts where the expert stood
    assert d.meta["reached"] and np.diff(d.stamps).min() == pytest.approx(0.3)


def test_balanced_projection_gives_both_signs_equal_weight():
    y = np.array([1.0] * 30 + [-1.0] * 10)
    w = sample_weights(y, True)
    assert w[y > 0].sum() == pytest.approx(w[y < 0].sum()) and w.sum() == pytest.approx(len(y))
    assert (sample_weights(y, False) == 1).all()
    rows = np.random.default_rng(0).random((40, 3))
    rows[:, 0] = 1.0  # the constant
    fits = {}
    for balanced in (False, True):
        m = LearnedCost.zero(("constant", "static_risk", "dynamic_risk"))
        update(m, rows, y, LearchConfig(features=m.features, balanced=balanced, ridge=0.0), 0)
        fits[balanced] = m.expand(rows) @ m.weights
    # unbalanced, the surplus of positive targets raises every cost; balanced, they cancel on average
    assert fits[False].mean() == pytest.approx(0.5, abs=0.05) and fits[True] @ w / w.sum() == pytest.approx(0, abs=1e-6)


def test_corridor_replans_the_example_near_the_demonstration(examples):
    cfg = LearchConfig()
    planner = StateCostPlanner(cfg.planner)
    ex = max(examples, key=lambda e: np.abs(e.xy[:, 1]).max())  # one that turns
    cost = LearnedCost.zero(cfg.features).state_cost(ex.space)
    for width in (0.0, 0.5):
        cells, inside, xy = corridor_example(planner, cost, ex, width)
        off = np.hypot(*(xy[1:] - ex.xy[1:]).T)
        own = (cells[1:] == ex.cells[1:]).all(1)
        assert ((off <= width + 1e-6) | own).all()
        alt = cfg.alternate_cost * cfg.planner.dt
        assert path_cost(cost, cells, inside, xy, ex.terminal, cfg.planner, 0.12, alt) <= \
            path_cost(cost, ex.cells, ex.inside, ex.xy, ex.terminal, cfg.planner, 0.12, alt) + 0.05
    a = learn(examples[:30], dataclasses.replace(cfg, iterations=2), progress=False)
    b = learn(examples[:30], dataclasses.replace(cfg, iterations=2, corridor=0.5), progress=False)
    assert not np.allclose(a.weights, b.weights)


def test_filtering_drops_outlying_timesteps():
    slack = np.array([0.1, 0.2, 0.15, 0.12, 0.18, 3.0, 0.11, 5.0, 0.14, 0.16])
    assert np.flatnonzero(outliers(slack, 3.0, 0.5)).tolist() == [5, 7]
    assert np.flatnonzero(outliers(slack, 3.0, 0.1)).tolist() == [7]  # at most 10 %: the largest


def test_filtering_runs_on_demonstrations_and_keeps_most(examples):
    cfg = LearchConfig(filter_k=3.0, filter_iterations=3, filter_max=0.2)
    mine = [ex for ex in examples if ex.demo in (0, 1)]
    kept, dropped = filter_examples(mine, cfg, progress=False)
    assert len(kept) + len(dropped) == len(mine) and len(dropped) <= 0.2 * len(mine) + 2
    assert {(e.demo, e.index) for e in kept}.isdisjoint({(e.demo, e.index) for e in dropped})


def test_tree_features_and_tree_ensembles_survive_the_json_file(examples, tmp_path):
    for kw in ({"tree_features": 2, "tree_every": 1}, {"hypothesis": "trees"}):
        cfg = LearchConfig(iterations=2, margin=0.0, **kw)
        model = learn(examples[:25], cfg, progress=False)
        assert len(model.tree_features) == kw.get("tree_features", 0) and len(model.trees) == (2 if kw.get(
            "hypothesis") else 0)
        model.save(tmp_path / "learned.json")
        json.loads((tmp_path / "learned.json").read_text())  # plain JSON
        back = LearnedCost.load(tmp_path / "learned.json")
        f = examples[0].space.features
        assert np.allclose(back.log_cost(f), model.log_cost(f), atol=1e-5)


# ---- files, the learned cost as a planner, the command -------------------------------------------------
def test_learned_cost_plans_from_an_sogm_with_the_navigators_inputs():
    cost = LearnedCost.linear(DEFAULT_HIDDEN)
    s = empty_sogm()
    s[:, 2, C - 2:C + 3, C + 10:C + 15] = 1.0  # someone standing 1.5 m ahead
    costs, space = state_cost(cost, s)
    assert costs.shape == (13, 2 * space.half + 1, 2 * space.half + 1) and costs.min() > 0
    terminal = local_terminal(np.zeros((H, H)), np.zeros((H, H), bool), np.array([6.0, 0.0]), 0.12, 0.0)
    path = LearnedPlanner(cost).plan_sogm(s, None, terminal, origin=(-C * 0.12, -C * 0.12))
    assert np.allclose(path.xy[0], 0.0) and path.xy[-1, 0] > 2.5
    assert np.abs(path.xy[:, 1]).max() > 0.3  # it went around


def test_demonstration_files_round_trip_and_bad_input_names_the_file(expert_demos, tmp_path):
    d = expert_demos[0]
    d.save(tmp_path / "a.npz")
    back = load_demo(tmp_path / "a.npz")
    assert back.kind == "expert" and np.array_equal(back.sogm, d.sogm) and back.meta["seed"] == 300
    with pytest.raises(SogmError, match="missing.npz: no such demonstration"):
        load_demo(tmp_path / "missing.npz")
    bad = Demonstration("expert", d.stamps, d.poses[:, :2], d.goal, d.sogm[:, :1])
    np.savez(tmp_path / "bad.npz", kind="expert", stamps=bad.stamps, poses=bad.poses, goal=bad.goal, sogm=bad.sogm)
    with pytest.raises(SogmError, match=r"bad.npz: 'poses' has shape"):
        load_demo(tmp_path / "bad.npz")
    (tmp_path / "junk.npz").write_bytes(b"not an npz")
    with pytest.raises(SogmError, match="junk.npz: cannot read"):
        load_demo(tmp_path / "junk.npz")
    (tmp_path / "cost.json").write_text(json.dumps({"format": "sogm-learned-cost", "version": 1,
                                                    "features": ["constant"], "weights": [1.0, 2.0]}))
    with pytest.raises(SogmError, match="cost.json: 2 weights for 1 features"):
        LearnedCost.load(tmp_path / "cost.json")


def run_cli(args, capsys) -> tuple[int, str, str]:
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_command_writes_and_reads_demonstrations_and_costs(tmp_path, capsys):
    demos = tmp_path / "demos"
    code, out, _ = run_cli(["learch", "demos", "expert", "--out", demos, "--episodes", 2, "--seed", 302,
                            "--goal-distance", 3, "--predictor", "gtlinsogm"], capsys)
    assert code == 0 and len(list(demos.glob("expert_*.npz"))) == 2 and (demos / "hidden.json").exists()
    cost = tmp_path / "learned.json"
    code, out, _ = run_cli(["learch", "train", demos, "--out", cost, "--iterations", 2, "--set", "margin=0"], capsys)
    assert code == 0 and "margin loss, training" in out
    learned = json.loads(cost.read_text())
    assert learned["format"] == "sogm-learned-cost" and learned["settings"]["learch"]["margin"] == 0
    code, out, _ = run_cli(["learch", "eval", cost, demos, "--json", tmp_path / "eval.json"], capsys)
    scores = json.loads((tmp_path / "eval.json").read_text())
    assert code == 0 and 0 <= scores["margin_loss"] <= 1 and "weight_correlation" in scores
    code, _, err = run_cli(["learch", "train", tmp_path / "nothing.npz", "--out", cost], capsys)
    assert code == 2 and err.strip().count("\n") == 0 and "nothing.npz" in err
    code, _, err = run_cli(["learch", "eval", tmp_path / "none.json", demos], capsys)
    assert code == 2 and "none.json: no such learned cost file" in err


def test_command_reads_pedestrians_and_a_robot_trajectory_from_logs(tiny_log, tmp_path, capsys):
    log = tmp_path / "log"
    shutil.copytree(tiny_log.root, log)
    code, out, _ = run_cli(["learch", "demos", "pedestrians", log, "--session", "s01_run", "--out", tmp_path / "p",
                            "--duration", 1.5, "--min-path", 0.5, "--max-demos", 2], capsys)
    assert code == 0
    peds = [load_demo(p) for p in sorted((tmp_path / "p").glob("*.npz"))]
    assert 1 <= len(peds) <= 2 and all(p.kind == "pedestrian" for p in peds)
    p = peds[0]
    assert np.allclose(p.goal, p.track_xy[-1]) and p.terminal.shape == (len(p), H, H)
    assert p.sogm[:, 0, 2].any()  # someone else is around
    session = Log(log).session("s01_run")
    write_tum(poses_path(Log(log), "s01_run"), session.stamps, session.gt_poses())  # as `sogm annotate` writes
    code, out, _ = run_cli(["learch", "demos", "robot", log, "--session", "s01_run", "--out", tmp_path / "r",
                            "--source", "gt"], capsys)
    assert code == 0
    (robot,) = [load_demo(p) for p in (tmp_path / "r").glob("*.npz")]
    assert robot.kind == "robot" and np.allclose(robot.goal, robot.track_xy[-1]) and robot.valid.shape[1] == 41
    code, _, err = run_cli(["learch", "demos", "robot", log, "--session", "s00_map", "--out", tmp_path / "x"], capsys)
    assert code == 2 and "poses.txt" in err and err.strip().count("\n") == 0
