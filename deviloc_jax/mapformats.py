"""Maps in the formats users have, read into a `maps.SceneMap` (`read_map`), and their poses for
`map --poses` (`read_poses`); the format is found from the files present (`detect_format`) or named.

| format   | found as | read |
|----------|----------|------|
| colmap   | a folder with images.bin or images.txt | `SceneMap.from_colmap` |
| scenemap | a .npz | `SceneMap.load` |
| kapture  | a folder with sensors/ (or its sensors/trajectories.txt) | `_read_kapture` |
| nvm      | a .nvm file (VisualSFM NVM_V3) | `_read_nvm` |
| bundler  | bundle.out (v0.3) with list.txt | `_read_bundler` |
| openmvg  | sfm_data.json | `_read_openmvg` |
| opensfm  | reconstruction.json | `_read_opensfm` |

Conventions. Poses become world-to-camera [4, 4] in the computer-vision camera frame (x right, y down,
z forward). Each reader turns its format's image coordinates into COLMAP's, and `_scene_map` takes them
`from_colmap`, as `SceneMap.from_colmap` does, into the matcher convention SceneMap stores
(conventions: `deviloc_jax.pixels`). Cameras become COLMAP
models (`cameras.MODELS`); a fisheye one is refused when the map is read (`cameras.refuse_fisheye`).

A map without per-image observations (OpenSfM's reconstruction.json has none; a kapture without
reconstruction/observations.txt) keeps its points but no observations: `localize` then says to use
`--method sparse`, which re-triangulates the map from its poses, or to build a map from its poses
with `deviloc-jax map --poses`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .cameras import Camera, check_pose, qvec_to_rotmat, refuse_fisheye, rotmat_to_qvec
from .errors import MapError
from .maps import SceneMap
from .pixels import from_colmap

FORMATS = ("colmap", "scenemap", "kapture", "nvm", "bundler", "openmvg", "opensfm")
FORMATS_HELP = ("colmap (a folder with images.bin or images.txt), scenemap (.npz), kapture (a folder with sensors/), "
                "nvm (VisualSFM .nvm), bundler (bundle.out with list.txt), openmvg (sfm_data.json), "
                "opensfm (reconstruction.json)")
# what marks each format inside a folder, in the order they are tried
_IN_FOLDER = {"colmap": ("images.bin", "images.txt"), "kapture": ("sensors/sensors.txt", "sensors/trajectories.txt"),
              "openmvg": ("sfm_data.json",), "opensfm": ("reconstruction.json",),
              "bundler": ("bundle.out", "bundle/bundle.out"), "nvm": ("*.nvm",)}
_RECORDS_DATA = "sensors/records_data"


# ----------------------------------------------------------------------------- entry points
# |norm - 1| allowed in a poses file's quaternions (rounding to 4 decimals stays within it)
QUATERNION_TOL = 1e-3

def detect_format(path, fmt: str | None = None, flag: str = "--map-format") -> tuple[str, Path]:
    """The format of a map and the path its reader takes.

    path: a map folder or file. fmt: the format if named (one of FORMATS), else found from the files.
    flag: the option that names it, for the error message.
    Returns (format, path): a folder for colmap and kapture, else the file.
    Raises MapError (one line: the formats and how to convert) when no format fits.
    """
    p = Path(path)
    if not p.exists():
        raise MapError(f"{p}: not found")
    if fmt is not None and fmt not in FORMATS:
        raise MapError(f"unknown map format {fmt!r}; known: {', '.join(FORMATS)}")
    if p.is_file():
        found = fmt or _format_of_file(p)
        if found is not None:
            return found, _reader_path(found, p)
    else:
        for name in [fmt] if fmt else list(_IN_FOLDER):
            hits = sorted(h for pattern in _IN_FOLDER.get(name, ()) for h in p.glob(pattern))
            if name == "nvm" and len(hits) > 1:
                raise MapError(f"{p} holds several .nvm files ({', '.join(h.name for h in hits)}): pass one")
            if hits:
                return name, _reader_path(name, hits[0])
    named = f"as {fmt} " if fmt else ""
    raise MapError(f"{p}: no map {named}found; known formats: {FORMATS_HELP}. Name the format with {flag} if the "
                   "files are named otherwise, or convert the map to a COLMAP model (e.g. with kapture's "
                   "kapture_import_*.py then kapture_export_colmap.py)")


def read_map(path, image_dir, fmt: str | None = None, cache_dir=None) -> SceneMap:
    """The map at `path` (any of FORMATS, found by `detect_format` unless fmt names it).

    image_dir: the folder the map's image names are relative to (NVM and Bundler read the image
      sizes from these files).
    cache_dir: where a COLMAP model's conversion is cached (`SceneMap.from_colmap`; None: not cached).
    Returns a SceneMap; MapError for an unreadable map or a fisheye camera.
    """
    fmt, p = detect_format(path, fmt)
    image_dir = Path(image_dir)
    if fmt == "colmap":
        smap = SceneMap.from_colmap(p, image_dir, cache_dir=cache_dir)
    elif fmt == "scenemap":
        smap = SceneMap.load(p)
    else:
        smap = _READERS[fmt](p, image_dir)
    refuse_fisheye(smap.cameras, f"map {p}")
    return smap


def read_poses(path, image_dir, fmt: str | None = None) -> tuple[dict[str, np.ndarray], dict[str, Camera] | None]:
    """Known poses for `map --poses`: a results file (`name qw qx qy qz tx ty tz` per line,
    world-to-camera; fmt "results"), a kapture trajectories.txt or folder, or any map of FORMATS.

    Returns (name -> [4, 4] world-to-camera, name -> Camera or None for a results file, which has no
    intrinsics). MapError, one line, for a file that is none of these.
    """
    p = Path(path)
    if fmt == "results" or (fmt is None and p.is_file() and _format_of_file(p) is None):
        return _read_results(p), None
    fmt, root = detect_format(p, fmt, flag="--poses-format")
    if fmt == "kapture":
        cameras, poses = _kapture_images(root)
        return poses, cameras
    smap = read_map(root, image_dir, fmt)
    return smap.poses, smap.cameras


def write_kapture(out_dir, cameras: dict[str, Camera], poses: dict[str, np.ndarray]) -> None:
    """Writes images, cameras and poses as a kapture (sensors/sensors.txt, records_camera.txt,
    trajectories.txt) in out_dir.

    cameras: name -> Camera for every image (in record order: its index is the timestamp); images
      sharing a camera share a sensor (cam0, cam1, ...). poses: name -> [4, 4] world-to-camera, for
      the images that have one (the others get a record, no trajectory).
    """
    from .atomic import atomic_write_text

    bad = [n for n in cameras if "," in n]
    if bad:
        raise MapError(f"kapture cannot hold image names with a comma, e.g. {bad[0]!r}")
    sensor_of: dict[Camera, str] = {}
    records, trajectories = [], []
    for ts, (name, cam) in enumerate(cameras.items()):
        sensor = sensor_of.setdefault(cam, f"cam{len(sensor_of)}")
        records.append(f"{ts}, {sensor}, {name}")
        if name in poses:
            T = np.asarray(poses[name], np.float64)
            vals = list(rotmat_to_qvec(T[:3, :3])) + list(T[:3, 3])
            trajectories.append(f"{ts}, {sensor}, " + ", ".join(f"{v:.10g}" for v in vals))
    sensors = [f"{s}, , camera, {c.model}, {c.width}, {c.height}, " + ", ".join(repr(v) for v in c.params)
               for c, s in sensor_of.items()]
    head = "# kapture format: 1.1\n"
    out = Path(out_dir) / "sensors"
    for fname, columns, rows in (
            ("sensors.txt", "sensor_device_id, name, sensor_type, [sensor_params]+", sensors),
            ("records_camera.txt", "timestamp, device_id, image_path", records),
            ("trajectories.txt", "timestamp, device_id, qw, qx, qy, qz, tx, ty, tz", trajectories)):
        atomic_write_text(out / fname, head + f"# {columns}\n" + "".join(r + "\n" for r in rows))


# ----------------------------------------------------------------------------- shared steps
def _format_of_file(p: Path) -> str | None:
    """The format a map file's name says, or None."""
    if p.suffix == ".npz":
        return "scenemap"
    if p.suffix.lower() == ".nvm":
        return "nvm"
    if p.suffix == ".out":
        return "bundler"
    if p.parent.name == "sensors" and p.suffix == ".txt":
        return "kapture"
    return {"images.bin": "colmap", "images.txt": "colmap", "sfm_data.json": "openmvg",
            "reconstruction.json": "opensfm"}.get(p.name)


def _reader_path(fmt: str, p: Path) -> Path:
    """The folder (colmap, kapture) or file (the others) a reader takes, from a file that marks it."""
    if p.is_dir():
        return p
    if fmt == "colmap":
        return p.parent
    if fmt == "kapture":
        if p.parent.name != "sensors":
            raise MapError(f"{p}: a kapture file lies in KAPTURE/sensors/; pass the kapture folder")
        return p.parent.parent
    return p


def _read_results(p: Path) -> dict[str, np.ndarray]:
    """results.read_results (quaternions within QUATERNION_TOL of unit); a line that is not
    `name qw qx qy qz tx ty tz` (the file may be of another format) raises one MapError line that names
    the other formats, a bad quaternion its own."""
    from .results import RESULTS_LINE, read_results

    try:
        return read_results(p, unit_tol=QUATERNION_TOL)
    except ValueError as e:
        if f"expected {RESULTS_LINE!r}, got" not in str(e):
            raise
        raise MapError(f"{e}; --poses also reads {FORMATS_HELP}, or name one with --poses-format") from None


def _pose(q, t, where: str) -> np.ndarray:
    """[4, 4] world-to-camera from a quaternion (w, x, y, z) and a translation; MapError naming `where`."""
    q = np.asarray(q, np.float64)
    if not np.all(np.isfinite(q)) or np.linalg.norm(q) < 1e-12:
        raise MapError(f"{where}: the quaternion {q.tolist()} is not a rotation")
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = qvec_to_rotmat(q), t
    return check_pose(T, where)


def _rt_pose(R, t, where: str) -> np.ndarray:
    """[4, 4] world-to-camera from a rotation [3, 3] and a translation [3]; MapError naming `where`."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return check_pose(T, where)


def _camera(model: str, width, height, params, where: str) -> Camera:
    """Camera, its MapError prefixed with `where`."""
    try:
        return Camera(model, int(width), int(height), tuple(float(v) for v in params))
    except (MapError, ValueError) as e:
        raise MapError(f"{where}: {e}") from None


def _scene_map(cameras: dict[str, Camera], poses: dict[str, np.ndarray], points3d,
               obs: dict[str, tuple[list, list]], image_dir: Path) -> SceneMap:
    """The SceneMap of images with cameras and poses (name -> ..., the same names).

    points3d: [P, 3] world points. obs: name -> (xy list [n] of (x, y) in COLMAP's pixel convention,
      point index list [n]); a name without obs observes nothing.
    Observations are stored in the matcher convention (`pixels.from_colmap`), as `SceneMap.from_colmap` does.
    """
    names = sorted(poses)
    obs_xy = {n: from_colmap(np.array(obs.get(n, ([], []))[0], np.float64).reshape(-1, 2)) for n in names}
    obs_ids = {n: np.array(obs.get(n, ([], []))[1], np.int64) for n in names}
    return SceneMap(names, {n: cameras[n] for n in names}, {n: poses[n] for n in names},
                    np.asarray(points3d, np.float64).reshape(-1, 3), obs_xy, obs_ids, image_dir)


def _add_obs(obs: dict, name: str, xy, point: int) -> None:
    xys, ids = obs.setdefault(name, ([], []))
    xys.append(xy)
    ids.append(point)


def _numbers(tokens: list[str], where: str) -> np.ndarray:
    """tokens as float64 [n]; MapError naming `where` and the first token that is not a number."""
    try:
        return np.array(tokens, np.float64)
    except ValueError:
        bad = next(t for t in tokens if not _is_number(t))
        raise MapError(f"{where}: expected numbers, got {bad[:40]!r}") from None


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _image_dimensions(image_dir: Path, name: str, fmt: str) -> tuple[int, int]:
    """(w, h) of a map image: NVM and Bundler do not store it."""
    from .images import ImageReadError, image_dimensions

    try:
        return image_dimensions(image_dir / name)
    except ImageReadError as e:
        raise MapError(f"{e}: {fmt} stores no image sizes, so they are read from the images; --images must be "
                       "the folder the map's image names are relative to") from None


# ----------------------------------------------------------------------------- kapture
def _kapture_rows(path: Path, min_fields: int, exact: bool = False) -> list[tuple[str, list[str]]]:
    """A kapture CSV file -> [(where, fields)], comments and blank lines skipped, fields stripped; MapError
    for a row of fewer than min_fields fields (exact: of another count)."""
    if not path.is_file():
        raise MapError(f"kapture file not found: {path}")
    rows = []
    for k, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        fields = [f.strip() for f in line.split(",")]
        if len(fields) < min_fields or (exact and len(fields) != min_fields):
            raise MapError(f"{path}:{k}: expected {'' if exact else 'at least '}{min_fields} comma-separated fields, "
                           f"got {line!r}")
        rows.append((f"{path}:{k}", fields))
    return rows


def _kapture_images(root: Path) -> tuple[dict[str, Camera], dict[str, np.ndarray]]:
    """The posed camera images of a kapture: (name -> Camera, name -> [4, 4] world-to-camera).

    sensors.txt: `sensor_id, name, camera, MODEL, w, h, params...` (COLMAP models). trajectories.txt:
    `timestamp, device_id, qw, qx, qy, qz, tx, ty, tz`, world-to-device; a rig's pose reaches its
    cameras through rigs.txt (`rig_id, sensor_id, rig-to-sensor q, t`). records_camera.txt:
    `timestamp, sensor_id, image_path`. Images without a pose (queries) are left out.
    """
    sensors = root / "sensors"
    cams = {}
    for where, f in _kapture_rows(sensors / "sensors.txt", 3):
        if f[2] == "camera":
            if len(f) < 6:
                raise MapError(f"{where}: a camera needs MODEL, WIDTH, HEIGHT and parameters")
            cams[f[0]] = _camera(f[3], _numbers(f[4:5], where)[0], _numbers(f[5:6], where)[0], f[6:], where)
    traj = {(f[0], f[1]): _pose(_numbers(f[2:6], where), _numbers(f[6:9], where), where)
            for where, f in _kapture_rows(sensors / "trajectories.txt", 9, exact=True)}
    rigs = {}
    if (sensors / "rigs.txt").is_file():
        rigs = {f[1]: (f[0], _pose(_numbers(f[2:6], where), _numbers(f[6:9], where), where))
                for where, f in _kapture_rows(sensors / "rigs.txt", 9, exact=True)}
    cameras, poses = {}, {}
    for where, (ts, sensor, image) in _kapture_rows(sensors / "records_camera.txt", 3, exact=True):
        if sensor not in cams:
            raise MapError(f"{where}: sensor {sensor!r} is not a camera of {sensors / 'sensors.txt'}")
        T = traj.get((ts, sensor))
        if T is None and sensor in rigs and (ts, rigs[sensor][0]) in traj:
            T = rigs[sensor][1] @ traj[ts, rigs[sensor][0]]          # sensor-from-rig @ rig-from-world
        if T is not None:
            cameras[image], poses[image] = cams[sensor], T
    if not poses:
        raise MapError(f"{root}: no image of records_camera.txt has a pose in trajectories.txt")
    return cameras, poses


def _read_kapture(root: Path, image_dir: Path) -> SceneMap:
    """A kapture folder (format 1.0 or 1.1): its posed images (`_kapture_images`) and, where present,
    reconstruction/points3d.txt (`X, Y, Z[, R, G, B]`) with reconstruction/observations.txt (1.1:
    `point_id, keypoints_type, [image_path, keypoint_index]*`; 1.0: without keypoints_type) and the
    keypoints files they index (reconstruction/keypoints[/TYPE]/IMAGE.kpt, raw little-endian rows of
    keypoints.txt's `name, dtype, dsize`, x and y first, in COLMAP's pixel convention as kapture's
    COLMAP import writes them). Of several keypoint types, the first observations.txt names is used.
    Image names are the records' paths (relative to sensors/records_data)."""
    cameras, poses = _kapture_images(root)
    rec = root / "reconstruction"
    points = np.zeros((0, 3))
    obs: dict = {}
    if (rec / "points3d.txt").is_file():
        points = np.array([_numbers(f[:3], w) for w, f in _kapture_rows(rec / "points3d.txt", 3)]).reshape(-1, 3)
    if (rec / "observations.txt").is_file():
        _kapture_observations(rec, poses, len(points), obs)
    return _scene_map(cameras, poses, points, obs, image_dir)


def _kapture_observations(rec: Path, poses: dict, n_points: int, obs: dict) -> None:
    """Fills obs (name -> (xy, ids)) from reconstruction/observations.txt; see `_read_kapture`."""
    keypoints: dict[str, np.ndarray] = {}
    kp_type = None
    for where, f in _kapture_rows(rec / "observations.txt", 3):
        typed = len(f) % 2 == 0                       # 1.1: point, type, pairs; 1.0: point, pairs
        if typed:
            kp_type = f[1] if kp_type is None else kp_type
            if f[1] != kp_type:
                continue
        kdir = rec / "keypoints" / kp_type if typed else rec / "keypoints"
        pid = int(_numbers(f[:1], where)[0])
        if not 0 <= pid < n_points:
            raise MapError(f"{where}: point {pid} is not a line of points3d.txt ({n_points} points)")
        pairs = f[2:] if typed else f[1:]
        for image, feat in zip(pairs[::2], pairs[1::2]):
            if image not in poses:
                continue
            if image not in keypoints:
                keypoints[image] = _kapture_keypoints(kdir, image)
            k = int(_numbers([feat], where)[0])
            if not 0 <= k < len(keypoints[image]):
                raise MapError(f"{where}: keypoint {k} of {image} is beyond its {len(keypoints[image])} keypoints")
            _add_obs(obs, image, keypoints[image][k], pid)


def _kapture_keypoints(kdir: Path, image: str) -> np.ndarray:
    """[n, 2] keypoints xy of one image from KDIR/IMAGE.kpt (dtype and row size from KDIR/keypoints.txt)."""
    if (kdir / "keypoints.tar").is_file():
        raise MapError(f"{kdir}: keypoints in keypoints.tar are not read: extract it there first "
                       "(tar xf keypoints.tar)")
    where, f = _kapture_rows(kdir / "keypoints.txt", 3)[0]
    try:
        dtype, dsize = np.dtype(f[1]).newbyteorder("<"), int(f[2])
    except (TypeError, ValueError):
        raise MapError(f"{where}: expected `name, dtype, dsize`, got {', '.join(f)!r}") from None
    path = kdir / f"{image}.kpt"
    if not path.is_file():
        raise MapError(f"keypoints file not found: {path} (observations.txt refers to {image})")
    raw = np.fromfile(path, dtype)
    if dsize < 2 or raw.size % dsize:
        raise MapError(f"{path}: {raw.size} values are not rows of {dsize} (keypoints.txt's dsize)")
    return raw.reshape(-1, dsize)[:, :2].astype(np.float64)


# ----------------------------------------------------------------------------- VisualSFM NVM
def _read_nvm(path: Path, image_dir: Path) -> SceneMap:
    """VisualSFM's NVM_V3, its first model: `n_cameras`, then per camera `name focal qw qx qy qz cx cy cz
    d 0` (the quaternion of the world-to-camera rotation, the camera CENTRE, VisualSFM's radial
    distortion d), then `n_points`, per point `X Y Z R G B n [image feature x y]*n` with x, y from the
    image centre (x right, y down). The principal point is the image centre; the sizes come from the
    image files. VisualSFM's distortion acts on measured pixels, undistorted = measured * (1 + d |measured /
    focal|^2); d = 0 gives SIMPLE_PINHOLE, else the RADIAL camera that fits that inverse (`_nvm_radial`).
    The measurements' centre is (w/2, h/2) in COLMAP's convention (SiftGPU's keypoints have the
    top-left image corner at 0)."""
    lines = [ln for ln in path.read_text().splitlines() if ln.strip()]
    if not lines or not lines[0].startswith("NVM_V3"):
        raise MapError(f"{path}: not an NVM_V3 file (its first line is {lines[0][:40]!r})" if lines
                       else f"{path}: empty NVM file")
    if "FixedK" in lines[0]:
        raise MapError(f"{path}: NVM with a fixed calibration (FixedK) is not read; export the model without it")
    try:
        n_cams = int(lines[1])
        cam_lines = lines[2:2 + n_cams]
        n_points = int(lines[2 + n_cams])
        point_lines = lines[3 + n_cams:3 + n_cams + n_points]
    except (IndexError, ValueError):
        raise MapError(f"{path}: truncated or malformed NVM (camera and point counts)") from None
    if len(cam_lines) < n_cams or len(point_lines) < n_points:
        raise MapError(f"{path}: truncated NVM: fewer cameras or points than its counts")
    names, cameras, poses, sizes = [], {}, {}, []
    for k, line in enumerate(cam_lines, 3):
        elems = line.split()
        where = f"{path}:{k}"
        if len(elems) < 10:
            raise MapError(f"{where}: expected 'name focal qw qx qy qz cx cy cz d 0', got {line!r}")
        name, (f, qw, qx, qy, qz, cx, cy, cz, d) = elems[0], _numbers(elems[1:10], where)
        w, h = _image_dimensions(image_dir, name, "NVM")
        R = _pose([qw, qx, qy, qz], np.zeros(3), where)[:3, :3]
        poses[name] = _rt_pose(R, -R @ np.array([cx, cy, cz]), where)     # NVM stores the centre C: t = -R C
        if d == 0:
            cameras[name] = _camera("SIMPLE_PINHOLE", w, h, (f, w / 2, h / 2), where)
        else:
            cameras[name] = _camera("RADIAL", w, h, (f, w / 2, h / 2, *_nvm_radial(f, d, w, h, where)), where)
        names.append(name)
        sizes.append((w, h))
    points, obs = [], {}
    for k, line in enumerate(point_lines, 4 + n_cams):
        where = f"{path}:{k}"
        v = _numbers(line.split(), where)
        if len(v) < 7 or len(v) != 7 + 4 * int(v[6]):
            raise MapError(f"{where}: expected 'X Y Z R G B n' and n measurements 'image feature x y'")
        for i, _, x, y in v[7:].reshape(-1, 4):
            if not 0 <= int(i) < n_cams:
                raise MapError(f"{where}: image index {int(i)} is not one of the {n_cams} cameras")
            w, h = sizes[int(i)]
            _add_obs(obs, names[int(i)], (x + w / 2, y + h / 2), len(points))
        points.append(v[:3])
    return _scene_map(cameras, poses, points, obs, image_dir)


def _nvm_radial(focal: float, d: float, w: int, h: int, where: str, tol_px: float = 0.05) -> tuple[float, float]:
    """COLMAP RADIAL (k1, k2) of VisualSFM's measurement distortion d (see `_read_nvm`).

    COLMAP distorts undistorted normalised points, u -> u (1 + k1 |u|^2 + k2 |u|^4); VisualSFM undistorts
    measured ones, v -> v (1 + d |v|^2). k1, k2 are the least-squares fit of the first to the inverse of
    the second out to the image corners. MapError (undistort the images instead) when the fit is off by
    more than tol_px pixels somewhere, or when VisualSFM's mapping folds over within the image.
    """
    v = np.linspace(0.0, np.hypot(w, h) / 2 / focal, 256)
    u = v * (1 + d * v ** 2)
    if np.any(np.diff(u) <= 0):
        raise MapError(f"{where}: VisualSFM's radial distortion {d} folds the image over; undistort the images "
                       "(VisualSFM's export of undistorted images) and use that NVM")
    (k1, k2), *_ = np.linalg.lstsq(np.stack([u ** 3, u ** 5], 1), v - u, rcond=None)
    err = focal * np.abs(u * (1 + k1 * u ** 2 + k2 * u ** 4) - v).max()
    if err > tol_px:
        raise MapError(f"{where}: VisualSFM's radial distortion {d} has no COLMAP RADIAL form within {tol_px} px "
                       f"({err:.2g} px off at the image corners); undistort the images (VisualSFM's export of "
                       "undistorted images) and use that NVM")
    return float(k1), float(k2)


# ----------------------------------------------------------------------------- Bundler
def _read_bundler(path: Path, image_dir: Path) -> SceneMap:
    """Bundler's bundle.out (v0.3) with its image list list.txt (beside it or one folder up; the first
    word of each line an image path, in camera order). Per camera `f k1 k2`, R (3 rows), t: the camera
    frame looks down -z with y up, so R, t are turned into the computer-vision frame (y and z negated).
    Its distortion, p' = f (1 + k1 |p|^2 + k2 |p|^4) p, is COLMAP's RADIAL with the principal point at the
    image centre. Per point: position, colour, `n [camera key x y]*n`, x, y from the image centre with y
    up. Cameras with f = 0 are unregistered and left out. Image sizes come from the image files."""
    lst = next((c for c in (path.parent / "list.txt", path.parent.parent / "list.txt") if c.is_file()), None)
    if lst is None:
        raise MapError(f"{path}: no list.txt (Bundler's image list) beside it or in {path.parent.parent}")
    image_names = [ln.split()[0].removeprefix("./") for ln in lst.read_text().splitlines() if ln.strip()]
    lines = path.read_text().splitlines()
    if not lines or not lines[0].startswith("# Bundle file v0.3"):
        raise MapError(f"{path}: not a Bundler v0.3 file (its first line must be '# Bundle file v0.3')")
    v = _numbers(" ".join(lines[1:]).split(), str(path))
    try:
        n_cams, n_points = int(v[0]), int(v[1])
        cams = v[2:2 + 15 * n_cams].reshape(n_cams, 15)
    except (IndexError, ValueError):
        raise MapError(f"{path}: truncated Bundler file (camera block)") from None
    if n_cams != len(image_names):
        raise MapError(f"{path} has {n_cams} cameras but {lst} lists {len(image_names)} images")
    flip = np.diag([1.0, -1.0, -1.0])        # Bundler camera (y up, looking down -z) -> x right, y down, z forward
    cameras, poses, sizes = {}, {}, {}
    for i, (name, c) in enumerate(zip(image_names, cams)):
        if c[0] == 0:
            continue
        where = f"{path}: camera {i} ({name})"
        w, h = _image_dimensions(image_dir, name, "Bundler")
        cameras[name] = _camera("RADIAL", w, h, (c[0], w / 2, h / 2, c[1], c[2]), where)
        poses[name] = _rt_pose(flip @ c[3:12].reshape(3, 3), flip @ c[12:15], where)
        sizes[name] = (w, h)
    points, obs, at = [], {}, 2 + 15 * n_cams
    for p in range(n_points):
        if at + 7 > len(v) or at + 7 + 4 * int(v[at + 6]) > len(v):
            raise MapError(f"{path}: truncated Bundler file (point {p} of {n_points})")
        n = int(v[at + 6])
        for i, _, x, y in v[at + 7:at + 7 + 4 * n].reshape(-1, 4):
            if not 0 <= int(i) < n_cams:
                raise MapError(f"{path}: point {p} is seen by camera {int(i)}, not one of the {n_cams}")
            name = image_names[int(i)]
            if name in sizes:
                w, h = sizes[name]
                _add_obs(obs, name, (x + w / 2, h / 2 - y), p)
        points.append(v[at:at + 3])
        at += 7 + 4 * n
    return _scene_map(cameras, poses, points, obs, image_dir)


# ----------------------------------------------------------------------------- OpenMVG
def _read_openmvg(path: Path, image_dir: Path) -> SceneMap:
    """OpenMVG's sfm_data.json (cereal JSON): views (filename under local_path, id_intrinsic, id_pose),
    intrinsics (`_openmvg_camera`), extrinsics (rotation: world-to-camera R, center: the camera
    centre, so t = -R C), structure (X and observations `{key: view, value: {id_feat, x}}`). Pixel
    coordinates are taken as COLMAP's, as OpenMVG's own COLMAP export writes them unchanged. Views without
    a pose or intrinsic are unregistered and left out."""
    data = _json(path)
    try:
        kinds: dict[int, str] = {}
        intrinsics = {}
        for item in data["intrinsics"]:
            val = item["value"]
            pid = int(val["polymorphic_id"]) & 0x7FFFFFFF   # the first of a type carries its name (high bit set)
            if "polymorphic_name" in val:
                kinds[pid] = val["polymorphic_name"]
            intrinsics[item["key"]] = _openmvg_camera(kinds.get(pid, "?"), val["ptr_wrapper"]["data"],
                                                      f"{path}: intrinsic {item['key']}")
        extrinsics = {item["key"]: item["value"] for item in data["extrinsics"]}
        view_name, cameras, poses = {}, {}, {}
        for item in data["views"]:
            view = item["value"]["ptr_wrapper"]["data"]
            if view["id_intrinsic"] not in intrinsics or view["id_pose"] not in extrinsics:
                continue
            name = str(Path(view.get("local_path") or "") / view["filename"])
            ext = extrinsics[view["id_pose"]]
            R = np.array(ext["rotation"], np.float64)
            poses[name] = _rt_pose(R, -R @ np.array(ext["center"], np.float64), f"{path}: view {name}")
            cameras[name] = intrinsics[view["id_intrinsic"]]
            view_name[item["key"]] = name
        points, obs = [], {}
        for item in data["structure"]:
            for ob in item["value"]["observations"]:
                if ob["key"] in view_name:
                    _add_obs(obs, view_name[ob["key"]], tuple(ob["value"]["x"]), len(points))
            points.append(item["value"]["X"])
    except (KeyError, TypeError, ValueError) as e:
        raise MapError(f"{path}: not an OpenMVG sfm_data.json as expected (at {e!r}); re-export it with "
                       "openMVG_main_ConvertSfM_DataFormat -i sfm_data.bin -o sfm_data.json") from None
    return _scene_map(cameras, poses, points, obs, image_dir)


def _openmvg_camera(kind: str, d: dict, where: str) -> Camera:
    """COLMAP camera of an OpenMVG intrinsic: pinhole, pinhole_radial_k1, pinhole_radial_k3 (radial
    k1 k2 k3), pinhole_brown_t2 (k1 k2 k3 and OpenCV's p1 p2 as t1 t2), fisheye (refused later)."""
    f, (cx, cy), w, h = d["focal_length"], d["principal_point"], d["width"], d["height"]
    if kind == "pinhole":
        return _camera("SIMPLE_PINHOLE", w, h, (f, cx, cy), where)
    if kind == "pinhole_radial_k1":
        return _camera("SIMPLE_RADIAL", w, h, (f, cx, cy, *d["disto_k1"]), where)
    if kind == "pinhole_radial_k3":
        k1, k2, k3 = d["disto_k3"]
        return _camera("FULL_OPENCV", w, h, (f, f, cx, cy, k1, k2, 0, 0, k3, 0, 0, 0), where)
    if kind == "pinhole_brown_t2":
        k1, k2, k3, t1, t2 = d["disto_t2"]
        return _camera("FULL_OPENCV", w, h, (f, f, cx, cy, k1, k2, t1, t2, k3, 0, 0, 0), where)
    if kind == "fisheye":
        return _camera("OPENCV_FISHEYE", w, h, (f, f, cx, cy, *d["fisheye"]), where)
    raise MapError(f"{where}: OpenMVG camera model {kind!r} is not read (pinhole, pinhole_radial_k1, "
                   "pinhole_radial_k3, pinhole_brown_t2 are)")


# ----------------------------------------------------------------------------- OpenSfM
def _read_opensfm(path: Path, image_dir: Path) -> SceneMap:
    """OpenSfM's reconstruction.json, its first reconstruction (OpenSfM writes the largest first): shots
    (camera, rotation: axis-angle, and translation, world-to-camera), cameras (`_opensfm_camera`), points
    (coordinates). reconstruction.json holds no per-image observations (OpenSfM keeps them in tracks.csv,
    not read), so the map has points and no observations (see the module docstring)."""
    from scipy.spatial.transform import Rotation

    data = _json(path)
    try:
        rec = data[0]
        cams = {cid: _opensfm_camera(c, f"{path}: camera {cid!r}") for cid, c in rec["cameras"].items()}
        cameras, poses = {}, {}
        for name, shot in rec["shots"].items():
            R = Rotation.from_rotvec(np.array(shot["rotation"], np.float64)).as_matrix()
            poses[name] = _rt_pose(R, np.array(shot["translation"], np.float64), f"{path}: shot {name}")
            cameras[name] = cams[shot["camera"]]
        points = [p["coordinates"] for p in rec.get("points", {}).values()]
    except (KeyError, IndexError, TypeError, ValueError) as e:
        raise MapError(f"{path}: not an OpenSfM reconstruction.json as expected (at {e!r})") from None
    return _scene_map(cameras, poses, points, {}, image_dir)


def _opensfm_camera(c: dict, where: str) -> Camera:
    """COLMAP camera of an OpenSfM camera. OpenSfM's focal and principal point are in units of the image's
    larger side, from the image centre: in COLMAP's pixels, fx = focal * max(w, h), cx = w / 2 + c_x *
    max(w, h). perspective -> RADIAL; simple_radial, radial -> OPENCV; brown -> FULL_OPENCV (OpenCV's
    k1 k2 p1 p2 k3). Fisheye and spherical cameras are refused (undistort them with OpenSfM first)."""
    kind, w, h = c["projection_type"], c["width"], c["height"]
    s = max(w, h)
    if kind == "perspective":
        return _camera("RADIAL", w, h, (c["focal"] * s, w / 2, h / 2, c.get("k1", 0.0), c.get("k2", 0.0)), where)
    if kind not in ("simple_radial", "radial", "brown"):
        raise MapError(f"{where}: OpenSfM camera model {kind!r} is not read: undistort with `opensfm undistort "
                       "DATASET` and use DATASET/undistorted/reconstruction.json with its images")
    fx, fy = c["focal_x"] * s, c["focal_y"] * s
    cx, cy = w / 2 + c["c_x"] * s, h / 2 + c["c_y"] * s
    k1, k2 = c["k1"], c.get("k2", 0.0)
    if kind == "brown":
        return _camera("FULL_OPENCV", w, h, (fx, fy, cx, cy, k1, k2, c["p1"], c["p2"], c["k3"], 0, 0, 0), where)
    return _camera("OPENCV", w, h, (fx, fy, cx, cy, k1, k2, 0, 0), where)


def _json(path: Path):
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise MapError(f"{path}: not valid JSON ({e})") from None


_READERS = {"kapture": _read_kapture, "nvm": _read_nvm, "bundler": _read_bundler, "openmvg": _read_openmvg,
            "opensfm": _read_opensfm}
