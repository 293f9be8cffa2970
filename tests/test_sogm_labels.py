"""SOGM labels: geometry of the grids, validity near the session end, caching, errors, the CLI."""

from __future__ import annotations

import numpy as np
import pytest
from synthetic_sogm_log import make_log, people_positions, robot_pose

from sogm.cli import main as cli_main
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.labels.sogm_labels import LabelParams, build_sogm_labels, cache_dir, load_future_valid, load_sogm

GRID = GridConfig()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    log = make_log(tmp_path_factory.mktemp("sogm_labels") / "log", sessions=1, frames=30)
    build_sogm_labels(log, "s00", source="gt", progress=False)
    return log


def cell_of(xy: np.ndarray, grid: GridConfig = GRID) -> tuple[np.ndarray, np.ndarray]:
    half = grid.size // 2
    return np.round(xy[..., 1] / grid.dl).astype(int) + half, np.round(xy[..., 0] / grid.dl).astype(int) + half


def test_shapes_ranges_and_static_channels(log):
    sogm, valid = load_sogm(log, "s00", 3, "gt", GRID, return_valid=True)
    assert sogm.shape == (41, 3, 95, 95) and sogm.dtype == np.float32
    assert sogm.min() >= 0 and sogm.max() <= 1
    assert valid.dtype == bool and valid.shape == (41,)
    # static channels do not move: identical at every step
    assert np.array_equal(sogm[:, :2], np.broadcast_to(sogm[:1, :2], sogm[:, :2].shape))
    # dynamic values are counts / 10
    assert np.allclose(sogm[:, 2] * 10, np.round(sogm[:, 2] * 10))


def test_future_validity_at_session_end(log):
    # 30 frames at 10 Hz: frame 20 has futures up to 0.9 s (frames 21..29), nothing after
    valid = load_future_valid(log, "s00", 20, "gt", GRID)
    assert valid[:10].all() and not valid[10:].any()
    sogm = load_sogm(log, "s00", 20, "gt", GRID)
    assert sogm[10:, 2].max() == 0  # invalid steps carry no dynamic occupancy
    assert load_future_valid(log, "s00", 29, "gt", GRID).sum() == 1  # only t = 0


def test_people_are_where_the_poses_put_them(log):
    i, stamps = 2, log.session("s00").stamps
    t_i = stamps[i] - stamps[0]
    inv = np.linalg.inv(robot_pose(t_i))
    sogm, valid = load_sogm(log, "s00", i, "gt", GRID, return_valid=True)
    hits, expected = 0, 0
    for k in np.flatnonzero(valid):
        people = people_positions(t_i + k * GRID.dt)
        local = people @ inv[:2, :2].T + inv[:2, 3]
        inside = np.abs(local).max(1) < GRID.half_extent - 0.5
        dyn = sogm[k, 2]
        occupied = np.argwhere(dyn > 0)
        centres = (occupied[:, ::-1] - GRID.size // 2) * GRID.dl  # (x, y) of occupied cells
        # every occupied dynamic cell is within a person's radius (+ a cell) of a true position at that step
        d = np.linalg.norm(centres[:, None] - local[None], axis=2).min(1)
        assert (d < 0.25 + 1.5 * GRID.dl).all(), (k, d.max())
        # and every person inside the grid is seen
        for p in local[inside]:
            r, c = cell_of(p)
            hits += dyn[r - 3:r + 4, c - 3:c + 4].max() > 0
            expected += 1
    assert expected > 50 and hits == expected
    # the standing person (index 3) leaves the same trace at every step
    local = people_positions(t_i)[3] @ inv[:2, :2].T + inv[:2, 3]
    r, c = cell_of(local)
    block = sogm[valid][:, 2, r - 3:r + 4, c - 3:c + 4]
    assert (block.reshape(len(block), -1).max(1) > 0).all()


def test_permanent_pillar_and_movable_box(log):
    i = 0
    inv = np.linalg.inv(robot_pose(0.0))
    sogm = load_sogm(log, "s00", i, "gt", GRID)
    pillar = np.array([2.0, 1.0]) @ inv[:2, :2].T + inv[:2, 3]
    box = np.array([-1.0, -2.0]) @ inv[:2, :2].T + inv[:2, 3]
    r, c = cell_of(pillar)
    assert sogm[0, 0, r - 3:r + 4, c - 3:c + 4].max() > 0.1
    assert sogm[0, 1, r - 3:r + 4, c - 3:c + 4].max() == 0
    r, c = cell_of(box)
    assert sogm[0, 1, r - 3:r + 4, c - 3:c + 4].max() > 0.1
    # the robot's own cell is free of everything
    h = GRID.size // 2
    assert sogm[:, :, h - 2:h + 3, h - 2:h + 3].max() == 0


def test_cache_is_resumable_and_rebuilds_on_new_settings(log, tmp_path):
    d = cache_dir(log, "s00", "gt")
    files = sorted(d.glob("frame_*.npz"))
    assert len(files) == 30 and (d / "params.json").exists()
    before = load_sogm(log, "s00", 7, "gt", GRID)
    mtimes = {f.name: f.stat().st_mtime_ns for f in files}
    (d / "frame_000007.npz").unlink()
    build_sogm_labels(log, "s00", source="gt", progress=False)
    assert np.array_equal(load_sogm(log, "s00", 7, "gt", GRID), before)
    assert all(f.stat().st_mtime_ns == mtimes[f.name] for f in files if f.name != "frame_000007.npz")
    assert not list(d.glob(".*tmp*"))  # no temporary files left behind
    # new source labels (here: new true poses) invalidate the cache
    other = make_log(tmp_path / "moved", sessions=1, frames=6)
    build_sogm_labels(other, "s00", source="gt", progress=False)
    session = other.session("s00")
    poses = session.gt_poses()
    first = load_sogm(other, "s00", 0, "gt", GRID)
    poses[1:, 0, 3] += 1.0  # the later frames 1 m further along x: the futures of frame 0 move
    session.write_poses(session.stamps, poses, gt=True)
    build_sogm_labels(other, "s00", source="gt", progress=False)
    assert not np.array_equal(load_sogm(other, "s00", 0, "gt", GRID), first)
    # another grid on a copy: the cache is rebuilt, and loading with the old grid says so
    other = make_log(tmp_path / "log", sessions=1, frames=12)
    build_sogm_labels(other, "s00", source="gt", progress=False)
    small = GridConfig(dl=0.2, radius=4.0, n_future=5)
    build_sogm_labels(other, "s00", source="gt", grid=small, progress=False, params=LabelParams(remove_pepper=False))
    assert load_sogm(other, "s00", 0, "gt", small).shape == (6, 3, small.size, small.size)
    with pytest.raises(SogmError, match="grid"):
        load_sogm(other, "s00", 0, "gt", GRID)


def test_a_longer_input_window_reuses_the_cache(log):
    """The labels are the future around each frame: a network reading 5 input frames trains on the same cache."""
    d = cache_dir(log, "s00", "gt")
    mtimes = {f.name: f.stat().st_mtime_ns for f in d.iterdir()}
    five = GridConfig(n_input_frames=5)
    build_sogm_labels(log, "s00", source="gt", grid=five, progress=False)
    assert {f.name: f.stat().st_mtime_ns for f in d.iterdir()} == mtimes
    assert np.array_equal(load_sogm(log, "s00", 7, "gt", five), load_sogm(log, "s00", 7, "gt", GRID))


def test_errors_name_the_problem(log, tmp_path):
    with pytest.raises(SogmError, match="source"):
        build_sogm_labels(log, "s00", source="lidar")
    with pytest.raises(SogmError, match="no session"):
        build_sogm_labels(log, "nope", source="gt")
    with pytest.raises(SogmError, match="annotate"):
        build_sogm_labels(log, "s00", source="annotation")  # the synthetic log has no annotation
    with pytest.raises(SogmError, match="sogm-labels"):
        load_sogm(log, "s00", 999, "gt", GRID)
    bad = make_log(tmp_path / "bad", sessions=1, frames=3)
    np.save(bad.session("s00").root / "gt" / "labels" / ("%.6f.npy" % bad.session("s00").stamps[1]),
            np.zeros(5, np.uint8))
    with pytest.raises(SogmError, match="labels for"):
        build_sogm_labels(bad, "s00", source="gt", progress=False)


def test_cli_builds_every_session(tmp_path, capsys):
    log = make_log(tmp_path / "log", sessions=2, frames=4)
    assert cli_main(["sogm-labels", str(log.root), "--source", "gt"]) == 0
    assert len(list(cache_dir(log, "s01", "gt").glob("frame_*.npz"))) == 4
    assert "s01" in capsys.readouterr().out
    assert cli_main(["sogm-labels", str(log.root)]) == 2  # no annotation: a one-line error, exit 2


def test_a_person_the_annotation_labelled_in_part_static_stays_dynamic():
    from sogm.core.classes import Label
    from sogm.labels.sogm_labels import _frame_points_world

    rng = np.random.default_rng(0)
    # a standing person: a 0.25 m disc of returns, one in five labelled permanent or movable by the annotation
    a = rng.uniform(0, 2 * np.pi, 400)
    rad = 0.25 * np.sqrt(rng.uniform(0, 1, 400))
    person = np.column_stack([2 + rad * np.cos(a), rad * np.sin(a), rng.uniform(0.1, 1.7, 400)])
    person_lab = np.where(rng.uniform(size=400) < 0.2, rng.choice([Label.PERMANENT, Label.MOVABLE], 400),
                          Label.DYNAMIC)
    # a wall 1.5 m away, and a stray dynamic return 0.1 m in front of it (an annotation error at a wall)
    wall = np.column_stack([np.linspace(-2, 2, 200), np.full(200, 1.5), np.full(200, 1.0)])
    stray = np.array([[0.0, 1.4, 1.0]])
    pts = np.concatenate([person, wall, stray]).astype(np.float32)
    lab = np.concatenate([person_lab, np.full(200, Label.PERMANENT), [Label.DYNAMIC]]).astype(np.uint8)

    def channels(relabel: bool):
        world, ch = _frame_points_world(pts, lab, np.eye(4), GRID, LabelParams(), "frame", relabel_islands=relabel)
        near_person = np.hypot(world[:, 0] - 2, world[:, 1]) < 0.3
        return ch[near_person], ch[~near_person & (np.abs(world[:, 1] - 1.45) < 0.1)]

    person_ch, wall_ch = channels(relabel=True)
    assert len(person_ch) > 20 and (person_ch == 2).all()  # the whole person is dynamic
    assert (wall_ch == 0).all() and len(wall_ch) > 50  # the wall stays, the stray return next to it is dropped
    person_ch, _ = channels(relabel=False)  # the original rule: the static fifth erases the person
    assert (person_ch == 2).mean() < 0.5
