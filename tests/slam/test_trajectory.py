"""slam.trajectory: TUM / KITTI / EuRoC round trips, format guessing, malformed rows, interpolation."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from slam import se3
from slam.errors import DatasetError
from slam.trajectory import Trajectory, guess_format

DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"
EVO = DATA / "evo_test_trajectories"


def _traj(n: int = 20, t0: float = 1305031098.0, seed: int = 0) -> Trajectory:
    """A random-walk trajectory with general 3D rotations, 10 Hz stamps starting at ``t0`` (s)."""
    rng = np.random.default_rng(seed)
    R = Rotation.random(n, random_state=rng).as_matrix()
    t = np.cumsum(rng.normal(0.0, 0.5, (n, 3)), axis=0)
    poses = np.stack([se3.make_T(R[k], t[k]) for k in range(n)])
    return Trajectory(t0 + 0.1 * np.arange(n, dtype=np.float64), poses)


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


# --- round trips ---------------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", ["tum", "kitti", "euroc"])
def test_write_read_round_trip(tmp_path: Path, fmt: str) -> None:
    # Realistic epoch stamps (~1.3e9 s); EuRoC stores integer ns, float64 holds them to ~0.3 us.
    traj = _traj()
    path = tmp_path / f"traj.{fmt}"
    traj.write(path, fmt)  # type: ignore[arg-type]
    assert guess_format(path.read_text()) == fmt
    back = Trajectory.read(path)  # format recognized from the content
    assert len(back) == len(traj)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)  # 9 decimals -> 1e-9 m / quat entries
    if fmt == "kitti":
        np.testing.assert_array_equal(back.stamps, np.arange(len(traj)))  # KITTI carries no stamps
    else:
        np.testing.assert_allclose(back.stamps, traj.stamps, atol=1e-6)  # s


def test_euroc_round_trip_with_small_stamps(tmp_path: Path) -> None:
    traj = _traj(t0=0.0)
    path = tmp_path / "traj.csv"
    traj.write(path, "euroc")
    back = Trajectory.read(path)
    np.testing.assert_allclose(back.stamps, traj.stamps, atol=1e-6)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)


def test_euroc_explicit_format_reads_small_ns_stamps(tmp_path: Path) -> None:
    traj = _traj(t0=0.0)
    path = tmp_path / "traj.csv"
    traj.write(path, "euroc")
    back = Trajectory.read(path, "euroc")
    np.testing.assert_allclose(back.stamps, traj.stamps, atol=1e-9)
    np.testing.assert_allclose(back.poses, traj.poses, atol=1e-8)


def test_write_rejects_unknown_format(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="tum|kitti|euroc"):
        _traj().write(tmp_path / "x.txt", "ply")  # type: ignore[arg-type]


# --- format guessing ------------------------------------------------------------------------------


def test_guess_comma_separated_tum(tmp_path: Path) -> None:
    text = "# timestamp,tx,ty,tz,qx,qy,qz,qw\n1.0,1,2,3,0,0,0,1\n2.0, 4, 5, 6, 0, 0, 0.7071067811865476, 0.7071067811865476\n"
    p = _write(tmp_path, "a.txt", text)
    assert guess_format(text) == "tum"
    traj = Trajectory.read(p)
    np.testing.assert_array_equal(traj.stamps, [1.0, 2.0])
    np.testing.assert_allclose(traj.positions, [[1, 2, 3], [4, 5, 6]], atol=0)
    np.testing.assert_allclose(traj.poses[1, :3, :3], se3.rpy_to_R(0, 0, np.pi / 2), atol=1e-12)


def test_guess_euroc_ns_stamps_w_first_and_extra_columns(tmp_path: Path) -> None:
    # EuRoC ground truth: ns stamp, p xyz, q wxyz, then velocity and biases (17 columns).
    q_wxyz = [np.sqrt(0.5), 0.0, 0.0, np.sqrt(0.5)]  # 90 deg about z
    rows = [
        [1403636579763555584, 4.68, -1.78, 0.79, *q_wxyz, *([0.0] * 9)],
        [1403636579768555520, 4.69, -1.77, 0.80, 1.0, 0.0, 0.0, 0.0, *([0.0] * 9)],
    ]
    text = "#timestamp,p_x,p_y,p_z,q_w,q_x,q_y,q_z,v...\n" + "".join(",".join(str(v) for v in r) + "\n" for r in rows)
    p = _write(tmp_path, "data.csv", text)
    assert guess_format(text) == "euroc"
    traj = Trajectory.read(p)
    np.testing.assert_allclose(traj.stamps, [1403636579.763555584, 1403636579.768555520], atol=1e-6)
    np.testing.assert_allclose(traj.positions[0], [4.68, -1.78, 0.79], atol=0)
    np.testing.assert_allclose(traj.poses[0, :3, :3], se3.rpy_to_R(0, 0, np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(traj.poses[1, :3, :3], np.eye(3), atol=0)


def test_guess_kitti_and_skips_comments_and_blank_lines() -> None:
    row = " ".join(["1", "0", "0", "0", "0", "1", "0", "0", "0", "0", "1", "0"])
    assert guess_format(f"% comment\n\n# other\n{row}\n") == "kitti"
    assert guess_format("\n0 0 0 0 0 0 0 1\n") == "tum"


def test_guess_format_errors(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match=r"f\.txt line 2: cannot recognize .* got '1 2 3'"):
        guess_format("# header\n1 2 3\n", "f.txt")
    with pytest.raises(DatasetError, match="holds no poses"):
        guess_format("# only a comment\n", "f.txt")
    with pytest.raises(DatasetError, match="no such trajectory file"):
        Trajectory.read(tmp_path / "missing.txt")


# --- malformed rows -----------------------------------------------------------------------------------

_GOOD = "0.0 0 0 0 0 0 0 1\n"


@pytest.mark.parametrize(
    ("text", "fmt", "fragment"),
    [
        (_GOOD + "0.1 0 abc 0 0 0 0 1\n", None, "line 2 field ty: expected a number, got 'abc'"),
        (_GOOD + "0.1 0 0 nan 0 0 0 1\n", None, "line 2 field tz: value is not finite"),
        ("# h\n" + _GOOD + "0.1 0 0 0 0 0 1\n", None, "line 3: TUM expects 8 columns"),
        (_GOOD + "0.1 0 0 0 0 0 0 2\n", None, "line 2 field qx..qw: quaternion is not unit (norm 2.0000)"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1\n", None, "line 2: KITTI expects 12 columns"),
        ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 x 0\n", None, "line 2 field r22: expected a number"),
        ("1000000000000000,0,0,0,1,0,0,0\n2000000000000000,0,0,0,1,0,0\n", None, "line 2: EuRoC expects >= 8"),
        ("1000000000000000,0,0,0,1,0,0,0\n2000000000000000,0,0,0,1,0,y,0\n", None, "line 2 field q_y: expected"),
    ],
    ids=["non-numeric", "nan", "tum-columns", "non-unit-quat", "kitti-columns", "kitti-non-numeric",
         "euroc-columns", "euroc-non-numeric"],
)
def test_malformed_rows_name_file_line_and_field(tmp_path: Path, text: str, fmt: str | None, fragment: str) -> None:
    p = _write(tmp_path, "bad.txt", text)
    with pytest.raises(DatasetError) as e:
        Trajectory.read(p, fmt)  # type: ignore[arg-type]
    msg = str(e.value)
    assert msg.startswith(str(p)), msg
    assert fragment in msg, msg


def test_non_increasing_stamps_raise(tmp_path: Path) -> None:
    p = _write(tmp_path, "bad.txt", _GOOD + "1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError, match=r"bad\.txt line 3 field timestamp: stamps must be strictly increasing"):
        Trajectory.read(p)


def test_non_increasing_stamps_name_line_and_field(tmp_path: Path) -> None:
    p = _write(tmp_path, "bad.txt", "# header\n" + _GOOD + "1.0 0 0 0 0 0 0 1\n1.0 0 0 0 0 0 0 1\n")
    with pytest.raises(DatasetError) as e:
        Trajectory.read(p)
    msg = str(e.value)
    assert "line 4 field timestamp" in msg and "np.float64" not in msg, msg


def test_trajectory_constructor_checks_shapes() -> None:
    with pytest.raises(DatasetError, match=r"poses must be \(N,4,4\)"):
        Trajectory(np.zeros(2), np.zeros((2, 3, 4)))
    with pytest.raises(DatasetError, match="2 stamps but 3 poses"):
        Trajectory(np.zeros(2), np.tile(np.eye(4), (3, 1, 1)))
    with pytest.raises(TypeError):
        _traj()[0]  # type: ignore[index]


# --- interpolation and lengths ---------------------------------------------------------------------


def test_interpolate_at_keyframe_stamps_returns_the_poses() -> None:
    traj = _traj()
    out = traj.interpolate(traj.stamps)
    np.testing.assert_allclose(out.poses, traj.poses, atol=1e-9)
    np.testing.assert_array_equal(out.stamps, traj.stamps)


def test_interpolate_midpoint_is_slerp_and_linear_translation() -> None:
    # t0 = 0: at epoch stamps (~1e9 s) the float64 midpoint itself is off by ~1e-7 s.
    traj = _traj(t0=0.0)
    mids = 0.5 * (traj.stamps[:-1] + traj.stamps[1:])
    out = traj.interpolate(mids)
    for k in range(len(mids)):
        np.testing.assert_allclose(out.poses[k], se3.interpolate(traj.poses[k], traj.poses[k + 1], 0.5), atol=1e-9)


def test_interpolate_out_of_range_raises_unless_extrapolate() -> None:
    traj = _traj(t0=0.0)
    with pytest.raises(DatasetError, match="outside trajectory"):
        traj.interpolate([-0.5])
    with pytest.raises(DatasetError, match="outside trajectory"):
        traj.interpolate([0.5, traj.stamps[-1] + 0.01])
    out = traj.interpolate([-0.5, traj.stamps[-1] + 5.0], extrapolate=True)
    np.testing.assert_allclose(out.poses[0], traj.poses[0], atol=1e-12)  # clamped (held), not extrapolated
    np.testing.assert_allclose(out.poses[1], traj.poses[-1], atol=1e-12)
    np.testing.assert_array_equal(out.stamps, [-0.5, traj.stamps[-1] + 5.0])


def test_path_length_of_a_square() -> None:
    corners = np.array([[0, 0, 0], [2, 0, 0], [2, 2, 0], [0, 2, 0], [0, 0, 0]], dtype=float)
    poses = np.stack([se3.make_T(t=c) for c in corners])
    traj = Trajectory(np.arange(5.0), poses)
    assert traj.path_length() == pytest.approx(8.0, abs=1e-12)  # m
    np.testing.assert_allclose(traj.distances(), [0, 2, 4, 6, 8], atol=1e-12)
    assert traj.duration == 4.0
    assert traj[:1].path_length() == 0.0


def test_transform_left_multiplies() -> None:
    traj = _traj()
    T = se3.make_T(se3.rpy_to_R(0.1, 0.2, 0.3), [1, 2, 3])
    out = traj.transform(T)
    np.testing.assert_allclose(out.poses[4], T @ traj.poses[4], atol=1e-12)
    assert out.path_length() == pytest.approx(traj.path_length(), abs=1e-9)  # rigid: lengths kept


# --- real files ---------------------------------------------------------------------------------------


@pytest.mark.skipif(not (EVO / "freiburg1_xyz-groundtruth.txt").is_file(), reason=f"evo test data not in {EVO}")
def test_real_tum_groundtruth_loads() -> None:
    traj = Trajectory.read(EVO / "freiburg1_xyz-groundtruth.txt")
    assert len(traj) == 3000
    assert traj.stamps[0] == pytest.approx(1305031098.6659, abs=1e-6)
    np.testing.assert_allclose(traj.positions[0], [1.3563, 0.6305, 1.6380], atol=1e-12)


@pytest.mark.skipif(not (EVO / "KITTI_00_gt.txt").is_file(), reason=f"evo test data not in {EVO}")
def test_real_kitti_groundtruth_loads() -> None:
    traj = Trajectory.read(EVO / "KITTI_00_gt.txt")
    assert len(traj) == 4541
    np.testing.assert_allclose(traj.poses[0], np.eye(4), atol=1e-6)
    # KITTI 00 is ~3.7 km long.
    assert 3500.0 < traj.path_length() < 3900.0
