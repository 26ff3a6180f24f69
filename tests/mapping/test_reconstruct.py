"""mapping.reconstruct: BPA + alpha meshing, degenerate input, the texture occlusion test, GLB / PLY files."""

from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest

from mapping import reconstruct as rec
from mapping.cloud import Cloud
from mapping.frames import PosedRgbd
from slam.camera import CameraModel
from slam.errors import ConfigError, DatasetError
from slam.o3d import open3d


def _sphere(n: int, r: float, seed: int) -> Cloud:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, 3))
    d /= np.linalg.norm(d, axis=1)[:, None]
    return Cloud(r * d, np.full((n, 3), 0.5), d.copy())


def _samples(mesh: object, n: int = 20000) -> np.ndarray:
    return np.asarray(mesh.sample_points_uniformly(n).points)  # type: ignore[attr-defined]


def test_sphere_within_tolerance_of_the_true_surface() -> None:
    r = 0.5
    mesh, st = rec.mesh_cloud(_sphere(4000, r, seed=1), rec.ReconstructConfig())
    assert st["reason"] is None and st["triangles"] > 4000
    err = np.abs(np.linalg.norm(_samples(mesh), axis=1) - r)
    # chords of ~1.5-3 spacings (spacing ~8 mm) sag below the sphere by < 1 mm
    assert np.sqrt(np.mean(err ** 2)) < 1.5e-3, np.sqrt(np.mean(err ** 2))
    # every mesh vertex is an input point, and the mesh closes most of the sphere
    assert np.allclose(np.linalg.norm(np.asarray(mesh.vertices), axis=1), r)
    assert mesh.get_surface_area() > 0.95 * 4 * np.pi * r * r
    # triangles face the way the normals do (outward)
    tri = np.asarray(mesh.triangles)
    v = np.asarray(mesh.vertices)
    face = np.cross(v[tri[:, 1]] - v[tri[:, 0]], v[tri[:, 2]] - v[tri[:, 0]])
    assert np.mean(np.einsum("ij,ij->i", face, v[tri].mean(axis=1)) > 0) > 0.99


def test_noisy_plane_bpa_and_alpha() -> None:
    rng = np.random.default_rng(2)
    xy = rng.uniform(0.0, 1.0, (3000, 2))
    z = rng.normal(0.0, 0.0005, len(xy))
    c = Cloud(np.column_stack([xy, z]), None, np.tile([0.0, 0.0, 1.0], (len(xy), 1)))
    mesh, st = rec.mesh_cloud(c, rec.ReconstructConfig())
    assert st["reason"] is None and st["alpha_reason"] is None and st["alpha_triangles"] > 0
    assert np.sqrt(np.mean(_samples(mesh)[:, 2] ** 2)) < 2e-3
    # uniform sampling leaves voids BPA cannot bridge; the alpha shape fills some (never removes any)
    bpa_only, _ = rec.mesh_cloud(c, rec.ReconstructConfig(alpha_factor=0.0))
    assert st["alpha_kept"] > 0
    assert bpa_only.get_surface_area() < mesh.get_surface_area() < 1.0
    assert mesh.get_surface_area() > 0.85
    # the alpha shape's cost bound: skipped and counted, the BPA mesh stays
    capped, st_c = rec.mesh_cloud(c, rec.ReconstructConfig(alpha_max_points=10))
    assert st_c["alpha_reason"] == "too_many_hole_points" and st_c["reason"] is None
    assert len(capped.triangles) == st_c["bpa_triangles"] > 0


def test_exact_plane_meshes_with_bpa_and_counts_the_skipped_alpha_shape() -> None:
    rng = np.random.default_rng(3)
    xy = rng.uniform(0.0, 1.0, (2000, 2))
    c = Cloud(np.column_stack([xy, np.zeros(len(xy))]))  # no normals: estimated, oriented consistently
    mesh, st = rec.mesh_cloud(c, rec.ReconstructConfig(), viewpoint=np.array([0.5, 0.5, 2.0]))
    assert st["reason"] is None and st["alpha_reason"] == "coplanar"
    assert np.abs(np.asarray(mesh.vertices)[:, 2]).max() == 0.0
    assert mesh.get_surface_area() > 0.85


@pytest.mark.parametrize("points, reason", [
    (np.zeros((0, 3)), "too_few_points"),
    (np.random.default_rng(4).uniform(size=(3, 3)), "too_few_points"),
    (np.column_stack([np.linspace(0, 1, 50)] * 3), "collinear"),
    (np.tile([[1.0, 2.0, 3.0]], (40, 1)), "too_few_points"),  # coincident: one point after de-duplication
    (np.array([[0.0, 0, 0]] * 20 + [[1.0, 1, 1]] * 20), "too_few_points"),
])
def test_degenerate_input_gives_an_empty_mesh_and_a_reason(points: np.ndarray, reason: str) -> None:
    mesh, st = rec.mesh_cloud(Cloud(points), rec.ReconstructConfig())
    assert len(mesh.triangles) == 0
    assert st["reason"] == reason


def test_collinear_after_dedup_and_nan_points_do_not_crash() -> None:
    p = np.column_stack([np.linspace(0, 1, 30), 2 * np.linspace(0, 1, 30), np.zeros(30)])
    p = np.vstack([p, [[np.nan, 0, 0]]])
    mesh, st = rec.mesh_cloud(Cloud(p), rec.ReconstructConfig())
    assert len(mesh.triangles) == 0 and st["reason"] == "collinear"


def _frame(rgb: np.ndarray, depth: np.ndarray, cam: CameraModel, T_world_cam: np.ndarray, stamp: float = 0.0) -> PosedRgbd:
    return PosedRgbd(stamp, rgb, depth.astype(np.float32), cam, T_world_cam)


def test_occlusion_test_keeps_the_background_from_the_foreground_colour() -> None:
    cam = CameraModel(64, 48, 50.0, 50.0, 31.5, 23.5)
    depth = np.full((48, 64), 2.0)
    rgb = np.zeros((48, 64, 3), np.uint8)
    rgb[:] = (0, 0, 255)  # far plane: blue
    depth[14:34, 22:42] = 1.0  # near square: red, in front of the plane's centre
    rgb[14:34, 22:42] = (255, 0, 0)
    frames = [_frame(rgb, depth, cam, np.eye(4))]
    # vertex 0 on the far plane behind the square, vertex 1 on the far plane beside it, vertex 2 on the square
    verts = np.array([[0.0, 0.0, 2.0], [1.0, 0.0, 2.0], [0.0, 0.0, 1.0]])
    normals = np.tile([0.0, 0.0, -1.0], (3, 1))
    fallback = np.full((3, 3), 0.5)
    tris = np.array([[0, 1, 2]])
    cfg = rec.ReconstructConfig(keyframe_every=1)
    m, st = rec.texture_mesh(verts, tris, normals, fallback, frames, np.eye(4)[None], cfg)
    assert np.allclose(m.vertex_colors[0], 0.5)  # hidden in the only frame: keeps the map colour, not red
    assert np.allclose(m.vertex_colors[1], [0, 0, 1])
    assert np.allclose(m.vertex_colors[2], [1, 0, 0])
    assert st["occluded_views"] == 1 and st["vertices_unseen"] == 1
    assert len(m.untextured) == 1  # no frame sees all three corners
    naive, _ = rec.texture_mesh(verts, tris, normals, fallback, frames, np.eye(4)[None],
                                rec.ReconstructConfig(keyframe_every=1, occlusion_test=False))
    assert np.allclose(naive.vertex_colors[0], [1, 0, 0])  # without the test the post takes the leaf's colour


def _plane_frames(n: int = 3) -> tuple[list[PosedRgbd], np.ndarray]:
    """A fronto-parallel textured plane at 1 m seen from ``n`` cameras stepping 0.1 m along x."""
    cam = CameraModel(80, 60, 60.0, 60.0, 39.5, 29.5)
    frames = []
    for k in range(n):
        T = np.eye(4)
        T[0, 3] = 0.1 * k
        u = np.arange(80)
        xw = (u - cam.cx) / cam.fx * 1.0 + T[0, 3]  # world x of each column
        r = np.clip(128 + 400 * xw, 0, 255)
        rgb = np.zeros((60, 80, 3), np.uint8)
        rgb[:, :, 0] = r[None, :].astype(np.uint8)
        rgb[:, :, 1] = 100
        frames.append(_frame(rgb, np.ones((60, 80)), cam, T, 0.5 * k))
    return frames, np.stack([f.T_world_cam for f in frames])


def test_reconstruct_a_textured_plane_from_three_frames() -> None:
    frames, T = _plane_frames()
    cfg = rec.ReconstructConfig(stride=1, voxel_m=0.01, keyframe_every=1)
    mesh, st = rec.reconstruct(frames, T, cfg)
    assert st["reason"] is None and mesh.n_triangles > 1000
    assert np.abs(mesh.vertices[:, 2] - 1.0).max() < 1e-6
    want_r = np.clip(128 + 400 * mesh.vertices[:, 0], 0, 255) / 255.0
    seen = st["texture"]["vertices_seen"]
    assert seen > 0.95 * len(mesh.vertices)
    assert np.median(np.abs(mesh.vertex_colors[:, 0] - want_r)) < 3 / 255.0
    assert np.allclose(mesh.vertex_colors[:, 1], 100 / 255.0, atol=1e-3)
    # every triangle textured by one keyframe; UVs reproduce the texture's colour at the corners
    assert sum(len(p.triangles) for p in mesh.primitives) + len(mesh.untextured) == mesh.n_triangles
    p = max(mesh.primitives, key=lambda q: len(q.triangles))
    u_px = p.uv[:, 0] * 80 - 0.5
    got = p.image[0, np.clip(np.rint(u_px).astype(int), 0, 79), 0] / 255.0
    assert np.median(np.abs(got - want_r[p.vertex_ids])) < 3 / 255.0
    assert set(st["seconds"]) == {"enhance", "mesh", "texture"}
    # keyframes fusion: same surface, no triangle twice
    mk, stk = rec.reconstruct(frames, T, rec.ReconstructConfig(stride=1, voxel_m=0.01, keyframe_every=1,
                                                               fusion="keyframes"))
    assert stk["reason"] is None and np.abs(mk.vertices[:, 2] - 1.0).max() < 1e-6
    assert stk["mesh"]["kept_triangles"] < stk["mesh"]["keyframe_triangles"]


def test_reconstruct_takes_a_map_cloud_and_checks_the_poses() -> None:
    frames, T = _plane_frames(2)
    rng = np.random.default_rng(5)
    pts = np.column_stack([rng.uniform(-0.3, 0.4, 3000), rng.uniform(-0.25, 0.25, 3000), np.ones(3000)])
    mesh, st = rec.reconstruct(frames, T, rec.ReconstructConfig(keyframe_every=1), map_cloud=Cloud(pts))
    assert st["map_points"] == 3000 and mesh.n_triangles > 1000
    n = mesh.vertex_normals
    assert n is not None and np.all(n[:, 2] < 0)  # turned toward the cameras (at z = 0)
    with pytest.raises(DatasetError, match=r"\(2,4,4\)"):
        rec.reconstruct(frames, T[:1])


def _small_textured(tmp: Path) -> rec.TexturedMesh:
    frames, T = _plane_frames(2)
    mesh, _ = rec.reconstruct(frames, T, rec.ReconstructConfig(stride=2, voxel_m=0.02, keyframe_every=1))
    assert mesh.primitives
    return mesh


def test_glb_is_valid_gltf_and_open3d_reads_it(tmp_path: Path) -> None:
    mesh = _small_textured(tmp_path)
    mesh.untextured = np.arange(min(5, mesh.n_triangles))  # force a vertex-colour primitive too
    for p in mesh.primitives:
        p.triangles = np.setdiff1d(p.triangles, mesh.untextured)
    path = tmp_path / "mesh.glb"
    rec.write_glb(path, mesh)
    data = path.read_bytes()
    magic, version, length = struct.unpack_from("<III", data, 0)
    assert (magic, version, length) == (0x46546C67, 2, len(data))
    jlen, jtype = struct.unpack_from("<II", data, 12)
    assert jtype == 0x4E4F534A and jlen % 4 == 0
    doc = json.loads(data[20:20 + jlen])
    blen, btype = struct.unpack_from("<II", data, 20 + jlen)
    assert btype == 0x004E4942 and blen == doc["buffers"][0]["byteLength"] and 28 + jlen + blen == len(data)
    prims = doc["meshes"][0]["primitives"]
    assert len(prims) == len(mesh.primitives) + 1
    n_idx = sum(doc["accessors"][p["indices"]]["count"] for p in prims)
    assert n_idx == 3 * mesh.n_triangles
    for view in doc["bufferViews"]:
        assert view["byteOffset"] % 4 == 0 and view["byteOffset"] + view["byteLength"] <= blen
    assert len(doc["images"]) == len(mesh.primitives)
    img0 = doc["bufferViews"][doc["images"][0]["bufferView"]]
    assert data[28 + jlen + img0["byteOffset"]:][:2] == b"\xff\xd8"  # a JPEG
    o3d = open3d()
    back = o3d.io.read_triangle_mesh(str(path))
    assert len(back.triangles) == mesh.n_triangles
    model = o3d.io.read_triangle_model(str(path))
    assert len(model.meshes) >= 1


def test_frames_without_depth_give_an_empty_mesh_and_valid_files(tmp_path: Path) -> None:
    cam = CameraModel(40, 30, 30.0, 30.0, 19.5, 14.5)
    frames = [_frame(np.zeros((30, 40, 3), np.uint8), np.zeros((30, 40)), cam, np.eye(4), 0.5 * k) for k in range(2)]
    for fusion in ("map", "keyframes"):
        mesh, st = rec.reconstruct(frames, np.stack([np.eye(4)] * 2), rec.ReconstructConfig(fusion=fusion))
        assert mesh.n_triangles == 0 and st["reason"] == "too_few_points"
    rec.write_mesh_ply(tmp_path / "mesh.ply", mesh)
    rec.write_map_ply(tmp_path / "map.ply", st["map_cloud"])
    rec.write_glb(tmp_path / "mesh.glb", mesh)
    assert len(open3d().io.read_triangle_mesh(str(tmp_path / "mesh.ply")).vertices) == 0
    data = (tmp_path / "mesh.glb").read_bytes()
    assert struct.unpack_from("<III", data, 0)[2] == len(data)
    json.loads(data[20:20 + struct.unpack_from("<I", data, 12)[0]])


def test_ply_round_trips_with_colours(tmp_path: Path) -> None:
    mesh = _small_textured(tmp_path)
    path = tmp_path / "mesh.ply"
    rec.write_mesh_ply(path, mesh)
    assert not list(tmp_path.glob(".*tmp*"))  # atomic: no temporary file left
    back = open3d().io.read_triangle_mesh(str(path))
    assert np.allclose(np.asarray(back.vertices), mesh.vertices, atol=1e-6)
    assert np.array_equal(np.asarray(back.triangles), mesh.triangles)
    assert np.abs(np.asarray(back.vertex_colors) - mesh.vertex_colors).max() <= 0.5 / 255.0 + 1e-9
    rec.write_map_ply(tmp_path / "map.ply", Cloud(mesh.vertices, mesh.vertex_colors))
    assert len(open3d().io.read_point_cloud(str(tmp_path / "map.ply")).points) == len(mesh.vertices)


def test_config_is_validated() -> None:
    with pytest.raises(ConfigError, match="voxel_m"):
        rec.ReconstructConfig(voxel_m=0.0)
    with pytest.raises(ConfigError, match="bpa_radius_factors"):
        rec.ReconstructConfig(bpa_radius_factors=(3.0, 1.5))
    with pytest.raises(ConfigError, match="fusion"):
        rec.ReconstructConfig(fusion="concat")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="run.yaml reconstruct: unknown key"):
        rec.reconstruct_config_from_dict({"voxel": 0.01}, "run.yaml reconstruct")
    with pytest.raises(ConfigError, match="cfg: .*depth_min_m"):
        rec.reconstruct_config_from_dict({"depth_min_m": 3.0, "depth_max_m": 2.0}, "cfg")
    cfg = rec.reconstruct_config_from_dict({"bpa_radius_factors": [1, 2, 4], "fusion": "keyframes"})
    assert cfg.bpa_radius_factors == (1.0, 2.0, 4.0) and cfg.fusion == "keyframes"
