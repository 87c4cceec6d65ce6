"""Mini benchmark scenes in the exact layouts the original DeViLoc's dataset classes read, built
from the shared datasets (a few images each) into the cache, never into the repository.

    scenes = build_all(datasets_dir, cache_dir)      # {layout: MiniScene}

  layout     source                      what upstream reads (deviloc/datasets/*.py)
  cambridge  maupertuis_colmap, 4 views  CambridgeLandmarks_Colmap_Retriangulated_1024px/SCENE/
                                         {model_train (bin, 1024 px, SIMPLE_RADIAL), empty_all (txt),
                                         list_query.txt, pairs-query-netvlad20.txt}; SCENE/seqN/*.png
                                         with dataset_train.txt / dataset_test.txt
  7scenes    7scenes_stairs_sample       7scenes_sfm_triangulated/stairs/triangulated (bin, all frames,
                                         points from the depth maps) + list_test.txt;
                                         stairs/seq-XX/frame-XXXXXX.{color.png,pose.txt}, splits;
                                         7scenes_densevlad_retrieval_top_10/stairs_top10.txt
  aachen     maupertuis_colmap           images/images_upright/{db,query/...}, 3D-models/aachen_v_1_0
                                         (bin), queries/{day,night}_time_queries_with_intrinsics.txt,
                                         pairs/pairs-query-netvlad50.txt
  robotcar   maupertuis_colmap, 1024x1024 crops   images/<condition>/<cam>/*.jpg, intrinsics/,
                                         extrinsics/, 3D-models/individual/colmap_reconstructions/
                                         001..049_aligned (txt, names .png), queries_per_location/,
                                         pairs-query-cosplace20.txt
  cmu        maupertuis_colmap, 1024x768 crops    intrinsics.txt, slice2/{database,query,sparse (bin)},
                                         test-images-slice2.txt, pairs-query-cosplace10.txt

Each scene has queries that are other views (hard) and queries that are a map image shifted by a
few pixels (its camera's principal point shifted alike, same pose: easy even for untrained
matcher weights), and one reference observing exactly 50 points, the original's n_pts[0]
(`len(pts3d_ids) > n_pts[0]` keeps only references observing more). `MiniScene.truth` holds what
each loader must return, from the values written into the files.
"""
from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deviloc_jax.cameras import Camera, camera_center, qvec_to_rotmat, rotmat_to_qvec
from deviloc_jax.atomic import atomic_write_text
from deviloc_jax.maps import SceneMap
from deviloc_jax.pixels import from_colmap, to_colmap

# bump when a builder changes: the cache folder is keyed by it
VERSION = 1
LAYOUTS = ("cambridge", "7scenes", "aachen", "robotcar", "cmu")
SHIFT = (6, -4)                  # px (x, y) of the shifted-copy queries
THIN_OBS = 50                    # observations of the one reference the n_pts[0] rule drops
ROBOTCAR_LOCATIONS = 49          # the original opens every location's model and query list


@dataclass
class RefTruth:
    """What a loader must give for one reference: its image file, camera (COLMAP), pose [4, 4]
    world-to-camera, observations xy [n, 2] (COLMAP convention) and their points xyz [n, 3], in
    file order."""

    image: Path
    camera: Camera
    T: np.ndarray
    xy: np.ndarray
    xyz: np.ndarray


@dataclass
class QueryTruth:
    """What a loader must give for one query: its name, image file, camera, ranked references as
    the pairs file lists them and the ground-truth pose (None when the benchmark withholds it)."""

    name: str
    image: Path
    camera: Camera
    refs: list[str]
    T: np.ndarray | None = None


@dataclass
class MiniScene:
    """layout; dataset: the `deviloc-jax evaluate` dataset; scene: its --scene folder; options: its
    per-dataset options (sfm, pairs, query_model, slice); upstream: (class name, keyword arguments
    of the original's dataset class but its test settings); queries: name -> QueryTruth;
    refs: name -> RefTruth of every map image."""

    layout: str
    dataset: str
    scene: Path
    options: dict
    upstream: tuple[str, dict]
    queries: dict[str, QueryTruth] = field(default_factory=dict)
    refs: dict[str, RefTruth] = field(default_factory=dict)


# ------------------------------------------------------------------ sources and writers
def _maupertuis(datasets: Path) -> tuple[SceneMap, dict[str, np.ndarray]]:
    """The shared COLMAP model (4 views, 1919x1079) and its images (BGR uint8)."""
    import cv2

    d = Path(datasets) / "maupertuis_colmap"
    smap = SceneMap.from_colmap(d / "reconstruction", d / "images")
    smap.poses = {n: _as_written(T) for n, T in smap.poses.items()}
    return smap, {n: cv2.imread(str(d / "images" / n), cv2.IMREAD_COLOR) for n in smap.names}


def _shifted(img: np.ndarray, shift=SHIFT) -> np.ndarray:
    """img moved by shift (x, y) px, edge pixels repeated: a point at p appears at p + shift."""
    import cv2

    M = np.float32([[1, 0, shift[0]], [0, 1, shift[1]]])
    return cv2.warpAffine(img, M, img.shape[1::-1], flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)


def _write_image(path: Path, img: np.ndarray) -> None:
    import cv2

    path.parent.mkdir(parents=True, exist_ok=True)
    params = [cv2.IMWRITE_JPEG_QUALITY, 92] if path.suffix == ".jpg" else []
    if not cv2.imwrite(str(path), img, params):
        raise OSError(f"cannot write {path}")


def _as_written(T: np.ndarray) -> np.ndarray:
    """The pose a COLMAP model holds for T: its rotation through the unit quaternion (the shared
    model's quaternions have 6 digits, so its rotations are orthonormal to 1e-6 only)."""
    T = np.array(T, np.float64)
    T[:3, :3] = qvec_to_rotmat(rotmat_to_qvec(T[:3, :3]))
    return T


def _write_model(path: Path, names, cameras, poses, obs: dict, points3d: np.ndarray, binary: bool) -> None:
    """A COLMAP model of `names` (obs: name -> (xy [n, 2] COLMAP convention, point ids [n]))."""
    empty = (np.zeros((0, 2)), np.zeros(0, np.int64))
    smap = SceneMap(list(names), cameras, poses, np.asarray(points3d, np.float64).reshape(-1, 3),
                    {n: from_colmap(np.asarray(obs.get(n, empty)[0], np.float64).reshape(-1, 2)) for n in names},
                    {n: np.asarray(obs.get(n, empty)[1], np.int64) for n in names}, path)
    rec = smap.to_reconstruction()
    path.mkdir(parents=True, exist_ok=True)
    rec.write_binary(str(path)) if binary else rec.write_text(str(path))


def _thin(obs: dict, name: str, n: int = THIN_OBS) -> dict:
    """obs with `name` keeping its first n observations only."""
    xy, ids = obs[name]
    return {**obs, name: (xy[:n], ids[:n])}


def _crop(cam: Camera, img: np.ndarray, xy: np.ndarray, ids: np.ndarray, x0: int, y0: int, w: int, h: int):
    """A w x h crop at (x0, y0): the camera with its principal point moved, the observations inside."""
    K = cam.K()
    inside = (xy[:, 0] >= x0) & (xy[:, 0] < x0 + w) & (xy[:, 1] >= y0) & (xy[:, 1] < y0 + h)
    c = Camera(cam.model, w, h, (K[0, 0], K[0, 2] - x0, K[1, 2] - y0) + cam.params[3:])
    return c, img[y0:y0 + h, x0:x0 + w], xy[inside] - [x0, y0], ids[inside]


def _with_model(cam: Camera, model: str, extra=()) -> Camera:
    """A SIMPLE_PINHOLE camera as `model` (same focal length and principal point, `extra` distortion)."""
    f, cx, cy = cam.params[:3]
    params = {"SIMPLE_RADIAL": (f, cx, cy), "OPENCV": (f, f, cx, cy), "PINHOLE": (f, f, cx, cy)}[model]
    return Camera(model, cam.width, cam.height, params + tuple(extra))


def _ref_truths(image_dir: Path, names, cameras, poses, obs, points3d) -> dict[str, RefTruth]:
    return {n: RefTruth(image_dir / n, cameras[n], np.asarray(poses[n], np.float64), np.asarray(obs[n][0], np.float64),
                        np.asarray(points3d, np.float64)[np.asarray(obs[n][1], np.int64)]) for n in names}


def _pairs_text(pairs: dict[str, list[str]], q_prefix: str = "", r_prefix: str = "") -> str:
    return "".join(f"{q_prefix}{q} {r_prefix}{r}\n" for q, refs in pairs.items() for r in refs)


def _kept(scene: MiniScene, refs: list[str], min_obs: int = THIN_OBS) -> list[str]:
    """refs as the original keeps them: observing more than min_obs points."""
    return [r for r in refs if len(scene.refs[r].xy) > min_obs]


# ------------------------------------------------------------------ the five layouts
def build_cambridge(datasets: Path, root: Path) -> MiniScene:
    """hloc's Cambridge layout: three training views and two test queries (view 03, and view 01
    shifted), images padded to 1920x1080 PNGs, the model at 1024x576 (scale 1.875 exactly, as
    the original's scale_sfm_images asserts), SIMPLE_RADIAL with a small k1."""
    import cv2

    smap, images = _maupertuis(datasets)
    scene_name = "mini"
    colmap = root / "CambridgeLandmarks_Colmap_Retriangulated_1024px" / scene_name
    scene = root / scene_name
    train = {"seq1/frame00001.png": "00.jpg", "seq1/frame00002.png": "01.jpg", "seq1/frame00003.png": "02.jpg"}
    test = {"seq2/frame00001.png": "03.jpg", "seq2/frame00002.png": "01.jpg"}
    shifted = {"seq2/frame00002.png"}
    s = 1024 / 1920
    full_cam, cams_1024, poses = {}, {}, {}
    for n, src in {**train, **test}.items():
        img = cv2.copyMakeBorder(images[src], 0, 1, 0, 1, cv2.BORDER_REPLICATE)          # 1920 x 1080
        dx, dy = SHIFT if n in shifted else (0, 0)
        _write_image(scene / n, _shifted(img, (dx, dy)) if n in shifted else img)
        f, cx, cy = smap.cameras[src].params
        full_cam[n] = Camera("SIMPLE_RADIAL", 1920, 1080, (f, cx + dx, cy + dy, -0.002))
        cams_1024[n] = Camera("SIMPLE_RADIAL", 1024, 576, (f * s, (cx + dx) * s, (cy + dy) * s, -0.002))
        poses[n] = smap.poses[src]
    obs_full = {n: (to_colmap(smap.obs_xy[src]), smap.obs_ids[src]) for n, src in train.items()}
    obs_full = _thin(obs_full, "seq1/frame00003.png")
    _write_model(colmap / "model_train", train, {n: cams_1024[n] for n in train}, poses,
                 {n: (xy * s, ids) for n, (xy, ids) in obs_full.items()}, smap.points3d, binary=True)
    _write_model(colmap / "empty_all", list(train) + list(test), cams_1024, poses, {}, np.zeros((0, 3)), binary=False)
    atomic_write_text(colmap / "list_query.txt", "\n".join(test) + "\n")
    pairs = {"seq2/frame00001.png": ["seq1/frame00003.png", "seq1/frame00002.png", "seq1/frame00001.png"],
             "seq2/frame00002.png": ["seq1/frame00002.png", "seq1/frame00003.png", "seq1/frame00001.png"]}
    atomic_write_text(colmap / "pairs-query-netvlad20.txt", _pairs_text(pairs))

    def lines(names):
        out = "Visual Landmark Dataset V1\nImageFile, Camera Position [X Y Z W P Q R]\n\n"
        for n in names:
            T = poses[n]
            out += " ".join([n] + [repr(float(v)) for v in (*camera_center(T), *rotmat_to_qvec(T[:3, :3]))]) + "\n"
        return out

    atomic_write_text(scene / "dataset_train.txt", lines(train))
    atomic_write_text(scene / "dataset_test.txt", lines(test))
    ms = MiniScene("cambridge", "cambridge", scene,
                   {"sfm": str(colmap / "model_train"), "query_model": str(colmap / "empty_all"),
                    "pairs": str(colmap / "pairs-query-netvlad20.txt")},
                   ("Cambridge", {"root_dir": str(root), "scene_name": scene_name,
                                  "pair_file": "pairs-query-netvlad20.txt"}))
    ms.refs = _ref_truths(scene, train, full_cam, poses, obs_full, smap.points3d)
    ms.queries = {n: QueryTruth(n, scene / n, full_cam[n], _kept(ms, pairs[n]), poses[n]) for n in test}
    return ms


def _depth_points(scene: Path, train: list[str], names: list[str], poses: dict, step: int = 40):
    """A point cloud standing in for hloc's triangulated model (a SIFT map of the sample's
    consecutive frames has almost no points): depth pixels of the training frames on a grid
    (depth camera f=585, not registered to the colour one, so the points are as noisy as SfM's),
    in world coordinates, observed where they project into each frame's colour camera.
    Returns (points3d [P, 3], obs: name -> (xy [n, 2] COLMAP convention, ids [n]))."""
    from deviloc_jax.datasets.sevenscenes import COLOR_CAMERA, DEPTH_FOCAL, read_depth

    pts = []
    for n in train:
        d = read_depth(scene / (n.split(".color.")[0] + ".depth.png"))
        v, u = np.mgrid[step // 2:d.shape[0]:step, step // 2:d.shape[1]:step].reshape(2, -1)
        z = d[v, u]
        ok = z > 0
        cam = np.stack([(u[ok] - 319.5) / DEPTH_FOCAL * z[ok], (v[ok] - 239.5) / DEPTH_FOCAL * z[ok], z[ok]], 1)
        T = poses[n]
        pts.append((cam - T[:3, 3]) @ T[:3, :3])
    points3d = np.concatenate(pts)
    K = COLOR_CAMERA.K()
    obs = {}
    for n in names:
        T = poses[n]
        cam = points3d @ T[:3, :3].T + T[:3, 3]
        front = cam[:, 2] > 0.1
        xy = cam[:, :2] / np.where(front, cam[:, 2], 1)[:, None] * K[0, 0] + K[:2, 2]
        keep = np.flatnonzero(front & (xy[:, 0] >= 0) & (xy[:, 0] < 640) & (xy[:, 1] >= 0) & (xy[:, 1] < 480))
        obs[n] = (xy[keep], keep)
    return points3d, obs


def build_sevenscenes(datasets: Path, root: Path) -> MiniScene:
    """hloc's 7-Scenes layout: the training frames of the sample (seq-02, seq-03) map, three test
    frames (seq-01 0 and 1, seq-04 0) query; the triangulated model holds all of them
    (`_depth_points`); frames as PNG, as the dataset has them."""
    import cv2

    from deviloc_jax.datasets.sevenscenes import COLOR_CAMERA, read_pose
    from deviloc_jax.retrieval import pairs_from_poses

    src = Path(datasets) / "7scenes_stairs_sample"
    scene = root / "stairs"
    colmap = root / "7scenes_sfm_triangulated" / "stairs" / "triangulated"
    train = [f"seq-0{s}/frame-00000{i}.color.png" for s in (2, 3) for i in range(3)]
    test = ["seq-01/frame-000000.color.png", "seq-01/frame-000001.color.png", "seq-04/frame-000000.color.png"]
    poses = {}
    for n in train + test:
        stem = n.split(".color.")[0]
        _write_image(scene / n, cv2.imread(str(src / (stem + ".color.jpg")), cv2.IMREAD_COLOR))
        for ext in (".pose.txt", ".depth.png"):
            shutil.copyfile(src / (stem + ext), scene / (stem + ext))
        poses[n] = _as_written(read_pose(scene / (stem + ".pose.txt")))
    for split in ("TrainSplit.txt", "TestSplit.txt"):
        shutil.copyfile(src / split, scene / split)
    cams = {n: COLOR_CAMERA for n in train + test}
    points3d, obs = _depth_points(scene, train, train + test, poses)
    obs = _thin(obs, train[-1])
    _write_model(colmap, train + test, cams, poses, obs, points3d, binary=True)
    atomic_write_text(colmap / "list_test.txt", "\n".join(test) + "\n")
    pairs = pairs_from_poses({n: poses[n] for n in test}, {n: poses[n] for n in train}, 10, max_angle_deg=180)
    pair_file = root / "7scenes_densevlad_retrieval_top_10" / "stairs_top10.txt"
    atomic_write_text(pair_file, _pairs_text(pairs))
    ms = MiniScene("7scenes", "7scenes", scene, {"sfm": str(colmap), "pairs": str(pair_file)},
                   ("Se7Scenes", {"root_dir": str(root), "scene_name": "stairs", "pair_file": str(pair_file)}))
    ms.refs = _ref_truths(scene, train, cams, poses, obs, points3d)
    ms.queries = {n: QueryTruth(n, scene / n, COLOR_CAMERA, _kept(ms, pairs[n]), poses[n]) for n in test}
    return ms


def build_aachen(datasets: Path, root: Path) -> MiniScene:
    """The Aachen Day-Night layout: three database views, a day query (view 03) and a night query
    (view 01 shifted), SIMPLE_RADIAL everywhere; no ground truth."""
    smap, images = _maupertuis(datasets)
    db = {"db/1000.jpg": "00.jpg", "db/1001.jpg": "01.jpg", "db/1002.jpg": "02.jpg"}
    queries = {"query/day/milestone/2010-10-30_17-47-25_73.jpg": ("03.jpg", (0, 0)),
               "query/night/nexus5x/IMG_20161227_173116.jpg": ("01.jpg", SHIFT)}
    image_dir = root / "images" / "images_upright"
    cams = {n: _with_model(smap.cameras[s], "SIMPLE_RADIAL", (0.0,)) for n, s in db.items()}
    for n, s in db.items():
        _write_image(image_dir / n, images[s])
    obs = _thin({n: (to_colmap(smap.obs_xy[s]), smap.obs_ids[s]) for n, s in db.items()}, "db/1000.jpg")
    _write_model(root / "3D-models" / "aachen_v_1_0", db, cams, {n: smap.poses[s] for n, s in db.items()}, obs,
                 smap.points3d, binary=True)
    qcams = {}
    for n, (s, (dx, dy)) in queries.items():
        _write_image(image_dir / n, _shifted(images[s], (dx, dy)) if dx or dy else images[s])
        f, cx, cy = smap.cameras[s].params
        qcams[n] = Camera("SIMPLE_RADIAL", 1919, 1079, (f, cx + dx, cy + dy, -0.0353))
    day, night = list(queries)
    atomic_write_text(root / "queries" / "day_time_queries_with_intrinsics.txt", qcams[day].to_line(day) + "\n")
    atomic_write_text(root / "queries" / "night_time_queries_with_intrinsics.txt", qcams[night].to_line(night) + "\n")
    pairs = {day: ["db/1002.jpg", "db/1000.jpg", "db/1001.jpg"], night: ["db/1001.jpg", "db/1000.jpg", "db/1002.jpg"]}
    atomic_write_text(root / "pairs" / "pairs-query-netvlad50.txt", _pairs_text(pairs))
    ms = MiniScene("aachen", "aachen", root, {},
                   ("AachenDayNight", {"root_dir": str(root), "img_pairs": str(root / "pairs" / "pairs-query-netvlad50.txt"),
                                       "sfm_model_dir": str(root / "3D-models" / "aachen_v_1_0"),
                                       "query_intrinsics": [str(root / "queries" / f"{t}_time_queries_with_intrinsics.txt")
                                                            for t in ("day", "night")]}))
    ms.refs = _ref_truths(image_dir, db, cams, {n: smap.poses[s] for n, s in db.items()}, obs, smap.points3d)
    ms.queries = {n: QueryTruth(n, image_dir / n, qcams[n], _kept(ms, pairs[n])) for n in queries}
    return ms


def build_robotcar(datasets: Path, root: Path) -> MiniScene:
    """The RobotCar Seasons layout: 1024x1024 crops, two of the 49 locations with three reference
    views each (the rest empty, as the original opens all), a night query per location (left:
    view 03; rear: view 00 shifted), intrinsics/extrinsics per camera; no ground truth."""
    smap, images = _maupertuis(datasets)
    x0, y0 = 447, 27
    locs = {"001": {"overcast-reference/rear/1417176000.png": "00.jpg", "overcast-reference/rear/1417177000.png": "01.jpg",
                    "overcast-reference/rear/1417178000.png": "02.jpg"},
            "002": {"overcast-reference/left/1417179000.png": "01.jpg", "overcast-reference/left/1417180000.png": "02.jpg",
                    "overcast-reference/left/1417181000.png": "03.jpg"}}
    queries = {"night/left/1418235000.jpg": ("001", "03.jpg", (0, 0)),
               "night/rear/1418236000.jpg": ("002", "00.jpg", SHIFT)}
    rec_dir = root / "3D-models" / "individual" / "colmap_reconstructions"
    q_dir = root / "3D-models" / "individual" / "queries_per_location"
    refs: dict[str, RefTruth] = {}
    for k in range(1, ROBOTCAR_LOCATIONS + 1):
        loc = f"{k:03d}"
        names, cams, poses, obs = [], {}, {}, {}
        for n, s in locs.get(loc, {}).items():
            cam, img, xy, ids = _crop(smap.cameras[s], images[s], to_colmap(smap.obs_xy[s]), smap.obs_ids[s], x0, y0,
                                      1024, 1024)
            cams[n], poses[n], obs[n] = _with_model(cam, "SIMPLE_RADIAL", (0.0,)), smap.poses[s], (xy, ids)
            _write_image(root / "images" / n.replace(".png", ".jpg"), img)
            names.append(n)
        if loc == "002":
            obs = _thin(obs, names[0])
        _write_model(rec_dir / f"{loc}_aligned", names, cams, poses, obs, smap.points3d, binary=False)
        jpg = {n: n.replace(".png", ".jpg") for n in names}
        refs.update(_ref_truths(root / "images", list(jpg.values()), {jpg[n]: cams[n] for n in names},
                                {jpg[n]: poses[n] for n in names}, {jpg[n]: obs[n] for n in names}, smap.points3d))
        atomic_write_text(q_dir / f"queries_location_{loc}.txt",
                          "".join(f"{q}\n" for q, (ql, _, _) in queries.items() if ql == loc))
    f, cx, cy = smap.cameras["00.jpg"].params
    for cam in ("left", "rear", "right"):
        atomic_write_text(root / "intrinsics" / f"{cam}_intrinsics.txt",
                          f"fx: {f:.6f}\nfy: {f:.6f}\ncx: {cx - x0:.6f}\ncy: {cy - y0:.6f}\n")
        atomic_write_text(root / "extrinsics" / f"{cam}_extrinsics.txt",
                          "\n".join(",".join(f"{v:.6f}" for v in row) for row in np.eye(4)) + "\n")
    qcam = Camera("SIMPLE_RADIAL", 1024, 1024, (float(f"{f:.6f}"), float(f"{cx - x0:.6f}"), float(f"{cy - y0:.6f}"), 0.0))
    pairs = {}
    for q, (loc, s, shift) in queries.items():
        img = images[s][y0:y0 + 1024, x0:x0 + 1024]
        _write_image(root / "images" / q, _shifted(img, shift) if any(shift) else img)
        pairs[q] = [n.replace(".png", ".jpg") for n in reversed(list(locs[loc]))]
    atomic_write_text(root / "pairs-query-cosplace20.txt", _pairs_text(pairs))
    ms = MiniScene("robotcar", "robotcar", root, {"pairs": str(root / "pairs-query-cosplace20.txt")},
                   ("RobotCarSeasons", {"root_dir": str(root), "img_pairs": str(root / "pairs-query-cosplace20.txt"),
                                        "sfm_dir": "3D-models/individual/colmap_reconstructions",
                                        "query_dir": "3D-models/individual/queries_per_location"}))
    ms.refs = refs
    ms.queries = {q: QueryTruth(q, root / "images" / q, qcam, _kept(ms, pairs[q])) for q in queries}
    return ms


def build_cmu(datasets: Path, root: Path) -> MiniScene:
    """The Extended CMU-Seasons layout, slice 2: 1024x768 crops, OPENCV cameras with distortion,
    three database views (c0), a c1 query (view 03) and a c0 query (view 01 shifted)."""
    smap, images = _maupertuis(datasets)
    x0, y0 = 447, 155
    dist = (-0.05, 0.01, 1e-4, -2e-4)
    sdir = root / "slice2"
    db = {"img_00100_c0_1283347879534213us.jpg": "00.jpg", "img_00101_c0_1283347880534213us.jpg": "01.jpg",
          "img_00102_c0_1283347881534213us.jpg": "02.jpg"}
    queries = {"img_01000_c1_1287503834101229us.jpg": ("03.jpg", (0, 0)),
               "img_01001_c0_1287503835101229us.jpg": ("01.jpg", SHIFT)}
    cams, poses, obs = {}, {}, {}
    for n, s in db.items():
        cam, img, xy, ids = _crop(smap.cameras[s], images[s], to_colmap(smap.obs_xy[s]), smap.obs_ids[s], x0, y0,
                                  1024, 768)
        cams[n], poses[n], obs[n] = _with_model(cam, "OPENCV", dist), smap.poses[s], (xy, ids)
        _write_image(sdir / "database" / n, img)
    obs = _thin(obs, list(db)[1])
    _write_model(sdir / "sparse", db, cams, poses, obs, smap.points3d, binary=True)
    f, cx, cy = smap.cameras["00.jpg"].params
    intr = {c: Camera("OPENCV", 1024, 768, (f + d, f + d, cx - x0, cy - y0) + dist) for c, d in (("c0", 0.0), ("c1", 5.0))}
    atomic_write_text(root / "intrinsics.txt", "# camera intrinsics\n" + "".join(c.to_line(k) + "\n" for k, c in intr.items()))
    for q, (s, shift) in queries.items():
        img = images[s][y0:y0 + 768, x0:x0 + 1024]
        _write_image(sdir / "query" / q, _shifted(img, shift) if any(shift) else img)
    atomic_write_text(sdir / "test-images-slice2.txt", "".join(f"{q}\n" for q in queries))
    pairs = {q: list(db) if i % 2 else list(reversed(list(db))) for i, q in enumerate(queries)}
    atomic_write_text(sdir / "pairs-query-cosplace10.txt", _pairs_text(pairs, "query/", "database/"))
    ms = MiniScene("cmu", "cmu", root, {"slice": 2},
                   ("CMUSeasons", {"root_dir": str(root), "slice_list": [2], "pair_type": "cosplace10"}))
    ms.refs = _ref_truths(sdir / "database", db, cams, poses, obs, smap.points3d)
    ms.queries = {q: QueryTruth(q, sdir / "query" / q, intr[q.split("_")[2]], _kept(ms, pairs[q])) for q in queries}
    return ms


def build(layout: str, datasets: Path, cache_dir: Path) -> MiniScene:
    """Builds one mini scene into cache_dir/crosscheck/mini-vVERSION/<layout> (anew: the original's
    classes write files into their dataset folders)."""
    from deviloc_jax.errors import UsageError

    if layout not in LAYOUTS:
        raise UsageError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    root = Path(cache_dir) / "crosscheck" / f"mini-v{VERSION}" / layout
    shutil.rmtree(root, ignore_errors=True)
    root.mkdir(parents=True)
    datasets = Path(datasets)
    return {"cambridge": build_cambridge, "7scenes": build_sevenscenes, "aachen": build_aachen,
            "robotcar": build_robotcar, "cmu": build_cmu}[layout](datasets, root)
