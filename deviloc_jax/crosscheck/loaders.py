"""`deviloc-jax crosscheck --loaders [--live DEVILOC_DIR]`: this project's dataset loaders on the
mini scenes (`mini_scenes`), query by query, against what the files hold and, with --live,
against the original's dataset classes (deviloc/datasets/*.py, test mode, the settings of its
configs/*.yml).

Compared per query (`Loaded`): the name; the camera PnP gets (model, size, parameters), its K
and distortion as PIN gets them; the matcher's input image (TopicFM's: grey, long side at the
protocol size, sides floored to multiples of 16; shape, pixels and scale); the references kept
(the pairs file's order, those observing more than n_pts[0] points, the first top-k); per
reference its K, distortion, pose, image as the matcher gets it, and the observed 2D/3D points
after selection (count, order, values).

Conventions the comparison maps (on purpose, docs/crosscheck.md): the project keeps
observations and keypoints with integer = pixel centre (COLMAP xy - 0.5), the original uses
COLMAP's xy as they are; `Loaded` holds COLMAP's. Above max_obs points the original draws its
subset from NumPy's global random stream (the order queries are loaded in decides it), the
project from a per-reference seed (`SceneMap.observed`): there only the count and that both are
subsets of the reference's points without repeats are compared.

Tolerances: names, counts, reference lists, image sizes and pixels (both decode with cv2 and
resize with cv2.INTER_LINEAR from the same uint8 grey), K and distortion (the same float64
parameters cast to float32) and 3D points (float64 from the same file cast to float32) are
exact. Poses: the original casts its float64 rotation (from the quaternion, its own
qvec2rotmat) to float32, the project keeps pycolmap's float64: equal within one float32
rounding of the value (2^-24 relative, `F32_ULP`). Observations: the project rounds COLMAP's
float64 xy - 0.5 to float32, the original COLMAP's xy: within one float32 rounding of |xy|.
"""
from __future__ import annotations

import dataclasses
import types
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from deviloc_jax.cameras import Camera
from deviloc_jax.pixels import to_colmap

from .compare import Check, compare, compare_exact
from .mini_scenes import LAYOUTS, MiniScene, build

F32_ULP = 2.0 ** -24     # relative error of one float32 rounding

# The test settings of the original's configs/*.yml: top-k retrieval, image size, n_pts (min, max)
UPSTREAM_TEST = {
    "cambridge": {"topk_retrieval": 20, "img_size": 864, "n_pts": (50, 10000)},
    "7scenes": {"topk_retrieval": 10, "img_size": 640, "n_pts": (50, 5000)},
    "aachen": {"topk_retrieval": 50, "img_size": 864, "n_pts": (50, 8000)},
    "robotcar": {"topk_retrieval": 20, "img_size": 864, "n_pts": (50, 10000)},
    "cmu": {"topk_retrieval": 10, "img_size": 864, "n_pts": (50, 10000)},
}


@dataclass
class Loaded:
    """One query as a loader gives it. camera: what PnP gets; K [3, 3] float32 and dist [4]
    float32 (OpenCV k1 k2 p1 p2) as PIN gets them; image [h, w] float32 in [0, 1] and scale [2]
    (original / resized, x then y): the matcher's input (None: not read); refs: resolved image
    paths of the references kept, in order; per reference: K, dist, T [4, 4], obs_xy [n, 2]
    (COLMAP convention), obs_xyz [n, 3] and its matcher image (grey, scale) or None."""

    name: str
    camera: Camera
    K: np.ndarray
    dist: np.ndarray
    image: np.ndarray | None
    scale: np.ndarray | None
    refs: list[Path]
    ref_K: list[np.ndarray] = field(default_factory=list)
    ref_dist: list[np.ndarray] = field(default_factory=list)
    ref_T: list[np.ndarray] = field(default_factory=list)
    obs_xy: list[np.ndarray] = field(default_factory=list)
    obs_xyz: list[np.ndarray] = field(default_factory=list)
    ref_images: list[tuple[np.ndarray, np.ndarray] | None] = field(default_factory=list)


def _K_dist(cam: Camera) -> tuple[np.ndarray, np.ndarray]:
    K, dist = cam.opencv()
    return K, dist[:4]


# ------------------------------------------------------------------ the three sides
def protocol_of(scene: MiniScene, max_obs: int | None = None):
    """The project's protocol of the scene's dataset (max_obs: override, to exercise selection)."""
    from deviloc_jax.datasets.evalset import eval_dataset

    return eval_dataset(scene.dataset).protocol.replace(max_obs=max_obs)


def truth_records(scene: MiniScene, max_obs: int | None = None) -> dict[str, Loaded]:
    """What the files hold (`MiniScene.queries` / `.refs`), references cut to the protocol's top-k."""
    protocol = protocol_of(scene, max_obs)
    out = {}
    for q in scene.queries.values():
        K, dist = _K_dist(q.camera)
        rec = Loaded(q.name, q.camera, K, dist, None, None, [scene.refs[r].image.resolve() for r in q.refs[:protocol.topk]])
        for r in q.refs[:protocol.topk]:
            t = scene.refs[r]
            K, dist = _K_dist(t.camera)
            rec.ref_K.append(K)
            rec.ref_dist.append(dist)
            rec.ref_T.append(t.T)
            rec.obs_xy.append(t.xy)
            rec.obs_xyz.append(t.xyz.astype(np.float32))
            rec.ref_images.append(None)
        out[q.name] = rec
    return out


def project_records(scene: MiniScene, cache_dir, max_obs: int | None = None,
                    images: bool = True) -> tuple[dict[str, Loaded], object]:
    """This project's loader (`deviloc-jax evaluate DATASET` with the scene's options), the
    Localizer's reference choice and observed points, TopicFM's input images. Returns (records,
    the EvalSet)."""
    from deviloc_jax.assembly import localize_config
    from deviloc_jax.datasets.evalset import eval_dataset
    from deviloc_jax.localize import Localizer
    from deviloc_jax.models.topicfm import TopicFMMatcher, preprocess

    ds = eval_dataset(scene.dataset)
    protocol = protocol_of(scene, max_obs)
    evset = ds.load(scene.scene, protocol, cache_dir, **scene.options)
    no_matcher = types.SimpleNamespace(name="none", dim_feat=0, n_matches=0, config=None, weights_digest="")
    loc = Localizer(evset.smap, no_matcher, localize_config(protocol, "baseline"))
    read = TopicFMMatcher.read_image
    out = {}
    for q in evset.queries:
        refs, _ = loc.usable_refs(q)
        K, dist = _K_dist(q.camera)
        img, scale = preprocess(read(q.image_path), protocol.image_size) if images else (None, None)
        rec = Loaded(q.name, q.camera, K, dist, None if img is None else img[..., 0], scale,
                     [evset.smap.image_path(r).resolve() for r in refs])
        P = loc.obs_size(refs) if refs else 0
        for r in refs:
            K, dist = _K_dist(evset.smap.cameras[r])
            obs = loc.observed(r, P)
            rec.ref_K.append(K)
            rec.ref_dist.append(dist)
            rec.ref_T.append(evset.smap.poses[r])
            rec.obs_xy.append(to_colmap(obs.xy[obs.valid].astype(np.float64)))
            rec.obs_xyz.append(obs.xyz[obs.valid])
            if images:
                g, s = preprocess(read(evset.smap.image_path(r)), protocol.image_size)
                rec.ref_images.append((g[..., 0], s))
            else:
                rec.ref_images.append(None)
        out[q.name] = rec
    return out, evset


def upstream_topicfm(upstream: Path, topicfm_dir=None) -> Path:
    """The TopicFM checkout the original imports as third_party/feat_matcher/TopicFM (its git
    submodule), or `topicfm_dir`."""
    return Path(topicfm_dir) if topicfm_dir else upstream / "third_party" / "feat_matcher" / "TopicFM"


def import_upstream_datasets(upstream_dir, topicfm_dir=None) -> dict[str, type]:
    """The original's dataset classes by name (Cambridge, Se7Scenes, AachenDayNight,
    RobotCarSeasons, CMUSeasons). The package `__init__` files (MegaDepth, pytorch_lightning)
    are not run; third_party.feat_matcher.TopicFM is the TopicFM checkout (`upstream_topicfm`)."""
    import importlib

    from .live import LiveUnavailable, _stand_in_optional_modules, enter_packages, require_torch

    require_torch()
    up = Path(upstream_dir).resolve()
    if not (up / "deviloc" / "datasets" / "cambridge.py").is_file():
        raise LiveUnavailable(f"{up} is not a DeViLoc checkout (no deviloc/datasets/cambridge.py)")
    tf = upstream_topicfm(up, topicfm_dir).resolve()
    if not (tf / "src" / "utils" / "dataset.py").is_file():
        raise LiveUnavailable(f"no TopicFM checkout at {tf} (the original's git submodule: clone DeViLoc with "
                              "--recursive, or pass --topicfm DIR)")
    _stand_in_optional_modules()
    enter_packages({"deviloc": up / "deviloc", "deviloc.datasets": up / "deviloc" / "datasets",
                    "deviloc.utils": up / "deviloc" / "utils", "deviloc.models": up / "deviloc" / "models",
                    "third_party": up / "third_party", "third_party.feat_matcher": up / "third_party" / "feat_matcher",
                    "third_party.feat_matcher.TopicFM": tf})
    mods = {"Cambridge": "cambridge", "Se7Scenes": "se7scenes", "AachenDayNight": "aachen",
            "RobotCarSeasons": "robotcar", "CMUSeasons": "cmu"}
    try:
        return {c: getattr(importlib.import_module(f"deviloc.datasets.{m}"), c) for c, m in mods.items()}
    except ImportError as e:
        raise LiveUnavailable(f"cannot import the original's dataset classes from {up}: {e}") from e


def upstream_records(scene: MiniScene, classes: dict[str, type], max_obs: int | None = None,
                     images: bool = True) -> dict[str, Loaded]:
    """The original's dataset class of the scene, every item of it as a `Loaded`; reference
    images resized as its Dense2D3DMatcher does (read_img_gray at the query's resized long side)."""
    read_img_gray = __import__("third_party.feat_matcher.TopicFM.src.utils.dataset",
                               fromlist=["read_img_gray"]).read_img_gray
    name, kwargs = scene.upstream
    test = dict(UPSTREAM_TEST[scene.layout])
    if max_obs is not None:
        test["n_pts"] = (test["n_pts"][0], max_obs)
    ds = classes[name](**kwargs, **test)
    out = {}
    for i in range(len(ds)):
        d = ds[i]
        _, cam = Camera.from_line(d["query_pycol_cam"])
        dist = d.get("query_dist_coeffs")
        rec = Loaded(d["query_name"], cam, d["query_K"].numpy(),
                     np.zeros(4, np.float32) if dist is None else dist.numpy(),
                     d["query_img"][0].numpy() if images else None, d["query_img_scale"].numpy() if images else None,
                     [Path(p).resolve() for p in d["db_imgs"]])
        size = max(d["query_img"].shape[1:])
        for k in range(len(d["db_imgs"])):
            rec.ref_K.append(d["db_Ks"][k].numpy())
            rec.ref_dist.append(d["db_dist_coeffs"][k].numpy())
            rec.ref_T.append(d["db_Ts"][k].numpy())
            rec.obs_xy.append(d["db_pts2d"][k].numpy())
            rec.obs_xyz.append(d["db_pts3d"][k].numpy())
            if images:
                g, s = read_img_gray(d["db_imgs"][k], resize=size)
                rec.ref_images.append((g[0].numpy(), s.numpy()))
            else:
                rec.ref_images.append(None)
        out[rec.name] = rec
    return out


# ------------------------------------------------------------------ comparison
class _Worst:
    """The worst Check of a quantity over the queries and references of a layout."""

    def __init__(self):
        self.rows: dict[str, Check] = {}

    def add(self, fixture: str, quantity: str, check: Check, where: str) -> None:
        check.fixture, check.quantity = fixture, quantity
        if not check.passed:
            check.note = f"{where}: {check.note}".strip(": ")
        old = self.rows.get(quantity)
        if old is None or (old.passed and not check.passed) or (old.passed == check.passed
                                                                  and check.max_abs_err > old.max_abs_err):
            self.rows[quantity] = check


def _short(paths: list[Path]) -> list[str]:
    return ["/".join(p.parts[-2:]) for p in paths]


def _same(got, want, note: str = "") -> Check:
    ok = got == want
    return Check("", "", 0.0 if ok else 1.0, 0.0 if ok else 1.0, 0.0, 0.0, bool(ok),
                 note or ("" if ok else f"{got!r} != {want!r}"))


def _ulp(got, want, note: str = "") -> Check:
    """Within one float32 rounding of |want| (elementwise; absolute floor 2^-24 for entries near 0)."""
    want = np.asarray(want, np.float64)
    return compare("", "", got, want, atol=F32_ULP, rtol=F32_ULP, note=note)


def compare_records(fixture: str, got: dict[str, Loaded], want: dict[str, Loaded], want_name: str) -> list[Check]:
    """Checks of the project's records `got` against `want` (the files' truth or the original's),
    one row per quantity: the worst query and reference."""
    w = _Worst()
    w.add(fixture, "query names", _same(sorted(got), sorted(want)), "")
    for name in sorted(set(got) & set(want)):
        g, t = got[name], want[name]
        w.add(fixture, "query camera (model, size)", _same((g.camera.model, g.camera.width, g.camera.height),
                                                           (t.camera.model, t.camera.width, t.camera.height)), name)
        w.add(fixture, "query camera parameters", compare("", "", g.camera.params, t.camera.params, atol=0,
                                                          rtol=4 * 2.0 ** -52), name)
        w.add(fixture, "query K, distortion (float32)", compare_exact("", "", np.concatenate(
            [np.ravel(g.K), g.dist]).astype(np.float32), np.concatenate([np.ravel(t.K), t.dist]).astype(np.float32)),
            name)
        if g.image is not None and t.image is not None:
            w.add(fixture, "query image shape", _same(g.image.shape, t.image.shape), name)
            if g.image.shape == t.image.shape:
                w.add(fixture, "query image pixels", compare_exact("", "", g.image, t.image), name)
            w.add(fixture, "query image scale (x, y)", compare_exact("", "", g.scale, t.scale), name)
        w.add(fixture, "references kept, in order", _same(g.refs, t.refs, "" if g.refs == t.refs else
                                                          f"{_short(g.refs)} != {_short(t.refs)}"), name)
        if g.refs != t.refs:
            continue
        for k, ref in enumerate(g.refs):
            where = f"{name} ref {ref.name}"
            w.add(fixture, "reference K, distortion (float32)", compare_exact("", "", np.concatenate(
                [np.ravel(g.ref_K[k]), g.ref_dist[k]]).astype(np.float32), np.concatenate(
                [np.ravel(t.ref_K[k]), t.ref_dist[k]]).astype(np.float32)), where)
            w.add(fixture, "reference pose (1 float32 rounding)", _ulp(g.ref_T[k], t.ref_T[k]), where)
            n_g, n_t = len(g.obs_xy[k]), len(t.obs_xy[k])
            w.add(fixture, "observed points: count", _same(n_g, n_t), where)
            if n_g != n_t:
                continue
            w.add(fixture, "observed 2D (COLMAP px, 1 float32 rounding)", compare(
                "", "", g.obs_xy[k], t.obs_xy[k], atol=0, rtol=0) if n_g == 0 else _ulp(g.obs_xy[k], t.obs_xy[k]),
                where)
            w.add(fixture, "observed 3D (float32)", compare_exact("", "", np.asarray(g.obs_xyz[k], np.float32),
                                                                  np.asarray(t.obs_xyz[k], np.float32)), where)
            gi, ti = g.ref_images[k], t.ref_images[k]
            if gi is not None and ti is not None:
                w.add(fixture, "reference image shape", _same(gi[0].shape, ti[0].shape), where)
                if gi[0].shape == ti[0].shape:
                    w.add(fixture, "reference image pixels", compare_exact("", "", gi[0], ti[0]), where)
                w.add(fixture, "reference image scale (x, y)", compare_exact("", "", gi[1], ti[1]), where)
    for c in w.rows.values():
        c.note = c.note or f"vs {want_name}"
    return list(w.rows.values())


def selection_checks(fixture: str, got: dict[str, Loaded], want: dict[str, Loaded], full: dict[str, Loaded],
                     max_obs: int) -> list[Check]:
    """Above max_obs observed points: both sides keep max_obs of the reference's points, no point
    twice (the subsets are drawn differently on purpose, module docstring)."""
    w = _Worst()
    for name in sorted(set(got) & set(want) & set(full)):
        for k, ref in enumerate(full[name].refs):
            n = len(full[name].obs_xyz[k])
            if n <= max_obs or k >= len(got[name].refs) or k >= len(want[name].refs):
                continue
            # observations by their 3D point, as multisets (an image may see two points at one place)
            pool = Counter(map(tuple, np.asarray(full[name].obs_xyz[k], np.float32)))
            for side, rec in (("project", got[name]), ("original", want[name])):
                sel = Counter(map(tuple, np.asarray(rec.obs_xyz[k], np.float32)))
                extra = sel - pool
                ok = sel.total() == max_obs and not extra
                w.add(fixture, f"selection above max_obs ({side}: {max_obs} of the points, no repeats)",
                      _same(ok, True, "" if ok else f"{sel.total()} kept, {extra.total()} not among the points"),
                      f"{name} {ref.name}")
    return list(w.rows.values())


# ------------------------------------------------------------------ the settings
# layout -> the original's config file (configs/NAME.yml, over deviloc/default_config.py)
UPSTREAM_CONFIG = {"cambridge": "cambridge", "7scenes": "se7scenes", "aachen": "aachen", "robotcar": "robotcar",
                   "cmu": "cmu"}


def protocol_checks(upstream_dir) -> list[Check]:
    """Each layout's protocol against the original's config as its evaluate.py assembles it
    (get_cfg_defaults, then configs/NAME.yml): top-k, image size, n_pts, qt_size, conf_thr,
    ransac_thr, TopicFM's coarse threshold, and UPSTREAM_TEST (what the dataset classes are given
    here) against the file. Exact. n_matches is the XFeat*-sized protocol's (2048) where the file
    asks TopicFM for 5000: reported, not failed (`evaluate --matcher topicfm --n-matches 5000`)."""
    from yacs.config import CfgNode

    from deviloc_jax.assembly import localize_config
    from deviloc_jax.datasets.evalset import eval_dataset

    up = Path(upstream_dir).resolve()
    defaults = __import__("deviloc.default_config", fromlist=["get_cfg_defaults"]).get_cfg_defaults
    update = __import__("deviloc.utils.misc", fromlist=["update_config"]).update_config
    checks = []
    for layout, name in UPSTREAM_CONFIG.items():
        cfg = defaults()
        with open(up / "configs" / f"{name}.yml") as f:
            update(cfg, CfgNode().load_cfg(f))
        # configs/cmu.yml spells its dataset section `ddataset` (the original's evaluate.py would
        # not find its test settings): read as meant
        data = cfg.dataset if "test" in cfg.dataset else cfg.get("ddataset", cfg.dataset)
        test, model, pre = data.test, cfg.model, eval_dataset(layout).protocol
        want = {"topk": test.topk_retrieval, "image_size": test.img_size, "min_obs": test.n_pts[0],
                "max_obs": test.n_pts[1], "qt_size": model.qt_size, "conf_thr": model.conf_thr,
                "ransac": cfg.trainer.ransac_thr, "match_thr": model.matcher.topicfm.match_coarse.thr}
        loc = localize_config(pre, "deviloc")
        got = {"topk": loc.topk, "image_size": pre.image_size, "min_obs": loc.min_obs, "max_obs": loc.max_obs,
               "qt_size": loc.qt_size, "conf_thr": loc.conf_thr, "ransac": loc.pnp.ransac, "match_thr": pre.match_thr}
        c = _same(got, want, "" if got == want else
                  "; ".join(f"{k} {got[k]} != {want[k]}" for k in want if got[k] != want[k]))
        checks.append(dataclasses.replace(c, fixture=f"presets vs original {layout}",
                                          quantity=f"protocol = configs/{name}.yml"))
        ours = {"topk_retrieval": test.topk_retrieval, "img_size": test.img_size, "n_pts": tuple(test.n_pts)}
        c = _same(UPSTREAM_TEST[layout], ours)
        checks.append(dataclasses.replace(c, fixture=f"presets vs original {layout}",
                                          quantity="UPSTREAM_TEST = the file"))
        n, ours = model.matcher.n_matches, pre.n_matches or 2048       # 2048: both matchers' config default
        checks.append(Check(f"presets vs original {layout}", "n_matches (reported)", abs(ours - n), 0.0,
                            0, 0, True, f"protocol {ours}, TopicFM in the original {n}"))
    return checks


# ------------------------------------------------------------------ the command
def run_loaders(datasets, cache_dir, upstream_dir=None, topicfm_dir=None, layouts=LAYOUTS,
                selection_max_obs: int = 40) -> dict[str, list[Check]]:
    """Builds each mini scene anew and checks the project's loader against the files and (with
    upstream_dir) against the original's class, at the protocol's max_obs and again at
    selection_max_obs (below every reference's count: the subsampling path). Returns
    {"loaders LAYOUT": checks}."""
    classes = import_upstream_datasets(upstream_dir, topicfm_dir) if upstream_dir else None
    results = {}
    for layout in layouts:
        scene = build(layout, datasets, cache_dir)
        fx = f"loaders {layout}"
        got, _ = project_records(scene, cache_dir, images=classes is not None)
        checks = compare_records(fx, got, truth_records(scene), want_name="files")
        if classes is not None:
            checks += compare_records(fx + " vs original", got, upstream_records(scene, classes), want_name="original")
            low_g, _ = project_records(scene, cache_dir, max_obs=selection_max_obs, images=False)
            low_u = upstream_records(scene, classes, max_obs=selection_max_obs, images=False)
            checks += selection_checks(fx + " vs original", low_g, low_u, got, selection_max_obs)
        results[fx] = checks
    if classes is not None:
        results["presets vs original"] = protocol_checks(upstream_dir)
    return results

