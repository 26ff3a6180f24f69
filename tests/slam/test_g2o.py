"""slam.g2o: reading against gtsam.readG2o (the oracle), malformed files, and write/read round trips."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from slam import g2o
from slam.errors import DatasetError
from slam.graph import PoseGraph, key
from slam.noise import pose3_noise, robust

ROOT = Path(__file__).resolve().parents[2]
DATA = (ROOT.parent / "shared" / "data").resolve()
SESYNC = DATA / "sesync_pose_graph_benchmarks"
TOY = DATA / "gtsam_example_data" / "pose_graphs"
TOL = 1e-12  # metres, radians, information units: "the same numbers"

needs_data = pytest.mark.skipif(not SESYNC.is_dir() or not TOY.is_dir(), reason=f"pose-graph data not found in {DATA}")


def _same_as_gtsam(pg: PoseGraph, path: Path) -> None:
    """Values, factor measurements, noise and the total error all equal gtsam.readG2o's, re-keyed to X(i)."""
    graph, values = gtsam.readG2o(str(path), pg.is3d)
    assert pg.n_keyframes == values.size()
    assert len(pg) == graph.size()
    for i in values.keys():
        if pg.is3d:
            assert pg.initial.atPose3(key(i)).equals(values.atPose3(i), TOL)
        else:
            assert pg.initial.atPose2(key(i)).equals(values.atPose2(i), TOL)
    for n in range(graph.size()):
        ours, theirs = pg.graph.at(n), graph.at(n)
        assert list(ours.keys()) == [key(k) for k in theirs.keys()]
        assert ours.measured().equals(theirs.measured(), TOL)
        np.testing.assert_allclose(ours.noiseModel().R(), theirs.noiseModel().R(), atol=TOL)
    rekeyed = gtsam.Values()
    for i in values.keys():
        rekeyed.insert(key(i), values.atPose3(i) if pg.is3d else values.atPose2(i))
    assert pg.graph.error(rekeyed) == pytest.approx(graph.error(values), rel=1e-12)


# --- reading ---------------------------------------------------------------------------------------------
@needs_data
def test_tiny_grid_3d():
    pg = g2o.read_g2o(SESYNC / "tinyGrid3D.g2o")
    assert pg.is3d
    assert pg.n_keyframes == 9 and len(pg) == 11
    assert pg.source_counts() == {"odometry": 8, "loop": 3}
    np.testing.assert_array_equal(pg.stamps_array(), np.arange(9, dtype=float))
    assert pg.poses(pg.initial).shape == (9, 4, 4)
    _same_as_gtsam(pg, SESYNC / "tinyGrid3D.g2o")


@needs_data
def test_small_grid_3d():
    pg = g2o.read_g2o(SESYNC / "smallGrid3D.g2o")
    assert pg.is3d and pg.n_keyframes == 125 and len(pg) == 297
    # Every factor's base noise is its own Gaussian model (chi-square reports need it).
    assert all(f.base_noise is not None for f in pg.factors)
    _same_as_gtsam(pg, SESYNC / "smallGrid3D.g2o")


@needs_data
@pytest.mark.parametrize(
    ("name", "is3d", "n_vertices", "n_edges"),
    [
        ("noisyToyGraph.txt", False, 4, 5),
        ("pose2example.txt", False, 11, 12),
        ("pose3example.txt", True, 5, 6),
        ("pose3example-offdiagonal.txt", True, 2, 1),
        ("toyExample.g2o", True, 5, 6),
        ("Klaus3.g2o", True, 3, 3),
    ],
)
def test_gtsam_toy_files(name, is3d, n_vertices, n_edges):
    pg = g2o.read_g2o(TOY / name)
    assert pg.is3d == is3d
    assert (pg.n_keyframes, len(pg)) == (n_vertices, n_edges)
    _same_as_gtsam(pg, TOY / name)


@needs_data
def test_2d_graph_holds_pose2():
    pg = g2o.read_g2o(SESYNC / "MIT.g2o")
    assert not pg.is3d
    assert isinstance(pg.graph.at(0), gtsam.BetweenFactorPose2)
    T = pg.poses(pg.initial)
    assert T.shape == (808, 4, 4)
    np.testing.assert_allclose(T[:, 2, 3], 0.0)
    assert set(pg.sources()) == {"odometry", "loop"}


@needs_data
def test_landmark_records_rejected():
    with pytest.raises(DatasetError, match=r"example_with_vertices\.g2o line 9: unknown g2o record 'VERTEX_TRACKXYZ'"):
        g2o.read_g2o(TOY / "example_with_vertices.g2o")


@needs_data
def test_edges_only_2d_composed_by_gtsam():
    pg = g2o.read_g2o(SESYNC / "CSAIL.g2o")  # SE-Sync's CSAIL has EDGE_SE2 lines only
    assert pg.n_keyframes == 1045
    assert all(pg.initial.exists(key(i)) for i in pg.keyframe_indices())
    assert pg.initial.atPose2(key(0)).equals(gtsam.Pose2(), TOL)


@needs_data
def test_edges_only_3d_composed_here(tmp_path):
    edges = [ln for ln in (SESYNC / "tinyGrid3D.g2o").read_text().splitlines() if ln.startswith("EDGE")]
    path = tmp_path / "edges.g2o"
    path.write_text("\n".join(edges) + "\n")
    pg = g2o.read_g2o(path)
    assert pg.n_keyframes == 9
    assert pg.initial.atPose3(key(0)).equals(gtsam.Pose3(), TOL)
    # Along the first edge 0 -> 1 the composed pose is the measurement itself.
    assert pg.initial.atPose3(key(1)).equals(pg.graph.at(0).measured(), TOL)


def test_consecutive_ids_are_odometry_with_sparse_ids(tmp_path):
    path = tmp_path / "sparse.g2o"
    info = "1 0 0 1 0 1"
    path.write_text(
        f"VERTEX_SE2 5 0 0 0\nVERTEX_SE2 7 1 0 0\nVERTEX_SE2 9 2 0 0\n"
        f"EDGE_SE2 5 7 1 0 0 {info}\nEDGE_SE2 7 9 1 0 0 {info}\nEDGE_SE2 9 5 -2 0 0 {info}\n"
    )
    pg = g2o.read_g2o(path)
    assert pg.keyframe_indices() == [5, 7, 9]
    assert [f.source for f in pg.factors] == ["odometry", "odometry", "loop"]
    assert pg.stamps == {5: 5.0, 7: 7.0, 9: 9.0}


# --- malformed files ----------------------------------------------------------------------------------------
_E2 = "EDGE_SE2 0 1 1 0 0 1 0 0 1 0 1"
_V2 = "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 1 1 0 0"
_INFO6 = " ".join(["1 0 0 0 0 0", "1 0 0 0 0", "1 0 0 0", "1 0 0", "1 0", "1"])
_V3 = "VERTEX_SE3:QUAT 0 0 0 0 0 0 0 1\nVERTEX_SE3:QUAT 1 1 0 0 0 0 0 1"


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (f"{_V2}\nFOO 1 2\n", r"line 3: unknown g2o record 'FOO'"),
        (f"{_V2}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0\n", r"line 3: EDGE_SE2 needs 11 fields .*got 10"),
        (f"{_V2}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 1 7\n", r"line 3: EDGE_SE2 needs 11 fields .*got 12"),
        ("VERTEX_SE2 0 0 0\n", r"line 1: VERTEX_SE2 needs 4 fields"),
        (f"{_V2}\nEDGE_SE2 0 1 1 abc 0 1 0 0 1 0 1\n", r"line 3 field dy: expected a number, got 'abc'"),
        (f"{_V2}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 x\n", r"line 3 field I33: expected a number, got 'x'"),
        (f"{_V2}\nEDGE_SE2 0 1.5 1 0 0 1 0 0 1 0 1\n", r"line 3 field j: expected an integer id in 0\.\.\d+, got '1\.5'"),
        ("VERTEX_SE2 -1 0 0 0\n", r"line 1 field id: expected an integer id in 0\.\.\d+, got '-1'"),
        ("VERTEX_SE2 99999999999999999999 0 0 0\n", r"line 1 field id: expected an integer id"),
        ("VERTEX_SE2 72057594037927936 0 0 0\n", r"line 1 field id: expected an integer id"),
        (f"{_V2}\nEDGE_SE2 0 1 nan 0 0 1 0 0 1 0 1\n", r"line 3 field dx: value is not finite"),
        (f"{_V2}\nEDGE_SE2 0 1 1 0 0 1 0 0 1 0 -1\n", r"line 3: edge information matrix is not positive definite"),
        (f"{_V2}\n{_E2}\nVERTEX_SE2 1 2 0 0\n", r"line 4: vertex 1 defined again \(first on line 2\)"),
        (f"{_V2}\nEDGE_SE2 1 1 1 0 0 1 0 0 1 0 1\n", r"line 3: edge from vertex 1 to itself"),
        (f"{_V2}\nEDGE_SE2 0 2 1 0 0 1 0 0 1 0 1\n", r"line 3: edge refers to vertex 2, which has no VERTEX line"),
        (f"{_V2}\n{_V3}\n", r"line 3: 3D record in a 2D file"),
        (f"{_V3}\n{_V2}\n", r"line 3: 2D record in a 3D file"),
        ("VERTEX_SE3:QUAT 0 0 0 0 0 0 0 0\n", r"line 1: VERTEX_SE3:QUAT quaternion .* is \(nearly\) zero"),
        (f"{_V3}\nEDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {_INFO6} 5\n", r"line 3: EDGE_SE3:QUAT needs 30 fields"),
        (f"{_V3}\nEDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {_INFO6.replace('1', '-1', 1)}\n", r"line 3: edge information"),
        ("# only a comment\n\n", r"no g2o records"),
    ],
)
def test_malformed_file_names_file_and_line(tmp_path, text, message):
    path = tmp_path / "bad.g2o"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message) as err:
        g2o.read_g2o(path)
    assert str(err.value).startswith(str(path))


def test_scan_detects_dimension_and_skips_comments():
    scan = g2o.scan_g2o(f"# header\n\n{_V3}\nEDGE_SE3:QUAT 0 1 1 0 0 0 0 0 1 {_INFO6}\n", "mem.g2o")
    assert scan.is3d
    np.testing.assert_array_equal(scan.vertex_ids, [0, 1])
    np.testing.assert_array_equal(scan.edge_ids, [[0, 1]])
    np.testing.assert_array_equal(scan.edge_lines, [5])
    assert not g2o.scan_g2o(f"{_V2}\n{_E2}\n").is3d


def test_missing_file(tmp_path):
    with pytest.raises(DatasetError, match=r"nope\.g2o: cannot read g2o file"):
        g2o.read_g2o(tmp_path / "nope.g2o")


# --- writing -----------------------------------------------------------------------------------------------
def _assert_same_graph(a: PoseGraph, b: PoseGraph, tol: float = 1e-12) -> None:
    assert a.is3d == b.is3d
    assert a.keyframe_indices() == b.keyframe_indices()
    for i in a.keyframe_indices():
        pa = a.initial.atPose3(key(i)) if a.is3d else a.initial.atPose2(key(i))
        pb = b.initial.atPose3(key(i)) if b.is3d else b.initial.atPose2(key(i))
        assert pa.equals(pb, tol)
    between = gtsam.BetweenFactorPose3 if a.is3d else gtsam.BetweenFactorPose2
    fa = [n for n in range(len(a)) if isinstance(a.graph.at(n), between)]
    assert len(fa) == len(b)
    for n, m in zip(fa, range(len(b)), strict=True):
        x, y = a.graph.at(n), b.graph.at(m)
        assert list(x.keys()) == list(y.keys())
        assert x.measured().equals(y.measured(), tol)
        Ra = (a.factors[n].base_noise or x.noiseModel()).R()
        np.testing.assert_allclose(Ra.T @ Ra, y.noiseModel().R().T @ y.noiseModel().R(), rtol=1e-12, atol=1e-9)
    assert [f.source for f in b.factors] == [a.factors[n].source for n in fa]


@needs_data
@pytest.mark.parametrize(
    "path",
    [SESYNC / "smallGrid3D.g2o", TOY / "pose3example-offdiagonal.txt", SESYNC / "intel.g2o", TOY / "pose2example.txt"],
    ids=lambda p: p.name,
)
def test_round_trip(tmp_path, path):
    pg = g2o.read_g2o(path)
    out = tmp_path / "out.g2o"
    summary = g2o.write_g2o(pg, pg.initial, out)
    assert (summary.n_vertices, summary.n_edges, summary.skipped) == (pg.n_keyframes, len(pg), {})
    back = g2o.read_g2o(out)
    _assert_same_graph(pg, back)
    # The written file reads the same in gtsam itself (conventions: [t R] information order, quat_xyzw).
    g_ours, _ = gtsam.readG2o(str(out), pg.is3d)
    g_orig, _ = gtsam.readG2o(str(path), pg.is3d)
    for n in range(g_orig.size()):
        np.testing.assert_allclose(g_ours.at(n).noiseModel().R(), g_orig.at(n).noiseModel().R(), atol=1e-9)
    assert list(tmp_path.iterdir()) == [out]  # no temporary file left behind


def test_write_uses_keyframe_indices_and_skips_non_edges(tmp_path):
    pg = PoseGraph()
    rng = np.random.default_rng(3)
    for i in range(4):
        pg.add_keyframe(i, float(i), np.eye(4))
    noise = pose3_noise(rot_rad=0.01, trans_m=0.05)
    T = np.eye(4)
    T[:3, 3] = [1.0, 0.0, 0.0]
    for i in range(3):
        pg.add_between(i, i + 1, T, noise, "vo_front")
    pg.add_between(3, 0, T, robust(noise, "huber", 1.345), "loop")
    pg.add_prior(0, np.eye(4), noise)
    pg.add(gtsam.GPSFactor(key(2), rng.normal(size=3), gtsam.noiseModel.Isotropic.Sigma(3, 0.1)), "gnss")
    values = gtsam.Values(pg.initial)
    out = tmp_path / "sub" / "graph.g2o"
    summary = g2o.write_g2o(pg, values, out)
    assert summary == g2o.G2oWriteSummary(n_vertices=4, n_edges=4, skipped={"prior": 1, "gnss": 1})
    lines = out.read_text().splitlines()
    assert [ln.split()[:2] for ln in lines[:4]] == [["VERTEX_SE3:QUAT", str(i)] for i in range(4)]
    assert lines[-1].split()[:3] == ["EDGE_SE3:QUAT", "3", "0"]
    back = g2o.read_g2o(out)
    # The robust loop closure was written with its Gaussian base.
    np.testing.assert_allclose(back.graph.at(3).noiseModel().sigmas(), noise.sigmas(), rtol=1e-12)


def test_write_2d_values(tmp_path):
    text = f"{_V2}\n{_E2}\n"
    src = tmp_path / "in.g2o"
    src.write_text(text)
    pg = g2o.read_g2o(src)
    moved = gtsam.Values()
    moved.insert(key(0), gtsam.Pose2(0.1, 0.2, 0.3))
    moved.insert(key(1), gtsam.Pose2(1.1, -0.2, -3.0))
    g2o.write_g2o(pg, moved, tmp_path / "out.g2o")
    back = g2o.read_g2o(tmp_path / "out.g2o")
    assert back.initial.atPose2(key(1)).equals(gtsam.Pose2(1.1, -0.2, -3.0), TOL)
