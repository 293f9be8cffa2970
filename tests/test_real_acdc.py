"""A real recording (../shared/real/acdc-vlp32c-front: VLP-32C range images of a drive, MIT licence, ika RWTH
Aachen) through `sogm import` and the benchmark that annotates it. Skipped where the data are absent."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from sogm.data.log import Log
from sogm.importers import detect_format, import_log
from sogm.importers.arrays import read_kept

REPO = Path(__file__).resolve().parents[1]
DATA = REPO / ".." / "shared" / "real" / "acdc-vlp32c-front"


def need_data() -> None:
    if not (DATA / "train").is_dir():
        pytest.skip(f"real recording not found: {DATA.resolve()} (it lives in ../shared/real beside the repository)")


def first_sweeps(tmp_path: Path, n: int) -> tuple[Path, list[Path]]:
    files = sorted((DATA / "train").glob("*.npy"), key=lambda p: int(p.stem))[:n]
    d = tmp_path / "first"
    d.mkdir()
    for p in files:
        (d / p.name).symlink_to(p.resolve())
    return d, files


def benchmark():
    spec = importlib.util.spec_from_file_location("real_acdc", REPO / "benchmarks" / "real_acdc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_twenty_real_sweeps_import_with_their_points_rings_and_labels(tmp_path):
    need_data()
    src, files = first_sweeps(tmp_path, 20)
    assert detect_format(src) == "npy"
    (summary,) = import_log(src, tmp_path / "log")
    s = Log(tmp_path / "log").session("first")
    assert len(s) == 20 and summary.written == 20 and summary.empty == 0
    np.testing.assert_allclose(s.stamps, [int(p.stem) * 1e-9 for p in files], rtol=0, atol=1e-6)
    assert s.meta["sensor"]["rings"] == 32 and s.meta["range_image"]["channels"][-1] == "label"
    total = 0
    for i, p in enumerate(files):
        a = np.load(p)
        keep = a[..., 4] > 0  # range 0: no return (this data has no NaN, and xyz is 0 exactly there)
        f, kept = s.read_frame(i), read_kept(s, i)
        assert len(f) == int(keep.sum()) > 3000
        rows, cols = np.nonzero(keep)
        np.testing.assert_array_equal(f.ring, rows)
        np.testing.assert_array_equal(kept["col"], cols)
        np.testing.assert_allclose(f.points, a[keep][:, :3], atol=1e-5)
        np.testing.assert_array_equal(kept["label"], a[keep][:, 5])
        total += len(f)
    assert summary.points == total and summary.dropped == 20 * 32 * 240 - total


def test_train_and_val_import_as_one_drive_in_stamp_order(tmp_path):
    need_data()
    (summary,) = import_log([DATA / "train", DATA / "val"], tmp_path / "log")
    s = Log(tmp_path / "log").session("acdc-vlp32c-front")
    n_train = len(list((DATA / "train").glob("*.npy")))
    val_first = min(int(p.stem) for p in (DATA / "val").glob("*.npy")) * 1e-9
    assert len(s) == 250 == summary.written and n_train == 200
    assert np.all(np.diff(s.stamps) > 0) and abs(s.stamps[n_train] - val_first) < 1e-6
    assert s.role == "map"


def test_the_benchmark_annotates_the_first_sweeps_and_draws_them(tmp_path, capsys):
    need_data()
    mod = benchmark()
    assert mod.main(["--frames", "20", "--out", str(tmp_path / "out"), "--log", str(tmp_path / "log")]) == 0
    printed = capsys.readouterr().out
    assert "| **static classes** |" in printed and "frames/s" in printed
    for name in ("acdc_map.png", "acdc_sweep.png", "table.md", "metrics.json"):
        assert (tmp_path / "out" / name).stat().st_size > 0
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert m["frames"] == 20 and m["shares"]["all"]["points"] == m["points"]
    assert m["odometry"]["forward_share_of_path"] > 0.8  # a car drives forward: +x in the sensor frame


def test_the_benchmark_skips_without_the_data(tmp_path, capsys):
    assert benchmark().main(["--data", str(tmp_path / "nowhere"), "--out", str(tmp_path / "out")]) == 0
    assert "skipped: the real recording is not there" in capsys.readouterr().out
    assert not (tmp_path / "out").exists()
