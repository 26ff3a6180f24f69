"""Camera images of a :class:`eval.scene.Scene`: ray casting (open3d / Embree, CPU), texturing, shading.

:class:`Renderer` holds an ``open3d.t.geometry.RaycastingScene`` of the scene's mesh (and one of the
hail net). :meth:`Renderer.render` casts one ray through every pixel centre (OpenCV convention: the
centre of the top-left pixel is (0, 0); ray direction ``R_world_cam @ [(u - cx)/fx, (v - cy)/fy, 1]``,
so the hit distance *is* the metric depth along the optical z axis), then per pixel:

1. texture: the hit point is projected on the plane of its normal's dominant axis (a one-axis
   triplanar lookup) into its material's tiled texture, at two incommensurate scales (the sum does
   not repeat within tens of metres); the mip level follows the pixel's footprint on the surface, so
   far ground does not sparkle; leaves also get a per-leaf brightness tint;
2. tag plates: 4 x 4 supersampled analytic ray-plane lookups into the tag's cells (crisp,
   anti-aliased edges, as ``eval.tag_render``);
3. shading: Lambert with a sun direction plus ambient sky light (leaves are lit from behind too,
   they are translucent); the sun is dimmed under the hail net; the net itself is a
   semi-transparent layer (coverage blend, seams every 3 m) over whatever lies beyond it;
4. sky: a gradient from horizon to zenith;
5. camera: exposure (fixed or auto), vignetting, optional motion blur (the average of renders at
   poses spread over the exposure), optional sun glare (bloom, veiling flare, streaks, saturation),
   shot and read noise, gamma 2.2 and 8 bits (``eval.tag_render``'s photometric helpers).

Lighting presets: ``sunny`` and ``overcast`` (:data:`LIGHTING`). No cast shadows (a second ray per
pixel would double the cost). Deterministic: noise is drawn from the ``rng`` passed in only.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt

from eval.scene import MAT, MATERIALS, Scene
from eval.tag_render import Sensor, _add_noise, _encode, _vignette
from eval.world import points_in_polygon
from slam import se3
from slam.camera import CameraModel, StereoCamera
from slam.errors import ConfigError
from slam.o3d import open3d

NDArrayF = npt.NDArray[np.float64]
NDArrayF32 = npt.NDArray[np.float32]
NDArrayU8 = npt.NDArray[np.uint8]

#: Second texture lookup: scale factor and offset (tile fractions) of the incommensurate layer.
_LAYER2_SCALE = 2.7182818
_LAYER2_WEIGHT = 0.4
#: Tag plate supersampling (per axis).
_TAG_SS = 4
#: Albedo of a tag plate seen from behind, and of the hail net's threads.
_PLATE_BACK_ALBEDO = 0.6
_NET_ALBEDO = (0.04, 0.04, 0.045)


@dataclass(frozen=True)
class Lighting:
    """Sun and sky. Radiances are linear (a white Lambertian surface facing the sun reads
    ``sun_irradiance + ambient`` before exposure)."""

    sun_elevation_deg: float
    """Sun elevation above the horizon, degrees."""
    sun_azimuth_deg: float
    """Sun bearing, degrees clockwise from north."""
    sun_irradiance: float
    """Direct sunlight on a surface facing the sun (linear units)."""
    ambient: float
    """Sky light on any surface, independent of its orientation (linear units)."""
    sky_horizon_rgb: tuple[float, float, float]
    """Linear radiance of the sky at the horizon."""
    sky_zenith_rgb: tuple[float, float, float]
    """Linear radiance of the sky at the zenith."""
    exposure: float
    """Default exposure gain (linear signal = radiance * exposure; 1.0 is full scale)."""

    @property
    def sun_dir_world(self) -> NDArrayF:
        """Unit vector toward the sun in world ENU."""
        el, az = math.radians(self.sun_elevation_deg), math.radians(self.sun_azimuth_deg)
        return np.array([math.cos(el) * math.sin(az), math.cos(el) * math.cos(az), math.sin(el)])


#: ``sunny``: sun 40 deg up in the south-west, strong direct light; ``overcast``: diffuse light only.
LIGHTING: dict[str, Lighting] = {
    "sunny": Lighting(40.0, 225.0, 1.0, 0.35, (0.75, 0.85, 1.0), (0.25, 0.45, 0.9), 0.95),
    "overcast": Lighting(40.0, 225.0, 0.08, 0.85, (0.85, 0.87, 0.9), (0.6, 0.62, 0.66), 1.05),
}


def lighting_preset(name: str) -> Lighting:
    """The :data:`LIGHTING` preset ``name`` (sunny | overcast)."""
    if name not in LIGHTING:
        raise ConfigError(f"render: lighting must be one of {'|'.join(LIGHTING)}, got {name!r}")
    return LIGHTING[name]


@dataclass(eq=False)
class View:
    """One rendered image with its per-pixel ground truth."""

    image: NDArrayU8
    """(H,W,3) RGB or (H,W) gray, 8 bits, gamma-encoded."""
    depth: NDArrayF32
    """(H,W) metres along the optical z axis; 0 where the ray hits nothing (sky)."""
    material_id: NDArrayU8
    """(H,W) material id (eval.scene.MATERIALS; 0 = sky)."""
    object_id: npt.NDArray[np.int32]
    """(H,W) object id (Scene.object_kind / object_index); -1 = sky."""

    @property
    def rgb(self) -> NDArrayU8:
        """(H,W,3) RGB (a gray image is replicated)."""
        return self.image if self.image.ndim == 3 else np.repeat(self.image[:, :, None], 3, axis=2)

    @property
    def gray(self) -> NDArrayU8:
        """(H,W) gray (Rec. 601 luma of an RGB image)."""
        if self.image.ndim == 2:
            return self.image
        import cv2

        return np.asarray(cv2.cvtColor(self.image, cv2.COLOR_RGB2GRAY), dtype=np.uint8)


@dataclass(eq=False)
class _Hits:
    t: NDArrayF32
    """(N,) hit distance in units of the ray direction (= depth), inf: none."""
    prim: npt.NDArray[np.int64]
    normal: NDArrayF32
    origin: NDArrayF32
    dirs: NDArrayF32
    """(N,3) world ray directions (camera z component 1)."""


@functools.cache
def _pixel_dirs(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> NDArrayF32:
    """(H*W,3) camera-frame ray directions through pixel centres, z = 1."""
    u, v = np.meshgrid(np.arange(width, dtype=np.float64), np.arange(height, dtype=np.float64))
    d = np.stack([(u - cx) / fx, (v - cy) / fy, np.ones_like(u)], -1).reshape(-1, 3)
    return d.astype(np.float32)


@functools.cache
def _dir_norms(width: int, height: int, fx: float, fy: float, cx: float, cy: float) -> NDArrayF32:
    """(H*W,) length of each pixel's ray direction (z = 1): distance = depth * norm."""
    return np.linalg.norm(_pixel_dirs(width, height, fx, fy, cx, cy), axis=1).astype(np.float32)


def _hash01(x: npt.NDArray[np.int64]) -> NDArrayF32:
    """A fixed pseudo-random number in [0, 1) per integer (per-triangle tint)."""
    h = (x.astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)) >> np.uint64(40)
    return (h.astype(np.float32) / np.float32(2**24)).astype(np.float32)


class Renderer:
    """Renders views of a :class:`Scene` (see the module docstring). One per process: it owns the
    Embree scenes. ``nthreads``: ray-casting threads (0: all cores)."""

    def __init__(self, scene: Scene, lighting: Lighting | str = "sunny", sensor: Sensor | None = None,
                 nthreads: int = 1) -> None:
        o3d = open3d()
        self.scene = scene
        self.lighting = lighting_preset(lighting) if isinstance(lighting, str) else lighting
        self.sensor = sensor or Sensor()
        self.nthreads = int(nthreads)
        self._o3d = o3d
        self._rc = o3d.t.geometry.RaycastingScene()
        self._rc.add_triangles(o3d.core.Tensor(scene.vertices), o3d.core.Tensor(scene.triangles))
        self._net: Any = None
        if len(scene.net_triangles):
            self._net = o3d.t.geometry.RaycastingScene()
            self._net.add_triangles(o3d.core.Tensor(scene.net_vertices), o3d.core.Tensor(scene.net_triangles))
        cfg = scene.config
        self._dark = np.zeros((len(MATERIALS), 3), np.float32)
        self._light = np.zeros((len(MATERIALS), 3), np.float32)
        self._tint = np.zeros(len(MATERIALS), np.float32)
        for name, look in cfg.looks.items():
            self._dark[MAT[name]], self._light[MAT[name]] = look.dark_rgb, look.light_rgb
            self._tint[MAT[name]] = look.tint
        self._R_block_world = scene.T_world_block[:3, :3].T.astype(np.float32)
        # all materials' mip levels in one flat array: one gather per texture layer for every pixel
        n0 = cfg.texture_px
        self._tex_n = n0
        self._n_levels = min(len(v) for v in scene.textures.values())
        self._inv_tile = np.ones(len(MATERIALS), np.float32)
        self._tex_offset = np.zeros((len(MATERIALS), self._n_levels), np.int64)
        chunks, off = [np.full(n0 * n0, 0.5, np.float32)], n0 * n0  # offset 0: flat 0.5 (sky, tag, net)
        for name, levels in scene.textures.items():
            self._inv_tile[MAT[name]] = 1.0 / cfg.looks[name].tile_m
            for k in range(self._n_levels):
                self._tex_offset[MAT[name], k] = off
                chunks.append(levels[k].ravel())
                off += levels[k].size
        for m in range(len(MATERIALS)):
            if MATERIALS[m] not in scene.textures:
                for k in range(self._n_levels):
                    self._tex_offset[m, k] = 0  # the flat block fits every level's indices
        self._atlas = np.concatenate(chunks)
        # the net's shade as a raster mask (0.1 m cells) over the nets' bounding box
        self._net_mask: npt.NDArray[np.bool_] | None = None
        self._net_grid = (0.0, 0.0, 0.1)
        if scene.net_polygons and cfg.net_shade > 0:
            allp = np.concatenate(scene.net_polygons)
            x0, y0 = allp.min(axis=0) - 0.5
            x1, y1 = allp.max(axis=0) + 0.5
            cell = 0.1
            gx = x0 + cell * (np.arange(int(np.ceil((x1 - x0) / cell))) + 0.5)
            gy = y0 + cell * (np.arange(int(np.ceil((y1 - y0) / cell))) + 0.5)
            X, Y = np.meshgrid(gx, gy)
            pts = np.column_stack([X.ravel(), Y.ravel()])
            mask = np.zeros(len(pts), bool)
            for poly in scene.net_polygons:
                mask |= points_in_polygon(pts, poly)
            self._net_mask = mask.reshape(X.shape)
            self._net_grid = (float(x0), float(y0), cell)

    # --- ray casting ---------------------------------------------------------------------------------
    def _cast(self, rc: Any, origin: NDArrayF32, dirs: NDArrayF32) -> dict[str, Any]:
        rays = np.empty((len(dirs), 6), np.float32)
        rays[:, :3] = origin
        rays[:, 3:] = dirs
        return rc.cast_rays(self._o3d.core.Tensor.from_numpy(rays), nthreads=self.nthreads)  # type: ignore[no-any-return]

    def cast(self, camera: CameraModel, T_world_cam: NDArrayF) -> _Hits:
        """Cast one ray per pixel centre of ``camera`` at ``T_world_cam`` (4,4)."""
        dirs_cam = _pixel_dirs(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
        R = np.asarray(T_world_cam[:3, :3], dtype=np.float32)
        origin = np.asarray(T_world_cam[:3, 3], dtype=np.float32)
        dirs = dirs_cam @ R.T
        ans = self._cast(self._rc, origin, dirs)
        t = ans["t_hit"].numpy()
        prim = ans["primitive_ids"].numpy().astype(np.int64)
        return _Hits(t, prim, ans["primitive_normals"].numpy(), origin, dirs)

    # --- the image -----------------------------------------------------------------------------------
    def render(self, camera: CameraModel, T_world_cam: NDArrayF, *, gray: bool = False, noise: bool = False,
               rng: np.random.Generator | None = None, exposure: float | None = None, auto_exposure: bool = False,
               glare: bool = False, motion_T_world_cam: NDArrayF | None = None) -> View:
        """Render ``camera`` (rectified: zero distortion) at ``T_world_cam`` (4,4).

        ``gray``: one luminance channel (a monochrome sensor) instead of RGB. ``noise``: shot and read
        noise drawn from ``rng`` (required then). ``exposure``: gain overriding the lighting's;
        ``auto_exposure``: gain that brings the mean linear signal to 0.25 (clamped to 1/8..8 times
        the default). ``glare``: the camera is blinded by the sun (see :func:`apply_glare`).
        ``motion_T_world_cam`` (M,4,4): poses over the exposure; the image is the mean of the M
        renders (motion blur) and depth and ids come from pose ``M // 2``.
        """
        if np.any(camera.distortion != 0.0):
            raise ConfigError("render: renders rectified images; pass a camera model with zero distortion")
        if noise and rng is None:
            raise ConfigError("render: noise=True needs an rng")
        poses = [np.asarray(T_world_cam, dtype=np.float64)] if motion_T_world_cam is None else list(
            np.asarray(motion_T_world_cam, dtype=np.float64).reshape(-1, 4, 4))
        mid = len(poses) // 2
        h, w = camera.height, camera.width
        radiance = np.zeros((h * w, 3), np.float32)
        depth = mat = obj = None
        for k, T in enumerate(poses):
            hits = self.cast(camera, T)
            rad, m, o = self._shade(camera, hits)
            radiance += rad
            if k == mid:
                depth = np.where(np.isfinite(hits.t), hits.t, 0.0).astype(np.float32).reshape(h, w)
                mat, obj = m.reshape(h, w), o.reshape(h, w)
        if len(poses) > 1:
            radiance *= np.float32(1.0 / len(poses))
        assert depth is not None and mat is not None and obj is not None
        img = radiance.reshape(h, w, 3)
        gain = self.lighting.exposure if exposure is None else float(exposure)
        if auto_exposure:
            mean = float(img.mean())
            gain = float(np.clip(0.25 / max(mean, 1e-6), gain / 8.0, gain * 8.0))
        img *= (_vignette(h, w, self.sensor.vignetting) * np.float32(gain))[:, :, None]
        if glare:
            img = apply_glare(img, camera, np.asarray(T_world_cam, dtype=np.float64), self.lighting)
        if gray:
            img = np.ascontiguousarray(img @ np.array([0.299, 0.587, 0.114], np.float32))[:, :, None]
        flat = np.ascontiguousarray(img.reshape(h, -1))
        if noise:
            assert rng is not None
            _add_noise(flat, 1.0 / 255.0, self.sensor.full_well_e, rng)
        out = _encode(flat, self.sensor.gamma).reshape(h, w, -1)
        return View(out[:, :, 0] if gray else out, depth, mat, obj)

    def _shade(self, camera: CameraModel, hits: _Hits) -> tuple[NDArrayF32, NDArrayU8, npt.NDArray[np.int32]]:
        """Linear radiance (N,3), material (N,) and object ids (N,) of cast rays.

        Every step runs over all N rays at once (sky rays on a dummy triangle, overwritten at the end):
        cheaper than gathering the hit subset for each of a dozen passes.
        """
        sc = self.scene
        light = self.lighting
        valid = np.isfinite(hits.t)
        prim = np.where(valid, hits.prim, 0)
        mat = np.where(valid, sc.tri_material[prim], 0).astype(np.uint8)
        obj = np.where(valid, sc.tri_object[prim], -1).astype(np.int32)
        t = np.where(valid, hits.t, 0.0).astype(np.float32)
        d = hits.dirs
        p = hits.origin + t[:, None] * d
        nrm = hits.normal
        d_norm = _dir_norms(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
        cos_signed = np.einsum("ij,ij->i", nrm, d) / d_norm
        # two-sided surfaces: the normal facing the camera
        nrm = nrm * np.where(cos_signed > 0, np.float32(-1.0), np.float32(1.0))[:, None]
        footprint = t * d_norm / np.float32(camera.fx) / np.maximum(np.abs(cos_signed), np.float32(0.25))

        value = self._texture(mat, p, nrm, footprint)
        albedo = self._dark[mat] + (self._light[mat] - self._dark[mat]) * value[:, None]
        tint = self._tint[mat]
        albedo *= (1.0 + tint * (2.0 * _hash01(prim) - 1.0))[:, None]
        tag_pix = np.flatnonzero(mat == MAT["tag"])
        if len(tag_pix):
            albedo[tag_pix] = self._tag_albedo(camera, hits, tag_pix, obj[tag_pix])[:, None]

        ndl = nrm @ light.sun_dir_world.astype(np.float32)
        direct = np.maximum(ndl, 0.0)
        # light through a translucent leaf from behind
        direct += np.where(mat == MAT["leaf"], np.float32(0.35), np.float32(0.0)) * np.maximum(-ndl, 0.0)
        if self._net_mask is not None:
            direct *= self._net_sun(p)
        out = albedo * (np.float32(light.ambient) + np.float32(light.sun_irradiance) * direct)[:, None]

        sky = np.flatnonzero(~valid)
        if len(sky):
            el = d[sky, 2] / d_norm[sky]
            s_ = np.sqrt(np.clip(el, 0.0, 1.0))[:, None]
            hor = np.asarray(light.sky_horizon_rgb, np.float32)
            zen = np.asarray(light.sky_zenith_rgb, np.float32)
            out[sky] = (hor + (zen - hor) * s_) * np.where(el < 0, np.float32(0.5), np.float32(1.0))[:, None]
        if self._net is not None:
            self._net_layer(hits, out)
        return out.astype(np.float32), mat, obj

    def _texture(self, mat: NDArrayU8, p: NDArrayF32, nrm: NDArrayF32, footprint: NDArrayF32) -> NDArrayF32:
        """Texture value in [0, 1] per ray: its material's texture at the hit point ``p`` (N,3) projected
        along the dominant axis of ``nrm``, two layers, mip level from ``footprint`` (m per pixel)."""
        ax = np.abs(nrm)
        x_dom = (ax[:, 0] >= ax[:, 1]) & (ax[:, 0] >= ax[:, 2])
        z_dom = ~x_dom & (ax[:, 2] >= ax[:, 1])
        a = np.where(x_dom, p[:, 1], p[:, 0])
        b = np.where(z_dom, p[:, 1], p[:, 2])
        inv_tile = self._inv_tile[mat]
        out = np.zeros(len(p), np.float32)
        n0 = self._tex_n
        for scale, weight, off in ((1.0, 1.0 - _LAYER2_WEIGHT, 0.0), (_LAYER2_SCALE, _LAYER2_WEIGHT, 0.37)):
            f = inv_tile / np.float32(scale)  # tiles per metre
            # texels of level 0 per pixel footprint -> level (each level halves the resolution)
            ratio = np.maximum(footprint * f * np.float32(n0), np.float32(1.0))
            lvl = np.minimum(np.frexp(ratio)[1] - 1, self._n_levels - 1)
            n = (n0 >> lvl).astype(np.int64)
            i = np.floor((b * f + np.float32(off * 1.7)) * n).astype(np.int64) & (n - 1)
            j = np.floor((a * f + np.float32(off)) * n).astype(np.int64) & (n - 1)
            out += np.float32(weight) * self._atlas[self._tex_offset[mat, lvl] + i * n + j]
        return out

    def _net_sun(self, p: NDArrayF32) -> NDArrayF32:
        """Factor on the direct sunlight at world points ``p`` (N,3): ``1 - net_shade`` under the net."""
        assert self._net_mask is not None
        x0, y0, cell = self._net_grid
        ix = np.floor((p[:, 0] - x0) / cell).astype(np.int64)
        iy = np.floor((p[:, 1] - y0) / cell).astype(np.int64)
        h, w = self._net_mask.shape
        inside = (ix >= 0) & (ix < w) & (iy >= 0) & (iy < h)
        under = np.zeros(len(p), bool)
        under[inside] = self._net_mask[iy[inside], ix[inside]]
        return np.where(under, np.float32(1.0 - self.scene.config.net_shade), np.float32(1.0))

    def _tag_albedo(self, camera: CameraModel, hits: _Hits, pix: npt.NDArray[np.int64],
                    obj: npt.NDArray[np.int32]) -> NDArrayF32:
        """Gray albedo of tag-plate pixels ``pix`` (flat indices): 4 x 4 ray-plane samples per pixel."""
        sc = self.scene
        out = np.empty(len(pix), np.float32)
        u = (pix % camera.width).astype(np.float64)
        v = (pix // camera.width).astype(np.float64)
        offs = (np.arange(_TAG_SS) + 0.5) / _TAG_SS - 0.5
        # camera -> world rotation recovered from the pixel rays: dirs = R @ [x, y, 1]
        R = self._R_from_hits(camera, hits)
        for oid in np.unique(obj):
            sel = np.flatnonzero(obj == oid)
            tag = sc.tags[int(sc.object_index[oid])]
            T_tag_world = se3.inv(tag.T_world_tag)
            o_t = T_tag_world[:3, :3] @ hits.origin.astype(np.float64) + T_tag_world[:3, 3]
            n_cells = tag.cells.shape[0]
            half = 0.5 * n_cells * tag.cell_m
            acc = np.zeros(len(sel))
            front = o_t[2] > 0
            for du in offs:
                for dv in offs:
                    d_cam = np.stack([(u[sel] + du - camera.cx) / camera.fx, (v[sel] + dv - camera.cy) / camera.fy,
                                      np.ones(len(sel))], 1)
                    d_t = d_cam @ (T_tag_world[:3, :3] @ R).T
                    s = -o_t[2] / np.where(np.abs(d_t[:, 2]) > 1e-12, d_t[:, 2], 1e-12)
                    qx, qy = o_t[0] + s * d_t[:, 0], o_t[1] + s * d_t[:, 1]
                    col = np.clip(np.floor((qx + half) / tag.cell_m), 0, n_cells - 1).astype(np.int64)
                    row = np.clip(np.floor((half - qy) / tag.cell_m), 0, n_cells - 1).astype(np.int64)
                    acc += tag.cells[row, col]
            out[sel] = acc / _TAG_SS**2 if front else _PLATE_BACK_ALBEDO
        return out

    @staticmethod
    def _R_from_hits(camera: CameraModel, hits: _Hits) -> NDArrayF:
        dirs_cam = _pixel_dirs(camera.width, camera.height, camera.fx, camera.fy, camera.cx, camera.cy)
        # three non-collinear pixel rays determine R exactly: dirs = dirs_cam @ R.T
        k = np.array([0, camera.width - 1, len(dirs_cam) - 1])
        A = dirs_cam[k].astype(np.float64)
        B = hits.dirs[k].astype(np.float64)
        return np.asarray(np.linalg.solve(A, B).T)

    def _net_layer(self, hits: _Hits, out: NDArrayF32) -> None:
        """Blend the hail net (coverage, seams) over rays that pass through it before their hit."""
        up = np.flatnonzero(hits.dirs[:, 2] > 0)  # the camera is below the net: only rays going up reach it
        if not len(up):
            return
        ans = self._cast(self._net, hits.origin, np.ascontiguousarray(hits.dirs[up]))
        t_up = ans["t_hit"].numpy()
        hit = np.isfinite(t_up) & (t_up < hits.t[up])
        sel = up[hit]
        t_net = np.full(len(hits.t), np.inf, np.float32)
        t_net[sel] = t_up[hit]
        if not len(sel):
            return
        p = hits.origin + t_net[sel, None] * hits.dirs[sel]
        u_block = p @ self._R_block_world[0]
        seam = np.abs(np.mod(u_block, 3.0) - 1.5) > 1.5 - 0.04
        alpha = np.where(seam, 0.75, self.scene.config.net_coverage).astype(np.float32)[:, None]
        light = self.lighting
        net_rgb = np.asarray(_NET_ALBEDO, np.float32) * np.float32(light.ambient + 0.5 * light.sun_irradiance)
        out[sel] = (1.0 - alpha) * out[sel] + alpha * net_rgb


def apply_glare(img: NDArrayF32, camera: CameraModel, T_world_cam: NDArrayF, lighting: Lighting) -> NDArrayF32:
    """A camera blinded by a low sun: scene contrast crushed under a huge bloom, veiling flare and
    streaks that saturate most of the frame (linear (H,W,3) image after exposure, returned anew).

    The glare centre is the sun's projection when it is in front of the camera, else a point above
    the image centre (the blackout of the simulation says the camera faces the sun, wherever the
    sun of the lighting preset is).
    """
    h, w = img.shape[:2]
    sun_cam = T_world_cam[:3, :3].T @ lighting.sun_dir_world
    if sun_cam[2] > 0.1:
        su, sv = camera.fx * sun_cam[0] / sun_cam[2] + camera.cx, camera.fy * sun_cam[1] / sun_cam[2] + camera.cy
        su, sv = float(np.clip(su, -0.5 * w, 1.5 * w)), float(np.clip(sv, -0.5 * h, 1.5 * h))
    else:
        su, sv = 0.5 * w, 0.3 * h
    y, x = np.mgrid[0:h, 0:w].astype(np.float32)
    dx, dy = (x - su) / w, (y - sv) / w
    r = np.sqrt(dx * dx + dy * dy)
    theta = np.arctan2(dy, dx)
    bloom = 6.0 * np.exp(-((r / 0.25) ** 2)) + 1.6 * np.exp(-r / 0.6) + 0.7
    streaks = 0.8 * np.abs(np.cos(3.0 * theta)) ** 30 * np.exp(-r / 0.9)
    g = (bloom + streaks).astype(np.float32)[:, :, None]
    warm = np.array([1.0, 0.95, 0.85], np.float32)
    return np.asarray(0.25 * img + g * warm, dtype=np.float32)


def render_stereo(renderer: Renderer, camera: StereoCamera | tuple[CameraModel, float], T_world_left: NDArrayF,
                  **kwargs: Any) -> tuple[View, View]:
    """Left and right views of a rectified pair: the right camera is ``baseline`` metres along the left
    optical +x. ``kwargs`` go to :meth:`Renderer.render` (an ``rng`` draws the left noise first)."""
    if isinstance(camera, StereoCamera):
        left_model, right_model, baseline = camera.left, camera.right, camera.baseline_m
    else:
        left_model, baseline = camera
        right_model = left_model
    if not baseline > 0:
        raise ConfigError(f"render_stereo: baseline must be > 0 m, got {baseline}")
    T_left = np.asarray(T_world_left, dtype=np.float64)
    T_left_right = se3.make_T(t=[baseline, 0.0, 0.0])
    motion = kwargs.pop("motion_T_world_cam", None)
    left = renderer.render(left_model, T_left, motion_T_world_cam=motion, **kwargs)
    motion_r = None if motion is None else np.asarray(motion) @ T_left_right
    right = renderer.render(right_model, T_left @ T_left_right, motion_T_world_cam=motion_r, **kwargs)
    return left, right
