"""slam.initialization: given / odometry / chordal / LAGO on synthetic graphs and GTSAM's own data."""

from __future__ import annotations

from pathlib import Path

import gtsam
import numpy as np
import pytest

from slam import g2o, se3
from slam.errors import ConfigError
from slam.graph import PoseGraph, key
from slam.initialization import INIT_METHODS, initialize
from slam.noise import pose3_noise

ROOT = Path(__file__).resolve().parents[2]
DATA = (ROOT.parent / "shared" / "data").resolve()
SESYNC = DATA / "sesync_pose_graph_benchmarks"
TOY = DATA / "gtsam_example_data" / "pose_graphs"

needs_data = pytest.mark.skipif(not SESYNC.is_dir() or not TOY.is_dir(), reason=f"pose-graph data not found in {DATA}")

PRIOR_2D = gtsam.noiseModel.Diagonal.Sigmas(np.array([1e-3, 1e-3, 1e-4]))  # Pose2 order [x y theta]


def _with_prior(pg: PoseGraph) -> PoseGraph:
    """The gauge prior of GTSAM's g2o examples on keyframe 0, at the identity."""
    if pg.is3d:
        pg.add_prior(0, np.eye(4), pose3_noise(rot_rad=1e-3, trans_m=1e-2))
    else:
        pg.add(gtsam.PriorFactorPose2(key(0), gtsam.Pose2(), PRIOR_2D), "prior", base_noise=PRIOR_2D)
    return pg


def _lm(pg: PoseGraph, values: gtsam.Values) -> float:
    return float(pg.graph.error(gtsam.LevenbergMarquardtOptimizer(pg.graph, values).optimize()))


def _synthetic_3d(n: int = 40, seed: int = 0, rot_sigma: float = 0.02, trans_sigma: float = 0.05,
                  init_rot_sigma: float = 0.6) -> tuple[PoseGraph, np.ndarray]:
    """A helix with loop closures every 10 keyframes; measurements noisy, given poses badly rotated."""
    rng = np.random.default_rng(seed)
    T_gt = []
    for i in range(n):
        a = 2.0 * np.pi * i / 10.0
        T_gt.append(se3.make_T(se3.rpy_to_R(0.0, 0.0, a + np.pi / 2), [3 * np.cos(a), 3 * np.sin(a), 0.1 * i]))
    noise = pose3_noise(rot_rad=rot_sigma, trans_m=trans_sigma)
    pg = PoseGraph()
    for i, T in enumerate(T_gt):
        T_init = T @ se3.exp_se3(np.r_[rng.normal(0, init_rot_sigma, 3), rng.normal(0, 0.5, 3)])
        pg.add_keyframe(i, float(i), T_init)
    pairs = [(i, i + 1, "vo_front") for i in range(n - 1)] + [(i, i + 10, "loop") for i in range(n - 10)]
    for i, j, src in pairs:
        z = se3.inv(T_gt[i]) @ T_gt[j] @ se3.exp_se3(np.r_[rng.normal(0, rot_sigma, 3), rng.normal(0, trans_sigma, 3)])
        pg.add_between(i, j, z, noise, src)
    pg.add_prior(0, T_gt[0], pose3_noise(rot_rad=1e-3, trans_m=1e-3))
    return pg, np.stack(T_gt)


def _rot_err(pg: PoseGraph, values: gtsam.Values, T_gt: np.ndarray) -> float:
    """Mean rotation error (rad) of ``values`` against ground truth."""
    T = pg.poses(values)
    return float(np.mean(se3.rot_angle(np.einsum("nji,njk->nik", T[:, :3, :3], T_gt[:, :3, :3]))))


# --- every method ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("method", ["given", "odometry", "chordal"])
def test_3d_methods_give_valid_values(method):
    pg, _ = _synthetic_3d()
    v = initialize(pg, method)
    assert all(v.exists(key(i)) for i in pg.keyframe_indices())
    T = pg.poses(v)
    assert np.all(np.isfinite(T))
    se3.check_transforms(T)
    assert np.isfinite(pg.graph.error(v))


@needs_data
@pytest.mark.parametrize("method", ["given", "odometry", "lago"])
def test_2d_methods_give_valid_values(method):
    pg = _with_prior(g2o.read_g2o(SESYNC / "MIT.g2o"))
    v = initialize(pg, method)
    assert v.size() == pg.n_keyframes
    assert np.all(np.isfinite(pg.poses(v)))


def test_given_is_a_copy():
    pg, _ = _synthetic_3d(n=12)
    v = initialize(pg, "given")
    assert v.equals(pg.initial, 0.0)
    v.update(key(0), gtsam.Pose3(gtsam.Rot3(), np.array([9.0, 9.0, 9.0])))
    assert not v.equals(pg.initial, 1e-9)


def test_given_needs_every_pose():
    pg, _ = _synthetic_3d(n=12)
    pg.initial.erase(key(5))
    with pytest.raises(ConfigError, match=r"1 keyframe\(s\) have no initial pose \(first: \[5\]\)"):
        initialize(pg, "given")


def test_wrong_dimension_and_unknown_method():
    pg3, _ = _synthetic_3d(n=12)
    with pytest.raises(ConfigError, match=r"'lago'\) needs a 2D"):
        initialize(pg3, "lago")
    pg2 = PoseGraph(is3d=False)
    pg2.stamps[0] = 0.0
    pg2.initial.insert(key(0), gtsam.Pose2())
    with pytest.raises(ConfigError, match=r"'chordal'\) needs a 3D"):
        initialize(pg2, "chordal")
    with pytest.raises(ConfigError, match=r"unknown initialization 'magic'; expected one of given\|odometry"):
        initialize(pg3, "magic")  # type: ignore[arg-type]
    assert INIT_METHODS == ("given", "odometry", "chordal", "lago")


# --- odometry ------------------------------------------------------------------------------------------
def test_odometry_composes_from_first_given_pose():
    pg, _ = _synthetic_3d(n=15)
    v = initialize(pg, "odometry")
    T_expected = pg.initial.atPose3(key(0)).matrix()
    assert np.allclose(v.atPose3(key(0)).matrix(), T_expected)
    for i in range(14):
        T_expected = T_expected @ pg.graph.at(i).measured().matrix()  # factors 0..13 are x_i -> x_i+1
        np.testing.assert_allclose(v.atPose3(key(i + 1)).matrix(), T_expected, atol=1e-9)


def test_odometry_prefers_sources_in_order_and_inverts_backward_factors():
    pg = PoseGraph()
    for i in range(3):
        pg.add_keyframe(i, float(i), np.eye(4))
    noise = pose3_noise(rot_rad=0.01, trans_m=0.01)
    step = se3.make_T(se3.rpy_to_R(0, 0, 0.3), [1.0, 0.0, 0.0])
    pg.add_between(0, 1, se3.make_T(t=[5.0, 0, 0]), noise, "wheel")  # loses to vo_front
    pg.add_between(0, 1, step, noise, "vo_front")
    pg.add_between(2, 1, se3.inv(step), noise, "vo_rear")  # backward: x2 -> x1
    pg.add_between(0, 2, se3.make_T(t=[-7.0, 0, 0]), noise, "loop")  # not odometry: ignored
    v = initialize(pg, "odometry")
    np.testing.assert_allclose(v.atPose3(key(1)).matrix(), step, atol=1e-12)
    np.testing.assert_allclose(v.atPose3(key(2)).matrix(), step @ step, atol=1e-12)


def test_odometry_gap_is_an_error():
    pg = PoseGraph()
    for i in range(3):
        pg.add_keyframe(i, float(i), np.eye(4))
    pg.add_between(0, 1, np.eye(4), pose3_noise(rot_rad=0.01, trans_m=0.01), "vo_front")
    with pytest.raises(ConfigError, match=r"no odometry Between factor .* links keyframes 1 and 2"):
        initialize(pg, "odometry")


def test_indices_limit_the_factors():
    pg, _ = _synthetic_3d(n=20)
    odo_only = pg.indices(["vo_front", "prior"])
    v_all = initialize(pg, "chordal")
    v_odo = initialize(pg, "chordal", odo_only)
    # Without loop closures chordal is dead-reckoning: it differs from the full solution.
    assert not v_all.equals(v_odo, 1e-6)
    assert v_odo.size() == pg.n_keyframes


# --- chordal -----------------------------------------------------------------------------------------------
def test_chordal_beats_given_on_noisy_synthetic_3d():
    pg, T_gt = _synthetic_3d(n=40, seed=1)
    given, chordal = initialize(pg, "given"), initialize(pg, "chordal")
    assert pg.graph.error(chordal) < 0.01 * pg.graph.error(given)
    assert _rot_err(pg, chordal, T_gt) < 0.05  # rad; measurements have 0.02 rad noise
    assert _rot_err(pg, given, T_gt) > 0.5
    assert _lm(pg, chordal) <= _lm(pg, given) * (1 + 1e-6)


def test_chordal_without_prior_anchors_first_keyframe():
    pg, T_gt = _synthetic_3d(n=20)
    no_prior = PoseGraph()
    for i in pg.keyframe_indices():
        no_prior.add_keyframe(i, float(i), T_gt[i] if i == 0 else np.eye(4))
    for n in pg.indices(["vo_front", "loop"]):
        no_prior.add(pg.graph.at(n), pg.factors[n].source)
    v = initialize(no_prior, "chordal")
    np.testing.assert_allclose(v.atPose3(key(0)).matrix(), T_gt[0], atol=1e-3)


def test_chordal_disconnected_is_an_error():
    pg, _ = _synthetic_3d(n=12)
    pg.add_keyframe(99, 99.0, np.eye(4))
    with pytest.raises(ConfigError, match=r"1 keyframe\(s\) \(first: \[99\]\) are not connected"):
        initialize(pg, "chordal")


@needs_data
def test_chordal_beats_given_on_small_grid():
    pg = _with_prior(g2o.read_g2o(SESYNC / "smallGrid3D.g2o"))
    given, chordal = initialize(pg, "given"), initialize(pg, "chordal")
    assert pg.graph.error(chordal) < 0.1 * pg.graph.error(given)  # 1.6e3 vs 8.4e4
    assert _lm(pg, chordal) <= _lm(pg, given) * (1 + 1e-6)


# --- LAGO --------------------------------------------------------------------------------------------------
@needs_data
def test_lago_matches_gtsam_expected_toy_result():
    # GTSAM's testLago: LAGO on noisyToyGraph with this prior gives optimizedNoisyToyGraph (6 decimals).
    pg = g2o.read_g2o(TOY / "noisyToyGraph.txt")
    prior = gtsam.noiseModel.Diagonal.Variances(np.array([1e-6, 1e-6, 1e-8]))
    pg.add(gtsam.PriorFactorPose2(key(0), gtsam.Pose2(), prior), "prior", base_noise=prior)
    v = initialize(pg, "lago")
    _, expected = gtsam.readG2o(str(TOY / "optimizedNoisyToyGraph.txt"), False)
    for i in range(4):
        assert v.atPose2(key(i)).equals(expected.atPose2(i), 1e-5)


@needs_data
def test_lago_with_full_information_matrices():
    # intel's edges carry full 3x3 information matrices, which gtsam.lago itself rejects.
    pg = _with_prior(g2o.read_g2o(SESYNC / "intel.g2o"))
    given, lago = initialize(pg, "given"), initialize(pg, "lago")
    assert pg.graph.error(lago) < 0.2 * pg.graph.error(given)
    assert _lm(pg, lago) <= _lm(pg, given) * (1 + 1e-6)


def test_lago_with_sparse_ids_uses_spanning_tree(tmp_path):
    info = "100 0 0 100 0 100"
    path = tmp_path / "sparse.g2o"
    path.write_text(
        "VERTEX_SE2 0 0 0 0\nVERTEX_SE2 2 0 0 0\nVERTEX_SE2 4 0 0 0\n"
        f"EDGE_SE2 0 2 1 0 1.5707963 {info}\nEDGE_SE2 2 4 1 0 1.5707963 {info}\nEDGE_SE2 4 0 1 1 3.1415927 {info}\n"
    )
    pg = g2o.read_g2o(path)
    v = initialize(pg, "lago")
    assert v.atPose2(key(2)).equals(gtsam.Pose2(1.0, 0.0, np.pi / 2), 1e-3)
    assert v.atPose2(key(4)).equals(gtsam.Pose2(1.0, 1.0, np.pi), 1e-3)
