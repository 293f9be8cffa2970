"""Settings files and --set overrides (sogm.core.settings), and the shipped configs/ files."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from sogm.annotate.config import AnnotateConfig
from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.core.settings import apply_settings, parse_sets, settings_from_args
from sogm.costmap.risk import RiskConfig
from sogm.planning.spatiotemporal import PlannerConfig

CONFIGS = Path(__file__).resolve().parents[1] / "configs"


def test_set_values_are_read_as_json_where_they_parse():
    assert parse_sets(["a.b=3", "a.c=0.5", "d=true", "e=[1, 2]", "f=focal", "g=null"]) == {
        "a": {"b": 3, "c": 0.5}, "d": True, "e": [1, 2], "f": "focal", "g": None}
    with pytest.raises(SogmError, match="section.field=value"):
        parse_sets(["no_equals_sign"])


def test_settings_change_only_the_named_fields():
    cfg = apply_settings(AnnotateConfig(), {"voxel": 0.2, "furniture_prior": False})
    assert cfg.voxel == 0.2 and cfg.furniture_prior is False
    assert cfg.margin_abs == AnnotateConfig().margin_abs
    assert isinstance(apply_settings(RiskConfig(), {"robot_radius": 1}).robot_radius, float)


def test_an_unknown_setting_is_named_with_the_file():
    with pytest.raises(SogmError, match="voxle") as e:
        apply_settings(AnnotateConfig(), {"voxle": 0.2}, "my.json")
    assert "my.json" in str(e.value)


def test_nested_sections_and_a_file_then_sets(tmp_path):
    from sogm.navigation.config import NavConfig

    f = tmp_path / "nav.json"
    f.write_text(json.dumps({"planner": {"w_time": 2.5}, "replan_period": 0.4}))
    cfg = settings_from_args(NavConfig(), f, ["replan_period=0.3"])
    assert cfg.planner.w_time == 2.5 and cfg.replan_period == 0.3
    assert cfg.planner.horizon == PlannerConfig().horizon
    with pytest.raises(SogmError, match="planner.w_tim"):
        settings_from_args(NavConfig(), None, ["planner.w_tim=2"])


def test_every_shipped_config_file_is_valid_json():
    files = sorted(CONFIGS.glob("*.json"))
    assert {"annotate.json", "costmap.json"} <= {f.name for f in files}
    for f in files:
        assert isinstance(json.loads(f.read_text()), dict), f


def test_shipped_stage_configs_are_the_defaults():
    assert settings_from_args(AnnotateConfig(), CONFIGS / "annotate.json", None) == AnnotateConfig()
    assert settings_from_args(RiskConfig(), CONFIGS / "costmap.json", None) == RiskConfig()


def test_annotate_refuses_an_unknown_setting_before_any_work(tmp_path, capsys):
    log = tmp_path / "log"
    assert main(["annotate", str(log), "--set", "voxle=0.2"]) == 2
    err = capsys.readouterr().err
    assert "voxle" in err and len(err.strip().splitlines()) == 1
    assert not log.exists()


def test_costmap_reads_settings_from_a_file(tmp_path):
    import numpy as np

    sogm = np.zeros((1, 41, 3, 95, 95), np.float32)
    sogm[0, :, 2, 40:44, 40:44] = 0.9
    np.savez(tmp_path / "s.npz", sogm=sogm)
    (tmp_path / "risk.json").write_text(json.dumps({"robot_radius": 0.6}))
    out_a, out_b = tmp_path / "a", tmp_path / "b"
    assert main(["costmap", "--sogm", str(tmp_path / "s.npz"), "--out", str(out_a), "--no-png"]) == 0
    assert main(["costmap", "--sogm", str(tmp_path / "s.npz"), "--out", str(out_b), "--no-png",
                 "--config", str(tmp_path / "risk.json")]) == 0
    with np.load(out_a / "costmap_000000.npz") as a, np.load(out_b / "costmap_000000.npz") as b:
        changed = [k for k in a.files if a[k].dtype != object and not np.array_equal(a[k], b[k])]
    assert changed, "a larger robot radius changes the costmap"
    assert main(["costmap", "--sogm", str(tmp_path / "s.npz"), "--out", str(tmp_path / "c"),
                 "--set", "robot_radus=0.6"]) == 2
