"""The range image's binning fitted to a sensor: from a ring field only where it holds rings, robust to
no-returns written as zeros; columns from the spacing of neighbouring returns (not their number), an elevation grid
where the directions form no rings; and which voxels are traced without an incidence angle."""

from __future__ import annotations

import numpy as np

from sogm.annotate.raytrace import estimate_sensor

ELEVATIONS = np.radians(np.linspace(-15, 15, 16))


def spinning_sweep(seed: int, zeros: float = 0.0):
    """A 16-ring spinning lidar, 720 azimuths: points (N, 3) and ring (N,); a share of beams without a return
    written as (0, 0, 0), as Ouster drivers do."""
    rng = np.random.default_rng(seed)
    ring, az = np.meshgrid(np.arange(16), np.radians(np.arange(0, 360, 0.5)), indexing="ij")
    r = rng.uniform(2, 20, ring.shape)
    el = ELEVATIONS[ring]
    pts = np.stack([r * np.cos(el) * np.cos(az), r * np.cos(el) * np.sin(az), r * np.sin(el)], -1).reshape(-1, 3)
    pts[rng.random(len(pts)) < zeros] = 0.0
    return pts.astype(np.float32), ring.reshape(-1).astype(np.uint16)


def test_rings_of_a_spinning_lidar_survive_no_returns_at_the_origin():
    sweeps = [spinning_sweep(k, zeros=0.6) for k in range(3)]
    sensor = estimate_sensor([p for p, _ in sweeps], [r for _, r in sweeps])
    np.testing.assert_allclose(sensor.ring_centres, ELEVATIONS, atol=np.radians(0.01))
    assert sensor.n_azimuth == 720


def test_a_ring_field_whose_rings_overlap_is_not_taken_for_rings():
    """Livox writes the laser of each point as `line`, and each laser sweeps the whole field of view."""
    sweeps = [spinning_sweep(k) for k in range(3)]
    lines = [np.random.default_rng(k).integers(0, 6, len(p)).astype(np.uint16) for k, (p, _) in enumerate(sweeps)]
    sensor = estimate_sensor([p for p, _ in sweeps], lines)
    np.testing.assert_allclose(sensor.ring_centres, ELEVATIONS, atol=np.radians(0.05))  # from the elevations
    pts = np.concatenate([p for p, _ in sweeps])
    _, index, _ = sensor.bins(pts)
    assert (index >= 0).mean() > 0.99  # every return lies in the model's field of view


def vlp32_sweep(seed: int, columns: int = 1800, keep=None):
    """A VLP-32C-like sweep (32 rings, denser near the horizon, `columns` azimuths) in an 18 x 20 m room with the
    lidar 0.6 m up: points (N, 3), ring (N,). keep(points, ring) -> bool mask (crop, ground removal, dropouts)."""
    from sogm.simulator.lidar import PRESETS

    rng = np.random.default_rng(seed)
    el = np.radians(PRESETS["vlp32"].elevations_deg)
    az = np.radians(np.arange(columns) * 360.0 / columns)
    A, E = np.meshgrid(az, el, indexing="xy")
    d = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.broadcast_to(np.arange(32)[:, None], E.shape).reshape(-1)
    t = np.full(len(d), np.inf)  # first hit of the floor (z = -0.6), the ceiling (z = 2.4) or a wall
    for axis, lo, hi in ((0, -12.0, 6.0), (1, -8.0, 12.0), (2, -0.6, 2.4)):
        with np.errstate(divide="ignore"):
            t = np.minimum(t, np.where(d[:, axis] > 0, hi / d[:, axis], np.where(d[:, axis] < 0, lo / d[:, axis],
                                                                                    np.inf)))
    pts = (d * (t + rng.normal(0, 0.01, len(t)))[:, None]).astype(np.float32)
    m = np.ones(len(pts), bool) if keep is None else keep(pts, ring)
    m &= rng.random(len(pts)) > 0.02  # dropouts
    return pts[m], ring[m].astype(np.uint16)


def test_the_column_step_comes_from_neighbouring_returns_not_from_their_number():
    """As in the issue's recording: a 32-beam lidar, ground removed upstream and most of the room cropped away,
    ~5,000 returns a sweep. Points per ring gave ~200 columns here (1.8 deg; 90 on that recording, 4 deg, wider than
    a person at 5 m); the spacing of azimuth neighbours within a ring gives the lidar's 1800."""
    def keep(p, ring):  # no floor, a 40 degree sector of the room, nothing beyond 8 m
        az = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        return (p[:, 2] > -0.55) & (np.abs(az) < 20) & (np.linalg.norm(p, axis=1) < 8)

    sweeps = [vlp32_sweep(k, keep=keep) for k in range(3)]
    assert 2500 < np.mean([len(p) for p, _ in sweeps]) < 6000
    for rings in ([r for _, r in sweeps], [None] * 3):  # with the ring field, and x y z only
        sensor = estimate_sensor([p for p, _ in sweeps], rings)
        assert sensor.rows == "rings" and sensor.n_azimuth == 1800, sensor.to_dict()
    d = sensor.to_dict()
    assert d["rows_from"] == "elevation clusters" and d["azimuth_from"].startswith("spacing of neighbouring")
    assert abs(d["angular_spacing_deg"] - 0.2) < 1e-3


def non_repetitive_sweep(seed: int, n: int = 20000):
    """A solid-state, non-repetitive pattern: directions anywhere in a 70 x 40 degree field of view (no rings, no
    columns), a wall 6 m ahead (x = 6)."""
    rng = np.random.default_rng(seed)
    az, el = np.radians(rng.uniform(-35, 35, n)), np.radians(rng.uniform(-20, 20, n))
    d = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1)
    return (d * (6.0 / d[:, :1])).astype(np.float32)


def test_directions_that_form_no_rings_are_traced_on_a_grid_at_their_spacing():
    from sogm.annotate.raytrace import range_image, trace

    sweeps = [non_repetitive_sweep(k) for k in range(3)]
    sensor = estimate_sensor(sweeps, [None] * 3)
    d = sensor.to_dict()
    assert sensor.grid and d["rows"] == "grid" and d["rows_from"].startswith("returns' angular spacing")
    # 20,000 directions in 70 x 40 deg: ~0.37 deg apart, the nearest neighbour ~half of that
    assert 0.1 < d["angular_spacing_deg"] < 0.3 and abs(d["row_step_deg"] - d["azimuth_step_deg"]) < 0.01
    img = range_image(sensor, sweeps[0], 0.4)
    # along the x axis: in front of the wall, on it, behind it; then far outside the field of view
    q = np.array([[3.0, 0, 0], [5.0, 0.5, 0.3], [6.0, 0, 0], [6.0, 1.0, -0.5], [8.0, 0, 0], [0, 5.0, 0]], np.float32)
    free, occ = trace(sensor, img, q, None, 0.1, 2.0, np.cos(np.radians(75)), 0.05)
    assert free.tolist() == [True, True, False, False, False, False]
    assert occ.tolist() == [False, False, True, True, False, False]


def test_a_wide_field_with_a_few_stray_returns_at_its_edge_is_not_taken_for_rings():
    """A deskewed solid-state sweep: one band of elevations 60 deg wide, and a few returns just above it, lifted by
    the deskew, which leave empty histogram bins between them; that is not five rings."""
    rng = np.random.default_rng(0)
    n = 20000
    az, el = rng.uniform(-np.pi, np.pi, n), np.radians(rng.uniform(-7.0, 52.0, n))
    el[:12] = np.radians(np.repeat([52.2, 52.35, 52.5, 52.7], 3))
    sweep = 6.0 * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], 1)
    assert estimate_sensor([sweep], [None]).rows == "grid"


def test_a_query_between_the_beams_of_a_sparse_pattern_is_not_observed():
    """On the grid a query looks only at the returns within its footprint: where a sparse pattern left a hole
    (no beam within 0.05 m of the query), nothing passed there, and the query is unknown, not free."""
    from sogm.annotate.raytrace import range_image, trace

    sweeps = [non_repetitive_sweep(k) for k in range(3)]
    sensor = estimate_sensor(sweeps, [None] * 3)
    p = sweeps[0]
    hole = np.degrees(np.arctan2(np.hypot(p[:, 1], p[:, 2]), p[:, 0])) < 3.0  # no returns within 3 deg of x
    img = range_image(sensor, p[~hole], 0.4)
    q = np.array([[3.0, 0, 0], [3.0, 0.0, 0.25]], np.float32)  # in the hole; 4.8 deg off: beams pass there
    free, _ = trace(sensor, img, q, None, 0.1, 2.0, np.cos(np.radians(75)), 0.05)
    assert free.tolist() == [False, True]


def test_a_path_swept_by_a_person_has_no_surface_normal_a_wall_has_one():
    """Voxel centroids of a wall (a plane with range noise) and of the slab a person sweeps walking 3 m (0.5 m wide,
    filled): the wall's normals are kept for the grazing rule, the slab's are not (occupancy.tracing_normals)."""
    from sogm.annotate.config import AnnotateConfig
    from sogm.annotate.occupancy import estimate_normals, tracing_normals

    rng = np.random.default_rng(0)
    g = np.arange(0, 3, 0.1)
    wall = np.stack(np.meshgrid(g, [0.0], g, indexing="ij"), -1).reshape(-1, 3) + rng.normal(0, 0.01, (900, 3))
    slab = np.stack(np.meshgrid(g, np.arange(2.0, 2.5, 0.1), np.arange(0, 1.7, 0.1), indexing="ij"), -1)
    pts = np.vstack([wall, slab.reshape(-1, 3)])
    normals, spread = estimate_normals(pts, 0.3)
    traced = tracing_normals(normals, spread, AnnotateConfig())
    inner = (pts[:, 0] > 0.3) & (pts[:, 0] < 2.7) & (pts[:, 2] > 0.3) & (pts[:, 2] < 1.4)  # away from the edges
    on_wall, in_slab = inner & (np.arange(len(pts)) < 900), inner & (np.arange(len(pts)) >= 900)
    assert np.isfinite(traced[on_wall]).all() and (np.abs(traced[on_wall, 1]) > 0.95).all()
    assert np.isnan(traced[in_slab, 0]).mean() > 0.9
