"""`sogm import` from folders of .ply / .pcd / KITTI .bin frames and from UTIn3D runs: real files, round trips."""

from __future__ import annotations

import numpy as np
import pytest

from sogm.cli import main
from sogm.data.log import Log
from sogm.data.ply import write_ply
from sogm.data.poses import write_tum
from sogm.importers import detect_format, import_log
from sogm.importers.files import write_kitti_bin
from sogm.importers.pcd import lzf_decompress, read_pcd, write_pcd


def cloud(n: int, seed: int, time: bool = True, ring: bool = True, intensity: bool = True) -> dict:
    rng = np.random.default_rng(seed)
    f = {"x": rng.uniform(-20, 20, n).astype(np.float32), "y": rng.uniform(-20, 20, n).astype(np.float32),
         "z": rng.uniform(-1, 3, n).astype(np.float32)}
    if intensity:
        f["intensity"] = rng.uniform(0, 255, n).astype(np.float32)
    if ring:
        f["ring"] = rng.integers(0, 32, n).astype(np.uint16)
    if time:
        f["time"] = np.sort(rng.uniform(0, 0.1, n)).astype(np.float32)
    return f


def write_ascii_ply(path, fields: dict) -> None:
    types = {np.dtype("float32"): "float", np.dtype("uint16"): "ushort", np.dtype("float64"): "double"}
    head = ["ply", "format ascii 1.0", f"element vertex {len(fields['x'])}"]
    head += [f"property {types[v.dtype]} {k}" for k, v in fields.items()]
    rows = np.column_stack([v.astype(np.float64) for v in fields.values()])
    body = "\n".join(" ".join(f"{x:.9g}" for x in r) for r in rows)
    path.write_text("\n".join(head) + "\nend_header\n" + body + "\n")


def lzf_compress(data: bytes) -> bytes:
    """A small greedy LZF compressor (literal runs and back-references, overlapping or not)."""
    out, lit, table, i, n = bytearray(), bytearray(), {}, 0, len(data)

    def flush():
        nonlocal lit
        while lit:
            out.append(len(lit[:32]) - 1)
            out.extend(lit[:32])
            lit = lit[32:]

    while i < n:
        j = table.get(data[i:i + 3]) if i + 3 <= n else None
        if i + 3 <= n:
            table[data[i:i + 3]] = i
        if j is not None and i - j - 1 < 8192:
            length = 0
            while i + length < n and data[j + length] == data[i + length] and length < 264:
                length += 1
            if length >= 3:
                flush()
                off, ln = i - j - 1, length - 2
                out.append(((min(ln, 7)) << 5) | (off >> 8))
                if ln >= 7:
                    out.append(ln - 7)
                out.append(off & 0xFF)
                i += length
                continue
        lit.append(data[i])
        i += 1
    flush()
    return bytes(out)


def write_compressed_pcd(path, fields: dict) -> None:
    names = list(fields)
    kinds = {np.dtype("float32"): ("F", 4), np.dtype("uint16"): ("U", 2)}
    n = len(fields["x"])
    raw = b"".join(np.ascontiguousarray(fields[k]).astype("<" + fields[k].dtype.str[1:]).tobytes() for k in names)
    comp = lzf_compress(raw)
    assert len(comp) < len(raw)  # the test data has repeats, so back-references are exercised
    head = ["VERSION 0.7", "FIELDS " + " ".join(names),
            "SIZE " + " ".join(str(kinds[fields[k].dtype][1]) for k in names),
            "TYPE " + " ".join(kinds[fields[k].dtype][0] for k in names), "COUNT " + " ".join("1" for _ in names),
            f"WIDTH {n}", "HEIGHT 1", "VIEWPOINT 0 0 0 1 0 0 0", f"POINTS {n}", "DATA binary_compressed"]
    path.write_bytes(("\n".join(head) + "\n").encode() + np.array([len(comp), len(raw)], "<u4").tobytes() + comp)


def assert_frame_matches(frame, fields: dict, keep: np.ndarray | None = None):
    keep = np.ones(len(fields["x"]), bool) if keep is None else keep
    xyz = np.column_stack([fields["x"], fields["y"], fields["z"]])[keep]
    np.testing.assert_allclose(frame.points, xyz, rtol=1e-6, atol=1e-6)
    for name in ("ring", "intensity", "time"):
        if name in fields:
            np.testing.assert_allclose(getattr(frame, name), fields[name][keep], rtol=1e-6, atol=1e-6)
        else:
            assert getattr(frame, name) is None


@pytest.mark.parametrize("writer", ["ply_binary", "ply_ascii", "pcd_binary", "pcd_ascii", "pcd_compressed"])
def test_folder_round_trip(tmp_path, writer):
    src = tmp_path / "src"
    src.mkdir()
    stamps = 1600000000.0 + 0.1 * np.arange(3)
    clouds = [cloud(300, k) for k in range(3)]
    for t, f in zip(stamps, clouds):
        name = f"{t:.6f}"
        if writer == "ply_binary":
            write_ply(src / f"{name}.ply", f)
        elif writer == "ply_ascii":
            write_ascii_ply(src / f"{name}.ply", f)
        elif writer == "pcd_compressed":
            f["z"][:100] = 0.0  # repeats for LZF back-references
            write_compressed_pcd(src / f"{name}.pcd", f)
        else:
            write_pcd(src / f"{name}.pcd", f, binary=writer == "pcd_binary")
    assert detect_format(src) == "folder"
    (summary,) = import_log(src, tmp_path / "log")
    assert summary.written == 3 and summary.fields == ["x", "y", "z", "time", "ring", "intensity"]
    s = Log(tmp_path / "log").session("src")
    assert s.role == "map" and s.meta["format"].startswith("folder/")
    np.testing.assert_allclose(s.stamps, stamps)
    for k, f in enumerate(clouds):
        assert_frame_matches(s.read_frame(k), f)
    assert s.meta["sensor"]["rings"] == 32


def test_pcd_reader_direct(tmp_path):
    f = cloud(64, 9)
    f["z"][:20] = 0.0
    write_compressed_pcd(tmp_path / "c.pcd", f)
    back = read_pcd(tmp_path / "c.pcd")
    for k in f:
        np.testing.assert_array_equal(back[k], f[k])
    assert back["ring"].dtype == np.uint16
    # an organised binary cloud with a COUNT 2 field and PCL's '_' padding
    rec = np.zeros(4, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("_", "<f4"), ("rgb", "<f4", (2,))])
    rec["x"] = [1, 2, 3, 4]
    rec["rgb"][:, 0] = 7
    hdr = ("VERSION .7\nFIELDS x y z _ rgb\nSIZE 4 4 4 4 4\nTYPE F F F F F\nCOUNT 1 1 1 1 2\nWIDTH 2\nHEIGHT 2\n"
           "POINTS 4\nDATA binary\n")
    (tmp_path / "o.pcd").write_bytes(hdr.encode() + rec.tobytes())
    o = read_pcd(tmp_path / "o.pcd")
    assert list(o) == ["x", "y", "z", "rgb"]
    np.testing.assert_array_equal(o["x"], [1, 2, 3, 4])
    np.testing.assert_array_equal(o["rgb"], [7] * 4)


def test_lzf_round_trip_overlapping_and_long_matches():
    data = bytes(range(50)) + b"\0" * 700 + bytes(range(50)) * 3 + b"ab" * 100
    comp = lzf_compress(data)
    assert len(comp) < len(data) / 3
    assert lzf_decompress(comp, len(data), "x") == data


def test_kitti_folder_with_times_and_kitti_poses(tmp_path):
    seq = tmp_path / "sequences" / "07"
    (seq / "velodyne").mkdir(parents=True)
    clouds = [cloud(200, k, time=False, ring=False) for k in range(4)]
    for k, f in enumerate(clouds):
        write_kitti_bin(seq / "velodyne" / f"{k:06d}.bin", np.column_stack([f["x"], f["y"], f["z"]]), f["intensity"])
    times = np.array([0.0, 0.1037, 0.2071, 0.3105])
    np.savetxt(seq / "times.txt", times)
    poses = np.tile(np.eye(4), (4, 1, 1))
    poses[:, 0, 3] = [0, 1, 2, 3]
    poses[:, :3, :3] = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]])
    np.savetxt(tmp_path / "07.txt", poses[:, :3, :].reshape(4, 12))
    (summary,) = import_log(seq, tmp_path / "log", poses=tmp_path / "07.txt")
    s = Log(tmp_path / "log").session("07")
    np.testing.assert_allclose(s.stamps, times)
    np.testing.assert_allclose(s.poses(), poses, atol=1e-8)
    for k, f in enumerate(clouds):
        assert_frame_matches(s.read_frame(k), f)
    assert s.meta["format"] == "folder/kitti" and summary.poses.startswith("4 (KITTI")
    assert any("no calib.txt" in w for w in summary.warnings)


def test_kitti_camera_poses_move_into_the_lidar_frame_by_calib_tr(tmp_path):
    from scipy.spatial.transform import Rotation

    seq = tmp_path / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True)
    for k in range(3):
        f = cloud(50, k, time=False, ring=False)
        write_kitti_bin(seq / "velodyne" / f"{k:06d}.bin", np.column_stack([f["x"], f["y"], f["z"]]), f["intensity"])
    np.savetxt(seq / "times.txt", [0.0, 0.1, 0.2])
    tr = np.eye(4)  # lidar (x forward, z up) -> camera (z forward, y down), as in KITTI's calib.txt
    tr[:3, :] = [[0, -1, 0, -0.004], [0, 0, -1, -0.076], [1, 0, 0, -0.27]]
    tr_row = " ".join(f"{v:g}" for v in tr[:3].ravel())
    (seq / "calib.txt").write_text("P0: " + " ".join(["0"] * 12) + "\nTr: " + tr_row)
    lidar = np.tile(np.eye(4), (3, 1, 1))  # the lidar drives 1 m per frame along x, turning about z (up)
    lidar[:, :3, :3] = Rotation.from_euler("z", [[0], [10], [20]], degrees=True).as_matrix()
    lidar[:, 0, 3] = [0, 1, 2]
    camera = tr @ lidar @ np.linalg.inv(tr)  # what KITTI's poses/00.txt holds
    np.savetxt(tmp_path / "00.txt", camera[:, :3, :].reshape(3, 12))
    (summary,) = import_log(seq / "velodyne", tmp_path / "log", poses=tmp_path / "00.txt")
    np.testing.assert_allclose(Log(tmp_path / "log").session("velodyne").poses(), lidar, atol=1e-9)
    assert "calib.txt" in summary.poses


def test_frame_numbers_without_times_use_the_rate(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in (0, 1, 2, 10):
        write_ply(src / f"{k:06d}.ply", cloud(20, k))
    (summary,) = import_log(src, tmp_path / "log", rate=20.0)
    np.testing.assert_allclose(Log(tmp_path / "log").session("src").stamps, [0, 0.05, 0.1, 0.5])
    assert any("frame numbers" in w for w in summary.warnings)


def test_tum_poses_interpolated_at_frame_stamps(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    stamps = 10 + 0.1 * np.arange(5)
    for k, t in enumerate(stamps):
        write_ply(src / f"{t:.6f}.ply", cloud(30, k))
    pose_t = np.array([9.95, 10.45])
    poses = np.tile(np.eye(4), (2, 1, 1))
    poses[1, :3, 3] = [5, 0, 0]
    write_tum(tmp_path / "gt.txt", pose_t, poses)
    import_log(src, tmp_path / "log", poses=tmp_path / "gt.txt", session_id="s1", role="run")
    s = Log(tmp_path / "log").session("s1")
    assert s.role == "run"
    np.testing.assert_allclose(s.poses()[:, 0, 3], (stamps - 9.95) / 0.5 * 5, atol=1e-6)
    # a pose track with a hole of more than half a second: interpolated, and said
    write_tum(tmp_path / "holes.txt", np.array([9.95, 10.05, 10.65]), np.tile(np.eye(4), (3, 1, 1)))
    (summary,) = import_log(src, tmp_path / "log2", poses=tmp_path / "holes.txt")
    assert any(w.startswith("4 frames lie between pose stamps more than 0.5 s apart") for w in summary.warnings)


def test_absolute_and_integer_point_times_become_relative(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    t0 = 1700000000.25
    f = cloud(50, 0, time=False)
    rel = np.linspace(0, 0.099, 50)
    write_ply(src / f"{t0:.6f}.ply", {**f, "timestamp": t0 + rel})  # absolute float64 seconds
    g = cloud(50, 1, time=False)
    write_ply(src / f"{t0 + 0.1:.6f}.ply", {**g, "t": (rel * 1e9).astype(np.uint32)})  # relative ns (Ouster)
    import_log(src, tmp_path / "log")
    s = Log(tmp_path / "log").session("src")
    np.testing.assert_allclose(s.read_frame(0).time, rel, atol=1e-5)
    np.testing.assert_allclose(s.read_frame(1).time, rel, atol=1e-6)


def test_nan_points_dropped_and_counted_and_empty_frame_skipped(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    f = cloud(40, 0)
    f["x"][:7] = np.nan
    write_ply(src / "1.000000.ply", f)
    g = cloud(10, 1)
    g["z"][:] = np.nan
    write_ply(src / "1.100000.ply", g)
    write_ply(src / "1.200000.ply", cloud(10, 2))
    (summary,) = import_log(src, tmp_path / "log")
    assert (summary.written, summary.empty, summary.dropped) == (2, 1, 7)
    assert any("1.100000.ply" in w and "no point with a return" in w for w in summary.warnings)
    s = Log(tmp_path / "log").session("src")
    assert len(s) == 2
    assert_frame_matches(s.read_frame(0), f, keep=np.arange(40) >= 7)


def test_points_at_the_origin_are_no_returns(tmp_path):
    """Ouster drivers write no-return as (0, 0, 0): dropped like NaN, and a sweep of nothing else is skipped."""
    src = tmp_path / "src"
    src.mkdir()
    f = cloud(40, 0)
    for k in ("x", "y", "z"):
        f[k][:9] = 0.0
    write_ply(src / "1.000000.ply", f)
    g = cloud(10, 1)
    for k in ("x", "y", "z"):
        g[k][:] = 0.0
    write_ply(src / "1.100000.ply", g)
    write_ply(src / "1.200000.ply", cloud(10, 2))
    (summary,) = import_log(src, tmp_path / "log")
    assert (summary.written, summary.empty, summary.dropped) == (2, 1, 9)
    assert_frame_matches(Log(tmp_path / "log").session("src").read_frame(0), f, keep=np.arange(40) >= 9)


def test_empty_kitti_bins_and_hidden_files_are_not_frames(tmp_path):
    """A 0-byte .bin is a sweep without returns (skipped); macOS "._NAME" copies and dot-files are no frames."""
    d = tmp_path / "velodyne"
    d.mkdir()
    clouds = [cloud(30, k, time=False, ring=False) for k in range(3)]
    for k, f in enumerate(clouds):
        write_kitti_bin(d / f"{k:06d}.bin", np.column_stack([f["x"], f["y"], f["z"]]), f["intensity"])
    (d / "000003.bin").write_bytes(b"")
    (d / "._000001.bin").write_bytes(b"\x00\x05\x16\x07" * 3)  # AppleDouble metadata, not a multiple of 16
    (summary,) = import_log(d, tmp_path / "log")
    assert (summary.written, summary.empty) == (3, 1)
    np.testing.assert_allclose(Log(tmp_path / "log").session("velodyne").stamps, [0, 0.1, 0.2])


def test_utin3d_runs_become_sessions(tmp_path):
    root = tmp_path / "utin3d"
    runs = ["2020-10-02_17-02-09", "2020-10-14_18-50-06"]
    for r, run in enumerate(runs):
        d = root / "runs" / run / "velodyne_frames"
        d.mkdir(parents=True)
        for k in range(3):
            f = cloud(100, 10 * r + k)
            f["time"] = f["time"].astype(np.float64)
            write_ply(d / f"{1601650929.0 + r * 1e6 + 0.1 * k:.6f}.ply", f)
    assert detect_format(root) == "utin3d"
    assert main(["import", str(root), str(tmp_path / "log")]) == 0
    log = Log(tmp_path / "log")
    assert log.session_ids() == runs
    assert [s.role for s in log.sessions()] == ["map", "run"]
    assert log.map_session().id == runs[0]
    assert all(len(s) == 3 and s.meta["format"] == "utin3d" for s in log.sessions())
    # a later run added to the same log is a run: the log already has its map
    more = tmp_path / "more" / "runs" / "2021-01-01_00-00-00" / "velodyne_frames"
    more.mkdir(parents=True)
    write_ply(more / "5.000000.ply", cloud(10, 99))
    assert main(["import", str(tmp_path / "more"), str(tmp_path / "log"), "--format", "utin3d"]) == 0
    assert Log(tmp_path / "log").session("2021-01-01_00-00-00").role == "run"


def test_interrupted_import_resumes_and_session_appears_whole(tmp_path, monkeypatch):
    import sogm.importers.files as files

    src = tmp_path / "src"
    src.mkdir()
    for k in range(5):
        write_ply(src / f"{2 + 0.1 * k:.6f}.ply", cloud(50, k))
    real, calls = files.read_points_file, []

    def flaky(path):
        calls.append(path)
        if len(calls) == 4:
            raise KeyboardInterrupt
        return real(path)

    monkeypatch.setattr(files, "read_points_file", flaky)
    out = tmp_path / "log"
    assert main(["import", str(src), str(out)]) == 130
    assert not (out / "sessions" / "src").exists()  # no half session
    assert len(list((out / ".import" / "src" / "frames").glob("*.ply"))) == 3
    # a process killed inside a write leaves its temporary behind (an interrupt cleans up; a kill cannot)
    (out / ".import" / "src" / "frames" / ".2.300000.ply.k1ll3d.tmp.ply").write_bytes(b"ply\nformat")
    monkeypatch.setattr(files, "read_points_file", real)
    (summary,) = import_log(src, out)
    assert (summary.already, summary.written) == (3, 2)
    assert len(Log(out).session("src")) == 5 and not (out / ".import").exists()
    assert not list((out / "sessions" / "src" / "frames").glob(".*"))  # the temporary did not come along
    (again,) = import_log(src, out)  # rerun of a finished import: nothing new, role kept
    assert (again.already, again.written) == (5, 0)
    assert Log(out).session("src").role == "map"


def test_cli_prints_what_it_read_and_wrote(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    write_ply(src / "3.000000.ply", cloud(25, 0, time=False, ring=False, intensity=False))
    assert main(["import", str(src), str(tmp_path / "log"), "--session-id", "bare"]) == 0
    out = capsys.readouterr().out
    assert "read " in out and "1 frames" in out and "wrote " in out and "fields x y z," in out
    f = Log(tmp_path / "log").session("bare").read_frame(0)
    assert f.time is None and f.ring is None and f.intensity is None and len(f) == 25


def test_reimport_a_simulated_session_folder(tiny_log, tmp_path):
    """A log's own frames/ folder is a folder of stamp-named .ply frames: importing it with the
    session's TUM poses gives back the same frames and poses."""
    s = tiny_log.sessions()[-1]
    (summary,) = import_log(s.root / "frames", tmp_path / "log", poses=s.root / "gt" / "poses.txt",
                            session_id="again")
    back = Log(tmp_path / "log").session("again")
    np.testing.assert_array_equal(back.stamps, s.stamps)
    np.testing.assert_allclose(back.poses(), s.gt_poses(), atol=1e-6)
    for i in (0, len(s) - 1):
        a, b = s.read_frame(i), back.read_frame(i)
        np.testing.assert_array_equal(a.points, b.points)
        for k in ("time", "ring", "intensity"):
            np.testing.assert_array_equal(getattr(a, k), getattr(b, k))
    assert summary.dropped == 0 and back.meta["sensor"]["rings"] == s.meta["sensor"]["rings"]


def test_relative_time_conventions():
    from sogm.importers.fields import relative_time

    stamp, rel = 1700000000.5, np.array([0.0, 0.05, 0.099])
    np.testing.assert_allclose(relative_time(rel.astype(np.float32), stamp), rel, atol=1e-7)  # Velodyne
    np.testing.assert_allclose(relative_time(stamp + rel, stamp), rel, atol=1e-6)  # Hesai: epoch seconds
    np.testing.assert_allclose(relative_time((rel * 1e9).astype(np.uint32), stamp), rel, atol=1e-9)  # Ouster
    ns = (np.int64(1700000000500000000) + (rel * 1e9).astype(np.int64)).astype(np.uint64)
    np.testing.assert_allclose(relative_time(ns, stamp), rel, atol=1e-6)  # Livox: epoch ns (integer)
    np.testing.assert_allclose(relative_time(ns.astype(np.float64), stamp), rel, atol=1e-6)  # epoch ns (float)


def names_folder(tmp_path, stems, suffix=".pcd"):
    d = tmp_path / "names"
    d.mkdir()
    for s in stems:
        (d / f"{s}{suffix}").write_bytes(b"")  # folder_source reads names only; frames load later
    return d


@pytest.mark.parametrize("label, stems, expected, note", [
    # ROS 2 pcl_ros pointcloud_to_pcd: f"{sec}.{nanosec}", nanoseconds not zero-padded
    ("sec.nsec", [f"{1700000000 + (5 + 100 * k) // 1000}.{(5 + 100 * k) % 1000 * 1000000}" for k in range(12)],
     1700000000.005 + 0.1 * np.arange(12), "pcl_ros"),
    ("decimals, trailing zeros cut", [f"{10 + 0.05 * k:.2f}".rstrip("0").rstrip(".") for k in range(12)],
     10 + 0.05 * np.arange(12), None),
    ("sec_nsec", [f"1700000000_{k * 100000000 + 5}" for k in range(5)], 1700000000 + 0.1 * np.arange(5) + 5e-9, None),
    ("microseconds", [str(1700000000000000 + k * 100000) for k in range(5)], 1700000000 + 0.1 * np.arange(5), " us"),
    ("ns since boot", [str(123456789000 + k * 100000000) for k in range(5)], 123.456789 + 0.1 * np.arange(5), " ns"),
    ("ns since the epoch", [str(1700000000000000000 + k * 100000000) for k in range(5)],
     1700000000 + 0.1 * np.arange(5), None),
])
def test_stamps_from_file_names_in_every_common_convention(tmp_path, label, stems, expected, note):
    from sogm.importers.files import folder_source

    src = folder_source(names_folder(tmp_path, stems))
    np.testing.assert_allclose(src.stamps, expected, rtol=0, atol=2e-6, err_msg=label)
    assert any(note in n for n in src.notes) if note else not src.notes


def test_stamps_in_an_unknown_unit_and_a_times_file_in_nanoseconds(tmp_path):
    from sogm.core.errors import SogmError
    from sogm.importers.files import folder_source

    with pytest.raises(SogmError, match="unit of the stamps"):  # 5 s or 5 ms apart: no lidar rate
        folder_source(names_folder(tmp_path, [str(2000000000 + 5 * k) for k in range(4)]))
    d = tmp_path / "kitti"
    d.mkdir()
    for k in range(4):
        (d / f"{k:06d}.bin").write_bytes(b"")
    np.savetxt(d / "times.txt", 1700000000000000000 + 100000000 * np.arange(4), fmt="%d")
    src = folder_source(d)
    np.testing.assert_allclose(src.stamps, 1700000000 + 0.1 * np.arange(4), rtol=0, atol=1e-6)
    assert any("read as ns" in n for n in src.notes)


def test_per_point_times_from_another_clock_are_re_based_and_meaningless_ones_dropped(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    rel = np.linspace(0, 0.099, 50).astype(np.float32)
    for k in range(3):  # a sensor clock an hour off the stamps: the sweep's shape is kept
        write_ply(src / f"{5 + 0.1 * k:.6f}.ply", {**cloud(50, k, time=False), "time": rel.astype(np.float64) + 3600})
    write_ply(src / "5.300000.ply", {**cloud(50, 3, time=False), "time": np.linspace(0, 40, 50, dtype=np.float32)})
    (summary,) = import_log(src, tmp_path / "log")
    s = Log(tmp_path / "log").session("src")
    np.testing.assert_allclose(s.read_frame(0).time, rel, atol=1e-6)
    assert s.read_frame(3).time is None  # 40 s within one sweep: no deskewing rather than a wrong one
    assert any("re-based" in w and "(3 frames)" in w for w in summary.warnings)
    assert any("dropped" in w and "(1 frames)" in w for w in summary.warnings)


# ---- organised range images (.npy / .npz) --------------------------------------------------------
def range_image(seed: int, rows: int = 4, cols: int = 5) -> np.ndarray:
    """(rows, cols, 6) = x, y, z, intensity, range, label; a few cells without a return."""
    rng = np.random.default_rng(seed)
    a = np.zeros((rows, cols, 6))
    a[..., :3] = rng.uniform(1, 20, (rows, cols, 3))
    a[..., 3] = rng.uniform(0, 255, (rows, cols))
    a[..., 4] = np.linalg.norm(a[..., :3], axis=-1)
    a[..., 5] = rng.integers(0, 11, (rows, cols))
    a[0, 0] = 0.0  # no return, as SqueezeSeg-style arrays write it: every channel 0
    a[1, 2, 4] = 0.0  # range 0 (xyz left over): no return
    a[2, 3, :3] = np.nan  # NaN coordinates: no return
    a[3, 1, :3] = 0.0  # a point at the origin: no return
    return a


def has_return(a: np.ndarray) -> np.ndarray:
    return (a[..., 4] > 0) & np.isfinite(a[..., :3]).all(-1) & (np.abs(a[..., :3]).sum(-1) > 0)


def test_range_images_fields_rings_stamps_and_kept_labels(tmp_path):
    from sogm.importers.arrays import read_kept

    src = tmp_path / "sweeps"
    src.mkdir()
    stamps_ns = [1565340174233512000 + k * 100_000_000 + 17 for k in range(3)]
    arrays = [range_image(k) for k in range(3)]
    for t, a in zip(stamps_ns, arrays):
        np.save(src / f"{t}.npy", a)
    assert detect_format(src) == "npy"
    (summary,) = import_log(src, tmp_path / "log")
    assert summary.format == "npy" and summary.fields == ["x", "y", "z", "ring", "intensity"]
    assert summary.written == 3 and summary.dropped == 3 * 4 and summary.kept == ["label", "row", "col"]
    s = Log(tmp_path / "log").session("sweeps")
    np.testing.assert_allclose(s.stamps, np.array(stamps_ns) * 1e-9, rtol=0, atol=1e-6)
    assert s.meta["sensor"]["rings"] == 4 and s.meta["range_image"]["channels"][5] == "label"
    for k, a in enumerate(arrays):
        f, kept = s.read_frame(k), read_kept(s, k)
        keep = has_return(a)
        rows, cols = np.nonzero(keep)  # row-major: the order of the frame's points
        np.testing.assert_allclose(f.points, a[keep][:, :3], rtol=1e-6)
        np.testing.assert_array_equal(f.ring, rows)  # rows are the rings
        np.testing.assert_allclose(f.intensity, a[keep][:, 3], rtol=1e-6)
        assert f.time is None
        np.testing.assert_array_equal(kept["row"], rows)
        np.testing.assert_array_equal(kept["col"], cols)
        np.testing.assert_array_equal(kept["label"], a[keep][:, 5])  # labels kept, index-aligned with the points
        assert (s.root / "import" / f"{s.frame_path(k).stem}.npz").is_file()


def test_range_images_npz_fields_option_and_a_ring_channel(tmp_path, capsys):
    from sogm.importers.arrays import read_kept

    src = tmp_path / "npz"
    src.mkdir()
    for k in range(3):
        a = range_image(k, rows=4, cols=6)
        b = np.concatenate([a[..., [4, 0, 1, 2]], np.full(a.shape[:2] + (1,), 7.0), a[..., [5, 3]]], axis=-1)
        b[..., 4] = 3 - np.arange(4)[:, None]  # a ring channel: rows counted from the bottom
        np.savez(src / f"{10 + 0.1 * k:.1f}.npz", b.astype(np.float32))
    fields = "range,x,y,z,laser_id,semantic,_"
    assert main(["import", str(src), str(tmp_path / "log"), "--fields", fields]) == 0
    assert "kept semantic row col per point" in capsys.readouterr().out
    s = Log(tmp_path / "log").session("npz")
    a = range_image(1, rows=4, cols=6)
    keep = has_return(a)
    f, kept = s.read_frame(1), read_kept(s, 1)
    np.testing.assert_allclose(f.points, a[keep][:, :3], rtol=1e-6)
    np.testing.assert_array_equal(f.ring, 3 - np.nonzero(keep)[0])  # the named ring channel, not the row
    assert f.intensity is None  # the skipped channel ('_') was the intensity
    np.testing.assert_array_equal(kept["semantic"], a[keep][:, 5].astype(np.float32))
    assert s.meta["range_image"]["kept"] == ["semantic", "row", "col"]


def test_range_image_folders_become_one_session_in_stamp_order(tmp_path):
    root = tmp_path / "drive"
    stamps = 1565340174000000000 + 100_000_000 * np.arange(6)
    for k, t in enumerate(stamps):
        d = root / ("train" if k in (0, 1, 3, 4) else "val")
        d.mkdir(parents=True, exist_ok=True)
        np.save(d / f"{t}.npy", range_image(k))
    assert main(["import", str(root / "train"), str(root / "val"), str(tmp_path / "log")]) == 0  # SRC SRC LOG
    s = Log(tmp_path / "log").session("drive")  # named by the folders' parent
    np.testing.assert_allclose(s.stamps, stamps * 1e-9, rtol=0, atol=1e-6)
    assert len(s) == 6 and " + " in s.meta["source"]
    np.testing.assert_allclose(s.read_frame(2).points, range_image(2)[has_return(range_image(2))][:, :3], rtol=1e-6)
    (again,) = import_log([root / "train", root / "val"], tmp_path / "log")  # a rerun finds them written
    assert (again.already, again.written) == (6, 0)
    np.save(root / "val" / f"{stamps[1]}.npy", range_image(9))  # one stamp in both folders
    from sogm.core.errors import SogmError

    with pytest.raises(SogmError, match=f"non-monotonic stamps: .*{stamps[1]}.npy"):
        import_log([root / "train", root / "val"], tmp_path / "log2")
    with pytest.raises(SogmError, match="several sources make one session only"):
        import_log([root / "train", root / "val"], tmp_path / "log3", fmt="utin3d")


@pytest.mark.parametrize("what, problem", [
    ("two_d", "expected a range image (rows, cols, channels)"),
    ("other_shape", "the folder's range images are (4, 5, 6)"),
    ("truncated", "not a readable numpy array"),
    ("two_arrays", "holds 2 arrays"),
    ("empty", "empty file"),
    ("objects", "holds Python objects"),
    ("garbage", "not a .npy file"),
])
def test_bad_range_image_files_are_named(tmp_path, capsys, what, problem):
    src = tmp_path / "src"
    src.mkdir()
    for k in range(3):
        np.save(src / f"{1.0 + 0.1 * k:.1f}.npy", range_image(k))
    bad = src / ("1.3.npz" if what == "two_arrays" else "1.3.npy")
    if what == "two_d":
        for p in src.glob("*.npy"):
            p.unlink()
        np.save(bad, np.ones((10, 6)))
    elif what == "other_shape":
        np.save(bad, range_image(3, rows=4, cols=6))
    elif what == "truncated":
        np.save(bad, range_image(3))
        bad.write_bytes(bad.read_bytes()[:300])
    elif what == "two_arrays":
        np.savez(bad, a=range_image(3), b=range_image(4))
    elif what == "empty":
        bad.write_bytes(b"")
    elif what == "objects":
        np.save(bad, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    elif what == "garbage":
        bad.write_text("x y z\n1 2 3\n")
    assert main(["import", str(src), str(tmp_path / "log")]) == 2
    err = capsys.readouterr().err
    last = err.strip().split("\n")[-1].split("\r")[-1]  # after the progress bar: one line naming the file
    assert str(bad) in last and problem in last
    assert not (tmp_path / "log" / "sessions").exists() or not any((tmp_path / "log" / "sessions").iterdir())


def test_range_image_channels_and_fields_checked(tmp_path, capsys):
    from sogm.core.errors import SogmError
    from sogm.importers.arrays import parse_fields

    src = tmp_path / "src"
    src.mkdir()
    for k in range(2):
        np.save(src / f"{1.0 + 0.1 * k:.1f}.npy", np.ones((2, 3, 7)))
    assert main(["import", str(src), str(tmp_path / "log")]) == 2
    assert "7 channels and no default for them: name them with --fields" in capsys.readouterr().err
    assert main(["import", str(src), str(tmp_path / "log"), "--fields", "x,y,z,intensity,range,label"]) == 2
    assert "has 7 channels but --fields names 6" in capsys.readouterr().err
    for text, problem in [("x,y,intensity", "must name x, y and z"), ("x,y,z,x", "names 'x' twice"),
                          ("x,y,z,row", "reserved"), ("x,y,z,2d", "not a channel name")]:
        with pytest.raises(SogmError, match=problem):
            parse_fields(text)
    ply = tmp_path / "ply"
    ply.mkdir()
    write_ply(ply / "1.000000.ply", cloud(5, 0))
    assert main(["import", str(ply), str(tmp_path / "log"), "--fields", "x,y,z"]) == 2
    assert "--fields names the channels of range images" in capsys.readouterr().err


def test_a_range_image_without_returns_among_many_is_skipped_and_counted(tmp_path):
    src = tmp_path / "src"
    src.mkdir()
    for k in range(4):
        a = range_image(k)
        if k == 2:
            a[..., :3] = np.nan  # a sweep of NaN: no return anywhere
        np.save(src / f"{1.0 + 0.1 * k:.1f}.npy", a)
    (summary,) = import_log(src, tmp_path / "log")
    assert (summary.written, summary.empty) == (3, 1)
    assert any("1.2.npy" in w and "no point with a return" in w for w in summary.warnings)
    assert len(Log(tmp_path / "log").session("src")) == 3


def test_kitti_folders_with_their_own_times_become_one_session(tmp_path):
    """Several folders of .bin frames, each with its times.txt (frame numbers restart in each): one session."""
    times = {"a": [0.0, 0.1, 0.25], "b": [0.35, 0.45]}
    for name, ts in times.items():
        d = tmp_path / "seq" / name
        d.mkdir(parents=True)
        for k in range(len(ts)):
            f = cloud(20, 10 * len(name) + k, time=False, ring=False)
            write_kitti_bin(d / f"{k:06d}.bin", np.column_stack([f["x"], f["y"], f["z"]]), f["intensity"])
        np.savetxt(d / "times.txt", ts)
    (summary,) = import_log([tmp_path / "seq" / "b", tmp_path / "seq" / "a"], tmp_path / "log")
    s = Log(tmp_path / "log").session("seq")
    np.testing.assert_allclose(s.stamps, times["a"] + times["b"])
    assert summary.written == 5 and s.meta["format"] == "folder/kitti"
