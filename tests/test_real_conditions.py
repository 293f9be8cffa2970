"""Annotation under the conditions of real recordings, each simulated small: sweeps with x y z only (no ring, time
or intensity), the ground removed upstream, a cropped range, a fixed sensor, a robot that parks, a sparse 16-beam
sensor, a non-repetitive solid-state sensor, 5 and 20 Hz. Each case checks the labels against the simulator's truth
(benchmarks/annotation.py --conditions runs the same cases larger, against DUFOMap) and what the report says of the
sensor model."""

from __future__ import annotations

import numpy as np
import pytest

from sogm.annotate import annotate_log, annotation_labels
from sogm.annotate.metrics import Confusion
from sogm.core.classes import Label
from sogm.core.errors import SogmError
from sogm.simulator import simulate
from sogm.simulator.lidar import get_preset


def scores(log) -> dict:
    """AA, the people's points labelled dynamic (DA) and the static points labelled dynamic (%) over every frame."""
    conf = Confusion()
    for s in log.sessions():
        for i in range(len(s)):
            conf.add(s.gt_labels(i), annotation_labels(log, s.id, i))
    out = conf.summary()
    return {"AA": out["AA"], "DA": out["DA"], "static_fp": 100.0 - out["SA"]}


def annotated(tmp_path, preset: str = "sparse16", seconds: float = 3.0, **options):
    rate = options.get("rate_hz") or get_preset(preset).rate_hz
    log = simulate(tmp_path / "log", sessions=2, frames=int(round(seconds * rate)), seed=0, preset=preset,
                   progress=False, with_poses=True, **options)
    reports = annotate_log(log, progress=False)
    return log, reports, scores(log)


def test_the_written_fields_are_what_a_driver_without_them_writes(tmp_path):
    """x y z only: no time, ring or intensity; each sweep deskewed to its stamp (the robot moves), so a sweep lies
    where the true pose at its stamp puts it; xyzi keeps the intensity."""
    full = simulate(tmp_path / "all", sessions=1, frames=3, seed=0, preset="sparse16", progress=False)
    xyz = simulate(tmp_path / "xyz", sessions=1, frames=3, seed=0, preset="sparse16", progress=False, fields="xyz")
    xyzi = simulate(tmp_path / "xyzi", sessions=1, frames=3, seed=0, preset="sparse16", progress=False, fields="xyzi")
    a, b, c = (log.sessions()[0] for log in (full, xyz, xyzi))
    for i in range(3):
        fa, fb, fc = a.read_frame(i), b.read_frame(i), c.read_frame(i)
        assert fb.time is None and fb.ring is None and fb.intensity is None
        assert fc.time is None and fc.ring is None and np.array_equal(fc.intensity, fa.intensity)
        assert np.array_equal(b.gt_labels(i), a.gt_labels(i)) and len(fb) == len(fa)
        moved = np.linalg.norm(fb.points - fa.points, axis=1)  # the sweep's end moved on by up to 0.12 m
        assert moved[: len(moved) // 20].max() < 0.01 and moved.max() > 0.02
    assert "simulator" in a.meta and "fields" not in a.meta["simulator"]  # default options: meta as before
    assert b.meta["simulator"]["fields"] == "xyz" and "deskewed" in b.meta["sensor"]["points_frame"]


def test_ground_removal_crop_fixed_park_and_rate_shape_the_log(tmp_path):
    log = simulate(tmp_path / "a", sessions=1, frames=8, seed=0, preset="sparse16", progress=False, ground=False,
                   crop=6.0, fixed=True)
    s = log.sessions()[0]
    for i in range(len(s)):
        f, gt = s.read_frame(i), s.gt_labels(i)
        assert len(gt) == len(f) and not (gt == Label.GROUND).any()
        assert np.linalg.norm(f.points, axis=1).max() <= 6.0
        inst = np.load(s.root / "gt" / "instances" / f"{s.stamps[i]:.6f}.npy")
        assert len(inst) == len(f) and np.array_equal(inst >= 0, gt == Label.DYNAMIC)
    P = s.gt_poses()
    assert np.abs(P - P[0]).max() == 0.0  # a tripod: no motion, no vibration
    parked = simulate(tmp_path / "b", sessions=1, frames=20, seed=0, preset="sparse16", progress=False, park=True)
    xy = parked.sessions()[0].gt_poses()[:, :2, 3]
    step = np.linalg.norm(np.diff(xy, axis=0), axis=1)
    assert step[:4].min() > 0.02 and step[6:14].max() < 1e-9 and step[-3:].min() > 0.02
    fast = simulate(tmp_path / "c", sessions=1, frames=4, seed=0, preset="vlp32", progress=False, rate_hz=20.0)
    s = fast.sessions()[0]
    assert np.allclose(np.diff(s.stamps), 0.05) and s.meta["sensor"]["columns"] == 900
    assert s.meta["sensor"]["name"] == "vlp32@20hz" and s.meta["simulator"]["rate_hz"] == 20.0
    with pytest.raises(SogmError, match="fixed and park"):
        simulate(tmp_path / "d", sessions=1, frames=2, fixed=True, park=True, progress=False)
    with pytest.raises(SogmError, match="unknown lidar preset"):
        get_preset("vlp32@fasthz")


def test_xyz_only_sweeps_of_a_moving_robot(tmp_path):
    """Deskewed xyz sweeps of a moving, vibrating robot: a 32-ring lidar's rings 0.33 deg apart blur into each
    other, so the range image falls back on an elevation grid at the returns' spacing (0.2 deg), not on 0.5 deg rows
    and as many columns as points per row."""
    log, reports, sc = annotated(tmp_path, "vlp32", seconds=2.0, fields="xyz")
    sensor = reports["s01_run"]["sensor"]
    assert sensor["rows"] == "grid" and abs(sensor["azimuth_step_deg"] - 0.2) < 0.03, sensor
    assert sc["AA"] >= 85, sc


def test_ground_removed_upstream(tmp_path):
    _, reports, sc = annotated(tmp_path, ground=False)
    assert reports["s01_run"]["sensor"]["n_azimuth"] == 300  # from the returns' spacing, not their number
    assert sc["AA"] >= 85, sc


def test_a_cropped_range(tmp_path):
    _, reports, sc = annotated(tmp_path, crop=6.0)
    assert reports["s01_run"]["sensor"]["n_azimuth"] == 300
    assert sc["AA"] >= 85, sc


def test_a_fixed_sensor_watching_people_walk(tmp_path):
    """The issue's recording: a fixed lidar, x y z only, the ground removed upstream."""
    _, reports, sc = annotated(tmp_path, "sparse16", seconds=4.0, fixed=True, fields="xyz", ground=False)
    assert any("never moves" in w for w in reports["s01_run"]["warnings"])
    assert reports["s01_run"]["sensor"]["rows"] == "rings" and reports["s01_run"]["sensor"]["n_azimuth"] == 300
    assert sc["DA"] >= 80 and sc["static_fp"] <= 2 and sc["AA"] >= 85, sc


def test_a_robot_that_parks_for_half_the_session(tmp_path):
    _, _, sc = annotated(tmp_path, park=True)
    assert sc["AA"] >= 85, sc


def test_a_sparse_16_beam_sensor(tmp_path):
    log, reports, sc = annotated(tmp_path)
    assert 3500 < np.mean([len(log.sessions()[1].read_frame(i)) for i in range(3)]) < 5000
    sensor = reports["s01_run"]["sensor"]
    assert sensor["n_rings"] == 16 and sensor["n_azimuth"] == 300 and sensor["rows_from"] == "ring field"
    assert sc["AA"] >= 85, sc


@pytest.mark.parametrize("rate", [5.0, 20.0])
def test_other_spin_rates(tmp_path, rate):
    _, reports, sc = annotated(tmp_path, rate_hz=rate)
    assert reports["s01_run"]["sensor"]["n_azimuth"] == round(300 * 10 / rate)
    assert sc["AA"] >= 85, sc


@pytest.mark.parametrize("fields", ["all", "xyz"])
def test_a_non_repetitive_solid_state_sensor(tmp_path, fields):
    """A Livox Mid-360-like pattern: its lasers' elevations change every sweep, so they form no rings (the ring
    field numbers 4 lasers that each cover the whole field of view), and the range image is an elevation grid at
    the returns' spacing."""
    log, reports, sc = annotated(tmp_path, "mid360", seconds=2.0, fields=fields)
    s = log.sessions()[1]
    a = s.read_frame(0)
    if fields == "all":
        assert set(np.unique(a.ring)) == {0, 1, 2, 3}
    el = np.degrees(np.arctan2(a.points[:, 2], np.hypot(a.points[:, 0], a.points[:, 1])))
    assert len(np.unique(np.round(el / 0.05))) > 0.8 * 59 / 0.05  # no rings: nearly every 0.05 deg has a return
    assert 15000 < len(a) <= 20000 and el.min() > -8.5 and el.max() < 53.5  # -7 to 52, deskewed
    sensor = reports["s01_run"]["sensor"]
    assert sensor["rows"] == "grid" and 0.3 < sensor["azimuth_step_deg"] < 1.0, sensor
    assert sc["AA"] >= 85 and sc["static_fp"] <= 2, sc


def test_the_solid_state_pattern_changes_every_sweep_and_replays_from_its_generator():
    from sogm.simulator.lidar import Lidar
    from sogm.simulator.simulation import _base_world

    lidar = Lidar(get_preset("mid360"), _base_world(0, None))
    drawn = []
    for seed in (1, 2, 1):
        lidar._draw_pattern(np.random.default_rng(seed))
        drawn.append(lidar.dirs.copy())
    assert drawn[0].shape == (1000, 20, 3) and np.allclose(np.linalg.norm(drawn[0], axis=-1), 1.0, atol=1e-5)
    assert np.abs(drawn[0] - drawn[1]).max() > 0.01 and np.array_equal(drawn[0], drawn[2])


def test_a_car_mounted_64_beam_lidar_in_a_street(tmp_path):
    """The street crossing: the car drives its lane at 5-9 m/s with the lidar 1.7 m up, past parked cars (movable:
    half of them leave between sessions) and moving ones (dynamic, their instance ids after the people's)."""
    log, reports, sc = annotated(tmp_path, "hdl64", seconds=2.0, layout="street", crowd="LOW")
    s = log.sessions()[1]
    P = s.gt_poses()
    speed = np.linalg.norm(P[-1, :2, 3] - P[0, :2, 3]) / (s.stamps[-1] - s.stamps[0])
    assert 5.0 <= speed <= 9.0 and abs(P[0, 2, 3] - 1.7) < 0.05
    f, gt = s.read_frame(10), s.gt_labels(10)
    assert 100_000 < len(f) < 135_000
    inst = np.load(s.root / "gt" / "instances" / f"{s.stamps[10]:.6f}.npy")
    people = np.load(s.root / "gt" / "agents.npz")["xy"].shape[1]
    assert (inst >= people).any() and (gt[inst >= people] == Label.DYNAMIC).all()  # moving cars were seen
    assert (gt == Label.MOVABLE).sum() > 5000  # parked cars
    conf = Confusion()
    for sess in log.sessions():
        for i in range(len(sess)):
            conf.add(sess.gt_labels(i), annotation_labels(log, sess.id, i))
    out = conf.summary()
    assert out["uncertain_share"] <= 0.10 and out["ground"]["iou"] >= 0.9 and sc["AA"] >= 85, (out, sc)
