"""Training: the resumable weighted sampler, streaming validation AP, the weight average, exact resume of a
tiny run, and configs from files and --set."""

from __future__ import annotations

import argparse
import json
import os
import signal
from pathlib import Path

import numpy as np
import pytest
import torch
from sklearn.metrics import average_precision_score
from synthetic_sogm_log import make_log

from sogm.commands import COMMANDS, run_command
from sogm.commands.train import add_arguments, config_from_args
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.inference.predict import Predictor
from sogm.model.config import BackboneConfig, Net2DConfig, SOGMConfig, TrainConfig, preset
from sogm.model.network import SOGMNet
from sogm.training.checkpoint import checkpoint_score
from sogm.training.config_files import load_config
from sogm.training.data import split_sessions, validation_target
from sogm.training.epoch import StopFlag
from sogm.training.sampling import WeightedEpochSampler
from sogm.training.step import WeightAverage
from sogm.training.train import train
from sogm.training.validation import StreamingSOGMMetrics

CONFIGS = Path(__file__).resolve().parents[1] / "configs"

GRID = GridConfig(radius=2.0, n_future=10)  # 23 x 23 cells, 11 steps


pytestmark = pytest.mark.usefixtures("one_torch_thread")


def tiny_config(**train) -> SOGMConfig:
    return SOGMConfig(
        preset="test", grid=GRID,
        backbone=BackboneConfig(first_features=8, num_layers=2, first_dl=0.24),
        net2d=Net2DConfig(channels=(8, 8, 16), prop_channels=8, prop_blocks=1, bottleneck_ratio=2),
        train=TrainConfig(**({"epochs": 2, "steps_per_epoch": 2, "batch_size": 2, "val_batches": 1,
                              "log_every": 1} | train)))


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return make_log(tmp_path_factory.mktemp("train") / "log", sessions=2, frames=8)


def test_sampler_is_seeded_split_between_ranks_and_resumable():
    w = torch.tensor([1.0, 1.0, 3.0, 1.0])
    one = WeightedEpochSampler(w, 8, seed=3)
    one.set_epoch(2)
    full = list(one)
    again = WeightedEpochSampler(w, 8, seed=3)
    again.set_epoch(2)
    assert list(again) == full and len(full) == 8
    again.set_epoch(3)
    assert list(again) != full
    ranks = [WeightedEpochSampler(w, 4, seed=3, rank=r, world_size=2) for r in range(2)]
    for r in ranks:
        r.set_epoch(2)
    shares = [list(r) for r in ranks]
    assert sorted(shares[0] + shares[1]) == sorted(full)  # the two ranks split one global draw
    assert shares[0] == full[0::2]
    ranks[1].set_epoch(2, start=3)
    assert list(ranks[1]) == shares[1][3:] and len(ranks[1]) == 1
    many = WeightedEpochSampler(w, 6000, seed=0)
    assert abs(np.bincount(list(many), minlength=4)[2] / 6000 - 0.5) < 0.03  # drawn in proportion to its weight
    with pytest.raises(SogmError):
        WeightedEpochSampler(torch.zeros(3), 4)


def test_streaming_ap_matches_sklearn():
    g = torch.Generator().manual_seed(0)
    target = (torch.rand(3, 11, 3, 20, 20, generator=g) > 0.9).float() * 0.5
    probs = (0.6 * target + 0.5 * torch.rand(target.shape, generator=g)).clamp(0, 1)
    valid = torch.ones(3, 11, dtype=torch.bool)
    valid[2, 10] = False
    m = StreamingSOGMMetrics(GRID, horizons=(0.5, 1.0))
    m.update(probs[:2], target[:2], valid[:2])
    m.update(probs[2:], target[2:], valid[2:])
    out = m.compute()
    for step, name in ((5, "0.5s"), (10, "1s")):
        keep = valid[:, step]
        y = (target[keep, step, 2] > 0.01).flatten().numpy()
        p = probs[keep, step, 2].flatten().numpy()
        assert abs(out[f"dyn_ap_{name}"] - average_precision_score(y, p)) < 0.02
        inter = (probs[keep, step, 2] * target[keep, step, 2]).sum()
        siou = inter / (probs[keep, step, 2].sum() + target[keep, step, 2].sum() - inter)
        assert abs(out[f"dyn_siou_{name}"] - siou.item()) < 1e-6


def weights(run, which: str = "model") -> dict:
    return torch.load(run / "checkpoints" / "last.pt", weights_only=False)[which]


def test_weight_average_follows_the_live_weights_with_the_ramped_decay():
    live = torch.nn.Linear(2, 1)
    avg = WeightAverage(live, decay=0.5)
    start = live.weight.detach().clone()
    with torch.no_grad():
        live.weight.fill_(1.0)
    avg.update(live, step=0)  # ramp: keep min(0.5, 1/10) of the old average
    assert torch.allclose(avg.model.weight, 0.1 * start + 0.9)
    for step in range(1, 60):
        avg.update(live, step)
    assert torch.allclose(avg.model.weight, torch.ones(1, 2))  # converges to a constant live model
    assert not avg.model.weight.requires_grad
    with pytest.raises(SogmError, match="ema_decay"):
        WeightAverage(live, decay=1.0)


def test_a_new_run_starts_from_an_earlier_runs_weights_and_config(log, tmp_path):
    """--init: a building's model learning its new sessions starts from the old weights, not from scratch."""
    kw = dict(source="gt", seed=5, progress=False)
    train([log.root], tmp_path / "old", tiny_config(ema_decay=0.9), **kw)
    frozen = tiny_config(lr=0.0, epochs=1, steps_per_epoch=1)  # lr 0: the weights stay where they started
    train([log.root], tmp_path / "new", frozen, init=tmp_path / "old", **kw)
    train([log.root], tmp_path / "fresh", frozen, **kw)
    params = [n for n, _ in SOGMNet(frozen).named_parameters()]
    new, fresh = weights(tmp_path / "new"), weights(tmp_path / "fresh")
    best = torch.load(tmp_path / "old" / "checkpoints" / "best.pt", weights_only=False)
    old_state = best["ema"]
    assert all(torch.equal(new[n], old_state[n]) for n in params)
    assert not all(torch.equal(fresh[n], old_state[n]) for n in params)  # a fresh start is not the old weights
    assert json.loads((tmp_path / "new" / "run.json").read_text())["init"]["step"] == best["global_step"]
    # the command takes the earlier run's config, changed by --set
    args = train_args("--init", str(tmp_path / "old"), "--set", "train.epochs=3")
    saved = SOGMConfig.from_dict(json.loads((tmp_path / "old" / "config.json").read_text()))
    assert config_from_args(args) == saved.replace(train={"epochs": 3})
    wider = tiny_config().replace(net2d={"prop_channels": 16})
    with pytest.raises(SogmError, match="do not fit"):
        train([log.root], tmp_path / "wider", wider, init=tmp_path / "old", **kw)
    with pytest.raises(SogmError, match="no such run folder"):
        train([log.root], tmp_path / "none", frozen, init=tmp_path / "missing", **kw)


def test_best_checkpoint_is_chosen_by_validation_dynamic_ap():
    better = {"val/total": 9.0, "val/dyn_ap_1s": 0.3, "val/dyn_ap_4s": 0.1}
    worse = {"val/total": 1.0, "val/dyn_ap_1s": 0.1, "val/dyn_ap_4s": 0.1}
    assert checkpoint_score(better) < checkpoint_score(worse)  # despite the higher loss
    assert checkpoint_score({"val/total": 2.0}) == 2.0  # no positives in validation: the loss decides
    assert checkpoint_score({}) == float("inf")


def test_resume_continues_exactly(log, tmp_path):
    cfg = tiny_config(ema_decay=0.9)
    kw = dict(source="gt", seed=5, progress=False)
    a = train([log.root], tmp_path / "a", cfg, **kw)
    assert a["global_step"] == 4 and a["stopped"] == "finished"
    # interrupted mid-epoch (step 3 of 4), then resumed
    b1 = train([log.root], tmp_path / "b", cfg, max_steps=3, **kw)
    assert b1["global_step"] == 3 and b1["stopped"] == "max_steps"
    w3 = weights(tmp_path / "b")
    with pytest.raises(SogmError, match="resume"):
        train([log.root], tmp_path / "b", cfg, **kw)
    b2 = train([log.root], tmp_path / "b", resume=True, **kw)
    assert b2["global_step"] == 4
    wa, wb = weights(tmp_path / "a"), weights(tmp_path / "b")
    assert wa.keys() == wb.keys()
    assert all(torch.equal(wa[k], wb[k]) for k in wa), "resumed weights differ from the uninterrupted run"
    assert not all(torch.equal(w3[k], wb[k]) for k in wa)  # the resumed step did train (the check above can fail)
    ea, eb = weights(tmp_path / "a", "ema"), weights(tmp_path / "b", "ema")
    assert all(torch.equal(ea[k], eb[k]) for k in ea), "the resumed weight average differs"
    assert not all(torch.equal(ea[k], wa[k]) for k in wa)
    # prediction uses the average unless asked for the live weights
    saved = SOGMConfig.from_dict(json.loads((tmp_path / "b" / "config.json").read_text()))
    for which, expected in (("auto", ea), ("live", wa)):
        net = SOGMNet(saved)
        net.load_state_dict(expected)
        want = Predictor(net, "cpu").model.state_dict()  # batchnorm folded, as from_run does
        got = Predictor.from_run(tmp_path / "b", "cpu", checkpoint="last", weights=which).model.state_dict()
        assert all(torch.equal(got[k], want[k]) for k in want), which
    run = tmp_path / "b"
    lines = [json.loads(x) for x in (run / "metrics.jsonl").read_text().splitlines()]
    train_steps = [x["step"] for x in lines if "train/total" in x]
    assert train_steps == [1, 2, 3, 4]  # no step logged twice across the resume
    val = [x for x in lines if "val/total" in x]
    assert len(val) == 2 and all(np.isfinite(x["val/total"]) for x in val)
    assert any(p.name.startswith("events.out.tfevents") for p in (run / "tb").iterdir())
    saved = SOGMConfig.from_dict(json.loads((run / "config.json").read_text()))
    limits = saved.backbone.neighbor_limits  # calibrated on the training samples, for training and inference
    assert len(limits) == cfg.backbone.num_layers and all(n >= 1 for n in limits)
    assert saved == cfg.replace(backbone={"neighbor_limits": limits})
    assert (run / "checkpoints" / "best.pt").exists()
    assert json.loads((run / "run.json").read_text())["val_target"] == "gt"


def test_a_validation_world_of_its_own_trains_on_every_session_of_the_training_logs(log, tmp_path):
    """--val-logs: best.pt is picked on a world never trained on, and a resume keeps that split."""
    other = make_log(tmp_path / "world2", sessions=2, frames=8, seed=1)
    cfg = tiny_config(epochs=1)
    with pytest.raises(SogmError, match="also training"):
        train([log.root], tmp_path / "x", cfg, source="gt", val_logs=[log.root], progress=False)
    train([log.root], tmp_path / "r", cfg, source="gt", seed=3, val_logs=[other.root], progress=False, max_steps=1)
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert info["train_sessions"] == [log.session_key(s) for s in log.session_ids()]  # nothing held out
    assert info["val_sessions"] == sorted(other.session_ids()) and info["val_logs"] == [str(other.root.resolve())]
    summary = train([log.root], tmp_path / "r", source="gt", resume=True, progress=False)
    assert summary["stopped"] == "finished"
    val = [json.loads(x) for x in (tmp_path / "r" / "metrics.jsonl").read_text().splitlines()]
    assert any("val/total" in x for x in val)


def test_validation_targets_are_the_training_labels_unless_truth_is_asked_for(log):
    assert validation_target([log], ["s01"], "gt", None) == "gt"
    assert validation_target([log], ["s01"], "annotation", "gt") == "gt"  # the research option, asked for
    with pytest.raises(SogmError, match="no 'annotation' labels"):  # never truth in silence
        validation_target([log], ["s01"], "annotation", None)


def test_test_sessions_are_neither_trained_nor_validated_on(tmp_path):
    log = make_log(tmp_path / "log", sessions=4, frames=4)
    train_keys, val = split_sessions([log], None, ["s03"])
    assert val == [log.session_key("s02")] and log.session_key("s03") not in train_keys
    assert train_keys == [log.session_key(s) for s in ("s00", "s01")]
    with pytest.raises(SogmError, match="both validation and test"):
        split_sessions([log], ["s03"], ["s03"])
    with pytest.raises(SogmError, match="unknown test"):
        split_sessions([log], None, ["s09"])
    train([log.root], tmp_path / "r", tiny_config(epochs=1), source="gt", test_sessions=["s03"], progress=False,
          max_steps=1)
    info = json.loads((tmp_path / "r" / "run.json").read_text())
    assert info["test_sessions"] == ["s03"] and info["val_sessions"] == [log.session_key("s02")]
    assert not any(k.endswith("s03") for k in info["train_sessions"])


def test_the_default_split_holds_out_one_session_of_one_log(tmp_path):
    # two logs with the same session ids (any two simulated logs): only the last log's last session is held out
    a, b = (make_log(tmp_path / name, sessions=2, frames=4) for name in ("a", "b"))
    train_keys, val = split_sessions([a, b], None)
    assert val == [b.session_key("s01")]
    assert train_keys == [a.session_key("s00"), a.session_key("s01"), b.session_key("s00")]
    assert a.select(val) == [] and b.select(val) == ["s01"] and a.select(train_keys) == ["s00", "s01"]
    assert split_sessions([a, b], ["s01"])[0] == [a.session_key("s00"), b.session_key("s00")]  # an ID: every log
    assert split_sessions([a, b], [f"{tmp_path}/a/s00"])[0][0] == a.session_key("s01")  # LOG/ID, as typed
    with pytest.raises(SogmError, match="nosuch"):
        split_sessions([a, b], [f"{tmp_path}/a/nosuch"])


def test_train_rejects_bad_input(log, tmp_path):
    with pytest.raises(SogmError, match="nosuch"):
        train([log.root], tmp_path / "x", tiny_config(), source="gt", val_sessions=["nosuch"], progress=False)
    with pytest.raises(SogmError, match="config.json"):
        train([log.root], tmp_path / "y", source="gt", resume=True, progress=False)


def test_stop_flag_turns_ctrl_c_into_a_clean_stop():
    before = signal.getsignal(signal.SIGINT)
    flag = StopFlag()
    os.kill(os.getpid(), signal.SIGINT)  # first Ctrl-C: finish the step, checkpoint, stop
    assert flag.set
    with pytest.raises(KeyboardInterrupt):  # second: abort now
        os.kill(os.getpid(), signal.SIGINT)
    flag.restore()
    assert signal.getsignal(signal.SIGINT) is before


def train_args(*argv: str) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    return parser.parse_args(["LOG", "--out", "RUN", *argv])


@pytest.mark.parametrize("name", ["small", "paper"])
def test_the_preset_files_are_the_presets(name):
    path = CONFIGS / f"{name}.json"
    assert load_config(path) == preset(name)
    assert SOGMConfig.from_dict(json.loads(path.read_text())) == preset(name)  # whole configs, as a run's
    assert json.loads(path.read_text()) == json.loads(json.dumps(preset(name).to_dict()))  # every field
    assert config_from_args(train_args("--config", str(path), "--preset", "small" if name == "paper" else "paper")) \
        == preset(name)  # the file's preset wins


def test_config_file_then_shortcuts_then_sets(tmp_path):
    config = config_from_args(train_args("--config", str(CONFIGS / "small.json"), "--set", "train.epochs=2",
                                         "--set", "grid.dl=0.1"))
    assert config.train.epochs == 2 and config.grid.dl == 0.1
    assert config == preset("small").replace(train={"epochs": 2}, grid={"dl": 0.1})
    config = config_from_args(train_args("--epochs", "5", "--lr", "0.1", "--set", "train.epochs=2"))
    assert config == preset("small").replace(train={"epochs": 2, "lr": 0.1})  # --set comes after the shortcuts
    partial = tmp_path / "partial.json"
    partial.write_text(json.dumps({"train": {"epochs": 3}, "net2d": {"channels": [8, 8, 16]}}))
    assert config_from_args(train_args("--config", str(partial), "--preset", "paper")) == \
        preset("paper").replace(train={"epochs": 3}, net2d={"channels": (8, 8, 16)})  # no preset key: --preset
    whole = tmp_path / "run_config.json"  # a run's config.json of no preset: read as it stands
    whole.write_text(json.dumps(tiny_config(epochs=7).to_dict()))
    assert load_config(whole) == tiny_config(epochs=7)


def test_unknown_settings_name_the_file_and_the_name(tmp_path, capsys):
    assert run_command(["train", str(tmp_path / "nolog"), "--out", str(tmp_path / "run"),
                        "--set", "train.nosuch=1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "train.nosuch" in err and "\n" not in err
    bad = tmp_path / "bad.json"
    for tree, name in (({"preset": "small", "train": {"epoch": 3}}, "train.epoch"), ({"trian": {}}, "trian"),
                       ({"preset": "smal", "train": {}}, "smal")):
        bad.write_text(json.dumps(tree))
        with pytest.raises(SogmError, match=name) as e:
            load_config(bad)
        assert str(bad) in str(e.value) and "\n" not in str(e.value)
    assert not (tmp_path / "run").exists()


def test_every_training_config_file_loads():
    """configs/COMMAND.json holds another command's settings (configs/nav.json: `sogm nav --config`); every other
    file there is a training config."""
    files = [p for p in sorted(CONFIGS.glob("*.json")) if p.stem not in COMMANDS or p.stem == "train"]
    assert {"small", "paper"} <= {p.stem for p in files}
    for path in files:
        assert isinstance(load_config(path), SOGMConfig), path
