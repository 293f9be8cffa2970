"""Inference: Predictor from a run, frames -> SOGM, batch and frame paths agree, the CLI and its breakdown."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from synthetic_sogm_log import make_log
from test_train import GRID, tiny_config

from sogm.cli import main as cli
from sogm.inference.predict import STAGES, Predictor
from sogm.labels.samples import SOGMDataset
from sogm.model.batch import collate_for

pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """A tiny run trained for 2 steps through the command line."""
    tmp = tmp_path_factory.mktemp("predict")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    log = make_log(tmp / "log", sessions=2, frames=8)
    cfg = tmp / "tiny.json"
    cfg.write_text(__import__("json").dumps(tiny_config().to_dict()))
    rc = cli(["train", str(log.root), "--config", str(cfg), "--out", str(tmp / "run"), "--source", "gt",
              "--max-steps", "2", "--no-progress"])
    torch.set_num_threads(threads)
    assert rc == 0
    return log, tmp / "run"


def test_predict_frames_matches_batch_path(trained):
    log, run = trained
    p = Predictor.from_run(run, device="cpu")
    session = log.session("s01")
    poses = session.gt_poses()
    probs = p.predict_frames([session.read_frame(i) for i in (3, 4, 5)], poses[3:6])
    h = GRID.size
    assert probs.shape == (GRID.n_steps, 3, h, h)
    assert probs.min() >= 0 and probs.max() <= 1
    lat = p.last_latency
    assert set(lat) == {*STAGES, "total"} and all(lat[k] > 0 for k in STAGES)
    assert abs(lat["total"] - sum(lat[k] for k in STAGES)) < 1e-6

    # the dataset path (merge, subsample, collate, pyramid) gives the same prediction for the same frame
    cfg = p.config
    ds = SOGMDataset([log], source="gt", grid=cfg.grid, sessions=["s01"], input_dl=cfg.backbone.first_dl)
    k = [i for i, (_, sid, f) in enumerate(ds.frame_ids()) if f == 5][0]
    batch = collate_for(cfg)([ds[k]])
    from_batch = p.predict_batch(batch)
    assert from_batch.shape == (1, *probs.shape)
    assert torch.allclose(from_batch[0], probs, atol=1e-5)


def test_traced_2d_stages_predict_what_the_eager_model_does_and_a_failed_trace_falls_back(trained, monkeypatch):
    log, run = trained
    session = log.session("s01")
    frames, poses = [session.read_frame(i) for i in (3, 4, 5)], session.gt_poses()[3:6]
    eager = Predictor.from_run(run, device="cpu")
    eager.trace = False
    want = eager.predict_frames(frames, poses)
    traced = Predictor.from_run(run, device="cpu")
    assert traced.trace  # the default on the CPU
    got = traced.predict_frames(frames, poses)
    assert torch.allclose(got, want, atol=1e-6)
    assert {key[0] for key in traced._stages} == {"decode_grid", "propagate"}
    assert all(isinstance(stage, torch.jit.ScriptModule) for stage in traced._stages.values())
    assert traced.setup_s > 0 and traced.last_latency["total"] < 1000 * traced.setup_s  # tracing is left out

    def broken(*args, **kwargs):
        raise RuntimeError("no TorchScript here")

    monkeypatch.setattr(torch.jit, "trace", broken)
    fallback = Predictor.from_run(run, device="cpu")
    with pytest.warns(UserWarning, match="runs untraced"):
        assert torch.allclose(fallback.predict_frames(frames, poses), want, atol=1e-6)


def test_predict_cli(trained, tmp_path, capsys):
    log, run = trained
    out = tmp_path / "pred.npz"
    rc = cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "5", "--out", str(out),
              "--device", "cpu", "--repeat", "2"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "latency (median of 2): pyramid" in printed and "propagation" in printed
    z = np.load(out)
    assert z["probs"].shape == (GRID.n_steps, 3, GRID.size, GRID.size) and int(z["frame"]) == 5
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "1"]) == 2
    assert "frame 1 has no sweep" in capsys.readouterr().err
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "999"]) == 2
    assert "--frame must be" in capsys.readouterr().err
    assert cli(["predict", str(tmp_path), str(log.root), "--session", "s01", "--frame", "5"]) == 2


def test_calibrate_fits_on_the_validation_sessions_and_the_predictor_applies_it(trained, capsys):
    import json

    log, run = trained
    assert cli(["calibrate", str(run)]) == 0  # defaults: the run's logs and validation sessions (s01)
    out = capsys.readouterr().out
    assert "frames of log/s01" in out and "recall / precision of the true future dynamic cells: 0.0 s" in out
    saved = json.loads((run / "calibration.json").read_text())
    assert saved["fitted_on"]["sessions"] == [log.session_key("s01")] and len(saved["thresholds"]) == GRID.n_steps
    recall = np.array(saved["fitted_on"]["recall"], float)  # NaN where a step has no threshold (no positives)
    assert np.array_equal(np.isnan(recall), np.isnan(np.array(saved["thresholds"], float)))
    p = Predictor.from_run(run, device="cpu")
    assert p.calibration is not None and p.calibration.checkpoint_step == p.checkpoint_step
    session = log.session("s01")
    probs = p.predict_frames([session.read_frame(i) for i in (3, 4, 5)], session.gt_poses()[3:6])
    risk_scale = p.for_risk(probs)
    assert risk_scale.shape == tuple(probs.shape) and np.allclose(risk_scale, p.calibration.apply(probs.numpy()))
    # what the predictor ranked higher stays higher on the risk maps' scale, step by step
    raw, cal = probs[5, 2].numpy().ravel(), risk_scale[5, 2].ravel()
    order = np.argsort(raw, kind="stable")
    assert (np.diff(cal[order]) >= -1e-7).all()
    # a precision floor only raises thresholds, and where it binds the lethal cells are that often occupied
    assert cli(["calibrate", str(run), "--min-precision", "0.5"]) == 0
    floored = json.loads((run / "calibration.json").read_text())
    th0, th1 = (np.array(d["thresholds"], float) for d in (saved, floored))
    assert (np.nan_to_num(th1) >= np.nan_to_num(th0)).all() and floored["fitted_on"]["min_precision"] == 0.5
    raised = th1 > np.nan_to_num(th0) + 1e-9
    assert (np.array(floored["fitted_on"]["precision"], float)[raised & (th1 < 1)] >= 0.5).all()
    (run / "calibration.json").unlink()
    assert Predictor.from_run(run, device="cpu").calibration is None
    assert cli(["calibrate", str(run), str(log.root), "--sessions", "nope"]) == 2


def test_retained_memory_spares_repeated_predictions_their_page_faults():
    import subprocess
    import sys

    # a `small` network (random weights) on a 4k-point window, in a fresh interpreter each: the setting is
    # process-wide, and the first predictions touch their pages in any case
    code = """
import resource, sys, torch
from sogm.inference.predict import Predictor
from sogm.model import SOGMNet, preset
torch.manual_seed(0)
cfg = preset("small")
p = Predictor(SOGMNet(cfg), "cpu", retain_memory=sys.argv[1] == "1")
h = cfg.grid.size
pts = (torch.rand(4000, 3) - 0.5) * torch.tensor([14.0, 14.0, 2.0])
feats = torch.nn.functional.one_hot(torch.randint(0, 3, (4000,)), 3).float()
occ = torch.rand(cfg.grid.n_occupancy, h, h)
for _ in range(2):
    p.predict_points(pts, feats, occ)
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(3):
    p.predict_points(pts, feats, occ)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0)
"""
    faults = int(subprocess.run([sys.executable, "-c", code, "1"], capture_output=True, text=True,
                                check=True).stdout.split()[-1])
    # per prediction: 120-600 with the heap kept; ~5-8k with glibc's defaults (but as few as ~250 when its
    # adaptive mmap threshold happens to settle high, so the two are not compared)
    assert faults / 3 < 1500, faults


def test_forecast_by_speed_tabulates_what_the_forecast_keeps_per_speed_class(trained, tmp_path, capsys, monkeypatch):
    import dataclasses
    import json
    import runpy
    import sys
    from pathlib import Path

    log, _ = trained
    cfg = tiny_config()
    cfg = dataclasses.replace(cfg, net2d=dataclasses.replace(cfg.net2d, advect=True, keep_present=True),
                              grid=dataclasses.replace(cfg.grid, radius=5.0))  # the synthetic people within reach
    (tmp_path / "advect.json").write_text(json.dumps(cfg.to_dict()))
    assert cli(["train", str(log.root), "--config", str(tmp_path / "advect.json"), "--out", str(tmp_path / "run"),
                "--source", "gt", "--max-steps", "1", "--no-progress"]) == 0
    script = Path(__file__).parents[1] / "scripts" / "forecast_by_speed.py"
    monkeypatch.setattr(sys, "argv", [str(script), str(tmp_path / "run"), str(log.root), "--frames", "12",
                                     "--horizon", "0.3", "--flow-horizon", "0.3"])  # 8-frame sessions
    capsys.readouterr()
    runpy.run_path(str(script), run_name="__main__")
    out = capsys.readouterr().out
    rows = [line for line in out.splitlines() if line.startswith("| 0") or line.startswith("| 0.")]
    assert "dynamic cells at t = 0" in out and rows, out
    for row in rows:  # cells, true and field speed, p at t = 0 and 2 s, kept ratio, target still there: numbers
        lo, hi = (float(v) for v in row.strip("|").split("|")[0].split("-"))
        values = [float(v) for v in row.strip("|").split("|")[1:]]
        assert values[0] >= 1 and lo <= values[1] < hi  # the true median lies in its own class
        assert 0 <= values[3] <= 1 and 0 <= values[4] <= 1 and 0 <= values[6] <= 1


def train_one_step(log, out, grid: dict, net2d: dict | None = None):
    """A run of tiny_config with these grid (and net2d) fields, trained for one step through the CLI -> its dir."""
    import dataclasses
    import json

    cfg = tiny_config()
    cfg = cfg.replace(grid=dataclasses.replace(cfg.grid, **grid), net2d=dataclasses.replace(cfg.net2d, **(net2d or {})))
    out.mkdir(parents=True, exist_ok=True)
    (out / "config.json").write_text(json.dumps(cfg.to_dict()))
    torch.set_num_threads(1)
    assert cli(["train", str(log.root), "--config", str(out / "config.json"), "--out", str(out / "run"),
                "--source", "gt", "--max-steps", "1", "--no-progress"]) == 0
    return out / "run"


def test_a_run_trained_on_five_sweeps_predicts_from_five(trained, tmp_path, capsys):
    log, _ = trained
    run = train_one_step(log, tmp_path, {"n_input_frames": 5})
    capsys.readouterr()
    assert Predictor.run_config(run).grid.window_steps == (4, 3, 2, 1, 0)
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "3"]) == 2
    assert "each of the 4 steps of 0.1 s before it" in capsys.readouterr().err
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "6"]) == 0
    assert "frames 2..6" in capsys.readouterr().err


def test_a_run_with_occupancy_history_reads_it_in_the_frame_and_batch_paths(trained, tmp_path, capsys):
    log, _ = trained
    run = train_one_step(log, tmp_path, {"history_steps": (5, 3)}, {"occupancy_input": True})
    p = Predictor.from_run(run, device="cpu")
    assert p.config.grid.window_steps == (5, 3, 2, 1, 0)
    session = log.session("s01")
    poses = session.gt_poses()
    for frame in (4, 6):  # frame 4: the sweep 5 steps back would be before the session (None, an empty grid)
        idx = [frame - s for s in p.config.grid.window_steps]
        frames = [session.read_frame(i) if i >= 0 else None for i in idx]
        probs = p.predict_frames(frames, poses[np.maximum(idx, 0)])
        ds = SOGMDataset([log], source="gt", grid=p.config.grid, sessions=["s01"], input_dl=p.config.backbone.first_dl)
        k = [i for i, (_, _, f) in enumerate(ds.frame_ids()) if f == frame][0]
        assert torch.allclose(p.predict_batch(collate_for(p.config)([ds[k]]))[0], probs, atol=1e-5)
    # the history reaches the network: without it the same frames predict something else
    assert not torch.allclose(p.predict_frames([None, None] + frames[2:], poses[idx]), probs, atol=1e-4)
    with pytest.raises(Exception, match="must all exist"):
        p.predict_frames(frames[:-1] + [None], poses[idx])
    capsys.readouterr()
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "6"]) == 0
    assert "frames 4..6, history 1, 3" in capsys.readouterr().err


def test_a_run_with_tracked_velocities_reads_them_in_the_frame_batch_and_cli_paths(trained, tmp_path, capsys):
    import json

    from sogm.core.errors import SogmError
    from sogm.labels.tracks import build_tracks, frame_tracks

    log, _ = trained
    run = train_one_step(log, tmp_path, {"track_velocity": True}, {"occupancy_input": True})
    p = Predictor.from_run(run, device="cpu")
    session, poses = log.session("s01"), log.session("s01").gt_poses()
    frames = [session.read_frame(i) for i in (4, 5, 6)]
    tracks = frame_tracks(build_tracks(log, "s01", "gt"), 6)
    assert np.abs(tracks[1]).max() > 0.5  # the walkers are tracked by frame 6
    probs = p.predict_frames(frames, poses[4:7], tracks)
    ds = SOGMDataset([log], source="gt", grid=p.config.grid, sessions=["s01"], input_dl=p.config.backbone.first_dl)
    k = [i for i, (_, _, f) in enumerate(ds.frame_ids()) if f == 6][0]
    assert torch.allclose(p.predict_batch(collate_for(p.config)([ds[k]]))[0], probs, atol=1e-5)
    # the velocities reach the network: a walker 0.5 m ahead predicts something else than one standing there
    ahead = poses[6][:2, 3][None] + [[0.5, 0.0]]
    walking = p.predict_frames(frames, poses[4:7], (ahead, np.array([[1.0, 0.0]])))
    assert not torch.allclose(p.predict_frames(frames, poses[4:7], (ahead, np.zeros((1, 2)))), walking, atol=1e-4)
    with pytest.raises(SogmError, match="tracked velocities"):
        p.predict_frames(frames, poses[4:7])
    capsys.readouterr()
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "6"]) == 0
    assert cli(["predict", str(run), str(log.root), "--session", "s01", "--frame", "6",
                "--poses", "log"]) == 2
    assert "--poses annotation" in capsys.readouterr().err
    # its evaluation scores the tracker it reads beside it, as one more baseline
    assert cli(["eval", str(run), str(log.root), "--sessions", "s01", "--json", str(tmp_path / "e.json"),
                "--methods", "model", "tracked_velocity"]) == 0
    res = json.loads((tmp_path / "e.json").read_text())
    assert set(res["methods"]) == {"model", "tracked_velocity"}
    assert len(res["methods"]["tracked_velocity"]["dynamic"]["ap"]) == len(res["horizons_s"])


def test_a_run_with_the_tracker_prior_is_scored_with_and_without_its_blend(trained, tmp_path):
    import json

    log, _ = trained
    run = train_one_step(log, tmp_path, {"track_velocity": True}, {"occupancy_input": True, "tracker_prior": True})
    assert cli(["eval", str(run), str(log.root), "--sessions", "s01", "--json", str(tmp_path / "e.json"),
                "--methods", "model", "model_own", "tracked_velocity"]) == 0
    res = json.loads((tmp_path / "e.json").read_text())["methods"]
    assert set(res) == {"model", "model_own", "tracked_velocity"}
    assert res["model"]["dynamic"]["mse"] != res["model_own"]["dynamic"]["mse"]  # the blend changes the forecast
