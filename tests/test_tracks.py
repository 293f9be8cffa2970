"""Tracked velocities (grid.track_velocity): the tracker over a labelled session, its cache, its input grids."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from synthetic_sogm_log import make_log, people_positions

from sogm.core.errors import SogmError
from sogm.core.grid import GridConfig
from sogm.labels.samples import SOGMDataset, augmentation_matrix
from sogm.labels.sogm_labels import source_poses
from sogm.labels.tracks import TRACKS_FILE, build_tracks, frame_tracks, sensor_velocity_grid, velocity_grid

GRID = GridConfig()
WALKERS = np.array([[1.2, 0.0], [-1.0, 0.0], [0.0, 1.1], [0.0, 0.0]])  # synthetic_sogm_log's people


@pytest.fixture(scope="module")
def log(tmp_path_factory):
    return make_log(tmp_path_factory.mktemp("tracks") / "log", sessions=1, frames=16)


BOX = np.array([-1.0, -2.0])  # synthetic_sogm_log's movable box


def test_each_person_gets_their_true_velocity_the_box_stands_still_and_the_map_is_not_tracked(log):
    """What is tracked is what lies off the static map (ground, permanent) in each sweep: people and the box."""
    tracks = build_tracks(log, "s00", "gt")
    assert len(tracks["offsets"]) == 16 + 1
    xy, v = frame_tracks(tracks, 0)
    assert len(xy) > 0 and not v.any()  # a track's first sweep has no velocity yet
    for i in (5, 12):
        xy, v = frame_tracks(tracks, i)
        things = np.vstack([people_positions(i / 10), BOX])
        nearest = np.argmin(np.hypot(*(xy[:, None] - things[None]).transpose(2, 0, 1)), axis=1)
        reach = np.where(nearest == len(things) - 1, 0.6, 0.4)  # the box is 0.8 m across, a person 0.5 m
        assert (np.hypot(*(xy - things[nearest]).T) < reach).all()  # no wall, pillar or ground
        assert (nearest == len(things) - 1).any()
        expected = np.vstack([WALKERS, [0.0, 0.0]])[nearest]
        assert np.abs(v - expected).max() < 0.15  # the one standing still and the box read 0 (under moving_speed)


def test_the_velocity_grid_moves_positions_and_velocities_with_the_sensor_and_the_augmentation():
    xy, v = np.array([[1.2, 0.0], [1.2, 0.05], [-2.4, 0.0]]), np.array([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])
    g = velocity_grid(xy, v, GRID)
    c = GRID.size // 2
    assert g.shape == (2, 95, 95) and g.dtype == np.float32
    assert g[:, c, c + 10].tolist() == [0.5, 0.5]  # two points in one cell: their mean
    assert g[:, c, c - 20].tolist() == [-1.0, 0.0] and np.count_nonzero(g.any(0)) == 2
    quarter = np.array([[0.0, -1.0], [1.0, 0.0]])  # +90 deg: (x, y) -> (-y, x), positions and velocities alike
    assert velocity_grid(xy, v, GRID, quarter)[:, c + 10, c].tolist() == [-0.5, 0.5]
    # world -> a sensor at (1, 0) turned +90 deg: the point 1.2 m ahead of it walking along world +y walks
    # straight away from it
    T = np.eye(4)
    T[:2, :2], T[:2, 3] = quarter, [1.0, 0.0]
    s = sensor_velocity_grid(np.array([[1.0, 1.2]]), np.array([[0.0, 1.0]]), T, GRID)
    assert s[:, c, c + 10].tolist() == pytest.approx([1.0, 0.0])
    with pytest.raises(SogmError, match="2 tracked points but 3 velocities"):
        velocity_grid(xy[:2], v, GRID)


def test_samples_read_the_tracks_in_the_current_sensor_frame_augmented_like_the_target(log):
    grid = dataclasses.replace(GRID, track_velocity=True)
    plain = SOGMDataset([log], source="gt", grid=GRID)
    ds = SOGMDataset([log], source="gt", grid=grid)
    item = ds[8]
    frame = item["meta"]["frame"]
    assert item["occupancy"].shape == (grid.n_occupancy, 95, 95) == (5, 95, 95)
    assert np.array_equal(item["occupancy"][:3].numpy(), plain[8]["occupancy"].numpy())
    pose = source_poses(log, "s00", "gt")[frame]
    want = sensor_velocity_grid(*frame_tracks(build_tracks(log, "s00", "gt"), frame), pose, grid)
    assert np.array_equal(item["occupancy"][3:].numpy(), want)
    # the fastest walker's cells carry its speed, turned into the sensor frame
    speed = np.hypot(*item["occupancy"][3:].numpy())
    assert speed.max() == pytest.approx(1.2, abs=0.15)
    aug = SOGMDataset([log], source="gt", grid=grid, augment=True, seed=3)
    a, scale = augmentation_matrix(np.random.default_rng([3, 0, 8]), aug.augment_config)
    assert np.allclose(aug[8]["occupancy"][3:].numpy(),
                       sensor_velocity_grid(*frame_tracks(build_tracks(log, "s00", "gt"), frame), pose, grid, a))
    # track dropout zeroes the velocities of that share of the samples, and nothing else
    dropped = SOGMDataset([log], source="gt", grid=grid, augment=True, seed=3,
                          augment_config=dataclasses.replace(aug.augment_config, track_dropout=0.5))
    zeroed = []
    for epoch in range(4):
        dropped.set_epoch(epoch)
        zeroed += [not dropped[k]["occupancy"][3:].any() for k in range(4, len(dropped))]  # all tracked by frame 6
    assert 0.25 < np.mean(zeroed) < 0.75 and all(aug[k]["occupancy"][3:].any() for k in range(4, len(aug)))
    dropped.set_epoch(0)
    k = 4 + zeroed.index(True)
    assert np.array_equal(dropped[k]["occupancy"][:3].numpy(), aug[k]["occupancy"][:3].numpy())


def test_the_tracks_are_cached_rebuilt_when_unreadable_and_bad_labels_name_the_frame(log, monkeypatch):
    import sogm.data.log as log_module
    import sogm.labels.tracks as tracks_module

    first = build_tracks(log, "s00", "gt")
    path = log.sogm_dir / "s00" / "gt" / TRACKS_FILE
    assert path.exists()

    def no_reading(*args, **kwargs):
        raise AssertionError("the cache should have been read")

    with monkeypatch.context() as m:
        m.setattr(log_module.Session, "read_frame", no_reading)
        again = build_tracks(log, "s00", "gt")
    assert all(np.array_equal(first[k], again[k]) for k in ("offsets", "xy", "v"))
    path.write_bytes(b"not an npz")
    assert np.array_equal(build_tracks(log, "s00", "gt")["xy"], first["xy"])
    path.unlink()
    monkeypatch.setattr(tracks_module, "source_labels", lambda *a: np.zeros(3, np.uint8))
    with pytest.raises(SogmError, match="3 labels for") as e:
        build_tracks(log, "s00", "gt")
    assert "frame" in str(e.value) or ".ply" in str(e.value)
    assert not path.exists()  # nothing half-written
