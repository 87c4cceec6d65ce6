"""Cameras and poses: COLMAP camera models (one table), pixel conventions, pose checks.

`Camera` holds a COLMAP camera (model name, size, parameters) in COLMAP's pixel
convention; `Camera.K_center()` is its intrinsic matrix in the matcher convention that matchers
and maps use, and `Camera.cam_from_img` takes such pixels (conventions: `deviloc_jax.pixels`).
Poses are [4, 4] world-to-camera matrices;
`check_pose` validates one read from a file, `camera_center` gives its centre; `refuse_fisheye`
stops a map or query list with a fisheye camera when it is read.
`undistort_points` is the JAX form of OpenCV's undistortion that PIN applies to keypoints.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import jax.numpy as jnp
import numpy as np

from .errors import MapError
from .pixels import from_colmap, to_colmap


class CameraModel(NamedTuple):
    """n_params: COLMAP parameter count; focal_pp: indices of fx, fy, cx, cy in the parameters;
    opencv: (OpenCV dist index, parameter index) pairs of its radial-tangential distortion
    (None: a fisheye model OpenCV's radial-tangential form cannot express)."""

    n_params: int
    focal_pp: tuple[int, int, int, int]
    opencv: tuple[tuple[int, int], ...] | None


MODELS: dict[str, CameraModel] = {
    "SIMPLE_PINHOLE": CameraModel(3, (0, 0, 1, 2), ()),
    "PINHOLE": CameraModel(4, (0, 1, 2, 3), ()),
    "SIMPLE_RADIAL": CameraModel(4, (0, 0, 1, 2), ((0, 3),)),
    "RADIAL": CameraModel(5, (0, 0, 1, 2), ((0, 3), (1, 4))),
    "OPENCV": CameraModel(8, (0, 1, 2, 3), ((0, 4), (1, 5), (2, 6), (3, 7))),
    "FULL_OPENCV": CameraModel(12, (0, 1, 2, 3), ((0, 4), (1, 5), (2, 6), (3, 7), (4, 8), (5, 9), (6, 10),
                                                  (7, 11))),
    "SIMPLE_RADIAL_FISHEYE": CameraModel(4, (0, 0, 1, 2), None),
    "RADIAL_FISHEYE": CameraModel(5, (0, 0, 1, 2), None),
    "OPENCV_FISHEYE": CameraModel(8, (0, 1, 2, 3), None),
}


@dataclass(frozen=True)
class Camera:
    """A COLMAP camera: model name, image size and parameters (COLMAP pixel convention)."""

    model: str
    width: int
    height: int
    params: tuple[float, ...]

    def __post_init__(self):
        if self.model not in MODELS:
            raise MapError(f"unsupported camera model {self.model!r}; known: {sorted(MODELS)}")
        if len(self.params) != MODELS[self.model].n_params:
            raise MapError(f"camera model {self.model} takes {MODELS[self.model].n_params} parameters, "
                           f"got {len(self.params)}: {self.params}")
        object.__setattr__(self, "params", tuple(float(p) for p in self.params))
        if not all(np.isfinite(self.params)):
            raise MapError(f"{self.model} camera has non-finite parameters {self.params}")
        i_fx, i_fy, _, _ = MODELS[self.model].focal_pp
        if self.params[i_fx] <= 0 or self.params[i_fy] <= 0:
            raise MapError(f"{self.model} camera has a non-positive focal length: {self.params}")
        if int(self.width) < 1 or int(self.height) < 1:
            raise MapError(f"camera size must be positive, got {self.width}x{self.height}")

    @classmethod
    def from_line(cls, line: str) -> tuple[str, "Camera"]:
        """Parses `NAME MODEL W H p1 p2 ...` (hloc query lists, cameras.txt) -> (name, Camera)."""
        elems = line.split()
        if len(elems) < 5:
            raise MapError(f"camera line needs NAME MODEL WIDTH HEIGHT PARAMS..., got {line!r}")
        return elems[0], cls(elems[1], int(elems[2]), int(elems[3]), tuple(map(float, elems[4:])))

    @classmethod
    def pinhole(cls, K: np.ndarray, width: int, height: int) -> "Camera":
        """A PINHOLE camera from a 3x3 intrinsic matrix K (COLMAP convention)."""
        K = np.asarray(K, np.float64)
        return cls("PINHOLE", int(width), int(height), (K[0, 0], K[1, 1], K[0, 2], K[1, 2]))

    @classmethod
    def from_K_center(cls, K: np.ndarray, width: int, height: int) -> "Camera":
        """A PINHOLE camera from a 3x3 K in the matcher convention: the inverse of `K_center`."""
        K = np.array(K, np.float64)
        K[:2, 2] = to_colmap(K[:2, 2])
        return cls.pinhole(K, width, height)

    @classmethod
    def from_pycolmap(cls, cam) -> "Camera":
        return cls(cam.model.name, int(cam.width), int(cam.height), tuple(np.asarray(cam.params).tolist()))

    def to_pycolmap(self):
        import pycolmap

        return pycolmap.Camera(model=self.model, width=self.width, height=self.height,
                               params=np.asarray(self.params, np.float64))

    def to_line(self, name: str) -> str:
        return " ".join([name, self.model, str(self.width), str(self.height)] + [repr(p) for p in self.params])

    def K(self) -> np.ndarray:
        """[3,3] intrinsic matrix in COLMAP's convention (distortion ignored)."""
        i_fx, i_fy, i_cx, i_cy = MODELS[self.model].focal_pp
        p = self.params
        return np.array([[p[i_fx], 0, p[i_cx]], [0, p[i_fy], p[i_cy]], [0, 0, 1]], np.float64)

    def cam_from_img(self, xy) -> np.ndarray:
        """Pixels [n, 2] in the matcher convention (integer = pixel centre) -> normalised,
        undistorted camera coordinates [n, 2] (x / z, y / z), distortion removed by pycolmap."""
        xy = np.asarray(xy, np.float64).reshape(-1, 2)
        return np.asarray(self.to_pycolmap().cam_from_img(to_colmap(xy)), np.float64).reshape(-1, 2)

    def opencv(self) -> tuple[np.ndarray, np.ndarray]:
        """(K [3, 3], dist [8]) float32 in COLMAP's pixel convention with OpenCV's distortion
        coefficients (k1, k2, p1, p2, k3, k4, k5, k6), for `undistort_points` / PIN's `dist`.
        Raises MapError for the fisheye models, which OpenCV's radial-tangential model cannot express."""
        spec = MODELS[self.model]
        if spec.opencv is None:
            raise MapError(f"camera model {self.model} has no OpenCV radial-tangential form")
        dist = np.zeros(8, np.float32)
        for i, j in spec.opencv:
            dist[i] = self.params[j]
        return self.K().astype(np.float32), dist

    def K_center(self) -> np.ndarray:
        """[3,3] intrinsics in the matcher convention (`pixels`): the principal point `from_colmap`."""
        K = self.K()
        K[:2, 2] = from_colmap(K[:2, 2])
        return K

    def scaled(self, sx: float, sy: float | None = None) -> "Camera":
        """The camera of the image resized by (sx, sy) (COLMAP rescaling: focal and principal point)."""
        sy = sx if sy is None else sy
        i_fx, i_fy, i_cx, i_cy = MODELS[self.model].focal_pp
        p = list(self.params)
        if i_fx == i_fy:
            if abs(sx - sy) > 1e-6:
                raise MapError(f"{self.model} has one focal length: cannot scale by ({sx}, {sy})")
            p[i_fx] *= sx
        else:
            p[i_fx] *= sx
            p[i_fy] *= sy
        p[i_cx] *= sx
        p[i_cy] *= sy
        return Camera(self.model, round(self.width * sx), round(self.height * sy), tuple(p))


UNDISTORT_ADVICE = ("undistort the images first, e.g. `colmap image_undistorter --image_path IMAGES --input_path MODEL "
                    "--output_path OUT` (OUT/images with a PINHOLE model in OUT/sparse), and use those")


def refuse_fisheye(cameras: dict[str, Camera], where: str) -> None:
    """MapError naming `where` if any of `cameras` (name -> Camera) has a fisheye model: PIN undistorts
    keypoints with OpenCV's radial-tangential model only, so such a camera would fail every query
    late; said up front, with the way out (`UNDISTORT_ADVICE`)."""
    fisheye = [n for n, c in cameras.items() if MODELS[c.model].opencv is None]
    if fisheye:
        models = sorted({cameras[n].model for n in fisheye})
        raise MapError(f"{where}: {len(fisheye)} camera(s) use the fisheye model {'/'.join(models)} (e.g. "
                       f"{fisheye[0]}), which the pipeline cannot undistort: {UNDISTORT_ADVICE}")


def check_pose(T, where: str) -> np.ndarray:
    """T as a [4,4] float64 world-to-camera pose, or MapError naming `where`: every entry finite,
    a rotation block orthonormal to 1e-3 with determinant +1, and a last row (0, 0, 0, 1)."""
    T = np.asarray(T, np.float64)
    if T.shape != (4, 4):
        raise MapError(f"{where}: a pose is 4x4, got shape {T.shape}")
    if not np.all(np.isfinite(T)):
        raise MapError(f"{where}: the pose has non-finite entries")
    R = T[:3, :3]
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-3 or np.linalg.det(R) < 0:
        raise MapError(f"{where}: the rotation is not a rotation (R R^T - I up to "
                       f"{np.abs(R @ R.T - np.eye(3)).max():.2g}, det {np.linalg.det(R):.3g})")
    if np.abs(T[3] - [0, 0, 0, 1]).max() > 1e-9:
        raise MapError(f"{where}: the last row of a pose must be 0 0 0 1, got {T[3]}")
    return T


def camera_center(T) -> np.ndarray:
    """Camera centre [3] in world coordinates of a [4,4] world-to-camera pose."""
    T = np.asarray(T, np.float64)
    return -T[:3, :3].T @ T[:3, 3]


def qvec_to_rotmat(q) -> np.ndarray:
    """COLMAP quaternion (w, x, y, z) -> [3,3] rotation (pycolmap's)."""
    import pycolmap

    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.asarray(pycolmap.Rotation3d(np.array([x, y, z, w])).matrix())


def rotmat_to_qvec(R) -> np.ndarray:
    """[3,3] rotation -> COLMAP quaternion (w, x, y, z), w >= 0 (pycolmap's)."""
    import pycolmap

    xyzw = pycolmap.Rotation3d(np.asarray(R, np.float64)).quat
    q = np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]])
    return q if q[0] >= 0 else -q


def undistort_points(pts2d, K, dist, num_iters: int = 5):
    """Removes OpenCV radial-tangential distortion from pixels (as kornia.undistort_points).

    pts2d: [N, 2] distorted pixels; K: [3, 3]; dist: [8] OpenCV coefficients
    (k1, k2, p1, p2, k3, k4, k5, k6; pad shorter vectors with zeros).
    Fixed-point iteration (num_iters, kornia's default 5), like cv::undistortPoints.
    Returns [N, 2] undistorted pixels (same K).
    """
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    k1, k2, p1, p2, k3, k4, k5, k6 = (dist[i] for i in range(8))
    x0 = (pts2d[:, 0] - cx) / fx
    y0 = (pts2d[:, 1] - cy) / fy
    x, y = x0, y0
    for _ in range(num_iters):
        r2 = x * x + y * y
        inv_rad = (1 + k4 * r2 + k5 * r2 * r2 + k6 * r2 ** 3) / (1 + k1 * r2 + k2 * r2 * r2 + k3 * r2 ** 3)
        dx = 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        dy = p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        x = (x0 - dx) * inv_rad
        y = (y0 - dy) * inv_rad
    return jnp.stack([fx * x + cx, fy * y + cy], axis=-1)
