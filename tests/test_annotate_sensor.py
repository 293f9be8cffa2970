"""The range image's binning fitted to a sensor: from a ring field only where it holds rings, robust to
no-returns written as zeros."""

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
