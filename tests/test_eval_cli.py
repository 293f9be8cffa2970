"""`sogm eval`: baselines-only runs on a synthetic log, the JSON layout, the PNG, errors."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from synthetic_sogm_log import make_log

from sogm.cli import main as cli_main
from sogm.core.errors import SogmError
from sogm.evaluation.evaluate import format_table, merge_baselines, steps_ahead

ROOT = Path(__file__).resolve().parents[1]


def eval_main(argv: list[str]) -> int:
    return cli_main(["eval", *argv])


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return make_log(tmp_path_factory.mktemp("eval_cli") / "log", sessions=2, frames=14, seed=4)


def test_eval_baselines_only_writes_json_and_png(log, tmp_path, capsys):
    out, png = tmp_path / "m.json", tmp_path / "ap.png"
    rc = cli_main(["eval", "none", str(log.root), "--json", str(out), "--png", str(png), "--sessions", "s01",
                   "--max-frames", "5"])
    assert rc == 0
    res = json.loads(out.read_text())
    assert set(res["methods"]) == {"static", "constant_velocity", "tracked_velocity"}  # no ceiling, no model
    assert res["n_frames"] == 5 and len(res["horizons_s"]) == 41 and res["horizons_s"][10] == 1.0
    assert res["logs"][str(log.root)] == {"input": "gt", "target": "gt", "sessions": ["s01"]}
    for per in res["methods"].values():
        assert set(per) == {"permanent", "movable", "dynamic"}
        for ch in per.values():
            for metric in ("ap", "soft_iou", "best_f1", "mse"):
                assert len(ch[metric]) == 41
                assert set(ch["summary"][metric]) == {"1s", "2s", "3s", "4s", "mean"}
        assert per["dynamic"]["ap"][0] > 0.5 and per["permanent"]["ap"][5] > 0.9
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "constant_velocity" in capsys.readouterr().out


def test_eval_of_two_logs_pools_them_and_scores_each_alone(log, tmp_path, capsys):
    other = make_log(tmp_path / "other", sessions=1, frames=8, seed=9)
    both, alone = tmp_path / "both.json", tmp_path / "alone.json"
    assert eval_main(["none", str(log.root), str(other.root), "--json", str(both), "--methods", "static"]) == 0
    assert eval_main(["none", str(other.root), "--json", str(alone), "--methods", "static"]) == 0
    res, single = json.loads(both.read_text()), json.loads(alone.read_text())
    assert "per_log" not in single
    assert list(res["per_log"]) == [str(log.root), str(other.root)]
    assert res["n_frames"] == sum(part["n_frames"] for part in res["per_log"].values())
    assert res["per_log"][str(other.root)]["methods"] == single["methods"]  # the same as evaluating it alone
    assert res["methods"] != single["methods"]
    assert f"{other.root} alone ({single['n_frames']} frames):" in capsys.readouterr().out
    # the model's evaluation takes each log's baselines from the earlier one as well as the pooled ones
    model_only = {**res, "methods": {}, "per_log": {k: {**v, "methods": {}} for k, v in res["per_log"].items()}}
    merged = merge_baselines(model_only, both)
    assert merged["per_log"] == res["per_log"] and merged["methods"] == res["methods"]


def test_eval_errors_are_one_line(log, tmp_path, capsys):
    assert eval_main(["none", str(log.root), "--json", str(tmp_path / "m.json"), "--sessions", "zz"]) == 2
    assert "zz" in capsys.readouterr().err
    assert eval_main([str(tmp_path / "no_run"), str(log.root), "--json", str(tmp_path / "m.json")]) == 2
    assert "config.json" in capsys.readouterr().err
    assert eval_main(["none", str(log.root), "--json", str(tmp_path / "m.json"), "--methods", "oracle"]) == 2
    assert not (tmp_path / "m.json").exists()


def test_eval_scores_a_run_beside_the_baselines(tmp_path):
    """An (untrained) run of a small config on a small grid: the model goes through Predictor and the pyramid."""
    import torch

    from sogm.core.grid import GridConfig
    from sogm.core.io import write_json
    from sogm.model.config import preset
    from sogm.model.network import SOGMNet

    grid = GridConfig(radius=3.0, n_future=4, track_velocity=True)
    config = preset("small").replace(grid=grid)
    run = tmp_path / "run"
    write_json(run / "config.json", config.to_dict())
    torch.manual_seed(0)
    (run / "checkpoints").mkdir(parents=True)
    torch.save({"model": SOGMNet(config).state_dict()}, run / "checkpoints" / "best.pt")
    log = make_log(tmp_path / "log", sessions=1, frames=4, seed=5)
    out = tmp_path / "m.json"
    assert eval_main([str(run), str(log.root), "--json", str(out), "--max-frames", "1", "--batch-size", "1"]) == 0
    res = json.loads(out.read_text())
    assert set(res["methods"]) == {"model", "model_present", "model_own", "model_tracked", "static",
                                   "constant_velocity", "tracked_velocity"}
    assert len(res["horizons_s"]) == 5 and res["grid"]["size"] == grid.size
    model = res["methods"]["model"]["dynamic"]
    assert len(model["ap"]) == 5 and all(0 <= v <= 1 for v in model["mse"] if v is not None)
    assert set(res["ahead_interval"]) == {"model", "model_tracked"}
    interval = res["ahead_interval"]["model"]
    assert interval["blocks"] == 1 and interval["baselines"] == ["static", "constant_velocity", "tracked_velocity"]
    assert len(interval["low"]) == 5 and interval["low"] == [None] * 5  # one block: no interval

    # the model alone, with the baselines of the evaluation above (same frames): nothing of the run is taken
    again = tmp_path / "again.json"
    assert eval_main([str(run), str(log.root), "--json", str(again), "--max-frames", "1", "--batch-size", "1",
                      "--methods", "model", "--baselines", str(out)]) == 0
    res2 = json.loads(again.read_text())
    assert set(res2["methods"]) == {"model", "static", "constant_velocity", "tracked_velocity"}
    assert res2["baselines_from"] == str(out)
    assert res2["methods"]["static"] == res["methods"]["static"]
    assert "ahead_interval" not in res2  # the baselines did not run here: nothing to resample them from
    partial = tmp_path / "partial.json"  # static ran here, the others came from the file: no interval of static alone
    assert eval_main([str(run), str(log.root), "--json", str(partial), "--max-frames", "1", "--batch-size", "1",
                      "--methods", "model", "static", "--baselines", str(out)]) == 0
    assert "ahead_interval" not in json.loads(partial.read_text())
    # baselines of other frames (no run: the inputs are subsampled at the grid cell, not the run's first_dl)
    other = tmp_path / "none.json"
    assert eval_main(["none", str(log.root), "--json", str(other), "--max-frames", "1"]) == 0
    refused = tmp_path / "refused.json"
    assert eval_main([str(run), str(log.root), "--json", str(refused), "--max-frames", "1", "--batch-size", "1",
                      "--methods", "model", "--baselines", str(other)]) == 2
    assert not refused.exists()
    # the same run through the viewer layer of `sogm view --run`
    import rerun as rr

    from sogm.viz.sogm_view import log_run

    rec = rr.RecordingStream("sogm-test")
    rec.memory_recording()
    shown = log_run(rec, log, run, max_frames=1)
    assert [s["session"] for s in shown] == ["s00"] and shown[0]["frames"] == 1


def _results(model_ap, static_ap, cv_ap):
    per = lambda ap: {"dynamic": {"ap": ap}}  # noqa: E731
    return {"horizons_s": [round(0.1 * k, 6) for k in range(41)],
            "methods": {"model": per(model_ap), "static": per(static_ap), "constant_velocity": per(cv_ap)}}


def test_steps_ahead_counts_the_steps_from_1_to_4_s_where_the_model_beats_every_baseline():
    model = [0.5] * 41
    model[11] = model[12] = 0.25  # behind constant velocity only
    model[40] = None  # undefined for the model: behind
    cv = [0.3] * 41
    cv[30] = None  # undefined for one baseline: compared with the other
    res = _results(model, [0.2] * 41, cv)
    check = steps_ahead(res)
    assert (check["ahead"], check["steps"], check["behind_s"]) == (28, 31, [1.1, 1.2, 4.0])
    assert check["baselines"] == ["static", "constant_velocity"]
    assert steps_ahead(res, baselines=("static",))["behind_s"] == [4.0]
    for name in res["methods"]:  # no valid future at 3.9 s: that step is not scored
        res["methods"][name]["dynamic"]["ap"][39] = None
    assert (steps_ahead(res)["ahead"], steps_ahead(res)["steps"]) == (27, 30)
    assert steps_ahead({**res, "methods": {"model": res["methods"]["model"]}}) is None  # no baseline to beat
    res["methods"]["model"]["dynamic"]["summary"] = {"ap": dict.fromkeys(("1s", "2s", "3s", "4s", "mean"), 0.5)}
    for name in ("static", "constant_velocity"):
        res["methods"][name]["dynamic"]["summary"] = res["methods"]["model"]["dynamic"]["summary"]
    assert "at 27 / 30 steps from 1 to 4 s (behind at 1.1-1.2, 4.0 s)" in format_table(res)
    # with the bootstrap interval of the lead: sure where it lies wholly on one side of zero
    low, high = [0.01] * 41, [0.3] * 41
    low[11] = low[12] = -0.2
    high[12], low[20] = -0.01, None  # behind for sure at 1.2 s; no interval at 2.0 s
    res["ahead_interval"] = {"model": {"method": "model", "baselines": ["static", "constant_velocity"],
                                       "channel": "dynamic", "metric": "ap", "level": 0.95, "block_s": 2.0,
                                       "blocks": 30, "low": low, "high": high}}
    check = steps_ahead(res)
    assert (len(check["surely_ahead_s"]), check["surely_behind_s"]) == (27, [1.2])
    assert "surely ahead at 27, surely behind at 1 (1.2 s): 95 % interval" in format_table(res)
    assert "surely_ahead_s" not in steps_ahead(res, baselines=("static",))  # an interval of other baselines
    res["ahead_interval"]["model"]["blocks"] = 4
    assert "no interval of the lead: 4 blocks of 2 s, 10 needed" in format_table(res)


def test_merge_baselines_refuses_a_file_that_is_not_an_evaluation(tmp_path):
    res = {**_results([0.5] * 41, [0.2] * 41, [0.3] * 41), "logs": {}, "n_frames": 3, "grid": {}}
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    for path, words in ((tmp_path / "missing.json", "no such"), (bad, "not a readable")):
        with pytest.raises(SogmError, match=words) as err:
            merge_baselines(res, path)
        assert str(path) in str(err.value)
    fewer = tmp_path / "fewer.json"
    fewer.write_text(json.dumps({**res, "n_frames": 2}))
    with pytest.raises(SogmError, match="n_frames"):
        merge_baselines(res, fewer)
