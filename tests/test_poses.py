"""Pose references from trackers: the readers (io.poses) and the twists in W (core.trajectory)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from ldvtool.core.model import shift_twist
from ldvtool.core.motion import random_smooth_motion
from ldvtool.core.se3 import invert, rotation_to_quaternion, so3_log
from ldvtool.core.trajectory import (
    PoseTrajectory,
    SimulatedTracker,
    reference_twists,
    simulated_trajectory,
)
from ldvtool.errors import InputFileError, OptionError
from ldvtool.io.poses import (
    ColumnSpec,
    parse_simulated_tracker,
    read_pose_trajectory,
    read_reference,
    reference_format,
)
from ldvtool.io.results import write_pose

ORIGIN = np.array([70.0, -70.0, 840.0])


def true_twist_W(motion, t_ldv, T_R_W):
    """The motion's spatial twist in W at W's origin (Ad(T_W_R) of the twist at R's origin)."""
    X_R = shift_twist(motion.twist(t_ldv), motion.origin_mm, np.zeros(3))
    T_W_R = invert(T_R_W)
    R, p = T_W_R[:3, :3], T_W_R[:3, 3]
    w = X_R[:, :3] @ R.T
    v = X_R[:, 3:] @ R.T + np.cross(p, w)
    return np.hstack([w, v])


def tracker_case(seed, **changes):
    tracker = SimulatedTracker(**changes)
    motion = random_smooth_motion(seed, ORIGIN)
    rng = np.random.default_rng(seed)
    traj = simulated_trajectory(motion, ORIGIN, 4.0, tracker, rng, marker_mm=(30.0, -20.0, 5.0))
    return tracker, motion, traj


def assert_same_poses(
    a: PoseTrajectory, b: PoseTrajectory, mm: float, rad: float, s: float = 1e-9
) -> None:
    np.testing.assert_allclose(a.t_s, b.t_s, atol=s)
    good = np.isfinite(b.T_W_M[:, 0, 0])
    np.testing.assert_array_equal(np.isfinite(a.T_W_M[:, 0, 0]), good)
    np.testing.assert_allclose(a.T_W_M[good, :3, 3], b.T_W_M[good, :3, 3], atol=mm)
    dR = np.swapaxes(a.T_W_M[good, :3, :3], 1, 2) @ b.T_W_M[good, :3, :3]
    assert np.max(np.linalg.norm(so3_log(dR), axis=1)) < rad


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("noise", [0.0, 1.0])
def test_simulated_tracker_twists_in_W_are_the_motions(seed: int, noise: float) -> None:
    tracker, motion, traj = tracker_case(
        seed, noise_mm=0.1 * noise, noise_deg=0.05 * noise, angle_deg=20.0 * seed + 10.0
    )
    ref = reference_twists(traj)
    truth = true_twist_W(motion, ref.t_s + tracker.offset_s, tracker.T_R_W())
    # the fit's own bias on the motion (a cubic over 0.2 s) plus noise: compare the ok rows
    err = ref.twist_W[ref.ok] - truth[ref.ok]
    scale = np.sqrt(np.mean(truth[ref.ok] ** 2, axis=0))
    rel = np.sqrt(np.mean(err**2, axis=0)) / scale
    assert ref.ok.mean() > 0.85
    assert rel.max() < (0.01 if noise == 0 else 0.05), rel
    assert ref.rate_hz == pytest.approx(240.0)
    assert ref.dropped == ref.lost == 0


@pytest.mark.parametrize("suffix", [".tum", ".csv"])
def test_tum_and_pose_csv_read_back_what_write_pose_wrote(tmp_path: Path, suffix: str) -> None:
    _, _, traj = tracker_case(3)
    path = tmp_path / f"poses{suffix}"
    write_pose(path, traj.t_s, traj.T_W_M, {"source": "test"})
    assert reference_format(path) == ("tum" if suffix == ".tum" else "pose-csv")
    got = read_pose_trajectory(path)
    assert got.format == reference_format(path)
    assert_same_poses(got, traj, mm=2e-6 if suffix == ".tum" else 1e-5, rad=1e-7)


def test_tum_with_another_suffix_is_told_from_its_lines(tmp_path: Path) -> None:
    path = tmp_path / "traj.txt"
    path.write_text("# evo\n0.0 1 2 3 0 0 0 1\n0.1 1 2 3 0 0 0 1\n")
    assert reference_format(path) == "tum"
    got = read_pose_trajectory(path)
    np.testing.assert_allclose(got.T_W_M[:, :3, 3], [[1000, 2000, 3000]] * 2)


def motive_text(traj: PoseTrajectory, unit: str = "Meters", extra: str = "") -> str:
    """A Motive 1.23 CSV export of the trajectory as rigid body "board", with a second rigid
    body, a rigid body marker and empty cells where the body was lost."""
    scale = {"Meters": 1e-3, "Millimeters": 1.0, "Centimeters": 0.1}[unit]
    q = rotation_to_quaternion(traj.T_W_M[:, :3, :3])
    p = traj.T_W_M[:, :3, 3] * scale
    head = (
        "Format Version,1.23,Take Name,Take 1,Capture Frame Rate,240.000000,"
        "Export Frame Rate,240.000000,Total Exported Frames,"
        f"{len(traj)},Rotation Type,Quaternion,{extra}Length Units,{unit},"
        "Coordinate Space,Global\n\n"
    )
    types = ",Type" + ",Rigid Body" * 8 + ",Rigid Body Marker" * 3 + ",Rigid Body" * 7
    names = ",Name" + ",board" * 8 + ",board:Marker1" * 3 + ",wand" * 7
    ids = ",ID" + ",1" * 8 + ",2" * 3 + ",3" * 7
    kinds = (
        ",,"
        + "Rotation," * 4
        + "Position," * 3
        + "Mean Marker Error,"
        + "Position," * 3
        + "Rotation," * 4
        + "Position," * 3
    ).rstrip(",")
    axes = "Frame,Time (Seconds),X,Y,Z,W,X,Y,Z,,X,Y,Z,X,Y,Z,W,X,Y,Z"
    rows = []
    for k in range(len(traj)):
        if not np.isfinite(p[k, 0]):
            body = ",,,,,,"
        else:
            body = ",".join(f"{v:.6f}" for v in (*q[k], *p[k]))
        rows.append(f"{k},{traj.t_s[k]:.6f},{body},0.0001,1,2,3,0,0,0,1,4,5,6")
    return head + "\n".join([types, names, ids, kinds, axes, *rows]) + "\n"


@pytest.mark.parametrize("unit", ["Meters", "Millimeters", "Centimeters"])
def test_motive_export_reads_the_rigid_body_in_the_stated_unit(tmp_path: Path, unit: str) -> None:
    _, _, traj = tracker_case(4)
    T = traj.T_W_M.copy()
    T[50:53] = np.nan
    traj = PoseTrajectory(traj.t_s - traj.t_s[0], T)
    path = tmp_path / "take.csv"
    path.write_text(motive_text(traj, unit))
    assert reference_format(path) == "motive"
    got = read_pose_trajectory(path, topic="board")
    mm = {"Meters": 1e-3, "Millimeters": 1e-6, "Centimeters": 1e-5}[unit]
    assert_same_poses(got, traj, mm=mm, rad=1e-5, s=1e-6)
    wand = read_pose_trajectory(path, topic="wand")
    to_mm = {"Meters": 1000.0, "Millimeters": 1.0, "Centimeters": 10.0}[unit]
    np.testing.assert_allclose(
        wand.T_W_M[:, :3, 3], np.tile([4.0, 5.0, 6.0], (len(traj), 1)) * to_mm
    )
    ref = reference_twists(got)
    assert ref.lost == 3 and ref.bridged == 3


def test_motive_errors_are_one_line(tmp_path: Path) -> None:
    _, _, traj = tracker_case(5)
    path = tmp_path / "take.csv"
    path.write_text(motive_text(traj))
    with pytest.raises(InputFileError, match="2 rigid bodies \\(board, wand\\): choose one"):
        read_pose_trajectory(path)
    with pytest.raises(InputFileError, match="no rigid body 'bord'; its rigid bodies are board"):
        read_pose_trajectory(path, topic="bord")
    path.write_text(motive_text(traj).replace("Length Units,Meters,", ""))
    with pytest.raises(InputFileError, match="states no Length Units"):
        read_pose_trajectory(path, topic="board")
    path.write_text(motive_text(traj).replace("Rotation Type,Quaternion", "Rotation Type,XYZ"))
    with pytest.raises(InputFileError, match="Rotation Type XYZ: only quaternions"):
        read_pose_trajectory(path, topic="board")
    tum = tmp_path / "poses.tum"
    write_pose(tum, traj.t_s, traj.T_W_M)
    with pytest.raises(InputFileError, match="line 1: not a Motive CSV export"):
        read_pose_trajectory(tum, "motive")
    path.write_text(motive_text(traj).replace("Length Units,Meters", "Length Units,Furlongs"))
    with pytest.raises(InputFileError, match="Furlongs' is not a known unit"):
        read_pose_trajectory(path, topic="board")


@pytest.mark.parametrize(
    ("spec", "unit_mm", "order"),
    [
        ("t=time,xyz=px:py:pz,unit=m,qxyzw=qx:qy:qz:qw", 1000.0, "xyzw"),
        ("t=time,xyz=px:py:pz,unit=cm,qwxyz=qw:qx:qy:qz,time_unit=ms", 10.0, "wxyz"),
        ("xyz=px:py:pz,t=time,unit=mm,rotvec=rx:ry:rz", 1.0, "rotvec"),
    ],
)
def test_generic_columns(tmp_path: Path, spec: str, unit_mm: float, order: str) -> None:
    _, _, traj = tracker_case(6)
    q = rotation_to_quaternion(traj.T_W_M[:, :3, :3])
    r = so3_log(traj.T_W_M[:, :3, :3])
    t = traj.t_s * (1e3 if "ms" in spec else 1.0)
    p = traj.T_W_M[:, :3, 3] / unit_mm
    cols = {"time": t, "px": p[:, 0], "py": p[:, 1], "pz": p[:, 2], "junk": t * 0 + 7}
    if order == "rotvec":
        cols.update(rx=r[:, 0], ry=r[:, 1], rz=r[:, 2])
    else:
        cols.update(qx=q[:, 0], qy=q[:, 1], qz=q[:, 2], qw=q[:, 3])
    names = list(cols)
    path = tmp_path / "poses.csv"
    lines = [",".join(names)] + [
        ",".join(f"{cols[n][k]:.12g}" for n in names) for k in range(len(t))
    ]
    path.write_text("\n".join(lines) + "\n")
    got = read_pose_trajectory(path, columns=ColumnSpec.parse(spec))
    assert got.format == "columns"
    assert_same_poses(got, traj, mm=1e-6, rad=1e-9)


@pytest.mark.parametrize(
    ("sep", "delimiter"), [("semicolon", ";"), (";", ";"), ("tab", "\t"), ("space", "   ")]
)
def test_generic_columns_with_other_separators(tmp_path: Path, sep: str, delimiter: str) -> None:
    """Semicolons (the CSV of many European locales), tabs and runs of spaces, with sep=; a
    lost frame (empty fields) stays a frame without a pose where the fields are delimited."""
    _, _, traj = tracker_case(7)
    q = rotation_to_quaternion(traj.T_W_M[:, :3, :3])
    p = traj.T_W_M[:, :3, 3] / 1000.0
    names = ["stamp", "x", "y", "z", "qx", "qy", "qz", "qw", "note"]
    rows = [[traj.t_s[k], *p[k], *q[k], 1.0] for k in range(len(traj))]
    text = [delimiter.join(names)] + [delimiter.join(f"{v:.12g}" for v in r) for r in rows]
    lost = 5
    if delimiter != "   ":  # empty fields exist only between delimiters
        text[1 + lost] = delimiter.join([f"{traj.t_s[lost]:.12g}", *[""] * 7, "1"])
    path = tmp_path / "poses.txt"
    path.write_text("\n".join(text) + "\n")
    spec = ColumnSpec.parse(f"t=stamp,xyz=x:y:z,unit=m,qxyzw=qx:qy:qz:qw,sep={sep}")
    got = read_pose_trajectory(path, columns=spec)
    if delimiter != "   ":
        assert np.isnan(got.T_W_M[lost]).all()
        keep = np.arange(len(traj)) != lost
        np.testing.assert_allclose(got.T_W_M[keep], traj.T_W_M[keep], atol=1e-6)
    else:
        assert_same_poses(got, traj, mm=1e-6, rad=1e-9)
    # a row with a field too many is one error naming the line and the separator
    bad = [*text[:3], text[3] + delimiter + "9", *text[4:]]
    path.write_text("\n".join(bad) + "\n")
    word = {"semicolon": "semicolon", ";": "semicolon", "tab": "tab", "space": "space"}[sep]
    with pytest.raises(InputFileError, match=f"line 4: expected 9 {word}-separated values"):
        read_pose_trajectory(path, columns=spec)


def test_generic_columns_refuse_rows_whose_extra_and_missing_fields_balance(tmp_path) -> None:
    """Each row is checked for its number of fields: one row with a field too many and another
    with one too few do not pass as a table of the right size (the pose columns would shift)."""
    head = "t,x,y,z,rx,ry,rz,note"
    rows = [f"{k * 0.01},0,0,0,0,0,0,1" for k in range(6)]
    rows[2] = "0.02,0,0,0,0,0,0,1,9"  # one field too many
    rows[4] = "0.04,0,0,0,0,0,1"  # one too few
    path = tmp_path / "poses.csv"
    path.write_text("\n".join([head, *rows]) + "\n")
    spec = ColumnSpec.parse("t=t,xyz=x:y:z,unit=m,rotvec=rx:ry:rz")
    with pytest.raises(InputFileError, match="line 4: expected 8 comma-separated values, got 9"):
        read_pose_trajectory(path, columns=spec)


def test_column_spec_errors() -> None:
    with pytest.raises(OptionError, match="unknown key \\(did you mean `unit`\\?\\)"):
        ColumnSpec.parse("t=a,xyz=b:c:d,units=m,qxyzw=e:f:g:h")
    with pytest.raises(OptionError, match="give one of qxyzw=, qwxyz= or rotvec="):
        ColumnSpec.parse("t=a,xyz=b:c:d,unit=m")
    with pytest.raises(OptionError, match="unit= is missing"):
        ColumnSpec.parse("t=a,xyz=b:c:d,rotvec=e:f:g")
    with pytest.raises(OptionError, match="xyz needs 3 column names"):
        ColumnSpec.parse("t=a,xyz=b:c,unit=m,rotvec=e:f:g")
    with pytest.raises(OptionError, match="unit must be m, cm or mm"):
        ColumnSpec.parse("t=a,xyz=b:c:d,unit=in,rotvec=e:f:g")
    with pytest.raises(OptionError, match=r"sep must be comma, semicolon, tab or space, got '\|'"):
        ColumnSpec.parse("t=a,xyz=b:c:d,unit=m,rotvec=e:f:g,sep=|")
    with pytest.raises(OptionError, match="unknown key \\(did you mean `sep`\\?\\)"):
        ColumnSpec.parse("t=a,xyz=b:c:d,unit=m,rotvec=e:f:g,seps=tab")


def write_tum(path: Path, rows: list[str]) -> Path:
    path.write_text("# t x y z qx qy qz qw\n" + "\n".join(rows) + "\n")
    return path


@pytest.mark.parametrize(
    ("rows", "message"),
    [
        (["0 0 0 0 0 0 0 1", "0.1 0 0 0 0 0 0 2"], "line 3: the quaternion is not of unit norm"),
        (["0 0 0 0 0 0 0 1", "0.1 0 0 0 nan 0 0 1"], "line 3: the quaternion is partly NaN"),
        (["0 0 0 0 0 0 0 1", "0.1 0 0 0 0 0 0 1", "0.05 0 0 0 0 0 0 1"],
         "line 4: the time goes backwards \\(0.05 s after 0.1 s\\)"),
        (["0 0 0 0 0 0 0 1", "0 0 0 0 0 0 0 1"], "line 3: the time repeats"),
        (["0 0 0 0 0 0 0 1", "0.1 0 0 0 0 0 1"], "line 3: expected 8 space-separated values"),
        (["0 0 0 0 0 0 0 1", "0.1 0 0 x 0 0 0 1"], "line 3: tz: 'x' is not a number"),
        (["0 0 0 0 0 0 0 1"], "1 pose\\(s\\): a trajectory needs at least two"),
    ],
)  # fmt: skip
def test_bad_tum_rows_are_one_line_naming_the_line(
    tmp_path: Path, rows: list[str], message: str
) -> None:
    path = write_tum(tmp_path / "bad.tum", rows)
    with pytest.raises(InputFileError, match=message) as err:
        read_pose_trajectory(path)
    assert "\n" not in str(err.value) and str(path) in str(err.value)


def test_missing_columns_and_unknown_formats(tmp_path: Path) -> None:
    path = tmp_path / "p.csv"
    path.write_text("t_s,x_mm,y_mm,z_mm,qx,qy,qz\n0,0,0,0,0,0,0\n")
    with pytest.raises(InputFileError, match="lacks column\\(s\\) qw \\(its columns: t_s"):
        read_pose_trajectory(path)
    with pytest.raises(InputFileError, match="lacks column\\(s\\) qw \\(its columns: t_s"):
        read_pose_trajectory(path, "pose-csv")
    # a .csv that is neither is read as the twist table a --reference was before
    other = tmp_path / "other.csv"
    other.write_text("time,a,b\n0,1,2\n")
    assert reference_format(other) == "twist"
    with pytest.raises(InputFileError, match="header lacks column\\(s\\) t_s, wx_rad_s"):
        read_reference(other)
    other = other.rename(tmp_path / "other.txt")
    with pytest.raises(InputFileError, match="cannot tell the reference's format"):
        read_reference(other)
    spec = ColumnSpec.parse("t=t_s,xyz=x_mm:y_mm:z_mm,unit=mm,qxyzw=qx:qy:qz:q_w")
    with pytest.raises(InputFileError, match="lacks column\\(s\\) q_w"):
        read_pose_trajectory(path, columns=spec)
    with pytest.raises(OptionError, match="--reference-topic applies to ROS 2 bags and Motive"):
        read_pose_trajectory(path, "pose-csv", topic="/x")
    with pytest.raises(OptionError, match="--reference-format 'vicon': expected one of"):
        read_pose_trajectory(path, "vicon")
    twist = tmp_path / "twist.csv"
    twist.write_text("t_s,wx_rad_s,wy_rad_s,wz_rad_s,vx_mm_s,vy_mm_s,vz_mm_s\n0,0,0,0,0,0,0\n")
    assert reference_format(twist) == "twist"
    with pytest.raises(OptionError, match="a twist table is not a pose file"):
        read_pose_trajectory(twist)


def test_dropped_and_lost_frames_are_bridged_and_long_gaps_reported() -> None:
    tracker, motion, traj = tracker_case(7, noise_mm=0.0, noise_deg=0.0)
    keep = np.ones(len(traj), dtype=bool)
    keep[200:204] = False  # 4 dropped frames (17 ms): bridged
    keep[500:560] = False  # 0.25 s: longer than the window's quarter
    T = traj.T_W_M[keep].copy()
    T[300:302] = np.nan  # 2 lost frames
    ref = reference_twists(PoseTrajectory(traj.t_s[keep], T))
    assert ref.dropped == 64 and ref.lost == 2
    assert len(ref.t_s) == len(traj)
    np.testing.assert_allclose(ref.t_s, traj.t_s, atol=1e-12)
    assert ref.gaps_s.shape == (1, 2)
    np.testing.assert_allclose(ref.gaps_s[0], traj.t_s[[499, 560]])
    assert ref.ok[200:204].all() and not ref.ok[500:560].any()
    truth = true_twist_W(motion, ref.t_s + tracker.offset_s, tracker.T_R_W())
    bridged = np.r_[200:204]
    err = np.abs(ref.twist_W[bridged] - truth[bridged]) / np.abs(truth).max(axis=0)
    assert err.max() < 0.01
    assert "64 dropped, 2 without a pose" in ref.summary()
    assert "1 gap(s) longer than 0.05 s" in ref.summary()


def test_simulated_tracker_spec() -> None:
    default = parse_simulated_tracker("")
    assert default == SimulatedTracker()
    T = default.T_R_W()
    assert math.degrees(np.linalg.norm(so3_log(T[:3, :3]))) == pytest.approx(40.0)
    assert np.linalg.norm(T[:3, 3]) == pytest.approx(2000.0)
    spec = parse_simulated_tracker("rate_hz=120, offset_s=-0.005,axis=0:0:1")
    assert (spec.rate_hz, spec.offset_s, spec.axis) == (120.0, -0.005, (0.0, 0.0, 1.0))
    with pytest.raises(OptionError, match="did you mean `noise_mm`"):
        parse_simulated_tracker("noise_m=1")
    with pytest.raises(OptionError, match=r"rate_hz=0'?: expected a positive number"):
        parse_simulated_tracker("rate_hz=0")
    with pytest.raises(OptionError, match="expected three numbers"):
        parse_simulated_tracker("axis=0:0:0")


def test_simulated_tracker_clock_and_frame() -> None:
    tracker, motion, traj = tracker_case(8, noise_mm=0.0, noise_deg=0.0, offset_s=0.012)
    # the tracker's frame k is at k / rate on its clock, the motion's time plus the offset
    assert traj.t_s[0] == pytest.approx(-0.012, abs=1 / 240)
    k = 100
    c = ORIGIN
    G = motion.pose(np.array([traj.t_s[k] + 0.012]))[0]
    start = np.eye(4)
    start[:3, 3] = c + np.array([30.0, -20.0, 5.0])
    D = np.eye(4)
    D[:3, 3] = -c
    T_R_M = invert(D) @ G @ D @ start
    np.testing.assert_allclose(tracker.T_R_W() @ traj.T_W_M[k], T_R_M, atol=1e-9)


# -- ROS 2 bags ------------------------------------------------------------------------------
START_NS = 1_765_000_000_123_000_000


def write_pose_bag(path: Path, traj: PoseTrajectory) -> None:
    """A bag with the trajectory as PoseStamped (/mocap/pose), Odometry (/odom), and in /tf
    (child "board", beside a second child "wand"), stamped START_NS + t."""
    pytest.importorskip("rosbags")
    from rosbags.rosbag2 import Writer

    from ldvtool.io.rosbag import typestore

    store = typestore()
    T = store.types
    q = rotation_to_quaternion(traj.T_W_M[:, :3, :3])
    p = traj.T_W_M[:, :3, 3] / 1000.0
    with Writer(path, version=9) as writer:
        conns = {
            "pose": writer.add_connection(
                "/mocap/pose", "geometry_msgs/msg/PoseStamped", typestore=store
            ),
            "odom": writer.add_connection("/odom", "nav_msgs/msg/Odometry", typestore=store),
            "tf": writer.add_connection("/tf", "tf2_msgs/msg/TFMessage", typestore=store),
            "transform": writer.add_connection(
                "/mocap/transform", "geometry_msgs/msg/TransformStamped", typestore=store
            ),
        }  # fmt: skip
        for k in range(len(traj)):
            ns = START_NS + round(traj.t_s[k] * 1e9)
            stamp = T["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
            header = T["std_msgs/msg/Header"](stamp=stamp, frame_id="world")
            point = T["geometry_msgs/msg/Point"](x=p[k, 0], y=p[k, 1], z=p[k, 2])
            quat = T["geometry_msgs/msg/Quaternion"](x=q[k, 0], y=q[k, 1], z=q[k, 2], w=q[k, 3])
            pose = T["geometry_msgs/msg/Pose"](position=point, orientation=quat)
            msgs = {
                "pose": T["geometry_msgs/msg/PoseStamped"](header=header, pose=pose),
                "odom": T["nav_msgs/msg/Odometry"](
                    header=header,
                    child_frame_id="board",
                    pose=T["geometry_msgs/msg/PoseWithCovariance"](
                        pose=pose, covariance=np.zeros(36)
                    ),
                    twist=T["geometry_msgs/msg/TwistWithCovariance"](
                        twist=T["geometry_msgs/msg/Twist"](
                            linear=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                            angular=T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0),
                        ),
                        covariance=np.zeros(36),
                    ),
                ),
            }
            transforms = []
            for child, xyz in (("board", p[k]), ("wand", (1.0, 2.0, 3.0))):
                transforms.append(
                    T["geometry_msgs/msg/TransformStamped"](
                        header=header,
                        child_frame_id=child,
                        transform=T["geometry_msgs/msg/Transform"](
                            translation=T["geometry_msgs/msg/Vector3"](
                                x=xyz[0], y=xyz[1], z=xyz[2]
                            ),
                            rotation=quat,
                        ),
                    )
                )
            msgs["tf"] = T["tf2_msgs/msg/TFMessage"](transforms=transforms)
            msgs["transform"] = transforms[0]
            for key, msg in msgs.items():
                writer.write(conns[key], ns, store.serialize_cdr(msg, conns[key].msgtype))


@pytest.mark.parametrize("topic", ["/mocap/pose", "/odom", "/tf:board", "/mocap/transform"])
def test_bag_poses(tmp_path: Path, topic: str) -> None:
    _, _, traj = tracker_case(9)
    traj = PoseTrajectory(traj.t_s[:200] - traj.t_s[0], traj.T_W_M[:200])
    bag = tmp_path / "mocap"
    write_pose_bag(bag, traj)
    assert reference_format(bag) == "rosbag"
    got = read_pose_trajectory(bag, topic=topic, epoch_ns=START_NS)
    assert got.format == "rosbag"
    assert_same_poses(got, traj, mm=1e-9, rad=1e-9)


def test_bag_errors(tmp_path: Path) -> None:
    _, _, traj = tracker_case(10)
    traj = PoseTrajectory(traj.t_s[:20] - traj.t_s[0], traj.T_W_M[:20])
    bag = tmp_path / "mocap"
    write_pose_bag(bag, traj)
    with pytest.raises(InputFileError, match="no topic /pose; its topics are /mocap/pose \\("):
        read_pose_trajectory(bag, topic="/pose")
    with pytest.raises(InputFileError, match="give --reference-topic /tf:CHILD"):
        read_pose_trajectory(bag, topic="/tf")
    with pytest.raises(InputFileError, match="no transform of child frame 'bord'"):
        read_pose_trajectory(bag, topic="/tf:bord")
    with pytest.raises(InputFileError, match="give the topic of the poses with --reference-topic"):
        read_pose_trajectory(bag)


# -- simulate recording --tracker-poses ------------------------------------------------------
def test_simulate_writes_tracker_poses_on_the_recordings_motion(tmp_path: Path) -> None:
    import json

    from typer.testing import CliRunner

    from ldvtool.cli.main import app
    from ldvtool.io.results import read_twist_table

    runner = CliRunner()
    rec, truth, poses = tmp_path / "rec.h5", tmp_path / "truth.csv", tmp_path / "mocap.tum"
    args = ["simulate", "recording", "-o", str(rec), "--truth", str(truth), "--pattern"]
    args += ["random", "--duration", "3", "--tracker-poses", str(poses), "--json"]
    res = runner.invoke(app, [*args, "--tracker", "noise_mm=0,noise_deg=0,offset_s=0.02"])
    assert res.exit_code == 0, res.output
    info = json.loads(res.stdout)["tracker"]
    T_R_W = np.eye(4)
    T_R_W[:3, :3] = info["T_R_W_rotation_matrix"]
    T_R_W[:3, 3] = info["T_R_W_translation_mm"]
    assert info["offset_s"] == 0.02
    ref = reference_twists(read_pose_trajectory(poses))
    # the truth (at the rig's origin c, on the LDV's clock) in W, at the tracker's times
    series, _ = read_twist_table(truth)
    t = ref.t_s[ref.ok] + 0.02
    inside = (t > series.t_s[0]) & (t < series.t_s[-1])
    X_R = np.column_stack([np.interp(t[inside], series.t_s, series.twist[:, d]) for d in range(6)])
    X_R = shift_twist(X_R, series.origin_mm, np.zeros(3))
    T_W_R = invert(T_R_W)
    w = X_R[:, :3] @ T_W_R[:3, :3].T
    v = X_R[:, 3:] @ T_W_R[:3, :3].T + np.cross(T_W_R[:3, 3], w)
    err = ref.twist_W[ref.ok][inside] - np.hstack([w, v])
    rel = np.sqrt(np.mean(err**2, axis=0)) / np.sqrt(np.mean(np.hstack([w, v]) ** 2, axis=0))
    assert rel.max() < 0.02, rel
    again = runner.invoke(app, args)
    assert again.exit_code == 1 and "exists; give --force" in again.stderr


# -- replay and refine --reference with a tracker's poses ------------------------------------
def _cli(args: list[str]):
    from typer.testing import CliRunner

    from ldvtool.cli.main import app

    return CliRunner().invoke(app, [str(a) for a in args])


@pytest.fixture(scope="module")
def tracked_recording(tmp_path_factory):
    """A recording of a lively motion with the true beams, and a tracker's poses of it in the
    default frame and clock (SimulatedTracker())."""
    from ldvtool.io.examples import example_rig_path

    folder = tmp_path_factory.mktemp("tracked")
    rec, poses = folder / "rec.h5", folder / "mocap.tum"
    args = ["simulate", "recording", "-o", rec, "--pattern", "random", "--duration", "8"]
    res = _cli([*args, "--noise", "0.5", "--tracker-poses", poses, "-q"])
    assert res.exit_code == 0, res.output
    return rec, poses, example_rig_path()


def test_replay_aligns_a_pose_reference_to_the_rig(tracked_recording) -> None:
    import json

    rec, poses, rig = tracked_recording
    res = _cli(["replay", rec, "-c", rig, "--reference", poses, "--json"])
    assert res.exit_code == 0, res.output
    assert "mocap.tum: tum poses, 19" in res.stderr  # the frames, at 240 Hz
    ref = json.loads(res.stdout)["reference"]
    truth = SimulatedTracker()
    assert ref["offset_s"] == pytest.approx(truth.offset_s, abs=5e-4)
    assert ref["frame"]["given"] is False
    R = np.asarray(ref["frame"]["rotation_matrix"])
    dR = so3_log(R.T @ truth.T_R_W()[:3, :3])
    assert math.degrees(np.linalg.norm(dR)) < 0.05
    np.testing.assert_allclose(ref["frame"]["translation_mm"], truth.T_R_W()[:3, 3], atol=1.0)


def test_reference_option_errors(tracked_recording, tmp_path: Path) -> None:
    import json

    from ldvtool.io.reference_frame import reference_frame_document

    rec, poses, rig = tracked_recording
    truth_table = tmp_path / "twist.csv"
    truth_table.write_text(
        "t_s,wx_rad_s,wy_rad_s,wz_rad_s,vx_mm_s,vy_mm_s,vz_mm_s\n0,0,0,0,0,0,0\n1,0,0,0,0,0,0\n"
    )
    out = tmp_path / "tw.csv"
    far = tmp_path / "far.tum"
    traj = read_pose_trajectory(poses)
    write_pose(far, traj.t_s - 100.0, traj.T_W_M)
    frame = tmp_path / "frame.json"
    frame.write_text(json.dumps(reference_frame_document(SimulatedTracker().T_R_W())))
    cases = [
        (["--reference-topic", "/x"], "error: --reference-topic needs --reference"),
        (["--reference-frame", frame], "error: --reference-frame needs --reference"),
        (["--reference", truth_table, "--reference-frame", frame],
         "--reference-frame needs a tracker's poses"),
        (["--reference", truth_table, "--reference-topic", "/x"],
         "--reference-topic needs a pose reference; "),
        (["--reference", poses, "--reference-columns", "t=a,xyz=b:c:d,unit=m"],
         "give one of qxyzw=, qwxyz= or rotvec="),
        (["--reference", poses, "--reference-format", "motive"], "not a Motive CSV export"),
        (["--reference", far], "does not overlap the recording in time"),
    ]  # fmt: skip
    for extra, message in cases:
        res = _cli(["replay", rec, "-c", rig, "-o", out, *extra])
        assert res.exit_code == 1, res.output
        errors = [ln for ln in res.stderr.splitlines() if ln.startswith("error:")]
        assert len(errors) == 1 and message in errors[0], res.stderr
        assert not out.exists()
    res = _cli(["refine", "-c", rig, "--recording", rec, "--reference", far, "--dry-run"])
    assert res.exit_code == 1 and "does not overlap the recording" in res.stderr, res.output


def test_replay_with_the_known_frame_estimates_only_the_offset(
    tracked_recording, tmp_path: Path
) -> None:
    import json

    from ldvtool.io.reference_frame import reference_frame_document

    rec, poses, rig = tracked_recording
    truth = SimulatedTracker()
    frame = tmp_path / "frame.json"
    frame.write_text(json.dumps(reference_frame_document(truth.T_R_W())))
    args = ["replay", rec, "-c", rig, "--reference", poses, "--reference-frame", frame]
    res = _cli([*args, "--json"])
    assert res.exit_code == 0, res.output
    ref = json.loads(res.stdout)["reference"]
    assert ref["frame"]["given"] is True
    assert ref["offset_s"] == pytest.approx(truth.offset_s, abs=5e-4)
    np.testing.assert_allclose(ref["frame"]["translation_mm"], truth.T_R_W()[:3, 3], atol=1e-9)


def test_a_bags_stamps_count_from_the_recordings_start(tmp_path: Path) -> None:
    from ldvtool.cli.common import Output
    from ldvtool.cli.reference_options import read_reference_option, reference_how
    from ldvtool.io.provenance import format_utc_ns

    _, _, traj = tracker_case(11)
    traj = PoseTrajectory(traj.t_s[:300] - traj.t_s[0] + 0.5, traj.T_W_M[:300])
    bag = tmp_path / "mocap"
    write_pose_bag(bag, traj)
    how = reference_how(bag, "auto", "/tf:board", None)
    ref, meta, poses = read_reference_option(
        Output(quiet=True), bag, how, {"start_utc": format_utc_ns(START_NS)}
    )
    assert poses["reference_poses"]["frames"] == 300
    np.testing.assert_allclose(ref.series.t_s, traj.t_s, atol=1e-9)
    assert meta["format"] == "rosbag" and meta["window_s"] == pytest.approx(0.2)
    # without a start, the stamps stay the bag's (ns since 1970)
    ref, _, _ = read_reference_option(Output(quiet=True), bag, how, {})
    assert ref.series.t_s[0] == pytest.approx(START_NS * 1e-9 + 0.5, abs=1e-6)


def test_the_format_option_offers_the_formats_the_readers_know() -> None:
    from typing import get_args

    from ldvtool.cli.reference_options import ReferenceFormat
    from ldvtool.io.poses import REFERENCE_FORMATS

    assert get_args(ReferenceFormat) == REFERENCE_FORMATS
