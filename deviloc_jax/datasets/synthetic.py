"""Synthetic textured scenes with exact depth, poses and a noisy SfM-like point cloud.

Everything is generated from a seed (numpy + OpenCV, no downloads):

    scene = make_scene(seed=0)                 # geometry, mapping + query views, points
    samples = scene.query_samples(topk=2)    # [QuerySample] for PIN training
    scene.write(out_dir)                       # images + COLMAP text model + query ground truth

Geometry is a set of textured rectangles ("quads": a ground plane, facades
forming a street corner, boxes standing on the ground). Views are ray-cast:
each pixel's ray is intersected with every quad's plane, the nearest hit wins
(z-buffer), and the quad's texture is sampled at the hit with a mip level
chosen from the pixel footprint. Depth is the exact camera z of the hit.

Textures are procedural and rich in matchable structure: multi-octave value
noise, random rectangles, ellipses, polylines and text-like glyph strings.

The point cloud imitates a SIFT SfM model: corners detected in the mapping
views are back-projected with the exact depth and merged, each point is
observed in the mapping views where it is visible (depth test) with an
incomplete track, its 3D position is jittered along and across the viewing ray
(triangulation noise), a few points are outliers (moved along the ray), and
each 2D observation carries detector noise.

World frame: z up, ground at z = 0, metres. T is world-to-camera (OpenCV
camera: x right, y down, z forward). Pixel centres at integer coordinates.
"""
from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from deviloc_jax.datasets import QuerySample, RefView
from deviloc_jax.atomic import atomic_save_npy, atomic_write_bytes, atomic_write_text
from deviloc_jax.cameras import Camera, rotmat_to_qvec
from deviloc_jax.pixels import to_colmap

_GLYPHS = "ABCDEFGHKLMNPRSTUVWXYZ0123456789#@&%"
_FONTS = (cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX, cv2.FONT_HERSHEY_COMPLEX,
          cv2.FONT_HERSHEY_TRIPLEX, cv2.FONT_HERSHEY_PLAIN)


# ----------------------------------------------------------------------------- textures

def _value_noise(rng: np.random.Generator, size: int, octaves: int = 6) -> np.ndarray:
    """Multi-octave value noise, [size, size, 3] float32 in about [0, 1]."""
    out = np.zeros((size, size, 3), np.float32)
    total = 0.0
    for o in range(octaves):
        cells = 2 ** (o + 2)
        amp = 0.65 ** o
        grid = rng.random((cells, cells, 3), dtype=np.float32)
        out += amp * cv2.resize(grid, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amp
    return np.clip(out / total, 0, 1)


def _color(rng: np.random.Generator) -> tuple[int, int, int]:
    return tuple(int(c) for c in rng.integers(0, 256, 3))


def procedural_texture(rng: np.random.Generator, size: int = 512, density: float = 1.0) -> np.ndarray:
    """A matchable texture: noise background, shapes, edges and glyph strings.

    rng: the generator (the texture is a function of its state); size: side in texels;
    density: scales the number of drawn elements. Returns [size, size, 3] uint8 RGB.
    """
    base = _value_noise(rng, size)
    tint = rng.uniform(0.35, 1.0, 3).astype(np.float32)
    img = np.clip(255 * (0.25 + 0.75 * base * tint), 0, 255).astype(np.uint8)
    n = max(1, int(density * size / 512 * 30))
    for _ in range(n):
        kind = rng.integers(0, 4)
        p = rng.integers(0, size, 2)
        s = int(rng.integers(max(4, size // 40), max(5, size // 6)))
        col = _color(rng)
        if kind == 0:
            q = p + rng.integers(-s, s + 1, 2)
            cv2.rectangle(img, tuple(int(v) for v in p), tuple(int(v) for v in q), col,
                          -1 if rng.random() < 0.6 else int(rng.integers(1, 5)), cv2.LINE_AA)
        elif kind == 1:
            axes = (int(rng.integers(2, s)), int(rng.integers(2, s)))
            cv2.ellipse(img, tuple(int(v) for v in p), axes, float(rng.uniform(0, 180)), 0, 360, col,
                        -1 if rng.random() < 0.5 else int(rng.integers(1, 4)), cv2.LINE_AA)
        elif kind == 2:
            pts = (p + rng.integers(-s, s + 1, (int(rng.integers(3, 7)), 2))).astype(np.int32)
            cv2.polylines(img, [pts], bool(rng.random() < 0.5), col, int(rng.integers(1, 4)), cv2.LINE_AA)
        else:
            text = "".join(rng.choice(list(_GLYPHS), int(rng.integers(2, 7))))
            scale = float(rng.uniform(0.6, 2.2)) * size / 512
            cv2.putText(img, text, tuple(int(v) for v in p), _FONTS[int(rng.integers(len(_FONTS)))],
                        scale, col, int(rng.integers(1, 4)), cv2.LINE_AA)
    return img


def facade_texture(rng: np.random.Generator, size: int = 512) -> np.ndarray:
    """A building-like texture: a procedural wall with an irregular grid of framed windows and signs."""
    img = procedural_texture(rng, size, density=0.5)
    rows, cols = int(rng.integers(2, 5)), int(rng.integers(2, 6))
    cw, ch = size / cols, size / rows
    for r in range(rows):
        for c in range(cols):
            if rng.random() < 0.2:
                continue
            x0 = int(c * cw + rng.uniform(0.12, 0.3) * cw)
            y0 = int(r * ch + rng.uniform(0.12, 0.3) * ch)
            x1 = int((c + 1) * cw - rng.uniform(0.12, 0.3) * cw)
            y1 = int((r + 1) * ch - rng.uniform(0.12, 0.3) * ch)
            glass = np.array(_color(rng)) // 3
            cv2.rectangle(img, (x0, y0), (x1, y1), tuple(int(v) for v in glass), -1, cv2.LINE_AA)
            cv2.rectangle(img, (x0, y0), (x1, y1), _color(rng), int(rng.integers(2, 6)), cv2.LINE_AA)
            if rng.random() < 0.4:
                text = "".join(rng.choice(list(_GLYPHS), int(rng.integers(2, 5))))
                cv2.putText(img, text, (x0 + 3, y1 - 4), _FONTS[int(rng.integers(len(_FONTS)))],
                            0.7 * size / 512, _color(rng), 2, cv2.LINE_AA)
    return img


# ----------------------------------------------------------------------------- geometry

@dataclass
class Quad:
    """A textured rectangle origin + s*u + t*v, s, t in [0, 1] (u, v orthogonal edges).

    origin, u, v: [3] float64 world; texture: [h, w, 3] uint8 (texel (0, 0) at origin,
    columns along u, rows along v); albedo: shading factor applied to the texture.
    """

    origin: np.ndarray
    u: np.ndarray
    v: np.ndarray
    texture: np.ndarray
    albedo: float = 1.0
    pyramid: list[np.ndarray] = field(default_factory=list, repr=False)

    def __post_init__(self):
        if abs(float(np.dot(self.u, self.v))) > 1e-6 * np.linalg.norm(self.u) * np.linalg.norm(self.v):
            raise ValueError("Quad edges u and v must be orthogonal")
        if not self.pyramid:
            levels = [self.texture.astype(np.float32)]
            while min(levels[-1].shape[:2]) > 8:
                levels.append(cv2.pyrDown(levels[-1]))
            self.pyramid = levels

    @property
    def normal(self) -> np.ndarray:
        n = np.cross(self.u, self.v)
        return n / np.linalg.norm(n)


def _box_quads(rng, center_xy, size, yaw, tex_size) -> list[Quad]:
    """The 4 sides and the top of a box standing on the ground."""
    sx, sy, sz = size
    c, s = np.cos(yaw), np.sin(yaw)
    ex = np.array([c, s, 0.0]) * sx
    ey = np.array([-s, c, 0.0]) * sy
    ez = np.array([0.0, 0.0, sz])
    o = np.array([center_xy[0], center_xy[1], 0.0]) - ex / 2 - ey / 2
    faces = [(o, ex, ez), (o + ex, ey, ez), (o + ex + ey, -ex, ez), (o + ey, -ey, ez), (o + ez, ex, ey)]
    return [Quad(fo, fu, fv, procedural_texture(rng, tex_size), float(rng.uniform(0.7, 1.0)))
            for fo, fu, fv in faces]


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """World-to-camera [4,4] of an OpenCV camera at eye looking at target (world z up)."""
    z = target - eye
    z = z / np.linalg.norm(z)
    x = np.cross(z, np.array([0.0, 0.0, 1.0]))
    x = x / np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ eye
    return T


# ----------------------------------------------------------------------------- rendering

def render(quads: list[Quad], K: np.ndarray, T: np.ndarray, hw: tuple[int, int],
           sky: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Ray-casts the quads into a view.

    quads: the scene; K [3,3]; T [4,4] world-to-camera; hw: (H, W); sky: optional [H, W, 3]
    float32 background. Returns (image [H, W, 3] float32 0..255 before shading noise,
    depth [H, W] float32 camera z, 0 where no surface is hit).
    """
    H, W = hw
    ys, xs = np.mgrid[0:H, 0:W]
    pix = np.stack([xs.ravel(), ys.ravel(), np.ones(H * W)], axis=1)
    rays = pix @ np.linalg.inv(K).T                      # z = 1
    ray_len = np.linalg.norm(rays, axis=1)
    R, t = T[:3, :3], T[:3, 3]
    f = 0.5 * (K[0, 0] + K[1, 1])
    zbuf = np.full(H * W, np.inf)
    image = np.zeros((H * W, 3), np.float32) if sky is None else sky.reshape(-1, 3).astype(np.float32).copy()
    for q in quads:
        o, u, v = R @ q.origin + t, R @ q.u, R @ q.v
        n = np.cross(u, v)
        n /= np.linalg.norm(n)
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            lam = (o @ n) / denom
        hit = np.isfinite(lam) & (lam > 1e-3) & (lam < zbuf)
        if not hit.any():
            continue
        idx = np.nonzero(hit)[0]
        X = rays[idx] * lam[idx, None]
        s = (X - o) @ u / (u @ u)
        tt = (X - o) @ v / (v @ v)
        inside = (s >= 0) & (s <= 1) & (tt >= 0) & (tt <= 1)
        idx, s, tt = idx[inside], s[inside], tt[inside]
        if idx.size == 0:
            continue
        lam_i = lam[idx]
        zbuf[idx] = lam_i
        th, tw = q.texture.shape[:2]
        # texels per pixel along the most stretched direction
        cos = np.abs(denom[idx]) / ray_len[idx]
        footprint = lam_i * ray_len[idx] / f / np.maximum(cos, 0.05) * max(tw / np.linalg.norm(q.u),
                                                                          th / np.linalg.norm(q.v))
        level = np.clip(np.round(np.log2(np.maximum(footprint, 1.0))), 0, len(q.pyramid) - 1).astype(int)
        shade = q.albedo * (0.6 + 0.4 * abs(float(n @ (R @ np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])))))
        for lv in np.unique(level):
            sel = level == lv
            tex = q.pyramid[lv]
            sc = tex.shape[1] / tw
            mx = s[sel] * (tw - 1) * sc
            my = tt[sel] * (th - 1) * tex.shape[0] / th
            image[idx[sel]] = _sample_texture(tex, mx, my) * shade
    depth = np.where(np.isfinite(zbuf), zbuf, 0.0).astype(np.float32)
    return image.reshape(H, W, 3), depth.reshape(H, W)


def _sample_texture(tex: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear texture lookup at texel positions x, y [n] -> [n, 3] (cv2.remap in 2D chunks)."""
    n = len(x)
    cols = 1024
    rows = -(-n // cols)
    mx = np.zeros(rows * cols, np.float32)
    my = np.zeros(rows * cols, np.float32)
    mx[:n], my[:n] = x, y
    vals = cv2.remap(tex, mx.reshape(rows, cols), my.reshape(rows, cols), cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_REFLECT)
    return vals.reshape(-1, 3)[:n]


def _finish(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Per-image exposure change, slight blur and sensor noise -> uint8."""
    gain, bias = rng.uniform(0.8, 1.2), rng.uniform(-15, 15)
    img = cv2.GaussianBlur(image * gain + bias, (0, 0), 0.6)
    img = img + rng.normal(0, 2.0, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


# ----------------------------------------------------------------------------- scene

@dataclass
class View:
    """A rendered view. image [H,W,3] uint8 RGB; K [3,3], T [4,4] world-to-camera (float32);
    depth [H,W] float32 camera z (0 = sky); name."""

    image: np.ndarray
    K: np.ndarray
    T: np.ndarray
    depth: np.ndarray
    name: str


@dataclass
class SyntheticScene:
    """A generated scene.

    quads: the geometry.  mapping, queries: rendered `View`s.
    points3d: [P, 3] float32 noisy SfM-like points (world).  points_true: [P, 3] their
    exact surface positions.  outlier: [P] bool, points moved far off the surface.
    obs_ids[i] [n_i] int, obs_xy[i] [n_i, 2] float32: points observed in mapping view i
    and their (noisy) 2D observations.
    """

    quads: list[Quad]
    mapping: list[View]
    queries: list[View]
    points3d: np.ndarray
    points_true: np.ndarray
    outlier: np.ndarray
    obs_ids: list[np.ndarray]
    obs_xy: list[np.ndarray]
    seed: int

    def ref_view(self, i: int) -> RefView:
        """Mapping view i with its observed points as a `RefView`."""
        m = self.mapping[i]
        ids = self.obs_ids[i]
        return RefView(m.image, m.K, m.T, self.obs_xy[i], self.points3d[ids], m.name)

    def covisibility(self, view: View) -> np.ndarray:
        """Number of map points visible in `view` that each mapping view observes -> [n_mapping]."""
        vis = visible_points(self.points_true, view)
        return np.array([int(np.count_nonzero(vis[ids])) for ids in self.obs_ids])

    def query_samples(self, topk: int = 2, queries: list[View] | None = None) -> list[QuerySample]:
        """One `QuerySample` per query, refs = the topk most co-visible mapping views."""
        out = []
        for q in self.queries if queries is None else queries:
            order = np.argsort(-self.covisibility(q), kind="stable")[:topk]
            out.append(QuerySample(q.image, q.K, q.T, q.depth, [self.ref_view(int(i)) for i in order], q.name))
        return out

    def mapping_samples(self, topk: int = 2) -> list[QuerySample]:
        """Mapping views used as queries against the other mapping views (more training data)."""
        out = []
        for i, m in enumerate(self.mapping):
            cov = self.covisibility(m)
            cov[i] = -1
            order = np.argsort(-cov, kind="stable")[:topk]
            out.append(QuerySample(m.image, m.K, m.T, m.depth, [self.ref_view(int(j)) for j in order], m.name))
        return out

    def write(self, out_dir: str | os.PathLike) -> Path:
        """Writes the scene for the localization pipeline and demo.

        Layout: images/<name>.png (mapping and query views), sfm/{cameras,images,points3D}.txt
        (COLMAP text model of the mapping views, PINHOLE cameras, COLMAP's pixel convention),
        queries.json (per query: image, K, T world-to-camera, width, height),
        depth/<name>.npy (float32 camera z). Files are written atomically. Returns out_dir.
        """
        out = Path(out_dir)
        (out / "images").mkdir(parents=True, exist_ok=True)
        (out / "sfm").mkdir(exist_ok=True)
        (out / "depth").mkdir(exist_ok=True)
        for v in self.mapping + self.queries:
            ok, buf = cv2.imencode(".png", cv2.cvtColor(v.image, cv2.COLOR_RGB2BGR))
            if not ok:
                raise RuntimeError(f"could not encode image {v.name}")
            atomic_write_bytes(out / "images" / f"{v.name}.png", buf.tobytes())
            atomic_save_npy(out / "depth" / f"{v.name}.npy", v.depth)
        cams, imgs = [], []
        point_tracks: dict[int, list[tuple[int, int]]] = {}
        for i, m in enumerate(self.mapping):
            H, W = m.depth.shape
            cam = Camera.from_K_center(m.K, W, H)
            cams.append(f"{i + 1} {cam.model} {W} {H} " + " ".join(f"{p:.10g}" for p in cam.params))
            qvec = rotmat_to_qvec(m.T[:3, :3].astype(np.float64))
            tvec = m.T[:3, 3]
            line = f"{i + 1} " + " ".join(f"{x:.12g}" for x in (*qvec, *tvec)) + f" {i + 1} {m.name}.png"
            obs = []
            for k, (pid, xy) in enumerate(zip(self.obs_ids[i], to_colmap(self.obs_xy[i]))):
                obs.append(f"{xy[0]:.6f} {xy[1]:.6f} {int(pid) + 1}")
                point_tracks.setdefault(int(pid), []).append((i + 1, k))
            imgs.append(line + "\n" + " ".join(obs))
        pts = []
        for pid in sorted(point_tracks):
            x, y, z = self.points3d[pid]
            track = " ".join(f"{im} {k}" for im, k in point_tracks[pid])
            pts.append(f"{pid + 1} {x:.8g} {y:.8g} {z:.8g} 128 128 128 1.0 {track}")
        atomic_write_text(out / "sfm" / "cameras.txt", "\n".join(cams) + "\n")
        atomic_write_text(out / "sfm" / "images.txt", "\n".join(imgs) + "\n")
        atomic_write_text(out / "sfm" / "points3D.txt", "\n".join(pts) + "\n")
        queries = [{"name": f"{q.name}.png", "K": q.K.tolist(), "T": q.T.tolist(),
                    "width": int(q.depth.shape[1]), "height": int(q.depth.shape[0])} for q in self.queries]
        atomic_write_text(out / "queries.json", json.dumps({"seed": self.seed, "queries": queries}, indent=1))
        return out


def visible_points(points: np.ndarray, view: View, rel_tol: float = 0.01) -> np.ndarray:
    """Which world points [P,3] are visible in `view` (in the image, in front, pass the depth test).

    A point is visible when its camera z agrees with the rendered depth at its pixel
    within rel_tol (relative). Returns [P] bool.
    """
    H, W = view.depth.shape
    cam = points @ view.T[:3, :3].T + view.T[:3, 3]
    z = cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = (cam / z[:, None]) @ view.K.T
    xi, yi = np.round(uv[:, 0]), np.round(uv[:, 1])
    ok = (z > 0) & (xi >= 0) & (xi <= W - 1) & (yi >= 0) & (yi <= H - 1)
    d = np.zeros(len(points))
    d[ok] = view.depth[yi[ok].astype(int), xi[ok].astype(int)]
    return ok & (d > 0) & (np.abs(d - z) <= rel_tol * np.maximum(z, 1e-6))


def _intrinsics(hw: tuple[int, int], fov_deg: float) -> np.ndarray:
    H, W = hw
    f = 0.5 * W / np.tan(np.deg2rad(fov_deg) / 2)
    return np.array([[f, 0, (W - 1) / 2], [0, f, (H - 1) / 2], [0, 0, 1]])


def make_scene(seed: int = 0, n_mapping: int = 10, n_queries: int = 5, hw: tuple[int, int] = (480, 640),
               tex_size: int = 512, n_boxes: int | None = None, max_corners: int = 600,
               obs_noise_px: float = 0.7, outlier_ratio: float = 0.04,
               track_keep: float = 0.7) -> SyntheticScene:
    """Generates a street-corner scene and renders it.

    seed: everything is a function of it.  n_mapping / n_queries: views along a walk in front
    of the facades (queries between and off the mapping trajectory).  hw: (H, W) of every view.
    tex_size: texture side.  n_boxes: boxes on the ground (random 2-5 if None).
    max_corners: corners detected per mapping view to seed the point cloud.
    obs_noise_px: std of 2D observation noise.  outlier_ratio: fraction of points moved
    off the surface.  track_keep: chance a visible point is observed in a further view.
    Returns a `SyntheticScene`.
    """
    rng = np.random.default_rng(seed)
    depth_back = rng.uniform(9, 14)
    half_w = rng.uniform(6, 9)
    h_wall = rng.uniform(5, 9)
    quads = [
        Quad(np.array([-3 * half_w, -4.0, 0.0]), np.array([6 * half_w, 0, 0]), np.array([0, depth_back + 6, 0.0]),
             procedural_texture(rng, tex_size * 2, density=2.0), 0.9),
        Quad(np.array([-half_w, depth_back, h_wall]), np.array([2 * half_w, 0, 0]), np.array([0, 0, -h_wall]),
             facade_texture(rng, tex_size * 2)),
        Quad(np.array([-half_w, -2.0, h_wall]), np.array([0, depth_back + 2, 0]), np.array([0, 0, -h_wall]),
             facade_texture(rng, tex_size)),
        Quad(np.array([half_w, depth_back, h_wall]), np.array([0, -(depth_back + 2), 0]), np.array([0, 0, -h_wall]),
             facade_texture(rng, tex_size)),
    ]
    for _ in range(int(rng.integers(2, 6)) if n_boxes is None else n_boxes):
        c = (rng.uniform(-0.7, 0.7) * half_w, rng.uniform(0.35, 0.85) * depth_back)
        size = (rng.uniform(0.6, 2.5), rng.uniform(0.6, 2.5), rng.uniform(0.5, 2.5))
        quads += _box_quads(rng, c, size, rng.uniform(0, np.pi), tex_size // 2)

    K = _intrinsics(hw, rng.uniform(55, 70))
    H, W = hw
    sky_col = np.array([150, 180, 220], np.float32) * rng.uniform(0.8, 1.1)
    sky = np.broadcast_to(sky_col * np.linspace(0.8, 1.1, H)[:, None, None], (H, W, 3))

    def camera(u: float, jitter: float) -> np.ndarray:
        eye = np.array([(u - 0.5) * 1.2 * half_w + rng.normal(0, jitter), rng.uniform(-1.5, 1.0) + rng.normal(0, jitter),
                        rng.uniform(1.2, 2.2)])
        target = np.array([rng.uniform(-0.5, 0.5) * half_w, rng.uniform(0.5, 1.0) * depth_back, rng.uniform(0.5, 2.5)])
        return _look_at(eye, target)

    def view(T: np.ndarray, name: str) -> View:
        img, depth = render(quads, K, T, hw, sky)
        return View(_finish(img, rng), K.astype(np.float32), T.astype(np.float32), depth, name)

    mapping = [view(camera(u, 0.2), f"map{i:03d}") for i, u in enumerate(np.linspace(0, 1, n_mapping))]
    queries = [view(camera(u, 0.5), f"query{i:03d}") for i, u in enumerate(rng.uniform(0.05, 0.95, n_queries))]

    # point cloud: corners of the mapping views, back-projected with exact depth
    pts = []
    for m in mapping:
        gray = cv2.cvtColor(m.image, cv2.COLOR_RGB2GRAY)
        c = cv2.goodFeaturesToTrack(gray, max_corners, 0.01, 6)
        if c is None:
            continue
        xy = np.round(c.reshape(-1, 2)).astype(int)
        d = m.depth[xy[:, 1], xy[:, 0]]
        xy, d = xy[d > 0], d[d > 0]
        cam = np.concatenate([xy, np.ones((len(xy), 1))], 1) @ np.linalg.inv(m.K.astype(np.float64)).T * d[:, None]
        R, t = m.T[:3, :3].astype(np.float64), m.T[:3, 3].astype(np.float64)
        pts.append((cam - t) @ R)
    points_true = np.concatenate(pts) if pts else np.zeros((0, 3))
    # merge near-duplicates (the same corner seen from several views)
    key = np.round(points_true / 0.02).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    points_true = points_true[np.sort(first)]

    vis = np.stack([visible_points(points_true, m) for m in mapping])      # [n_mapping, P]
    keep = rng.random(vis.shape) < track_keep
    first_seen = np.argmax(vis, axis=0)
    keep[first_seen, np.arange(vis.shape[1])] = True                         # observed where detected
    obs = vis & keep
    tracked = obs.sum(0) >= 2
    points_true, obs = points_true[tracked], obs[:, tracked]

    # triangulation noise: across-ray ~ obs noise at the nearest observing view, 3x along the ray
    P = len(points_true)
    noisy = points_true.copy()
    outlier = rng.random(P) < outlier_ratio
    for p in range(P):
        i = int(np.argmax(obs[:, p]))
        C = -mapping[i].T[:3, :3].T.astype(np.float64) @ mapping[i].T[:3, 3]
        ray = points_true[p] - C
        dist = np.linalg.norm(ray)
        ray /= dist
        sigma = obs_noise_px * dist / K[0, 0]
        noisy[p] += rng.normal(0, sigma, 3) + ray * rng.normal(0, 2 * sigma)
        if outlier[p]:
            noisy[p] += ray * dist * rng.choice([-1, 1]) * rng.uniform(0.05, 0.3)

    obs_ids, obs_xy = [], []
    for i, m in enumerate(mapping):
        ids = np.nonzero(obs[i])[0]
        cam = points_true[ids] @ m.T[:3, :3].T.astype(np.float64) + m.T[:3, 3]
        uv = (cam / cam[:, 2:3]) @ K.T
        xy = uv[:, :2] + rng.normal(0, obs_noise_px, (len(ids), 2))
        obs_ids.append(ids)
        obs_xy.append(xy.astype(np.float32))
    return SyntheticScene(quads, mapping, queries, noisy.astype(np.float32), points_true.astype(np.float32),
                          outlier, obs_ids, obs_xy, seed)
