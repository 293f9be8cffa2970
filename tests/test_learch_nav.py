"""A learned cost where a run uses it: `sogm nav --cost`, `sogm costmap --cost` and the viewer's cost images."""

from __future__ import annotations

import json

import numpy as np
import pytest

from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.costmap.nav2 import Nav2Costmap
from sogm.costmap.risk import compute_risk
from sogm.learch.cost import LearnedCost, LearnedPlanner
from sogm.learch.costmap import LearnedCostmap
from sogm.learch.experts import DEFAULT_HIDDEN
from sogm.learch.nav import with_learned_cost
from sogm.navigation.config import NavConfig
from sogm.navigation.episode import run_episode
from sogm.navigation.runner import read_episode

H, C = 95, 47
EXACT = ["--map-source", "true", "--pose-source", "true"]
NAV = ["nav", "--episodes", "1", "--predictor", "nopreds", "--time-limit", "1.0", "--crowd", "HIGH", *EXACT]


def hidden_file(path, **changes):
    cost = LearnedCost.linear({**DEFAULT_HIDDEN, **changes})
    cost.save(path)
    return path


def person_sogm():
    s = np.zeros((41, 3, H, H), np.float32)
    s[:, 0, :, C + 30] = 1.0  # a wall 3.6 m ahead
    s[:, 2, C - 2:C + 3, C + 10:C + 15] = 1.0  # someone standing 1.5 m ahead
    return s


class CountingPlanner(LearnedPlanner):
    calls = 0

    def plan_sogm(self, *args, **kwargs):
        CountingPlanner.calls += 1
        return super().plan_sogm(*args, **kwargs)


def test_an_episode_plans_every_replan_through_the_learned_cost(tmp_path):
    path = hidden_file(tmp_path / "hidden.json")
    cfg = NavConfig(time_limit=1.0, map_source="true", pose_source="true", cost=str(path))
    CountingPlanner.calls = 0
    r = run_episode(3, "HIGH", "nopreds", cfg, planner=CountingPlanner(LearnedCost.load(path)))
    assert r.replans == 5 and CountingPlanner.calls == 5 and r.path_length > 0.1
    assert np.isfinite(r.min_person_gap)
    with pytest.raises(SogmError, match="no planner"):  # the file named, but no planner built from it
        run_episode(3, "HIGH", "nopreds", cfg)
    with pytest.raises(SogmError, match="without NavConfig.cost"):  # a planner the episodes would not record
        run_episode(3, "HIGH", "nopreds", NavConfig(time_limit=1.0), planner=LearnedPlanner(LearnedCost.load(path)))


def test_nav_with_a_cost_records_it_and_refuses_another_cost_on_resume(tmp_path):
    a, b = hidden_file(tmp_path / "a.json"), hidden_file(tmp_path / "b.json", dynamic_risk=0.5)
    out = tmp_path / "out"
    assert main(NAV + ["--cost", str(a), "--out", str(out)]) == 0
    recorded = json.loads((out / "nopreds" / "config.json").read_text())
    assert recorded["nav"]["cost"] == str(a.resolve()) and len(recorded["cost_sha256"]) == 64
    assert recorded["nav"]["planner"] == json.loads(a.read_text())["planner"]
    episode = read_episode(next(f for f in (out / "nopreds").glob("*.json") if f.name != "config.json"))
    assert episode.replans == 5
    assert main(NAV + ["--cost", str(a), "--out", str(out)]) == 0  # the same cost resumes
    assert main(NAV + ["--cost", str(b), "--out", str(out)]) == 2  # another cost file
    assert main(NAV + ["--out", str(out)]) == 2  # the hand-set cost
    hidden_file(a, dynamic_risk=0.5)  # the same file, retrained in place
    assert main(NAV + ["--cost", str(a), "--out", str(out)]) == 2


def test_a_bad_cost_file_stops_with_its_name(tmp_path, capsys):
    good = json.loads(hidden_file(tmp_path / "good.json").read_text())
    no_weights = {k: v for k, v in good.items() if k != "weights"}
    nan = {**good, "weights": [float("nan")] + good["weights"][1:]}
    cases = {"missing.json": None, "fields.json": json.dumps(no_weights), "nan.json": json.dumps(nan),
             "text.json": "not json"}
    expected = {"missing.json": "no such learned cost file", "fields.json": "no field 'weights'",
                "nan.json": "weights not finite: constant", "text.json": "not valid JSON"}
    for name, text in cases.items():
        if text is not None:
            (tmp_path / name).write_text(text)
        assert main(NAV + ["--cost", str(tmp_path / name), "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert name in err and expected[name] in err, err
        with pytest.raises(SogmError, match=expected[name]):
            with_learned_cost(NavConfig(), tmp_path / name)
    assert not (tmp_path / "o" / "nopreds").exists()  # refused before any episode


def test_the_cost_brings_its_planner_settings_and_refuses_conflicting_ones(tmp_path):
    cost = LearnedCost.linear(DEFAULT_HIDDEN)
    cost.planner = type(cost.planner)(v_max=0.8)
    cost.save(tmp_path / "slow.json")
    cfg, planner = with_learned_cost(NavConfig(), tmp_path / "slow.json")
    assert cfg.planner.v_max == 0.8 and planner.cfg.v_max == 0.8 and cfg.cost == str((tmp_path / "slow.json"))
    assert with_learned_cost(NavConfig()) == (NavConfig(), None)
    with pytest.raises(SogmError, match="planner settings"):
        with_learned_cost(NavConfig(planner=type(cost.planner)(w_time=3.0)), tmp_path / "slow.json")


def test_costmap_writes_the_learned_maps_beside_the_hand_set_ones(tmp_path, capsys):
    np.savez(tmp_path / "s.npz", sogm=np.stack([person_sogm(), person_sogm()]), stamps=np.array([1.0, 2.0]))
    cost = hidden_file(tmp_path / "hidden.json")
    out = tmp_path / "out"
    assert main(["costmap", "--sogm", str(tmp_path / "s.npz"), "--out", str(out), "--cost", str(cost)]) == 0
    for i in (0, 1):
        for suffix in (".npz", ".png", "_learned.npz", "_learned.png"):
            assert (out / f"costmap_{i:06d}{suffix}").is_file()
    hand = Nav2Costmap.load_npz(out / "costmap_000001.npz")
    with np.load(out / "costmap_000001_learned.npz") as z:
        learned, rel, blocked = z["learned_cost"], z["relative_cost"], z["blocked"]
        assert np.allclose(z["origin"], hand.origin) and str(z["frame_id"]) == hand.frame_id
        assert float(z["stamp"]) == 2.0 == hand.stamp
        assert np.allclose(z["step_t"], 0.3 * np.arange(1, 14))
    assert learned.shape == (13, H, H) and np.isfinite(learned).all() and learned.min() > 0
    assert np.allclose(rel, learned / 0.3)
    # the person costs more than the open floor beside them, at every step; the wall is blocked
    assert (learned[:, C, C + 12] > 2 * learned[:, C + 20, C + 12]).all()
    assert blocked[C, C + 30] and not blocked[C, C]
    assert main(["costmap", "--sogm", str(tmp_path / "s.npz"), "--out", str(tmp_path / "o2"), "--cost",
                 str(tmp_path / "none.json")]) == 2
    assert "none.json" in capsys.readouterr().err and not (tmp_path / "o2").exists()


def test_the_viewer_shows_both_costs_of_an_sogm():
    import rerun as rr

    from sogm.viz.cost_view import handset_images, learned_images
    from sogm.viz.sogm_view import log_sogm_sequence

    cost = LearnedCost.linear(DEFAULT_HIDDEN)
    hand, learned = handset_images(person_sogm()), learned_images(cost, person_sogm())
    assert sorted(hand) == sorted(learned) == ["t0300", "t1200", "t2400", "t3600"]
    img = learned["t1200"]
    assert img.shape == (H, H, 3) and img.dtype == np.uint8
    row = H - 1 - C  # +y up: the centre row stays the centre row
    assert img[row, C + 12].sum() > img[row - 20, C + 12].sum()  # the person brighter than the floor
    assert tuple(img[row, C + 30]) == (255, 30, 30) and tuple(hand["t1200"][row, C + 30]) == (255, 30, 30)
    rec = Recorder()
    log_sogm_sequence(rec, np.stack([person_sogm()] * 2), points=False, cost=cost, entity="e")
    costs = [p for p in rec.paths if "/cost/" in p]
    assert len(costs) == 2 * 8 and {p.split("/")[2] for p in costs} == {"handset", "learned"}
    assert "e/cost/learned/t1200" in costs and "e/predicted/now" in rec.paths
    assert all(isinstance(a, rr.Image) for p, a in zip(rec.paths, rec.logged) if "/cost/" in p)


class Recorder:
    """What a RecordingStream is asked to log, by entity path."""

    def __init__(self):
        self.paths, self.logged = [], []

    def set_time(self, *args, **kwargs):
        pass

    def log(self, path, item):
        self.paths.append(path)
        self.logged.append(item)


def test_learned_costmap_marks_unknown_cells():
    unknown = np.zeros((H, H), bool)
    unknown[:5] = True
    cm = Nav2Costmap.from_risk(compute_risk(person_sogm()))
    lc = LearnedCostmap.from_sogm(LearnedCost.linear(DEFAULT_HIDDEN), person_sogm(), cm, unknown)
    assert np.isnan(lc.learned_cost[:, :5]).all() and np.isfinite(lc.learned_cost[:, 5:]).all()
