"""The log contract (sogm.data.log), PLY and pose I/O: round trips and regressions."""

from __future__ import annotations

import os
import stat

import numpy as np
import pytest

from sogm.core.errors import SogmError
from sogm.data.log import Frame, Log, load_labels, read_frame, stamp_name, write_frame
from sogm.data.ply import read_ply, write_ply
from sogm.data.poses import interpolate_poses, read_kitti_poses, read_tum, write_tum


def random_poses(n: int, seed: int = 0) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(seed)
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.from_rotvec(rng.normal(0, 1, (n, 3))).as_matrix()
    poses[:, :3, 3] = rng.normal(0, 10, (n, 3))
    return poses


def test_ply_binary_round_trip_keeps_dtypes(tmp_path):
    rng = np.random.default_rng(0)
    fields = {"x": rng.normal(size=100).astype(np.float32), "d": rng.normal(size=100),
              "ring": rng.integers(0, 64, 100).astype(np.uint16), "c": rng.integers(-100, 100, 100).astype(np.int8),
              "u": rng.integers(0, 2**31, 100).astype(np.uint32)}
    write_ply(tmp_path / "a.ply", fields)
    back = read_ply(tmp_path / "a.ply")
    assert list(back) == list(fields)
    for k, v in fields.items():
        assert back[k].dtype == v.dtype
        np.testing.assert_array_equal(back[k], v)


def test_ply_ascii_and_big_endian_read(tmp_path):
    body = "1.5 -2 3 7\n4 5 6.25 9\n"
    (tmp_path / "a.ply").write_text("ply\nformat ascii 1.0\ncomment made by hand\nelement vertex 2\n"
                                    "property float x\nproperty float y\nproperty double z\nproperty uchar ring\n"
                                    f"end_header\n{body}")
    a = read_ply(tmp_path / "a.ply")
    np.testing.assert_array_equal(a["x"], [1.5, 4])
    assert a["ring"].dtype == np.uint8 and list(a["ring"]) == [7, 9]
    rec = np.array([(1.0, 2), (3.0, 4)], dtype=[("x", ">f4"), ("ring", ">u2")])
    (tmp_path / "b.ply").write_bytes(b"ply\nformat binary_big_endian 1.0\nelement vertex 2\nproperty float x\n"
                                     b"property ushort ring\nend_header\n" + rec.tobytes())
    b = read_ply(tmp_path / "b.ply")
    np.testing.assert_array_equal(b["x"], [1, 3])
    np.testing.assert_array_equal(b["ring"], [2, 4])


def test_ply_header_edge_cases(tmp_path):
    # CRLF line ends
    (tmp_path / "crlf.ply").write_bytes(b"ply\r\nformat ascii 1.0\r\nelement vertex 1\r\nproperty float x\r\n"
                                        b"end_header\r\n2.5\r\n")
    assert read_ply(tmp_path / "crlf.ply")["x"][0] == 2.5
    # 'end_header' inside a comment does not end the header
    (tmp_path / "c.ply").write_bytes(b"ply\nformat ascii 1.0\ncomment no end_header here\nelement vertex 1\n"
                                     b"property float x\nend_header\n5\n")
    assert read_ply(tmp_path / "c.ply")["x"][0] == 5
    # a face element after the vertices is ignored
    (tmp_path / "f.ply").write_bytes(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\n"
                                     b"element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                                     b"1\n2\n2 0 1\n")
    np.testing.assert_array_equal(read_ply(tmp_path / "f.ply")["x"], [1, 2])


@pytest.mark.parametrize("header, problem", [
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header", "truncated"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty\nend_header\n1\n", "bad property"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nproperty float x\nend_header\n1 2\n", "twice"),
    (b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n\0\0\0\0", "truncated"),
    (b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\n", "no end_header"),
    (b"ply\nformat weird 1.0\nelement vertex 1\nproperty float x\nend_header\n1\n", "unsupported PLY format"),
    (b"PCD\n", "not a PLY"),
    (b"", "empty file"),
])
def test_ply_corrupt_headers_raise_sogm_error(tmp_path, header, problem):
    p = tmp_path / "bad.ply"
    p.write_bytes(header)
    with pytest.raises(SogmError, match=problem) as e:
        read_ply(p)
    assert str(p) in str(e.value)


def test_write_ply_rejects_unwritable_dtypes(tmp_path):
    with pytest.raises(SogmError, match="cannot be written"):
        write_ply(tmp_path / "a.ply", {"x": np.zeros(3, np.int64)})
    with pytest.raises(SogmError, match="cannot be written"):
        write_ply(tmp_path / "a.ply", {"x": np.zeros(3, bool)})
    assert not list(tmp_path.iterdir())  # nothing half-written


def test_tum_round_trip_and_kitti(tmp_path):
    poses = random_poses(5)
    stamps = 100 + 0.1 * np.arange(5)
    write_tum(tmp_path / "p.txt", stamps, poses)
    s, p = read_tum(tmp_path / "p.txt")
    np.testing.assert_allclose(s, stamps)
    np.testing.assert_allclose(p, poses, atol=1e-8)
    np.savetxt(tmp_path / "k.txt", poses[:, :3, :].reshape(5, 12))
    np.testing.assert_allclose(read_kitti_poses(tmp_path / "k.txt"), poses, atol=1e-12)


def test_interpolate_poses_midpoint_and_clamp():
    poses = random_poses(2, seed=3)
    q = interpolate_poses(np.array([0.0, 1.0]), poses, np.array([-1.0, 0.0, 0.5, 1.0, 2.0]))
    np.testing.assert_allclose(q[0], poses[0], atol=1e-9)
    np.testing.assert_allclose(q[-1], poses[1], atol=1e-9)
    np.testing.assert_allclose(q[2, :3, 3], poses[:, :3, 3].mean(0), atol=1e-9)
    r = q[2, :3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-9)


@pytest.mark.parametrize("text, problem", [
    ("", "no poses"),
    ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "strictly increasing"),
    ("1 0 0 0 0 0 0\n", "expected 8 values"),
    ("1 0 0 nan 0 0 0 1\n", "NaN"),
    ("1 0 0 x 0 0 0 1\n", "non-numeric"),
    ("1 0 0 0 0 0 0 0\n", "zero quaternion"),
])
def test_tum_bad_files(tmp_path, text, problem):
    p = tmp_path / "p.txt"
    p.write_text(text)
    with pytest.raises(SogmError, match=problem):
        read_tum(p)


@pytest.mark.parametrize("text, problem", [
    ("", "no poses"), ("1 0 0 0 0 1 0 0 0 0 1\n", "expected 12"), ("1 0 0 nan 0 1 0 0 0 0 1 0\n", "NaN"),
])
def test_kitti_bad_files(tmp_path, text, problem):
    p = tmp_path / "k.txt"
    p.write_text(text)
    with pytest.raises(SogmError, match=problem):
        read_kitti_poses(p)


def test_pose_file_that_is_a_directory(tmp_path):
    with pytest.raises(SogmError, match="cannot read"):
        read_tum(tmp_path)


def test_frame_round_trip_and_optional_fields(tmp_path):
    rng = np.random.default_rng(1)
    full = Frame(12.5, rng.normal(size=(50, 3)).astype(np.float32), rng.random(50).astype(np.float32),
                 rng.integers(0, 32, 50).astype(np.uint16), rng.random(50).astype(np.float32))
    write_frame(tmp_path / "a.ply", full)
    back = read_frame(tmp_path / "a.ply", 12.5)
    for k in ("points", "time", "ring", "intensity"):
        np.testing.assert_array_equal(getattr(back, k), getattr(full, k))
    bare = Frame(1.0, full.points)
    write_frame(tmp_path / "1.000000.ply", bare)
    back = read_frame(tmp_path / "1.000000.ply")
    assert back.stamp == 1.0 and back.time is None and back.ring is None and back.intensity is None


def test_log_session_round_trip(tmp_path):
    log = Log(tmp_path / "log", create=True)
    s = log.new_session("run1", {"role": "run", "sensor": {"rings": 32}})
    m = log.new_session("map0", {"role": "map"})
    stamps = 5 + 0.1 * np.arange(4)
    rng = np.random.default_rng(2)
    for t in stamps:
        s.write_frame(Frame(t, rng.normal(size=(10, 3)).astype(np.float32)))
        s.write_gt_labels(t, np.full(10, 3))
        m.write_frame(Frame(t, rng.normal(size=(10, 3)).astype(np.float32)))
    poses = random_poses(4)
    s.write_poses(stamps, poses)
    s.write_poses(stamps, poses, gt=True)
    (log.root / "sessions" / ".hidden").mkdir()  # e.g. an editor's or an importer's scratch folder
    log2 = Log(tmp_path / "log")
    assert log2.session_ids() == ["map0", "run1"]
    assert log2.map_session().id == "map0"
    r = log2.session("run1")
    np.testing.assert_allclose(r.stamps, stamps)
    assert r.meta["sensor"]["rings"] == 32 and r.role == "run"
    np.testing.assert_allclose(r.poses(), poses, atol=1e-8)
    np.testing.assert_allclose(r.gt_poses(), poses, atol=1e-8)
    assert r.frame_path(0).name == f"{stamp_name(stamps[0])}.ply"
    assert r.gt_labels(2).dtype == np.uint8 and len(r.gt_labels(2)) == 10
    assert log2.session("map0").poses() is None and log2.session("map0").gt_labels(0) is None


def test_gt_labels_after_writing_more_frames(tmp_path):
    """Regression: a stale file-name cache once made gt_labels(i) read another frame's labels."""
    log = Log(tmp_path, create=True)
    s = log.new_session("a", {"role": "map"})
    s.write_frame(Frame(2.0, np.zeros((3, 3), np.float32)))
    s.write_gt_labels(2.0, [1, 1, 1])
    assert len(s) == 1
    s.write_frame(Frame(1.0, np.zeros((2, 3), np.float32)))
    s.write_gt_labels(1.0, [4, 4])
    assert list(s.gt_labels(0)) == [4, 4] and list(s.gt_labels(1)) == [1, 1, 1]


def test_written_files_are_readable_by_others(tmp_path):
    """Regression: atomic writes went through mkstemp and left every file mode 0600."""
    write_frame(tmp_path / "a.ply", Frame(0.0, np.zeros((1, 3), np.float32)))
    mode = stat.S_IMODE(os.stat(tmp_path / "a.ply").st_mode)
    mask = os.umask(0)
    os.umask(mask)
    assert mode == 0o666 & ~mask


def test_load_labels_checks_length_and_type(tmp_path):
    np.save(tmp_path / "l.npy", np.ones(5, np.uint8))
    assert load_labels(tmp_path / "l.npy", 5).tolist() == [1] * 5
    assert load_labels(tmp_path / "missing.npy") is None
    with pytest.raises(SogmError, match="5 labels for a frame of 6"):
        load_labels(tmp_path / "l.npy", 6)
    np.save(tmp_path / "f.npy", np.ones((2, 2)))
    with pytest.raises(SogmError, match="1-D integer"):
        load_labels(tmp_path / "f.npy")
    (tmp_path / "c.npy").write_bytes(b"\x93NUMPY garbage")
    with pytest.raises(SogmError, match="corrupt label file"):
        load_labels(tmp_path / "c.npy")
