"""Bad input: one error type (SogmError) naming the file and the problem, CLI exit code 2, nothing half-written."""

from __future__ import annotations

import shutil

import numpy as np
import pytest

from sogm.cli import main
from sogm.core.errors import SogmError
from sogm.data.log import Frame, Log, write_frame
from sogm.data.ply import write_ply
from sogm.data.poses import write_tum
from sogm.importers.bags import write_bag
from sogm.importers.files import write_kitti_bin
from sogm.importers.pcd import write_pcd
from sogm.importers.pointcloud2 import encode_pointcloud2


def cloud(n=20, seed=0):
    rng = np.random.default_rng(seed)
    return {k: rng.normal(size=n).astype(np.float32) for k in ("x", "y", "z", "intensity")}


def good_folder(root, n=3, start=1.0):
    root.mkdir(parents=True, exist_ok=True)
    for k in range(n):
        write_ply(root / f"{start + 0.1 * k:.6f}.ply", cloud(seed=k))
    return root


def run_cli(args, capsys) -> tuple[int, str]:
    code = main([str(a) for a in args])
    return code, capsys.readouterr().err


def assert_nothing_imported(out):
    """No session appeared (an unfinished import may wait in .import/ for a rerun, never in sessions/)."""
    assert not (out / "sessions").exists() or not any((out / "sessions").iterdir())


# ---- frame files -----------------------------------------------------------------------------
@pytest.mark.parametrize("name, content, problem", [
    ("1.000000.ply", b"", "empty file"),
    ("1.000000.ply", b"ply\nformat binary_little_endian 1.0\nelement vertex 10\nproperty float x\n"
                     b"property float y\nproperty float z\nend_header\n" + b"\0" * 17, "truncated PLY"),
    ("1.000000.ply", b"\x00\x01garbage", "not a PLY"),
    ("1.000000.pcd", b"", "empty file"),
    ("1.000000.pcd", b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 5\nHEIGHT 1\n"
                     b"POINTS 5\nDATA binary\n" + b"\0" * 20, "truncated PCD"),
    ("1.000000.pcd", b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\n"
                     b"POINTS 1\nDATA binary_compressed\n" + np.array([4, 12], "<u4").tobytes() + b"\xff\xff\xff\xff",
     "bad LZF stream"),
    ("1.000000.pcd", b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA zip\n", "DATA mode"),
    ("1.000000.pcd", b"VERSION .7\nFIELDS x y\nSIZE 4 4 4\nTYPE F F F\nDATA ascii\n1 2 3\n", "differ in length"),
    ("1.000000.bin", b"\0" * 20, "not a multiple of 16"),
])
def test_corrupt_truncated_or_empty_frame_files(tmp_path, capsys, name, content, problem):
    src = good_folder(tmp_path / "src") if not name.endswith((".pcd", ".bin")) else tmp_path / "src"
    src.mkdir(exist_ok=True)
    for f in src.glob("*.ply"):
        if not name.endswith(".ply"):
            f.unlink()
    (src / name).write_bytes(content)
    if name.endswith(".pcd"):
        write_pcd(src / "0.500000.pcd", cloud())
    if name.endswith(".bin"):
        write_kitti_bin(src / "0.500000.bin", np.zeros((3, 3)), np.zeros(3))
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2
    assert str(src / name) in err and problem in err
    assert_nothing_imported(tmp_path / "out")


def test_missing_point_fields(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    write_ply(src / "1.000000.ply", {"x": np.zeros(3, np.float32), "y": np.zeros(3, np.float32)})
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "1.000000.ply" in err and "missing point field(s) z" in err
    assert_nothing_imported(tmp_path / "out")


def test_nan_points_in_a_log_frame_are_rejected(tmp_path):
    p = tmp_path / "1.000000.ply"
    with pytest.raises(SogmError, match="NaN or inf"):
        write_frame(p, Frame(1.0, np.array([[0, 0, np.nan]], np.float32)))
    assert not p.exists() and not list(tmp_path.iterdir())
    write_ply(p, {"x": np.array([0, np.nan], np.float32), "y": np.zeros(2, np.float32), "z": np.zeros(2, np.float32)})
    log = Log(tmp_path / "log", create=True)
    s = log.new_session("s", {"role": "map"})
    (s.root / "frames").mkdir()
    shutil.copy(p, s.root / "frames" / p.name)
    with pytest.raises(SogmError, match="1 of 2 points have NaN") as e:
        s.read_frame(0)
    assert "1.000000.ply" in str(e.value)


def test_only_nan_frames_is_an_error(tmp_path, capsys):
    src = tmp_path / "src"
    src.mkdir()
    f = cloud()
    f["x"][:] = np.nan
    write_ply(src / "1.000000.ply", f)
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "no usable frames" in err and "1.000000.ply" in err  # the warning names the file
    assert_nothing_imported(tmp_path / "out")


def test_field_lengths_and_bad_ring(tmp_path):
    from sogm.importers.fields import fields_to_frame

    with pytest.raises(SogmError, match="different lengths"):
        fields_to_frame({"x": np.zeros(3), "y": np.zeros(3), "z": np.zeros(2)}, 0.0, "f.ply")
    with pytest.raises(SogmError, match="not a laser index"):
        fields_to_frame({"x": np.ones(2), "y": np.ones(2), "z": np.ones(2), "ring": np.array([0.5, 1])}, 0.0, "f")


# ---- stamps -------------------------------------------------------------------------------------
def test_non_monotonic_times_txt(tmp_path, capsys):
    src = tmp_path / "seq"
    src.mkdir()
    for k in range(3):
        write_kitti_bin(src / f"{k:06d}.bin", np.ones((2, 3)), np.zeros(2))
    np.savetxt(src / "times.txt", [0.0, 0.2, 0.1])
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "times.txt" in err and "non-monotonic stamps" in err and "000002.bin" in err
    np.savetxt(src / "times.txt", [0.0, 0.1])
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "2 stamps for 3 frame files" in err
    assert_nothing_imported(tmp_path / "out")


def test_repeated_stamps_in_file_names(tmp_path, capsys):
    src = good_folder(tmp_path / "src", n=1)
    write_ply(src / "1.0.ply", cloud())
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "repeats" in err and str(src) in err


def test_unparseable_file_name(tmp_path, capsys):
    src = good_folder(tmp_path / "src", n=1)
    write_ply(src / "scan_a.ply", cloud())
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "scan_a" in err and "times.txt" in err


# ---- poses --------------------------------------------------------------------------------------
def test_kitti_poses_with_wrong_row_count_fail_before_writing(tmp_path, capsys):
    src = good_folder(tmp_path / "src", n=3)
    np.savetxt(tmp_path / "poses.txt", np.tile(np.eye(4)[:3].reshape(1, 12), (2, 1)))
    code, err = run_cli(["import", src, tmp_path / "out", "--poses", tmp_path / "poses.txt"], capsys)
    assert code == 2 and "poses.txt" in err and "2 KITTI pose rows for 3 frames" in err
    assert not (tmp_path / "out" / ".import" / "src" / "frames").exists()  # failed before any frame
    assert_nothing_imported(tmp_path / "out")


def test_tum_poses_matching_no_frame(tmp_path, capsys):
    src = good_folder(tmp_path / "src", n=3, start=1.0)
    write_tum(tmp_path / "tum.txt", np.array([100.0, 101.0]), np.tile(np.eye(4), (2, 1, 1)))
    code, err = run_cli(["import", src, tmp_path / "out", "--poses", tmp_path / "tum.txt"], capsys)
    assert code == 2 and "tum.txt" in err and "3 of 3 frame stamps" in err and "outside the pose stamps" in err
    assert_nothing_imported(tmp_path / "out")


@pytest.mark.parametrize("text, problem", [
    ("1 2 3 4 5 6 7\n", "unknown pose format: 7 values"),
    ("# only a comment\n", "no poses"),
    ("1 0 0 0 0 0 0 1\n1 0 0 0 0 0 0 1\n", "strictly increasing"),
    ("2 0 0 0 0 1 0 0 0 0 2 0\n", "not orthonormal"),
])
def test_bad_pose_files(tmp_path, capsys, text, problem):
    src = good_folder(tmp_path / "src", n=1)
    (tmp_path / "p.txt").write_text(text)
    code, err = run_cli(["import", src, tmp_path / "out", "--poses", tmp_path / "p.txt"], capsys)
    assert code == 2 and "p.txt" in err and problem in err


def test_bag_poses_checked_at_the_end_leave_no_session(tmp_path, capsys):
    bag = write_bag(tmp_path / "b.bag", "rosbag", [(t, encode_pointcloud2(cloud(seed=k)))
                                                   for k, t in enumerate([1.0, 1.1])])
    write_tum(tmp_path / "tum.txt", np.array([50.0, 51.0]), np.tile(np.eye(4), (2, 1, 1)))
    code, err = run_cli(["import", bag, tmp_path / "out", "--poses", tmp_path / "tum.txt"], capsys)
    assert code == 2 and "outside the pose stamps" in err
    assert_nothing_imported(tmp_path / "out")


# ---- bags ---------------------------------------------------------------------------------------
def test_corrupt_and_truncated_bags(tmp_path, capsys):
    clouds = [(1.0 + 0.1 * k, encode_pointcloud2(cloud(seed=k))) for k in range(3)]
    (tmp_path / "junk.bag").write_bytes(b"#ROSBAG V2.0\n" + b"\x07" * 100)
    code, err = run_cli(["import", tmp_path / "junk.bag", tmp_path / "o1"], capsys)
    assert code == 2 and "junk.bag" in err and "cannot read rosbag" in err

    mcap = next(write_bag(tmp_path / "m", "mcap", clouds).glob("*.mcap"))
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(mcap.read_bytes()[: mcap.stat().st_size // 2])
    code, err = run_cli(["import", cut, tmp_path / "o2"], capsys)
    assert code == 2 and "cut.mcap" in err and "cannot read mcap" in err

    (tmp_path / "empty.mcap").write_bytes(b"")
    code, err = run_cli(["import", tmp_path / "empty.mcap", tmp_path / "o3"], capsys)
    assert code == 2 and "empty.mcap" in err

    r2 = write_bag(tmp_path / "r2", "ros2", clouds)
    (r2 / "metadata.yaml").write_text("rosbag2_bagfile_information: [unclosed\n")
    code, err = run_cli(["import", r2, tmp_path / "o4"], capsys)
    assert code == 2 and "r2" in err and "cannot read ros2" in err
    for out in ("o1", "o2", "o3", "o4"):
        assert_nothing_imported(tmp_path / out)


def test_bag_without_pointcloud2(tmp_path, capsys):
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    with Writer(tmp_path / "s.bag") as w:
        c = w.add_connection("/chatter", "std_msgs/msg/String", typestore=store)
        w.write(c, 1, store.serialize_ros1(store.types["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
    code, err = run_cli(["import", tmp_path / "s.bag", tmp_path / "out"], capsys)
    assert code == 2 and "s.bag" in err and "no sensor_msgs/msg/PointCloud2 topic (topics: /chatter" in err


def test_malformed_pointcloud2_message_names_the_message(tmp_path, capsys):
    a = encode_pointcloud2(cloud(seed=0))
    a["data"] = a["data"][:-5]  # payload shorter than width x point_step
    bag = write_bag(tmp_path / "bad.bag", "rosbag", [(1.0, encode_pointcloud2(cloud(seed=1))), (1.1, a)])
    code, err = run_cli(["import", bag, tmp_path / "out"], capsys)
    assert code == 2 and "bad.bag message 1 on /points" in err and "PointCloud2 data has" in err
    assert_nothing_imported(tmp_path / "out")


# ---- formats and arguments ------------------------------------------------------------------------
def test_unknown_formats(tmp_path, capsys):
    (tmp_path / "cloud.xyz").write_text("1 2 3\n")
    code, err = run_cli(["import", tmp_path / "cloud.xyz", tmp_path / "out"], capsys)
    assert code == 2 and "cloud.xyz" in err and "unknown format '.xyz'" in err
    (tmp_path / "txts").mkdir()
    (tmp_path / "txts" / "a.txt").write_text("1 2 3\n")
    code, err = run_cli(["import", tmp_path / "txts", tmp_path / "out"], capsys)
    assert code == 2 and "unknown format: folder has no frame files" in err
    src = good_folder(tmp_path / "src", n=1)
    write_pcd(src / "2.000000.pcd", cloud())
    code, err = run_cli(["import", src, tmp_path / "out"], capsys)
    assert code == 2 and "mixes frame types .pcd, .ply" in err
    code, err = run_cli(["import", src, tmp_path / "out", "--format", "rosbag"], capsys)
    assert code == 2 and "not a rosbag bag" in err
    code, err = run_cli(["import", tmp_path / "nope", tmp_path / "out"], capsys)
    assert code == 2 and "nope: source not found" in err
    assert_nothing_imported(tmp_path / "out")


def test_bad_arguments_and_conflicts(tmp_path, capsys):
    src = good_folder(tmp_path / "src", n=2)
    code, err = run_cli(["import", src, tmp_path / "out", "--session-id", "../evil"], capsys)
    assert code == 2 and "session id '../evil'" in err
    code, err = run_cli(["import", src, tmp_path / "out", "--topic", "/points"], capsys)
    assert code == 2 and "--topic applies to bags" in err
    (tmp_path / "notalog").mkdir()
    (tmp_path / "notalog" / "x").write_text("keep me")
    code, err = run_cli(["import", src, tmp_path / "notalog"], capsys)
    assert code == 2 and "not a sogm log" in err
    assert main(["import", str(src), str(tmp_path / "out"), "--session-id", "s"]) == 0
    other = good_folder(tmp_path / "other", n=1, start=9.0)
    code, err = run_cli(["import", other, tmp_path / "out", "--session-id", "s"], capsys)
    assert code == 2 and "was imported from" in err and "choose another --session-id" in err
    assert len(Log(tmp_path / "out").session("s")) == 2  # untouched


def test_log_level_bad_input(tmp_path):
    with pytest.raises(SogmError, match="not a sogm log"):
        Log(tmp_path)
    log = Log(tmp_path / "log", create=True)
    with pytest.raises(SogmError, match="no session 'x'"):
        log.session("x")
    s = log.new_session("a", {"role": "map"})
    (s.root / "meta.json").write_text("{broken")
    with pytest.raises(SogmError, match="corrupt JSON") as e:
        s.meta
    assert "meta.json" in str(e.value)
    (s.root / "meta.json").write_text('{"role": "driver"}')
    with pytest.raises(SogmError, match="'role' must be one of"):
        s.role
    with pytest.raises(SogmError, match="no frames/ directory"):
        len(s)
    (s.root / "frames").mkdir()
    (s.root / "frames" / "abc.ply").write_bytes(b"")
    with pytest.raises(SogmError, match="not a stamp"):
        len(s)
