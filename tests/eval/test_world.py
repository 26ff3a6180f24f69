"""Tests for the synthetic block (eval.world): layout, zones, tags, terrain, files and the robot path."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import yaml

from eval.world import BlockConfig, World, build_world, plan_path, robot_path
from slam import se3
from slam.camera import parse_transform
from slam.errors import ConfigError, DatasetError


@pytest.fixture(scope="module")
def world() -> World:
    return build_world(BlockConfig(), seed=3)


@pytest.fixture(scope="module")
def path(world: World):
    return robot_path(world, rate_hz=50.0)


def _block_points(world: World, uv: list[tuple[float, float]]) -> np.ndarray:
    """World points (N,3) on the ground at block-frame (along, across) coordinates in metres."""
    p = np.column_stack([np.asarray(uv, dtype=float), np.zeros(len(uv))])
    return se3.transform_points(world.T_world_block, p)


def test_layout_counts_and_geometry(world: World) -> None:
    cfg = world.config
    assert world.rows.shape == (8, 2, 3)
    assert world.n_corridors == 7
    # rows are row_length_m long (in plan) and row_spacing_m apart, along heading_deg (compass)
    d = world.rows[0, 1, :2] - world.rows[0, 0, :2]
    assert np.linalg.norm(d) == pytest.approx(60.0, abs=1e-9)
    assert np.degrees(np.arctan2(d[0], d[1])) == pytest.approx(cfg.heading_deg, abs=1e-9)  # bearing from north
    gap = world.to_block(world.rows[1, 0])[0] - world.to_block(world.rows[0, 0])[0]
    assert gap[:2] == pytest.approx([0.0, 2.5], abs=1e-9)
    # posts every 6 m including both ends: 11 per row; 60 plants per row, with flags
    assert len(world.posts) == 8 * 11
    assert len(world.plants) == 8 * 60
    assert set(np.unique(world.plant_status)) <= {"ok", "weak", "missing"}
    n_missing = int(np.count_nonzero(world.plant_status == "missing"))
    assert 1 <= n_missing <= 40  # 3 % of 480 = 14.4 expected
    # the datum is the start post of row 0 and lies on the ground
    assert world.posts[0] == pytest.approx([0.0, 0.0, 0.0], abs=1e-9)


def test_terrain_slopes_and_undulation(world: World) -> None:
    uv = np.array([[u, v] for u in np.linspace(0, 60, 31) for v in np.linspace(0, 17.5, 8)])
    pts = _block_points(world, [tuple(x) for x in uv])
    h = world.ground_height(pts[:, :2])
    # planar slopes 3 % along, 2 % across: 1.8 m and 0.35 m over the block, plus <= 0.3 m waves
    lin = 0.03 * uv[:, 0] + 0.02 * uv[:, 1]
    resid = h - lin
    assert np.ptp(resid) > 0.1
    assert np.max(np.abs(resid - resid.mean())) < 0.6 + 1e-9
    # the normal agrees with a numerical gradient of the height
    xy = pts[:5, :2]
    eps = 1e-5
    gx = (world.ground_height(xy + [eps, 0]) - world.ground_height(xy - [eps, 0])) / (2 * eps)
    gy = (world.ground_height(xy + [0, eps]) - world.ground_height(xy - [0, eps])) / (2 * eps)
    n = np.column_stack([-gx, -gy, np.ones(5)])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert world.terrain.normal(xy) == pytest.approx(n, abs=1e-8)


def test_zone_of(world: World) -> None:
    pts = _block_points(world, [
        (30.0, 1.25),    # corridor 0: open sky
        (30.0, 8.75),    # corridor 3, just outside the net edge (row 4 at 10 m minus 0.5 m overhang)
        (30.0, 11.25),   # corridor 4: under the net
        (59.0, 16.25),   # corridor 6 near the row end: under the net
        (63.0, 16.25),   # beyond the row ends of a net corridor: headland, not net
        (-3.0, 1.25),    # start headland
        (30.0, 40.0),    # far outside the block
    ])
    zones = world.zone_of(pts)
    assert zones.tolist() == ["open", "open", "net", "net", "headland", "headland", "open"]
    assert world.zone_of(pts[:, :2]).tolist() == zones.tolist()  # (N,2) works too
    open_world = build_world(replace(BlockConfig(), net_rows=None), seed=3)
    assert "net" not in open_world.zone_of(pts).tolist()


def test_tags_face_the_headland(world: World) -> None:
    april = [t for t in world.tags if t.family == "tag36h11"]
    qr = [t for t in world.tags if t.family == "qr"]
    assert [t.id for t in april] == list(range(16))
    assert [t.id for t in qr] == [100, 101, 102, 103]
    along = world.T_world_block[:3, 0]
    for t in world.tags:
        T = se3.check_transform(t.T_world_tag)
        z = T[:3, 2]
        assert abs(z[2]) < 1e-12 and T[:3, 1] == pytest.approx([0, 0, 1])  # vertical face, y up
        post = world.posts[t.post]
        assert T[2, 3] - post[2] == pytest.approx(world.config.tag_height_m)
        u = world.to_block(post)[0, 0]
        if t.family == "tag36h11":
            assert t.size_m == 0.16
            # start-post tags look back along the rows (-x block), end-post tags forward (+x block)
            assert float(z @ along) == pytest.approx(-1.0 if u < 30 else 1.0)
        else:
            assert abs(float(z @ along)) < 1e-12  # QR codes face the corridor


def test_world_json_round_trip(tmp_path, world: World) -> None:
    world.save_json(tmp_path / "world.json")
    back = World.load_json(tmp_path / "world.json")
    assert back.config == world.config
    assert back.seed == world.seed
    for name in ("rows", "posts", "plants", "T_world_block"):
        assert np.array_equal(getattr(back, name), getattr(world, name)), name
    assert back.plant_status.tolist() == world.plant_status.tolist()
    assert [(t.id, t.family, t.size_m, t.row, t.post) for t in back.tags] == [
        (t.id, t.family, t.size_m, t.row, t.post) for t in world.tags
    ]
    assert all(np.array_equal(a.T_world_tag, b.T_world_tag) for a, b in zip(back.tags, world.tags))
    pts = np.random.default_rng(0).uniform([-10, -5, 0], [40, 70, 1], (500, 3))
    assert back.zone_of(pts).tolist() == world.zone_of(pts).tolist()
    assert np.array_equal(back.ground_height(pts[:, :2]), world.ground_height(pts[:, :2]))
    (tmp_path / "bad.json").write_text('{"format": "something else"}')
    with pytest.raises(DatasetError, match="format"):
        World.load_json(tmp_path / "bad.json")


def test_tags_yaml_format(tmp_path, world: World) -> None:
    world.write_tags_yaml(tmp_path / "tags.yaml")
    doc = yaml.safe_load((tmp_path / "tags.yaml").read_text())
    assert doc["frame"] == "world"
    assert len(doc["tags"]) == len(world.tags)
    for entry, tag in zip(doc["tags"], world.tags):
        assert set(entry) == {"id", "family", "size_m", "T_world_tag"}
        assert set(entry["T_world_tag"]) == {"xyz", "quat_xyzw"}
        assert entry["id"] == tag.id and entry["family"] == tag.family and entry["size_m"] == tag.size_m
        T = parse_transform(entry["T_world_tag"], "tags.yaml")
        assert T == pytest.approx(tag.T_world_tag, abs=1e-6)


def test_config_validation() -> None:
    with pytest.raises(ConfigError, match="n_rows"):
        BlockConfig(n_rows=1)
    with pytest.raises(ConfigError, match="net_rows"):
        BlockConfig(net_rows=(6, 9))
    with pytest.raises(ConfigError, match="headland_m"):
        plan_path(build_world(BlockConfig(headland_m=3.0)))


def test_path_covers_every_corridor_both_ways(world: World, path) -> None:
    cfg = world.config
    p_block = world.to_block(path.positions)
    x_block = np.einsum("ij,njk->nik", se3.inv(world.T_world_block), path.poses)[:, :3, 0]
    for c in range(world.n_corridors):
        on_line = np.abs(p_block[:, 1] - (c + 0.5) * cfg.row_spacing_m) < 1e-6
        in_rows = (p_block[:, 0] >= 0) & (p_block[:, 0] <= cfg.row_length_m)
        for direction in (1.0, -1.0):
            m = on_line & in_rows & (direction * x_block[:, 0] > 0.99)
            bins = np.unique(np.floor(p_block[m, 0]).astype(int))
            assert set(range(60)) <= set(bins.tolist()), (c, direction)
    # with the defaults: 7 corridors x 2 x 62 m plus turns, about 1000 m in about 1100 s
    assert 950.0 < path.path_length() < 1050.0
    assert 1000.0 < path.duration < 1250.0
    assert np.all(np.abs(p_block[:, 0] - 30.0) < 30.0 + cfg.headland_m)  # turns stay in the headlands


def test_path_is_smooth_and_follows_the_terrain(world: World, path) -> None:
    path.check()
    assert np.allclose(np.diff(path.stamps), 0.02)
    yaw = np.unwrap(np.asarray(se3.yaw_of(path.poses)))
    assert np.max(np.abs(np.diff(yaw))) < 0.01  # <= 0.5 rad/s at 50 Hz: no jumps
    v = np.diff(path.positions, axis=0) / 0.02
    assert np.max(np.linalg.norm(np.diff(v, axis=0), axis=1)) < 0.02  # C1: velocity continuous
    assert np.max(np.linalg.norm(v, axis=1)) < 1.01
    # on the ground, z axis along the ground normal, x forward
    xy = path.positions[:, :2]
    assert path.positions[:, 2] == pytest.approx(world.ground_height(xy), abs=1e-9)
    assert path.poses[:, :3, 2] == pytest.approx(world.terrain.normal(xy), abs=1e-9)
    fwd = np.einsum("nji,nj->ni", path.poses[:-1, :3, :3], v)
    assert np.all(fwd[:, 0] > 0.4) and np.max(np.abs(fwd[:, 1])) < 0.01
    tilt = np.degrees(np.arccos(np.clip(path.poses[:, 2, 2], -1, 1)))
    assert 1.0 < np.max(tilt) < 8.0  # roll/pitch: non-zero but small
