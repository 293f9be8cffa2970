"""`sogm annotate` on tiny simulated logs: per-class accuracy against gt, resume after a kill,
estimated poses, a single-session log, bad input, the CLI."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sogm.annotate import annotate_log, annotation_labels, annotation_poses, is_annotated
from sogm.annotate.metrics import Confusion, ate
from sogm.core.errors import SogmError
from sogm.data.log import Log


def _copy(log: Log, dst, with_poses: bool, frames: int | None = None) -> Log:
    shutil.copytree(log.root / "sessions", dst / "sessions")
    out = Log(dst)
    if frames is not None:  # keep only the first frames of each session
        for s in out.sessions():
            for i in range(frames, len(s)):
                s.frame_path(i).unlink()
                (s.root / "gt" / "labels" / s.frame_path(i).with_suffix(".npy").name).unlink()
    for s in out.sessions():
        if with_poses:  # the "poses given" case: a copy of the true poses (tests may read gt/)
            shutil.copy(s.root / "gt" / "poses.txt", s.root / "poses.txt")
        elif (s.root / "poses.txt").exists():
            (s.root / "poses.txt").unlink()
    return out


def _confusion(log: Log) -> Confusion:
    c = Confusion()
    for s in log.sessions():
        for i in range(len(s)):
            c.add(s.gt_labels(i), annotation_labels(log, s.id, i))
    return c


def _labels(log: Log) -> dict:
    return {(s.id, i): annotation_labels(log, s.id, i) for s in log.sessions() for i in range(len(s))}


@pytest.fixture(scope="module")
def given(tiny_log, tmp_path_factory):
    log = _copy(tiny_log, tmp_path_factory.mktemp("given"), with_poses=True)
    reports = annotate_log(log, progress=False)
    return log, reports


def test_accuracy_with_given_poses(given):
    log, reports = given
    m = _confusion(log).summary()
    assert m["ground"]["iou"] > 0.9, m
    assert m["permanent"]["iou"] > 0.9, m
    assert m["movable"]["iou"] > 0.5, m
    # 2 s sessions: people who stand still all session long are movable by definition (recall bound).
    assert m["dynamic"]["recall"] > 0.3 and m["dynamic"]["precision"] > 0.8, m
    assert m["SA"] > 99.0 and m["uncertain_share"] < 0.05, m
    for s in log.sessions():
        r = reports[s.id]
        assert is_annotated(log, s.id) and r["frames"] == len(s)
        assert sum(r["counts"].values()) == sum(len(s.read_frame(i)) for i in range(len(s)))
        assert np.allclose(annotation_poses(log, s.id), s.gt_poses(), atol=1e-6)
        assert annotation_labels(log, s.id, 0).dtype == np.uint8


def test_resume_after_kill_gives_same_labels(given, tiny_log, tmp_path, monkeypatch):
    ref_log, _ = given
    log = _copy(tiny_log, tmp_path, with_poses=True)
    import sogm.annotate.pipeline as pipeline

    calls = {"n": 0}
    real = pipeline.save_npy

    def dying_save(path, array):
        calls["n"] += 1
        if calls["n"] == 27:  # midway through the second session's labels
            raise KeyboardInterrupt
        real(path, array)

    monkeypatch.setattr(pipeline, "save_npy", dying_save)
    with pytest.raises(KeyboardInterrupt):
        annotate_log(log, progress=False)
    assert is_annotated(log, log.session_ids()[0]) and not is_annotated(log, log.session_ids()[1])
    monkeypatch.setattr(pipeline, "save_npy", real)
    annotate_log(log, progress=False)
    ref, got = _labels(ref_log), _labels(log)
    assert ref.keys() == got.keys()
    assert all(np.array_equal(ref[k], got[k]) for k in ref)
    # A finished log is skipped: nothing is rewritten.
    stamp = (log.annotation_dir / log.session_ids()[0] / "report.json").stat().st_mtime_ns
    annotate_log(log, progress=False)
    assert (log.annotation_dir / log.session_ids()[0] / "report.json").stat().st_mtime_ns == stamp


def test_estimated_poses(tiny_log, tmp_path):
    log = _copy(tiny_log, tmp_path, with_poses=False, frames=12)
    reports = annotate_log(log, progress=False, workers=2)
    assert all(r["poses"]["source"] == "kiss-icp" for r in reports.values())
    assert all(any("only 12 frames" in w for w in r["warnings"]) for r in reports.values())
    err = ate([annotation_poses(log, s.id) for s in log.sessions()], [s.gt_poses() for s in log.sessions()])
    assert err["ate_rmse"] < 0.15, err
    m = _confusion(log).summary()
    assert m["ground"]["iou"] > 0.85 and m["permanent"]["iou"] > 0.85, m
    assert m["SA"] > 98.0, m


def test_single_session_log(tiny_log, tmp_path):
    run = tiny_log.session_ids()[-1]
    shutil.copytree(tiny_log.root / "sessions" / run, tmp_path / "sessions" / run)
    shutil.copy(tmp_path / "sessions" / run / "gt" / "poses.txt", tmp_path / "sessions" / run / "poses.txt")
    log = Log(tmp_path)
    r = annotate_log(log, progress=False)[run]
    assert any("single-session" in w for w in r["warnings"]) and r["counts"]["movable"] == 0
    m = _confusion(log).summary()
    assert m["dynamic"]["recall"] > 0.3 and m["dynamic"]["precision"] > 0.8 and m["SA"] > 99.0, m
    assert m["ground"]["iou"] > 0.9, m


@pytest.fixture
def small(tiny_log, tmp_path):
    """A copy of the first session only with given poses: bad-input cases edit it."""
    sid = tiny_log.session_ids()[0]
    shutil.copytree(tiny_log.root / "sessions" / sid, tmp_path / "sessions" / sid)
    s = Log(tmp_path).session(sid)
    shutil.copy(s.root / "gt" / "poses.txt", s.root / "poses.txt")
    return Log(tmp_path), s


def test_bad_pose_rows(small):
    log, s = small
    lines = (s.root / "poses.txt").read_text().splitlines()
    lines[3] = " ".join(lines[3].split()[:7])
    (s.root / "poses.txt").write_text("\n".join(lines) + "\n")
    with pytest.raises(SogmError, match="poses.txt.*line 4"):
        annotate_log(log, progress=False)


def test_pose_stamps_matching_no_frame(small):
    log, s = small
    rows = [ln.split() for ln in (s.root / "poses.txt").read_text().splitlines() if not ln.startswith("#")]
    shifted = [" ".join([f"{float(r[0]) + 0.05:.6f}"] + r[1:]) for r in rows]
    (s.root / "poses.txt").write_text("\n".join(shifted) + "\n")
    with pytest.raises(SogmError, match="poses.txt.*no pose for frame"):
        annotate_log(log, progress=False)


def test_missing_and_broken_frames(small, tmp_path):
    log, s = small
    for i in range(0, 20, 2):  # 10 of 20 truncated: skipped (tests/test_bad_sweeps.py); one more is too many
        s.frame_path(i).write_bytes(s.frame_path(i).read_bytes()[:500])
    s.frame_path(19).write_bytes(s.frame_path(19).read_bytes()[:500])
    with pytest.raises(SogmError, match=rf"session '{s.id}': 11 of 20 sweeps are empty or unreadable.*truncated"):
        annotate_log(log, progress=False)
    assert not log.annotation_dir.exists()  # refused before any work
    for p in (s.root / "frames").glob("*.ply"):
        p.unlink()
    with pytest.raises(SogmError, match="no frames"):
        annotate_log(Log(log.root), progress=False)
    with pytest.raises(SogmError, match="no session"):
        annotate_log(log, session="nope", progress=False)


def test_cli_session_and_force(given, tmp_path, capsys):
    from sogm.cli import main

    ref_log, _ = given
    shutil.copytree(ref_log.root, tmp_path / "log")
    log = Log(tmp_path / "log")
    sid = log.session_ids()[1]
    (log.annotation_dir / sid / "report.json").unlink()
    assert main(["annotate", str(log.root), "--session", sid, "--quiet"]) == 0
    assert sid in capsys.readouterr().out and is_annotated(log, sid)
    ref = annotation_labels(log, sid, 3)
    assert main(["annotate", str(log.root), "--session", sid, "--force", "--quiet"]) == 0
    assert np.array_equal(annotation_labels(log, sid, 3), ref) and (log.annotation_dir / "map" / "map.npz").exists()
    assert main(["annotate", str(tmp_path / "nowhere")]) == 2
    assert "not a sogm log" in capsys.readouterr().err
    report = json.loads((log.annotation_dir / sid / "report.json").read_text())
    assert set(report["counts"]) == {"uncertain", "ground", "permanent", "movable", "dynamic"}


def test_odometry_starts_afresh_at_a_gap_in_the_stamps(tmp_path):
    """2 s without frames (a recorder that stalled): kiss-icp's guess of one sweep's motion is metres and tens
    of degrees off there; the part after the gap is joined to the part before by ICP, and the gap is reported."""
    from sogm.annotate.odometry import estimate_poses
    from sogm.simulator import simulate

    log = simulate(tmp_path / "log", sessions=1, frames=45, seed=4, preset="vlp32", crowd="LOW")
    s = log.sessions()[0]
    gt = s.gt_poses()
    for i in range(10, 30):
        s.frame_path(i).unlink()
    keep = np.r_[0:10, 30:45]
    s = log.sessions()[0]  # the frame list is re-read
    poses, gaps = estimate_poses(s, progress=False)
    assert len(gaps) == 1 and abs(gaps[0]["gap_s"] - 2.1) < 0.01 and gaps[0]["join_fitness"] > 0.5, gaps
    assert ate([poses], [gt[keep]])["ate_rmse"] < 0.1


def test_odometry_poses_are_for_the_frame_stamps_while_turning(tmp_path):
    """kiss-icp 1.x reports a sweep's pose at the time of its last point. Read as the sweep's middle, every pose was
    half a sweep late: the yaw error followed the turn rate (slope 0.05 s, 3.5 deg at 70 deg/s), and on 40 s
    sessions 80 % of the points labelled dynamic were walls cleared by misplaced rays."""
    from sogm.annotate.odometry import estimate_poses
    from sogm.simulator import simulate

    log = simulate(tmp_path / "log", sessions=1, frames=60, seed=26, preset="vlp32", crowd="NONE")
    s = log.sessions()[0]
    poses, _ = estimate_poses(s, progress=False)
    gt = s.gt_poses()

    def yaw(T):
        return np.unwrap(np.arctan2(T[:, 1, 0], T[:, 0, 0]))

    err = np.degrees((yaw(poses) - yaw(poses)[0]) - (yaw(gt) - yaw(gt)[0]))
    rate = np.degrees(np.gradient(yaw(gt), s.stamps))
    assert np.abs(rate).max() > 20  # the robot does turn
    slope = np.polyfit(rate, err, 1)[0]  # s: how late the poses are
    assert abs(slope) < 0.015, slope


def test_odometry_registers_its_first_seconds_again_once_settled(tmp_path, monkeypatch):
    """kiss-icp under-reads the first seconds of motion from an empty map: with a 16-beam lidar at 1.2 m in a
    crowd it was 0.37 m off there, and ray tracing saw through walls."""
    from sogm.annotate import odometry
    from sogm.simulator import lidar, simulate

    rings = tuple(np.linspace(-15.0, 15.0, 16).round(4).tolist())
    monkeypatch.setitem(lidar.PRESETS, "vlp16_high",
                        lidar.LidarPreset("vlp16_high", rings, 900, 20.0, 0.1, 30.0, 1.2, 0.015, 0.005, 10))
    log = simulate(tmp_path / "log", sessions=1, frames=80, seed=1, preset="vlp16_high", crowd="HIGH")
    s = log.sessions()[0]
    poses, _ = odometry.estimate_poses(s, progress=False)
    assert ate([poses], [s.gt_poses()])["ate_max"] < 0.25


def _drifting_odometry(gt: np.ndarray, scale: float, yaw_deg: float) -> np.ndarray:
    """Wheel odometry of a true trajectory: each step's translation `scale` times too long and turned yaw_deg more,
    in an odometry frame of its own (rotated and shifted from the world's)."""
    from scipy.spatial.transform import Rotation

    turn = np.eye(4)
    turn[:3, :3] = Rotation.from_euler("z", yaw_deg, degrees=True).as_matrix()
    start = np.eye(4)
    start[:3, :3], start[:3, 3] = Rotation.from_euler("z", 40, degrees=True).as_matrix(), [3.0, -2.0, 0.1]
    odo = [start @ gt[0]]
    for a, b in zip(gt[:-1], gt[1:]):
        step = np.linalg.inv(a) @ b
        step[:3, 3] *= scale
        odo.append(odo[-1] @ step @ turn)
    return np.stack(odo)


def test_the_robot_s_odometry_carries_kiss_icp_across_a_long_gap_and_the_lidar_corrects_its_drift(tmp_path):
    """A session with the robot's odometry (odometry.txt, as a bag import writes it): kiss-icp starts every sweep
    from the odometry's motion, so 3 s without sweeps is bridged instead of joined by ICP, and the poses are the
    lidar's, not the odometry's (8 % too long a step and a 0.4 degree turn per sweep: the lidar halves the error)."""
    from sogm.annotate.odometry import estimate_poses
    from sogm.simulator import simulate

    log = simulate(tmp_path / "log", sessions=1, frames=60, seed=4, preset="vlp32", crowd="LOW")
    s = log.sessions()[0]
    gt = s.gt_poses()
    s.write_odometry(s.stamps, _drifting_odometry(gt, 1.08, 0.4))
    for i in range(10, 40):
        s.frame_path(i).unlink()
    keep = np.r_[0:10, 40:60]
    s = log.sessions()[0]
    poses, gaps = estimate_poses(s, progress=False)
    assert len(gaps) == 1 and gaps[0]["bridged_by"] == "odometry" and abs(gaps[0]["gap_s"] - 3.1) < 0.01, gaps
    odometry_error = ate([s.odometry()], [gt[keep]])["ate_max"]
    lidar_error = ate([poses], [gt[keep]])["ate_max"]
    assert odometry_error > 0.2 and lidar_error < min(0.12, odometry_error / 2), (odometry_error, lidar_error)
    _, gaps = estimate_poses(s, progress=False, motion_prior=False)  # the ablation: the old way at the gap
    assert "join_fitness" in gaps[0]
