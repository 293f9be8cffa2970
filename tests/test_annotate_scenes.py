"""Annotation on small hand-built ray-cast scenes with controlled hard cases (each asserted per object):
a person standing still for the first half of a session, a person walking 0.15 m from a wall, a person
present from the first frame, a table moved between sessions; plus a static lidar and frames that carry
only x, y, z (no time, ring or intensity)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from sogm.annotate import annotate_log, annotation_labels
from sogm.annotate.pipeline import WEAK_ALIGNMENT
from sogm.core.classes import Label
from sogm.core.io import save_npy
from sogm.data.annotation import read_report
from sogm.data.log import Frame, Log
from sogm.simulator import simulate

G, P, M, D = int(Label.GROUND), int(Label.PERMANENT), int(Label.MOVABLE), int(Label.DYNAMIC)


def _box(cx, cy, z0, z1, hx, hy):
    import open3d as o3d

    m = o3d.geometry.TriangleMesh.create_box(2 * hx, 2 * hy, z1 - z0)
    m.translate((cx - hx, cy - hy, z0))
    return o3d.t.geometry.TriangleMesh.from_legacy(m)


def build_scene_log(root, sessions=2, frames=24, static_sensor=False, optional_fields=True, seed=0,
                    jitter_deg=0.0, radial_walker=False) -> Log:
    """A 12 x 8 m room, 3 m walls. Objects (instance name -> class) written to gt/objects.json;
    gt/labels hold the class per point and gt/instances the object index per point.
    jitter_deg: every beam's elevation moved by up to this much, anew in every sweep (a pattern without rings);
    radial_walker: one more person, walking straight away from the static sensor's place, along its beams."""
    import open3d as o3d

    rng = np.random.default_rng(seed)
    log = Log(root, create=True)
    rings, cols = 32, 900
    el = np.radians(np.linspace(-25, 15, rings))
    az = np.linspace(-np.pi, np.pi, cols, endpoint=False)
    A, E = np.meshgrid(az, el, indexing="ij")
    dirs = np.stack([np.cos(E) * np.cos(A), np.cos(E) * np.sin(A), np.sin(E)], -1).reshape(-1, 3)
    ring = np.tile(np.arange(rings), cols).astype(np.uint16)
    for s in range(sessions):
        objs = [("floor", G, _box(6, 4, -0.1, 0.0, 8, 6)),
                ("wall_s", P, _box(6, -0.1, 0, 3, 6.2, 0.1)), ("wall_n", P, _box(6, 8.1, 0, 3, 6.2, 0.1)),
                ("wall_w", P, _box(-0.1, 4, 0, 3, 0.1, 4.2)), ("wall_e", P, _box(12.1, 4, 0, 3, 0.1, 4.2)),
                ("pillar", P, _box(9, 4.5, 0, 3, 0.2, 0.2)),
                ("table", M, _box(8.5 if s == 0 else 3.0, 6.5, 0, 0.75, 0.6, 0.4))]
        sess = log.new_session(f"s{s}", {"role": "map" if s == 0 else "run", "sensor": {"max_range": 30.0}})
        stamps, poses = [], []
        for i in range(frames):
            u = i / (frames - 1)
            if jitter_deg:
                Ej = E + np.radians(rng.uniform(-jitter_deg, jitter_deg, E.shape))
                dirs = np.stack([np.cos(Ej) * np.cos(A), np.cos(Ej) * np.sin(A), np.sin(Ej)], -1).reshape(-1, 3)
            t = 1000.0 * s + 0.1 * i
            pose = np.eye(4)
            pose[:3, 3] = [6.0, 3.0, 0.6] if static_sensor else [2.0 + 7.0 * u, 2.5 + 0.5 * s, 0.6]
            c, sn = np.cos(0.4 * u), np.sin(0.4 * u)
            if not static_sensor:
                pose[:2, :2] = [[c, -sn], [sn, c]]
            stand = 0.0 if u < 0.5 else (u - 0.5) * 2
            people = [("walker", D, _box(10.0 - 7.0 * u, 1.5, 0, 1.75, 0.22, 0.22)),  # present from frame 0
                      ("stander", D, _box(5.0 + 4.0 * stand, 5.0, 0, 1.7, 0.22, 0.22)),  # still, then walks
                      ("wall_hugger", D, _box(2.0 + 8.0 * u, 7.63, 0, 1.7, 0.22, 0.22))]  # 0.15 m off wall_n
            if radial_walker:
                people.append(("radial", D, _box(6.8 + 4.4 * u, 3.0, 0, 1.75, 0.22, 0.22)))
            scene = o3d.t.geometry.RaycastingScene()
            all_objs = objs + people
            for _, _, mesh in all_objs:
                scene.add_triangles(mesh)
            dw = dirs @ pose[:3, :3].T
            rays = np.hstack([np.repeat(pose[None, :3, 3], len(dirs), 0), dw]).astype(np.float32)
            hit = scene.cast_rays(o3d.core.Tensor(rays))
            th, gid = hit["t_hit"].numpy(), hit["geometry_ids"].numpy()
            ok = np.isfinite(th) & (th < 30)
            rr = th[ok] + rng.normal(0, 0.01, ok.sum())
            pts = (dirs[ok] * rr[:, None]).astype(np.float32)
            if optional_fields:
                f = Frame(t, pts, np.zeros(len(pts), np.float32), ring[ok], np.ones(len(pts), np.float32))
            else:
                f = Frame(t, pts)
            sess.write_frame(f)
            cls = np.array([o[1] for o in all_objs], np.uint8)
            sess.write_gt_labels(t, cls[gid[ok]])
            save_npy(sess.root / "gt" / "instances" / f"{t:.6f}.npy", gid[ok].astype(np.int16))
            stamps.append(t)
            poses.append(pose)
        (sess.root / "gt" / "objects.json").write_text(json.dumps([o[0] for o in objs + people]))
        sess.write_poses(np.array(stamps), np.array(poses))
    return log


def per_object(log: Log) -> dict[str, np.ndarray]:
    """{object name: (5,) counts of annotation labels over all its points in all sessions}."""
    out: dict[str, np.ndarray] = {}
    for s in log.sessions():
        names = json.loads((s.root / "gt" / "objects.json").read_text())
        for i in range(len(s)):
            lab = annotation_labels(log, s.id, i)
            inst = np.load(s.root / "gt" / "instances" / f"{s.stamps[i]:.6f}.npy")
            for k, name in enumerate(names):
                c = np.bincount(lab[inst == k], minlength=5)
                out[name] = out.get(name, np.zeros(5, np.int64)) + c
    return out


def share(counts: np.ndarray, label: int) -> float:
    return float(counts[label] / max(counts.sum(), 1))


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    log = build_scene_log(tmp_path_factory.mktemp("scene"))
    reports = annotate_log(log, progress=False)
    return log, reports, per_object(log)


def test_structure_and_ground(scene):
    _, _, obj = scene
    assert share(obj["floor"], G) > 0.98
    for w in ("wall_s", "wall_n", "wall_w", "wall_e", "pillar"):
        assert share(obj[w], P) > 0.93, (w, obj[w])
        assert share(obj[w], D) < 0.01, (w, obj[w])


def test_hard_dynamic_cases(scene):
    _, _, obj = scene
    assert share(obj["walker"], D) > 0.85, obj["walker"]  # present from the first frame
    assert share(obj["stander"], D) > 0.8, obj["stander"]  # still for half the session
    assert share(obj["wall_hugger"], D) > 0.8, obj["wall_hugger"]  # 0.15 m from a wall


def test_moved_object_is_movable(scene):
    _, reports, obj = scene
    assert share(obj["table"], M) > 0.8, obj["table"]
    assert all(r["shares"]["uncertain"] < 0.05 for r in reports.values())


def test_static_lidar_without_optional_fields(tmp_path):
    log = build_scene_log(tmp_path, sessions=1, frames=20, static_sensor=True, optional_fields=False)
    assert log.session("s0").read_frame(0).ring is None and log.session("s0").read_frame(0).time is None
    rep = annotate_log(log, progress=False)["s0"]
    assert any("never moves" in w for w in rep["warnings"])
    assert any("single-session" in w for w in rep["warnings"])
    obj = per_object(log)
    assert share(obj["walker"], D) > 0.8, obj["walker"]
    assert share(obj["wall_hugger"], D) > 0.8, obj["wall_hugger"]
    for w in ("wall_s", "wall_n", "wall_w", "wall_e"):
        assert share(obj[w], P) > 0.9, (w, obj[w])
    assert read_report(log, "s0")["counts"]["movable"] == 0  # needs other sessions: none claimed


def test_a_static_lidar_without_rings_and_a_person_walking_along_its_beams(tmp_path):
    """x y z only, beams anywhere within 0.8 deg of where they were (rings 1.3 deg apart blur into each other): the
    range image is an elevation grid. Someone walking straight away from the lidar sweeps a slab along its beams,
    which the session's accumulated voxels see as a wall edge-on: it is cleared all the same."""
    log = build_scene_log(tmp_path, sessions=1, frames=20, static_sensor=True, optional_fields=False,
                          jitter_deg=0.8, radial_walker=True)
    rep = annotate_log(log, progress=False)["s0"]
    assert rep["sensor"]["rows"] == "grid" and rep["sanity"]["volume_share"] > 0.01, rep["sensor"]
    obj = per_object(log)
    for person in ("walker", "wall_hugger", "radial"):
        assert share(obj[person], D) > 0.8, (person, obj[person])
    for w in ("wall_s", "wall_n", "wall_w", "wall_e"):
        assert share(obj[w], P) > 0.9, (w, obj[w])
        assert share(obj[w], D) < 0.01, (w, obj[w])


def test_a_parked_lidar_whose_odometry_jitters_never_moves():
    # 120 sweeps of centimetre odometry noise add up to ~0.3 m of path; the sensor never got 0.1 m away
    from sogm.annotate.report import never_moves

    poses = np.tile(np.eye(4), (120, 1, 1))
    poses[:, :3, 3] = np.random.default_rng(0).normal(0, 0.002, (120, 3))
    assert np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum() > 0.3
    assert never_moves(poses)
    poses[60:, 0, 3] += 0.5  # it drove half a metre
    assert not never_moves(poses)


def test_a_session_that_does_not_fit_the_map_is_left_out_of_it_and_labelled_on_its_own(tmp_path):
    """A run recorded in another building (its poses estimated, as in a user's log): the alignment to the map
    session fails even after re-aligning, so the run is left out of the shared map with an error and labelled
    from its own sweeps; the runs that fit are labelled against the map as before."""
    home = simulate(tmp_path / "home", sessions=2, frames=12, seed=0, preset="sparse16", progress=False)
    other = simulate(tmp_path / "other", sessions=2, frames=12, seed=3, preset="sparse16", progress=False)
    shutil.copytree(other.root / "sessions" / "s01_run", home.root / "sessions" / "s02_run")
    reports = annotate_log(home.root, progress=False)
    stray, fits = reports["s02_run"], reports["s01_run"]
    assert stray["poses"]["excluded_from_map"] and stray["poses"]["alignment_fitness"] < WEAK_ALIGNMENT
    assert "realigned" in stray["poses"] and any(w.startswith("ERROR") for w in stray["warnings"])
    assert not fits["poses"].get("excluded_from_map") and fits["poses"]["alignment_fitness"] >= WEAK_ALIGNMENT
    meta = json.loads((home.annotation_dir / "map" / "meta.json").read_text())
    assert meta["excluded"] == ["s02_run"] and "s02_run" not in meta["removed_by_session"]
    assert stray["counts"]["movable"] == 0 and stray["counts"]["permanent"] > 0  # its own static points
