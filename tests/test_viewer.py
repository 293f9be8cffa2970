"""`sogm view`: a headless rerun recording that rerun reads back, and the PNG overview."""

from __future__ import annotations

import numpy as np
import pytest

from sogm.cli import main
from sogm.core.io import save_npy, save_npz
from sogm.data.log import Frame, Log
from sogm.viz import overview_png
from sogm.viz.log_view import load_agents, session_poses, write_recording

N_FRAMES, N_POINTS = 6, 120


def synthetic_log(root, with_annotation=True, seed=0) -> Log:
    """One session with gt labels, gt poses, agent tracks and (optionally) annotation labels
    that differ from gt on the first 10 points of every frame."""
    rng = np.random.default_rng(seed)
    log = Log(root, create=True)
    s = log.new_session("s0", {"role": "map"})
    stamps = 10 + 0.1 * np.arange(N_FRAMES)
    poses = np.tile(np.eye(4), (N_FRAMES, 1, 1))
    poses[:, 0, 3] = np.arange(N_FRAMES) * 0.5
    for t in stamps:
        s.write_frame(Frame(t, rng.uniform(-5, 5, (N_POINTS, 3)).astype(np.float32)))
        gt = rng.integers(1, 5, N_POINTS).astype(np.uint8)
        s.write_gt_labels(t, gt)
        if with_annotation:
            ann = gt.copy()
            ann[:10] = (gt[:10] % 4) + 1  # always different
            save_npy(log.annotation_dir / "s0" / "labels" / f"{t:.6f}.npy", ann)
    s.write_poses(stamps, poses, gt=True)
    T, A = 2 * N_FRAMES, 3
    present = np.ones((T, A), bool)
    present[:, 2] = False  # one agent never shows up
    save_npz(s.root / "gt" / "agents.npz", t=10 + 0.05 * np.arange(T), xy=rng.uniform(-3, 3, (T, A, 2)),
             present=present, radius=np.full(A, 0.25), height=np.array([1.6, 1.8, 1.7]))
    return log


def read_back(path) -> dict:
    """{entity path: [number of instances per row]} from an .rrd, via rerun's own reader."""
    import rerun as rr

    chunks = list(rr.chunk.RrdReader(path).stream().collect().stream())
    out: dict[str, list[int]] = {}
    for c in chunks:
        rb = c.to_record_batch()
        names = [n for n in rb.schema.names if n.endswith((":positions", ":centers", ":strips", ":translation"))]
        if names:
            col = rb.column(rb.schema.names.index(names[0])).to_pylist()
            out.setdefault(str(c.entity_path), []).extend(len(v) if isinstance(v, list) else 1 for v in col)
        else:
            out.setdefault(str(c.entity_path), [])
    return out


def test_recording_has_points_labels_disagreements_trajectory_and_pedestrians(tmp_path):
    log = synthetic_log(tmp_path / "log")
    out = tmp_path / "view.rrd"
    (shown,) = write_recording(log.root, out)
    assert out.stat().st_size > 1000
    assert shown["labels"] == ["annotation"] and shown["disagreements"] == 10 * N_FRAMES
    assert shown["poses"].endswith("gt/poses.txt")
    back = read_back(out)
    assert back["/world/s0/points"] == [N_POINTS] * N_FRAMES
    assert back["/world/s0/disagreement"] == [10] * N_FRAMES
    assert back["/world/s0/pedestrians"] == [2] * N_FRAMES  # the absent agent is not drawn
    assert back["/world/s0/trajectory"] == [1]
    assert "/world/s0/robot" in back and "/world" in back
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log", "view.rrd"]  # no temp file left


def test_gt_only_log_has_no_disagreement_layer_and_max_frames(tmp_path):
    log = synthetic_log(tmp_path / "log", with_annotation=False)
    (shown,) = write_recording(log.root, tmp_path / "v.rrd", max_frames=3)
    assert shown["labels"] == ["gt"] and shown["frames"] == 3
    back = read_back(tmp_path / "v.rrd")
    assert "/world/s0/disagreement" not in back and back["/world/s0/points"] == [N_POINTS] * 3


def test_points_are_in_the_world_frame(tmp_path):
    import rerun as rr

    log = synthetic_log(tmp_path / "log")
    write_recording(log.root, tmp_path / "v.rrd")
    chunks = [c for c in rr.chunk.RrdReader(tmp_path / "v.rrd").stream().collect().stream()
              if str(c.entity_path) == "/world/s0/points"]
    rb = chunks[0].to_record_batch()
    pos = rb.column(rb.schema.names.index("Points3D:positions")).to_pylist()
    frames = rb.column(rb.schema.names.index("frame")).to_pylist()
    s = log.session("s0")
    for p, i in zip(pos, frames):
        np.testing.assert_allclose(np.array(p), s.read_frame(i).points + [0.5 * i, 0, 0], atol=1e-5)


def test_pose_priority_annotation_then_log_then_gt(tmp_path):
    from sogm.data.poses import write_tum

    log = synthetic_log(tmp_path / "log")
    s = log.session("s0")
    assert session_poses(log, s).source.endswith("gt/poses.txt")
    p = np.tile(np.eye(4), (N_FRAMES, 1, 1))
    p[:, 1, 3] = 7
    s.write_poses(s.stamps, p)
    assert session_poses(log, s).source.endswith("sessions/s0/poses.txt")
    p[:, 1, 3] = 9
    write_tum(log.annotation_dir / "s0" / "poses.txt", s.stamps, p)
    got = session_poses(log, s)
    assert got.source.endswith("annotation/s0/poses.txt") and np.allclose(got.poses[:, 1, 3], 9)


def test_cli_view_and_png(tmp_path, capsys):
    log = synthetic_log(tmp_path / "log")
    rrd, png = tmp_path / "out.rrd", tmp_path / "map.png"
    assert main(["view", str(log.root), "--out", str(rrd), "--session", "s0", "--max-frames", "2",
                 "--png", str(png)]) == 0
    text = capsys.readouterr().out
    assert "s0: 2 frames" in text and "wrote" in text and "pedestrians: yes" in text
    assert rrd.stat().st_size > 0 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_overview_png_function(tmp_path):
    import matplotlib.image as mpimg

    log = synthetic_log(tmp_path / "log")
    out = overview_png(log, tmp_path / "o.png")
    img = mpimg.imread(out)
    assert img.shape[0] > 500 and img.shape[1] > 500
    # the label colours show up (permanent = blue)
    rgb = (img[..., :3] * 255).round().astype(int).reshape(-1, 3)
    assert (np.abs(rgb - [40, 120, 230]).sum(1) < 30).any()


def test_viewer_bad_input_exit_2_and_nothing_written(tmp_path, capsys):
    log = synthetic_log(tmp_path / "log")
    rrd = tmp_path / "v.rrd"
    assert main(["view", str(tmp_path / "nolog"), "--out", str(rrd)]) == 2
    assert "not a sogm log" in capsys.readouterr().err
    assert main(["view", str(log.root), "--out", str(rrd), "--session", "zz"]) == 2
    assert "no session 'zz'" in capsys.readouterr().err
    s = log.session("s0")
    bad = log.annotation_dir / "s0" / "labels" / f"{s.stamps[3]:.6f}.npy"
    np.save(bad, np.zeros(5, np.uint8))
    assert main(["view", str(log.root), "--out", str(rrd)]) == 2
    err = capsys.readouterr().err
    assert str(bad) in err and "5 labels for a frame of 120 points" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log"]  # no .rrd, no temp file


def test_corrupt_agents_file(tmp_path):
    from sogm.core.errors import SogmError

    log = synthetic_log(tmp_path / "log")
    s = log.session("s0")
    save_npz(s.root / "gt" / "agents.npz", t=np.zeros(3), xy=np.zeros((2, 1, 2)), present=np.ones((2, 1), bool),
             radius=np.ones(1), height=np.ones(1))
    with pytest.raises(SogmError, match="shapes disagree"):
        load_agents(s)


def test_view_of_a_simulated_log(tiny_log, tmp_path):
    """The simulator's log (gt labels, gt poses, agents) renders: every class shows up in the run."""
    shown = write_recording(tiny_log.root, tmp_path / "sim.rrd", max_frames=2)
    assert [s["session"] for s in shown] == tiny_log.session_ids()
    assert all(s["labels"] == ["gt"] and s["pedestrians"] and s["poses"].endswith("poses.txt") for s in shown)
    import rerun as rr

    ids = set()
    for c in rr.chunk.RrdReader(tmp_path / "sim.rrd").stream().collect().stream():
        if str(c.entity_path).endswith("/points"):
            rb = c.to_record_batch()
            for row in rb.column(rb.schema.names.index("Points3D:class_ids")).to_pylist():
                ids |= set(row)
    assert {1, 2, 3, 4} <= ids
    overview_png(tiny_log, tmp_path / "sim.png", session_id=tiny_log.session_ids()[-1], max_frames=4)
    assert (tmp_path / "sim.png").stat().st_size > 10_000
