"""The odd bad sweep among many is skipped and counted by every stage; a session whose frames changed since its
annotation is annotated again; a session of mostly bad sweeps is refused in one line naming it; and the annotation
report's sanity checks (the sensor model, the share of ray-traced voxels cleared, a poor-annotation warning)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sogm.annotate import annotate_log, annotation_labels, annotation_poses, is_annotated
from sogm.annotate.changes import frames_changed
from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.data import annotation as out
from sogm.data.log import Frame, Log
from sogm.data.ply import read_ply, write_ply
from sogm.labels.samples import SOGMDataset
from sogm.labels.sogm_labels import build_sogm_labels, cache_dir, load_future_valid

BAD = {7: "empty frame (0 points)", 15: "truncated PLY", 22: "NaN or inf"}  # file index -> the problem read


def spoil(path, how: str) -> None:
    """Make a frame file an empty sweep, a truncated file or a sweep of NaNs."""
    if how.startswith("empty"):
        write_ply(path, {k: np.zeros(0, np.float32) for k in ("x", "y", "z")})
    elif how.startswith("truncated"):
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    else:
        fields = read_ply(path)
        for k in ("x", "y", "z"):
            fields[k][:] = np.nan
        write_ply(path, fields)


def files(session) -> list:
    return sorted((session.root / "frames").glob("*.ply"))


@pytest.fixture(scope="module")
def sim(tmp_path_factory):
    from sogm.simulator.simulate import simulate

    return simulate(tmp_path_factory.mktemp("sim"), sessions=2, frames=30, seed=5, progress=False, with_poses=True)


def copy_sessions(log: Log, dst) -> Log:
    shutil.copytree(log.root / "sessions", dst / "sessions")
    return Log(dst)


@pytest.fixture(scope="module")
def spoilt(sim, tmp_path_factory):
    """The simulated log with an empty sweep, a truncated file and a sweep of NaNs in its run, annotated and
    labelled."""
    log = copy_sessions(sim, tmp_path_factory.mktemp("spoilt"))
    paths = files(log.session("s01_run"))
    for i, how in BAD.items():
        spoil(paths[i], how)
    reports = annotate_log(log, progress=False)
    for sid in log.session_ids():
        build_sogm_labels(log, sid, progress=False)
    return log, reports, [paths[i] for i in BAD]


def test_a_session_leaves_out_bad_sweeps_and_warns_once(tmp_path, caplog):
    log = Log(tmp_path, create=True)
    s = log.new_session("a", {"role": "map"})
    rng = np.random.default_rng(0)
    for k in range(6):
        s.write_frame(Frame(1.0 + 0.1 * k, rng.normal(size=(50, 3)).astype(np.float32)))
    fp = s.fingerprint()
    spoil(s.frame_path(2), "empty")
    spoil(s.frame_path(4), "truncated")
    s = log.session("a")
    assert len(s) == 4 and np.allclose(s.stamps, [1.0, 1.1, 1.3, 1.5])
    assert [n for n, _ in s.skipped] == ["1.200000.ply", "1.400000.ply"]
    assert "empty frame" in s.skipped[0][1] and "truncated PLY" in s.skipped[1][1]
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 1 and "session 'a'" in warned[0] and "skipped 2 of 6 sweeps" in warned[0]
    caplog.clear()
    assert len(log.session("a")) == 4 and not caplog.records  # once per process
    assert s.fingerprint() != fp  # two frames fewer
    (s.root / "frames" / "1.200000.ply").unlink()  # removing a bad sweep changes nothing
    assert log.session("a").fingerprint() == s.fingerprint()


def test_annotate_labels_and_dataset_skip_and_count_the_bad_sweeps(spoilt, capsys, caplog):
    log, reports, bad = spoilt
    run = log.session("s01_run")
    assert len(run) == 27 and [n for n, _ in run.skipped] == [p.name for p in bad]
    r = reports["s01_run"]
    assert r["frames"] == 27 and r["skipped_frames"] == 3
    assert [(d["file"], d["problem"]) for d in r["skipped"]] == run.skipped
    assert all(want in d["problem"] for d, want in zip(r["skipped"], BAD.values()))
    assert any("3 of 30 sweeps skipped" in w for w in r["warnings"])
    assert reports["s00_map"]["skipped_frames"] == 0 and reports["s00_map"]["frames"] == 30
    assert len(annotation_poses(log, "s01_run")) == 27
    assert all(len(annotation_labels(log, "s01_run", i)) == len(run.read_frame(i)) for i in range(len(run)))
    assert not any(out.labels_path(log, "s01_run", float(p.stem)).exists() for p in bad)
    assert json.loads(out.frames_path(log, "s01_run").read_text())["skipped"] == r["skipped"]
    # SOGM labels: the bad sweeps are counted, and a future step that would read one is invalid
    params = json.loads((cache_dir(log, "s01_run", "annotation") / "params.json").read_text())
    assert params["n_frames"] == 27 and params["skipped_frames"] == [p.name for p in bad]
    assert "skipped_frames" not in json.loads((cache_dir(log, "s00_map", "annotation") / "params.json").read_text())
    before = int(np.searchsorted(run.stamps, float(bad[0].stem))) - 2  # two sweeps before the empty one
    valid = load_future_valid(log, "s01_run", before)
    assert valid[1] and not valid[2] and valid[3]
    capsys.readouterr()
    assert main(["sogm-labels", str(log.root)]) == 0
    printed = capsys.readouterr().out
    assert "s01_run (annotation): 27 frames (3 sweeps skipped, empty or unreadable)" in printed
    assert main(["annotate", str(log.root), "--quiet"]) == 0  # finished: prints the reports
    printed = capsys.readouterr().out
    assert "s01_run: 27 frames (3 sweeps skipped)" in printed and "warning: 3 of 30 sweeps skipped" in printed
    # the training / evaluation dataset: no sample reads a bad sweep, and it says how many it left out
    caplog.clear()
    ds = SOGMDataset([log])
    assert ds.skipped_sweeps == {log.session_key("s01_run"): run.skipped}
    assert "dataset: 3 sweeps skipped" in caplog.text
    bad_stamps = {float(p.stem) for p in bad}
    for k in range(len(ds)):
        slot, i, frames, _ = ds._index[k]
        assert not bad_stamps & set(ds._session_objs[slot].stamps[frames].tolist())
    after = [i for _, sid, i in ds.frame_ids() if sid == "s01_run" and i > before]
    assert after[:2] == [before + 1, before + 4]  # the two frames whose window reads the empty sweep are no samples
    item = ds[ds.frame_ids().index((str(log.root), "s01_run", before + 4))]
    assert np.allclose(item["meta"]["input_times"], [-0.2, -0.1, 0.0], atol=0.02)


def test_a_session_whose_frames_changed_is_annotated_again(spoilt, tmp_path, caplog):
    """As on a real log: the annotation of the run was interrupted (no report), then a sweep was removed by hand."""
    src, _, _ = spoilt
    shutil.copytree(src.root, tmp_path / "log", copy_function=shutil.copy2)
    log = Log(tmp_path / "log")
    kept = {p: p.stat().st_mtime_ns for p in (out.poses_path(log, "s00_map"), out.session_dir(log, "s00_map")
                                              / "trace.npz")}
    out.report_path(log, "s01_run").unlink()
    files(log.session("s01_run"))[3].unlink()  # a good sweep
    assert frames_changed(log, "s01_run") and not frames_changed(log, "s00_map")
    reports = annotate_log(log, progress=False)
    assert "frames of session(s) s01_run changed" in caplog.text
    assert reports["s01_run"]["frames"] == 26 and reports["s01_run"]["skipped_frames"] == 3
    assert len(annotation_poses(log, "s01_run")) == 26 and is_annotated(log, "s00_map")
    assert all(p.stat().st_mtime_ns == t for p, t in kept.items())  # the mapping session's poses and statistics
    assert not frames_changed(log, "s01_run")
    build_sogm_labels(log, "s01_run", progress=False)  # the old SOGM cache (27 frames) is rebuilt
    assert json.loads((cache_dir(log, "s01_run", "annotation") / "params.json").read_text())["n_frames"] == 26


def test_what_counts_as_a_change_of_frames(spoilt, tmp_path):
    src, _, bad = spoilt
    shutil.copytree(src.root, tmp_path / "log", copy_function=shutil.copy2)
    log = Log(tmp_path / "log")
    run = log.session("s01_run")
    (run.root / "frames" / bad[0].name).unlink()  # a bad sweep removed: no change
    assert not frames_changed(log, "s01_run")
    p = files(run)[5]
    fields = read_ply(p)
    fields["x"] = fields["x"] + np.float32(0.01)  # the same points, moved: a change
    write_ply(p, fields)
    assert frames_changed(log, "s01_run")
    shutil.copy2(src.session("s01_run").root / "frames" / p.name, p)
    assert not frames_changed(log, "s01_run")
    out.frames_path(log, "s01_run").unlink()  # an annotation from before frames.json: its poses' stamps decide
    assert not frames_changed(log, "s01_run")
    files(run)[0].unlink()
    assert frames_changed(log, "s01_run")


def test_a_session_of_mostly_bad_sweeps_is_refused_in_one_line(sim, tmp_path, capsys):
    log = copy_sessions(sim, tmp_path / "log")
    for p in files(log.session("s01_run"))[::2][:15] + [files(log.session("s01_run"))[1]]:
        spoil(p, "empty")
    with pytest.raises(SogmError, match="session 's01_run': 16 of 30 sweeps are empty or unreadable") as e:
        annotate_log(log, progress=False)
    assert "\n" not in str(e.value) and not log.annotation_dir.exists()
    for args in (["annotate", log.root], ["sogm-labels", log.root, "--source", "gt"]):
        capsys.readouterr()
        assert main([str(a) for a in args]) == 2
        err = capsys.readouterr().err.strip()
        assert "\n" not in err and "session 's01_run': 16 of 30 sweeps" in err, err
    with pytest.raises(SogmError, match="session 's01_run': 16 of 30"):
        SOGMDataset([log], source="gt")


def test_a_fine_annotation_reports_its_ray_tracing(spoilt):
    _, reports, _ = spoilt
    for r in reports.values():
        s = r["sanity"]
        assert not s["likely_poor"] and s["cleared_share"] > 0.01 and s["observed_share"] > 0.9
        assert 1.0 < s["median_range_m"] < 20.0 and s["azimuth_bin_m"] < 0.1 and s["traced_voxels"] > 1000
        assert r["sensor"]["n_rings"] == 32 and r["sensor"]["n_azimuth"] > 1000
        assert not any("likely poor" in w for w in r["warnings"])


@pytest.mark.parametrize("model, warning", [
    ("coarse", "wider than a person"),  # 10 degree columns: over a metre wide at the median range
    ("misfit", "ever seen free"),  # rings 40 degrees above the lidar's: no beam passes any voxel
])
def test_a_poor_annotation_is_reported_and_printed(sim, tmp_path, monkeypatch, capsys, model, warning):
    import sogm.annotate.occupancy as occupancy
    from sogm.annotate.raytrace import SensorModel

    fitted = occupancy.estimate_sensor

    def forced(*args, **kwargs):
        s = fitted(*args, **kwargs)
        if model == "coarse":
            return SensorModel(s.ring_edges, s.ring_centres, 36)
        return SensorModel(s.ring_edges + np.radians(40), s.ring_centres + np.radians(40), s.n_azimuth)

    monkeypatch.setattr(occupancy, "estimate_sensor", forced)
    shutil.copytree(sim.root / "sessions" / "s00_map", tmp_path / "log" / "sessions" / "s00_map")
    capsys.readouterr()
    assert main(["annotate", str(tmp_path / "log"), "--quiet"]) == 0
    printed = capsys.readouterr().out
    r = json.loads(out.report_path(Log(tmp_path / "log"), "s00_map").read_text())
    s = r["sanity"]
    assert s["likely_poor"] and "cleared_share" in s
    assert (s["azimuth_bin_m"] > 0.5) == (model == "coarse")
    if model == "misfit":
        assert s["cleared_share"] < 0.001 and s["observed_share"] < 0.1
    poor = [w for w in r["warnings"] if w.startswith("likely poor annotation") and warning in w]
    assert len(poor) == 1, r["warnings"]
    assert f"warning: {poor[0]}" in printed and "sensor model: 32 rings x" in printed
