"""Rasteriser for scene.Scene: a z-buffer over planar faces, exact depth per pixel.

Each visible face is filled with OpenCV's polygon fill inside its bounding box;
its inverse depth is an affine function of the pixel (u, v) (a plane seen
through a pinhole), so the z-test and the ground-truth depth are exact at every
pixel centre. Shading is procedural, evaluated from each pixel's 3D point.
Camera matrices come from model/camera.py.
"""

from __future__ import annotations

import functools
import math

import cv2
import numpy as np
import torch

from model import camera
from pipeline.synth import scene as sc

NEAR = 0.05   # m, near clipping plane
FAR = 600.0   # m, faces wholly beyond are skipped
SUN = np.array([0.45, 0.35, 0.82]) / np.linalg.norm([0.45, 0.35, 0.82])   # default sun direction (scene frame)
AMBIENT, DIFFUSE = 0.6, 0.4   # default light: ambient + diffuse * max(n . sun, 0)
ASPHALT = (78, 78, 82)        # default road colour


def scaled_intrinsics(K: np.ndarray, factor: float) -> np.ndarray:
    """K of the same view rendered `factor` times larger (supersampling)."""
    f = torch.tensor([factor], dtype=torch.float64)
    return camera.rescale_intrinsics(torch.from_numpy(K)[None], f, f)[0].numpy()


def world_to_optical(world_from_flu: np.ndarray) -> np.ndarray:
    return camera.world_to_optical_rotation(torch.from_numpy(world_from_flu)[None])[0].numpy()


def _clip_near(poly: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against z = NEAR for one polygon (n,3) in the optical frame."""
    out = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        ina, inb = a[2] >= NEAR, b[2] >= NEAR
        if ina:
            out.append(a)
        if ina != inb:
            s = (NEAR - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out) if len(out) >= 3 else np.zeros((0, 3))


def _edges(poly: np.ndarray) -> np.ndarray:
    """Edge functions of convex polygons (..., n, 2) as (..., n, 3) rows (a, b, c), a u + b v + c >= 0 inside."""
    nxt = np.roll(poly, -1, axis=-2)
    a, b = poly[..., 1] - nxt[..., 1], nxt[..., 0] - poly[..., 0]
    c = -(a * poly[..., 0] + b * poly[..., 1])
    area = np.sum(poly[..., 0] * nxt[..., 1] - nxt[..., 0] * poly[..., 1], axis=-1, keepdims=True)
    sign = np.where(area >= 0, 1.0, -1.0)
    return np.stack([a * sign, b * sign, c * sign], -1)


def _coverage(edges: np.ndarray, poly: np.ndarray, scale: int, origin: tuple[int, int], us: np.ndarray,
              vs: np.ndarray) -> np.ndarray:
    """Samples of the grid us (w,) x vs (h,) whose centres lie inside the polygon: exactly, so depth is
    never extrapolated beyond a face.

    Small boxes are tested sample by sample with the edge functions (n,3); in
    large ones OpenCV's fill does the interior, and the band along the outline,
    which the fill also takes where the outline merely touches a sample, is
    decided again by the edge functions. edges and poly are in 1x pixel
    coordinates, the grid's samples at `scale` times that, starting at `origin`.
    """
    height, width = len(vs), len(us)
    if height * width <= 400:
        inside = edges[:, 0, None, None] * us[None, None, :] + edges[:, 1, None, None] * vs[None, :, None] \
            + edges[:, 2, None, None]
        return (inside >= 0).all(0)
    mask = np.zeros((height, width), np.uint8)
    pts = np.round(((poly + 0.5) * scale - 0.5 - origin) * 16).astype(np.int32)
    cv2.fillPoly(mask, [pts], 1, lineType=cv2.LINE_8, shift=4)
    band = np.zeros_like(mask)
    cv2.polylines(band, [pts], True, 1, thickness=3, lineType=cv2.LINE_8, shift=4)
    bv, bu = np.nonzero(band)
    mask[bv, bu] = ((edges[:, 0, None] * us[bu] + edges[:, 1, None] * vs[bv] + edges[:, 2, None]) >= 0).all(0)
    return mask.view(bool)


def rasterize(scene: sc.Scene, K: np.ndarray, world_from_flu: np.ndarray, centre: np.ndarray, height: int,
              width: int, scales: tuple[int, ...] = (1,)) -> list[tuple[np.ndarray, np.ndarray]]:
    """Face index (-1: sky) and inverse depth (0: sky) of a view, once per scale.

    Args:
        K: (3,3) intrinsics of the (height, width) image; scales: render each
        buffer `s` times larger (supersampling), K rescaled accordingly.
    Returns:
        per scale: ids (H*s, W*s) int32 and inverse depth (H*s, W*s) float64.
    Convention: pixel centres at integer coordinates; depth along the optical axis.
    """
    R = world_to_optical(world_from_flu)
    fx, fy, px, py = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    V = (scene.verts - centre) @ R.T                                         # (F,4,3) optical frame
    front = np.einsum("fk,fk->f", scene.normal, centre - scene.verts[:, 0]) > 1e-9
    z = V[..., 2]
    keep = front & (z.max(1) > NEAR) & (z.min(1) < FAR)
    with np.errstate(divide="ignore", invalid="ignore"):
        u = fx * V[..., 0] / z + px
        v = fy * V[..., 1] / z + py
    all_front = z.min(1) >= NEAR
    outside = all_front & ((u.max(1) < -1) | (u.min(1) > width) | (v.max(1) < -1) | (v.min(1) > height))
    keep &= ~outside
    normal_opt = scene.normal @ R.T
    plane_c = np.einsum("fk,fk->f", normal_opt, V[:, 0])
    # inverse depth of face f at pixel (u, v) of the 1x image: a u + b v + e
    a = normal_opt[:, 0] / (fx * plane_c)
    b = normal_opt[:, 1] / (fy * plane_c)
    e = (normal_opt[:, 2] - normal_opt[:, 0] * px / fx - normal_opt[:, 1] * py / fy) / plane_c
    max_inv_z = 1.0 / np.maximum(z.min(1), NEAR)
    buffers = [(np.full((height * s, width * s), -1, np.int32), np.zeros((height * s, width * s), np.float64))
               for s in scales]
    grids = [((np.arange(width * s) + 0.5) / s - 0.5, (np.arange(height * s) + 0.5) / s - 0.5) for s in scales]
    order = np.flatnonzero(keep)
    order = order[np.argsort(z.min(1)[order], kind="stable")]              # near to far: occluded faces exit early
    # per-face scalars as Python floats: the loop below is dominated by per-call overhead
    a_, b_, e_, max_inv_z_ = (x.tolist() for x in (a, b, e, max_inv_z))
    u_lo, u_hi, v_lo, v_hi = (x.tolist() for x in (u.min(1), u.max(1), v.min(1), v.max(1)))
    all_front_ = all_front.tolist()
    quads = np.stack([u, v], -1)                                            # (F,4,2), 1x pixel coordinates
    with np.errstate(invalid="ignore"):                                     # (unused) rows of clipped faces
        quad_edges = _edges(quads)
    for f in order.tolist():
        if all_front_[f]:
            poly, edges = quads[f], quad_edges[f]
            lo0, lo1, hi0, hi1 = u_lo[f], v_lo[f], u_hi[f], v_hi[f]
        else:
            clipped = _clip_near(V[f])
            if len(clipped) == 0:
                continue
            poly = np.stack([fx * clipped[:, 0] / clipped[:, 2] + px, fy * clipped[:, 1] / clipped[:, 2] + py], -1)
            (lo0, lo1), (hi0, hi1) = poly.min(0).tolist(), poly.max(0).tolist()
            edges = _edges(poly)
        boxes = []
        hidden = True
        for s, (ids, zbuf) in zip(scales, buffers):
            x0, y0 = max(math.floor((lo0 + 0.5) * s - 0.5), 0), max(math.floor((lo1 + 0.5) * s - 0.5), 0)
            x1 = min(math.ceil((hi0 + 0.5) * s - 0.5), width * s - 1)
            y1 = min(math.ceil((hi1 + 0.5) * s - 0.5), height * s - 1)
            if x0 > x1 or y0 > y1:
                boxes.append(None)
                continue
            boxes.append((x0, y0, x1, y1))
            if hidden and zbuf[y0:y1 + 1, x0:x1 + 1].min() <= max_inv_z_[f]:
                hidden = False
        if hidden:
            continue
        for s, (ids, zbuf), (us, vs), box in zip(scales, buffers, grids, boxes):
            if box is None:
                continue
            x0, y0, x1, y1 = box
            gu, gv = us[x0:x1 + 1], vs[y0:y1 + 1]
            mask = _coverage(edges, poly, s, (x0, y0), gu, gv)
            inv_z = a_[f] * gu[None, :] + b_[f] * gv[:, None] + e_[f]
            sub_z = zbuf[y0:y1 + 1, x0:x1 + 1]
            update = mask & (inv_z > sub_z)
            sub_z[update] = inv_z[update]
            ids[y0:y1 + 1, x0:x1 + 1][update] = f
    return buffers


def _hash(i: np.ndarray, j: np.ndarray, seed: float) -> np.ndarray:
    """Pseudo-random in [0, 1) per integer lattice cell (i, j); float32 (and its fast sin) on purpose."""
    h = np.sin((i * 12.9898 + j * 78.233 + seed * 0.618).astype(np.float32) % np.float32(6283.1853)) \
        * np.float32(43758.5453)
    return h - np.floor(h)


def _noise(s: np.ndarray, t: np.ndarray, cell: float, seed: float) -> np.ndarray:
    return _hash(np.floor(s / cell), np.floor(t / cell), seed)


@functools.lru_cache(maxsize=16)
def _pixel_rays(fx: float, fy: float, px: float, py: float, height: int, width: int) -> tuple[np.ndarray, ...]:
    """Optical-frame ray components (x, y) with z = 1 through the pixel centres, each (H*W,) float32."""
    vv, uu = np.mgrid[0:height, 0:width]
    rx = ((uu - px) / fx).astype(np.float32).ravel()
    ry = ((vv - py) / fy).astype(np.float32).ravel()
    rx.setflags(write=False)
    ry.setflags(write=False)
    return rx, ry


def _face_table(scene: sc.Scene) -> np.ndarray:
    """Per-face shading inputs, (13, F) float32 rows: lit colour (3), s axis (3), t axis (3), s0, t0, param0, and
    the face's light relative to the default light (1 unless the scene has its own sun or ambient light: it scales
    the painted textures, road and windows, which otherwise carry their own colour)."""
    table = getattr(scene, "_face_table", None)
    if table is None:
        st = scene.style
        default = AMBIENT + DIFFUSE * np.clip(scene.normal @ SUN, 0, 1)
        if st.get("sun") is None and "ambient" not in st and "diffuse" not in st:
            light, relight = default, np.ones_like(default)
        else:
            sun = np.asarray(st["sun"], np.float64) if st.get("sun") is not None else SUN
            light = st.get("ambient", AMBIENT) + st.get("diffuse", DIFFUSE) * np.clip(scene.normal @ sun, 0, 1)
            relight = light / default
        s0 = np.einsum("fk,fk->f", scene.tex_origin, scene.tex_s)
        t0 = np.einsum("fk,fk->f", scene.tex_origin, scene.tex_t)
        table = np.concatenate([scene.color * light[:, None], scene.tex_s, scene.tex_t, s0[:, None], t0[:, None],
                                scene.tex_param[:, :1], relight[:, None]], 1).T.astype(np.float32).copy()
        scene._face_table = table
    return table


def _rgb(c) -> np.ndarray:
    return np.asarray(c, np.float32)


def shade(scene: sc.Scene, ids: np.ndarray, inv_z: np.ndarray, K: np.ndarray, world_from_flu: np.ndarray,
          centre: np.ndarray) -> np.ndarray:
    """RGB float32 image (H,W,3) in 0-255 of a rasterised view.

    Structure of arrays in float32: numpy is several times faster on flat
    float32 arrays than on (N,3) float64 broadcasts.
    """
    height, width = ids.shape
    R = world_to_optical(world_from_flu).astype(np.float32)
    rx, ry = _pixel_rays(K[0, 0], K[1, 1], K[0, 2], K[1, 2], height, width)
    f = ids.ravel()
    sky = f < 0
    f = np.maximum(f, 0)
    with np.errstate(divide="ignore"):
        depth = np.where(sky, 0.0, 1.0 / inv_z.ravel()).astype(np.float32)
    # world direction = R^T (rx, ry, 1); point = centre + depth * direction
    dirs = [R[0, k] * rx + R[1, k] * ry + R[2, k] for k in range(3)]
    X = [np.float32(centre[k]) + depth * dirs[k] for k in range(3)]
    table = _face_table(scene)
    col = [np.take(table[k], f) for k in range(3)]
    s = sum(X[k] * np.take(table[3 + k], f) for k in range(3)) - np.take(table[9], f)
    t = sum(X[k] * np.take(table[6 + k], f) for k in range(3)) - np.take(table[10], f)
    mat = np.take(scene.material, f)
    mat[sky] = -1
    seed = float(scene.seed % 1000)
    fine = _noise(s, t, 0.07, seed) * 0.5 + _noise(s, t, 0.35, seed + 1) * 0.5
    grain = 0.82 + 0.36 * fine

    relit = bool((table[12] != 1).any())

    def paint(where, rgb, gain=None):
        if relit:
            gain = np.take(table[12], f[where]) * (1 if gain is None else gain)
        for k in range(3):
            col[k][where] = rgb[k] if gain is None else rgb[k] * gain

    g = np.flatnonzero(mat == sc.GROUND)
    if len(g):
        x, y = X[0][g], X[1][g]
        road = np.abs(y) < scene.road_half_width
        gr = g[road]
        asphalt = 0.75 + 0.5 * (_noise(x[road], y[road], 0.05, seed + 2) * 0.6
                                + _noise(x[road], y[road], 0.6, seed + 3) * 0.4)
        paint(gr, _rgb(scene.style.get("asphalt", ASPHALT)), asphalt / grain[gr])
        for ym, w, dashed, rgb in scene.markings:
            m = road & (np.abs(y - ym) < w / 2)
            if dashed:
                m &= (x / 9.0 - np.floor(x / 9.0)) < 0.45
            paint(g[m], _rgb(rgb), (0.9 + 0.1 * fine[g[m]]) / grain[g[m]])
    m = np.flatnonzero(mat == sc.SIDEWALK)
    if len(m):
        p = np.maximum(np.take(table[11], f[m]), 0.3)
        joints = ((s[m] / p) % 1 < 0.06) | ((t[m] / p) % 1 < 0.06)
        grain[m[joints]] *= 0.7
    m = np.flatnonzero(mat == sc.FACADE)
    if len(m):
        spacing, floor_h = scene.tex_param[f[m], 0], scene.tex_param[f[m], 1]
        z = X[2][m]
        cs, rz = s[m] / spacing, z / floor_h
        window = ((cs % 1) > 0.22) & ((cs % 1) < 0.78) & ((rz % 1) > 0.3) & ((rz % 1) < 0.82) & (z > 0.8)
        w = m[window]
        lit = _hash(np.floor(cs[window]), np.floor(rz[window]), seed + 4 + f[w] * 0.01)
        paint(w, _rgb((45, 60, 85)), (0.6 + 0.9 * lit) / grain[w])
    grain[mat == sc.ROOF] *= 0.7
    m = np.flatnonzero(mat == sc.CAR_GLASS)
    paint(m, _rgb((35, 42, 55)), (0.8 + 0.4 * fine[m]) / grain[m])
    m = np.flatnonzero(mat == sc.FOLIAGE)
    if len(m):
        leaves = _hash(np.floor(X[0][m] / 0.25) + 31 * np.floor(X[2][m] / 0.25), np.floor(X[1][m] / 0.25), seed)
        grain[m] *= 0.55 + 0.9 * leaves
    out = np.stack([c * grain for c in col], -1)
    horizon, zenith = _rgb(scene.style["sky"][0]), _rgb(scene.style["sky"][1])
    visibility = scene.style.get("fog_visibility")
    if visibility:   # haze: blend towards the horizon colour with the distance along the ray (sky stays as is)
        keep = np.exp(depth * (-np.sqrt(rx * rx + ry * ry + 1) / np.float32(visibility)))
        out = out * keep[:, None] + horizon * (1 - keep)[:, None]
    elev = np.clip(dirs[2][sky] / np.sqrt(dirs[0][sky] ** 2 + dirs[1][sky] ** 2 + dirs[2][sky] ** 2) * 2.5, 0, 1)
    out[sky] = horizon * (1 - elev[:, None]) + zenith * elev[:, None]
    return np.clip(out, 0, 255).reshape(height, width, 3)


@functools.lru_cache(maxsize=16)
def _vignette_r2(height: int, width: int) -> np.ndarray:
    """Squared distance from the image centre over that of the corners, (H,W,1) float32."""
    vv, uu = np.mgrid[0:height, 0:width].astype(np.float32)
    cu, cv = (width - 1) / 2, (height - 1) / 2
    r2 = ((uu - cu) ** 2 + (vv - cv) ** 2) / max(cu * cu + cv * cv, 1e-9)
    r2 = r2[..., None].astype(np.float32)
    r2.setflags(write=False)
    return r2


def photometric(rgb: np.ndarray, photo: dict, gain: float, rng: np.random.Generator) -> np.ndarray:
    """A sensor's rendition of a float RGB image (H,W,3) 0-255: uint8 (H,W,3).

    In order: exposure (photo["exposure"] times this image's `gain`), vignetting
    (1 - k r^2, r = 1 at the corners), Gaussian blur (sigma px, 0: none),
    per-channel colour gain, gamma, Gaussian noise (sigma, 0-255 scale, drawn
    from `rng`), quantisation, and a JPEG round trip (quality, 0: none).
    """
    height, width = rgb.shape[:2]
    x = rgb * np.float32(photo["exposure"] * gain / 255.0)
    if photo["vignetting"] > 0:
        x = x * (1 - np.float32(photo["vignetting"]) * _vignette_r2(height, width))
    if photo["blur_sigma"] > 0:
        x = cv2.GaussianBlur(x, (0, 0), photo["blur_sigma"], borderType=cv2.BORDER_REFLECT)
    x = np.clip(x * np.asarray(photo["color_gain"], np.float32), 0, 1) ** np.float32(photo["gamma"]) * 255
    if photo["noise_sigma"] > 0:
        x = x + rng.standard_normal(x.shape, np.float32) * np.float32(photo["noise_sigma"])
    out = np.clip(np.round(x), 0, 255).astype(np.uint8)
    if photo["jpeg_quality"]:
        ok, buf = cv2.imencode(".jpg", cv2.cvtColor(out, cv2.COLOR_RGB2BGR),
                               [cv2.IMWRITE_JPEG_QUALITY, int(photo["jpeg_quality"])])
        out = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    return out


def render_view(scene: sc.Scene, K: np.ndarray, world_from_flu: np.ndarray, centre: np.ndarray, height: int,
                width: int, supersample: int = 2, photo: dict | None = None, gain: float = 1.0,
                rng: np.random.Generator | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Anti-aliased RGB uint8 (H,W,3) and exact depth along the optical axis (H,W) float32 (inf: sky).

    Args:
        K: (3,3) intrinsics of the output image; world_from_flu: (3,3) camera
        orientation in the scene; centre: (3,) camera centre in the scene.
        photo, gain, rng: photometric post-processing of the image after the
        supersampling resize (see photometric); None: the plain rendition.
    """
    scales = (supersample, 1) if supersample != 1 else (1,)
    buffers = rasterize(scene, K, world_from_flu, centre, height, width, scales)
    Ks = scaled_intrinsics(K, supersample) if supersample != 1 else K
    rgb = shade(scene, *buffers[0], Ks, world_from_flu, centre).astype(np.float32)
    if supersample != 1:
        rgb = cv2.resize(rgb, (width, height), interpolation=cv2.INTER_AREA)
    ids, inv_z = buffers[-1]
    with np.errstate(divide="ignore"):
        depth = np.where(ids >= 0, 1.0 / inv_z, np.inf).astype(np.float32)
    if photo is not None:
        return photometric(rgb, photo, gain, rng if rng is not None else np.random.default_rng(0)), depth
    return np.clip(np.round(rgb), 0, 255).astype(np.uint8), depth
