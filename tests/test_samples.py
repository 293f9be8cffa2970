"""Samples: merged input frames, targets in the same frame, augmentation that moves both alike, sampler, collate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch
from synthetic_sogm_log import make_log, people_positions, robot_pose

from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.labels.samples import AugmentConfig, SOGMDataset, dynamic_weighted_sampler, merge_window, transform_grids
from sogm.model.batch import collate_sogm

GRID = GridConfig()


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return make_log(tmp_path_factory.mktemp("samples") / "log", sessions=2, frames=16, empty_sessions=(1,))


@pytest.fixture(scope="module")
def dataset(log):
    return SOGMDataset([log], source="gt", grid=GRID)


def cells_of(points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    half = GRID.size // 2
    return np.round(points[:, 1] / GRID.dl).astype(int) + half, np.round(points[:, 0] / GRID.dl).astype(int) + half


def test_item_fields(dataset):
    assert len(dataset) == 2 * (16 - 2)  # the first two frames of each session lack inputs
    item = dataset[0]
    n = len(item["points"])
    assert item["points"].shape == (n, 3) and item["points"].dtype == torch.float32
    assert item["features"].shape == (n, 3) and torch.equal(item["features"].sum(1), torch.ones(n))
    assert item["labels3d"].shape == (n,) and item["labels3d"].dtype == torch.int64
    assert set(item["labels3d"].unique().tolist()) <= {int(lab) for lab in Label}
    assert item["sogm"].shape == (41, 3, 95, 95) and item["future_valid"].shape == (41,)
    assert item["occupancy"].shape == (3, 95, 95) and item["occupancy"].min() >= 0
    assert item["future_valid"].dtype == torch.bool
    assert torch.hypot(item["points"][:, 0], item["points"][:, 1]).max() < GRID.radius
    assert item["meta"] == {"log": str(dataset.logs[0].root), "session": "s00", "frame": 2,
                            "stamp": pytest.approx(0.2), "source": "gt", "input_times": pytest.approx([-0.2, -0.1, 0])}
    assert all((item["features"][:, f] > 0).any() for f in range(3))


def test_frames_are_merged_in_the_current_sensor_frame(dataset):
    item = dataset[3]  # frame 5 of s00
    t = item["meta"]["stamp"]
    inv = np.linalg.inv(robot_pose(t))
    pts, lab = item["points"].numpy(), item["labels3d"].numpy()
    frame = item["features"].argmax(1).numpy()
    pillar = np.array([2.0, 1.0]) @ inv[:2, :2].T + inv[:2, 3]
    for f in range(3):  # the pillar's points of every input frame sit on the same circle
        p = pts[(lab == Label.PERMANENT) & (frame == f)]
        d = np.linalg.norm(p[:, :2] - pillar, axis=1)
        ring = d[d < 0.6]
        assert len(ring) > 5 and np.abs(ring - 0.3).max() < 0.02
    # a walking person moved by velocity * 0.2 s between the oldest and the current frame
    people = people_positions(t) @ inv[:2, :2].T + inv[:2, 3]
    dyn = lab == Label.DYNAMIC
    now, old = pts[dyn & (frame == 2)], pts[dyn & (frame == 0)]
    near_now = np.linalg.norm(now[:, None, :2] - people[None], axis=2).argmin(1)
    assert np.allclose(now[near_now == 0, :2].mean(0), people[0], atol=0.1)
    old_centre = old[np.linalg.norm(old[:, :2] - people[0] + np.array([1.2 * 0.2, 0.0]) @ inv[:2, :2].T,
                                    axis=1) < 0.5, :2].mean(0)
    assert np.linalg.norm(old_centre - people[0]) == pytest.approx(0.24, abs=0.08)


def _dynamic_points_in_dynamic_cells(item) -> float:
    pts, lab = item["points"].numpy(), item["labels3d"].numpy()
    now = pts[(lab == Label.DYNAMIC) & (item["features"][:, 2] > 0).numpy()]
    r, c = cells_of(now)
    inside = (r >= 0) & (r < GRID.size) & (c >= 0) & (c < GRID.size)
    r, c = r[inside], c[inside]
    return float((item["sogm"][0, 2].numpy()[r, c] > 0).mean())


def test_augmentation_moves_points_and_grids_alike(log, dataset):
    aug = SOGMDataset([log], source="gt", grid=GRID, augment=True, seed=3)
    plain_fraction = _dynamic_points_in_dynamic_cells(dataset[4])
    assert plain_fraction > 0.9
    for k in (4, 9):
        item = aug[k]
        assert _dynamic_points_in_dynamic_cells(item) > 0.8
        assert not torch.allclose(item["points"][:10], dataset[k]["points"][:10])
    # deterministic per (seed, epoch, index); a new epoch draws a new augmentation
    assert torch.equal(aug[4]["points"], aug[4]["points"])
    first = aug[4]["points"]
    aug.set_epoch(1)
    assert not torch.equal(first, aug[4]["points"])


def test_identity_augmentation_changes_nothing(log, dataset):
    none = AugmentConfig(rotate=False, flip_prob=0.0, scale=(1.0, 1.0), noise_std=0.0)
    aug = SOGMDataset([log], source="gt", grid=GRID, augment=True, augment_config=none)
    a, b = aug[5], dataset[5]
    assert torch.equal(a["points"], b["points"])
    assert torch.allclose(a["sogm"], b["sogm"], atol=2e-5)  # float32 resampling


def test_occupancy_counts_each_frames_voxels_per_cell():
    grid = GridConfig(radius=1.0)
    column = np.stack([np.full(10, 0.25), np.zeros(10), np.arange(10) * grid.dl + 0.01], 1)  # 10 voxels high
    twice = np.concatenate([column, column + 0.001])  # duplicates fall in the same voxels
    far = np.array([[5.0, 0.0, 0.0]])  # outside the radius
    moved = np.eye(4)
    moved[0, 3] = -grid.dl  # the second frame's sensor sits one cell further in x
    points, frame, source, occ = merge_window([np.concatenate([twice, far]), column], np.stack([np.eye(4), moved]),
                                              grid, input_dl=None)
    h = grid.size // 2
    assert occ.shape == (2, grid.size, grid.size)
    assert np.expm1(occ[0, h, h + 2]) == pytest.approx(10) and np.expm1(occ[1, h, h + 1]) == pytest.approx(10)
    assert np.count_nonzero(occ) == 2
    assert len(points) == 30 and source.max() < 31 and 20 not in source  # every point but the far one
    # the network's points: one per input_dl voxel, labels follow through `source`; the occupancy is the same
    coarse, _, src, occ2 = merge_window([twice], np.eye(4)[None], grid, input_dl=0.3)
    assert len(coarse) == 4 and np.allclose(coarse, twice[src]) and np.array_equal(occ2[0], occ[0])


def test_augmentation_moves_occupancy_with_the_target(log):
    aug = SOGMDataset([log], source="gt", grid=GRID, augment=True, seed=5)
    for k in (4, 9):
        item = aug[k]
        occupied = item["occupancy"][2] > np.log1p(3)  # columns of 4+ voxels in the current frame
        assert occupied.sum() > 10
        assert (item["sogm"][0].amax(0)[occupied] > 0).float().mean() > 0.8


def test_history_sweeps_add_the_occupancy_of_earlier_frames_in_the_current_frame(log, dataset):
    from sogm.labels.sogm_labels import source_poses

    hist = SOGMDataset([log], source="gt", grid=dataclasses.replace(GRID, history_steps=(4, 8)))
    assert len(hist) == len(dataset)  # a missing history sweep drops no sample
    item, plain = hist[8], dataset[8]  # frame 10 of s00: its sweeps 8 and 4 steps back are frames 2 and 6
    assert item["meta"]["frame"] == 10 and item["occupancy"].shape == (5, 95, 95)
    assert torch.equal(item["occupancy"][:3], plain["occupancy"]) and torch.equal(item["points"], plain["points"])
    session, poses = log.session("s00"), source_poses(log, "s00", "gt")
    for channel, j in ((3, 2), (4, 6)):  # oldest first, each counted as merge_window counts an input frame
        rel = (np.linalg.inv(poses[10]) @ poses[j])[None]
        want = merge_window([session.read_frame(j).points], rel, GRID, input_dl=None)[3][0]
        assert np.array_equal(item["occupancy"][channel].numpy(), want) and want.sum() > 0
    # the moving person's older cells differ from today's: the history shows motion
    assert not torch.equal(item["occupancy"][3], item["occupancy"][2])
    early = hist[2]  # frame 4: 8 steps back is before the session began -> an empty grid; 4 back is frame 0
    assert early["meta"]["frame"] == 4 and early["occupancy"][3].sum() == 0 and early["occupancy"][4].sum() > 0


def test_transform_grids_rotates_a_quarter_turn_exactly():
    g = torch.zeros(2, 95, 95)
    g[:, 47, 60] = 1.0  # a cell at x = +13 cells, y = 0
    rot = np.array([[0.0, -1.0], [1.0, 0.0]])  # +90 deg: (x, y) -> (-y, x)
    out = transform_grids(g, rot, GRID)
    assert out[:, 60, 47].min() == pytest.approx(1.0, abs=1e-5)  # now at x = 0, y = +13 cells
    assert out.sum() == pytest.approx(2.0, abs=1e-4)


def test_sampler_overweights_frames_with_people(dataset):
    has = dataset.has_dynamic()
    sessions = [sid for _, sid, _ in dataset.frame_ids()]
    assert has[np.array(sessions) == "s00"].all() and not has[np.array(sessions) == "s01"].any()
    sampler = dynamic_weighted_sampler(dataset, weight=20, num_samples=2000, seed=1)
    drawn = np.array(list(sampler))
    share = has[drawn].mean()
    assert share == pytest.approx(20 / 21, abs=0.03)  # equal counts of frames with and without people
    assert np.array_equal(drawn, np.array(list(dynamic_weighted_sampler(dataset, 20, 2000, seed=1))))


def test_collate_stacks_without_pyramid(dataset):
    items = [dataset[k] for k in (0, 1, 20)]
    batch = collate_sogm(items, pyramid=False)
    n = sum(len(i["points"]) for i in items)
    assert batch["points"].shape == (n, 3) and batch["features"].shape == (n, 3) and batch["labels3d"].shape == (n,)
    assert batch["lengths"].tolist() == [len(i["points"]) for i in items]
    assert batch["sogm"].shape == (3, 41, 3, 95, 95) and batch["future_valid"].shape == (3, 41)
    assert [m["session"] for m in batch["meta"]] == ["s00", "s00", "s01"]
    loader = torch.utils.data.DataLoader(dataset, batch_size=4, collate_fn=lambda s: collate_sogm(s, pyramid=False))
    assert next(iter(loader))["sogm"].shape[0] == 4


def test_sessions_filter_and_errors(log, tmp_path):
    only = SOGMDataset([log], source="gt", sessions=["s01"])
    assert {sid for _, sid, _ in only.frame_ids()} == {"s01"}
    with pytest.raises(SogmError, match="not found"):
        SOGMDataset([log], source="gt", sessions=["zz"])
    with pytest.raises(SogmError, match="no usable frames"):
        SOGMDataset([log], source="annotation")  # no annotation in the synthetic log
    with pytest.raises(SogmError, match="no usable frames"):  # 16 frames never hold a 4 s future
        SOGMDataset([log], source="gt", sessions=["s00"], full_future_only=True)
    short = GridConfig(n_future=5)
    full = SOGMDataset([make_log(tmp_path / "log", sessions=1, frames=10)], source="gt", grid=short,
                       full_future_only=True)
    assert [i for _, _, i in full.frame_ids()] == [2, 3, 4]  # frames 0, 1 lack inputs; 5.. lack a full future
    assert all(full[k]["future_valid"].all() and full[k]["sogm"].shape[0] == 6 for k in range(len(full)))


def test_collate_builds_the_kpconv_pyramid_on_the_samples(dataset):
    items = []
    for k in (0, 20):  # cropped to 3 m: the pyramid is the KPConv module's business, its cost is not tested here
        item = dict(dataset[k])
        near = torch.hypot(item["points"][:, 0], item["points"][:, 1]) < 3.0
        items.append({**item, **{key: item[key][near] for key in ("points", "features", "labels3d")}})
    batch = collate_sogm(items, num_layers=3, first_dl=0.12, conv_radius=2.5, neighbor_limits=[20, 20, 20])
    pyr = batch["pyramid"]
    assert pyr.num_layers == 3
    assert torch.equal(pyr.points[0], batch["points"]) and torch.equal(pyr.lengths[0], batch["lengths"])
    assert pyr.neighbors[0].shape == (len(batch["points"]), 20)
    assert pyr.points[1].shape[0] < pyr.points[0].shape[0]


def test_a_predictions_window_is_chosen_by_stamp_whatever_the_lidar_rate():
    from sogm.labels.samples import window_frames

    grid = GridConfig(n_input_frames=3, history_steps=(5,))
    twenty_hz = 100 + 0.05 * np.arange(12)
    assert window_frames(twenty_hz, 11, grid, "s") == [1, 7, 9, 11]  # 0.5, 0.2, 0.1, 0 s back
    assert window_frames(twenty_hz, 4, grid, "s") == [-1, 0, 2, 4]  # history before the session: none
    gap = np.array([0.0, 0.1, 0.2, 0.3, 0.7, 0.8, 0.9])
    with pytest.raises(SogmError, match="frame 5 has no sweep"):  # 0.2 s before 0.8 falls in the gap
        window_frames(gap, 5, grid, "s")
    with pytest.raises(SogmError, match="slower than 10 Hz"):
        window_frames(0.2 * np.arange(10), 9, grid, "s")  # 5 Hz: no sweep 0.1 s back


def test_sessions_of_a_lidar_too_slow_for_the_window_are_named(tmp_path, caplog):
    slow = make_log(tmp_path / "slow", sessions=1, frames=12, rate=5.0)
    with pytest.raises(SogmError, match=r"at least 10 Hz.*slow/sessions/s00 \(median frame spacing 0.2 s\)"):
        SOGMDataset([slow], source="gt", grid=GRID, progress=False)
    ok = make_log(tmp_path / "ok", sessions=1, frames=12)
    ds = SOGMDataset([ok, slow], source="gt", grid=GRID, progress=False)
    assert len(ds) == 10 and "slow/sessions/s00" in caplog.text
