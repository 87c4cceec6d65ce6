"""`deviloc-jax crosscheck --eval-path --live DEVILOC_DIR --ckpt FILE`: the whole evaluation path
on the mini Cambridge scene (`mini_scenes.build_cambridge`), the original's evaluate.py against
`deviloc-jax evaluate cambridge --matcher topicfm --method pin-cpa` with the same DeViLoc
checkpoint, query by query: the 2D-3D matches given to PnP (after CPA), the inlier count and the
pose.

The original runs as its evaluate.py does (its `run_per_dataloader` and `PoseEstimator`, the
Cambridge dataset class through a DataLoader, `Dense2D3DMatcher` with configs/cambridge.yml),
with two adaptations that change no number it computes: its pycolmap 0.4 call
`absolute_pose_estimation(..., estimation_options={"ransac": {...}})` is served by today's
`estimate_and_refine_absolute_pose` on pycolmap 0.4's RANSAC defaults (RANSAC_04) under the same
options, seeded with 0 as 0.4 seeded every call; and `Dense2D3DMatcher`'s pretrained-TopicFM file
is the matcher part of the same checkpoint. The project runs with its sub-pixel refinement off
(`--no-subpixel`): the original has none.

Pixel conventions (module docstring of `loaders`): the original matches COLMAP's observations
(pixel centre at +0.5) and TopicFM's keypoints (integer = pixel centre) as they are, gives PIN
COLMAP's K and PnP the keypoints without + 0.5; the project converts at each of those three
places. The comparison therefore runs the original twice: "mapped" with its observations and
reference K moved by -0.5 px and its keypoints by +0.5 px before PnP (the project's
conventions, so every number must agree), and "as is" (how far the convention moves the
poses; reported, not held to a tolerance).
"""
from __future__ import annotations

import importlib.util
import sys
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from deviloc_jax.pixels import from_colmap, to_colmap

from .compare import Check, compare
from .mini_scenes import MiniScene, build

# configs/cambridge.yml's matches per pair, which the project's protocol does not have
N_MATCHES = 5000
# TopicFM's coarse threshold on both sides: with seeded random weights the dual-softmax
# confidence is ~1 / (cells of one image x cells of the other), 2e-8 at 864 px: cambridge.yml's
# 0.25 (and the fixtures' 1e-4) leave no match at all, so every mutual nearest neighbour counts
MATCH_THR = 0.0


@dataclass
class QueryOutput:
    """One query's end of the path: pts2d [M, 2] (matcher convention), pts3d [M, 3], conf [M]
    (the 2D-3D matches given to PnP), n_inliers, T [4, 4] world-to-camera (None: failed)."""

    pts2d: np.ndarray
    pts3d: np.ndarray
    conf: np.ndarray
    n_inliers: int
    T: np.ndarray | None


# pycolmap 0.4's RANSACOptions() defaults (its estimators set max_error 12 on top), which
# evaluate.py's options then override in part; today's pycolmap has 0.1 / 100 / 10000 / 0.99999
RANSAC_04 = {"max_error": 12.0, "min_inlier_ratio": 0.01, "min_num_trials": 1000, "max_num_trials": 100000,
             "confidence": 0.9999}


def _pycolmap_04(seed: int = 0) -> types.SimpleNamespace:
    """The two calls of pycolmap 0.4 evaluate.py makes, on today's pycolmap."""
    import pycolmap

    def camera(model, width, height, params, cam_id=0):
        return pycolmap.Camera(model=model, width=int(width), height=int(height), params=np.asarray(params, np.float64))

    def absolute_pose_estimation(pts2d, pts3d, cam, estimation_options=None, refinement_options=None):
        est = pycolmap.AbsolutePoseEstimationOptions()
        for k, v in {**RANSAC_04, **(estimation_options or {}).get("ransac", {})}.items():
            setattr(est.ransac, k, v)
        est.ransac.random_seed = seed
        ref = pycolmap.AbsolutePoseRefinementOptions()
        for k, v in (refinement_options or {}).items():
            setattr(ref, k, v)
        ret = pycolmap.estimate_and_refine_absolute_pose(np.asarray(pts2d, np.float64), np.asarray(pts3d, np.float64),
                                                         cam, est, ref)
        if ret is None:
            return {"success": False}
        rig = ret["cam_from_world"]
        xyzw = np.asarray(rig.rotation.quat)
        return {"success": True, "qvec": np.array([xyzw[3], *xyzw[:3]]), "tvec": np.asarray(rig.translation),
                "num_inliers": int(ret["num_inliers"])}

    return types.SimpleNamespace(Camera=camera, absolute_pose_estimation=absolute_pose_estimation)


def _import_evaluate(upstream: Path, topicfm_dir=None):
    """The original's evaluate.py as a module (its imports entered as `loaders` does)."""
    from .loaders import import_upstream_datasets

    classes = import_upstream_datasets(upstream, topicfm_dir)
    model = importlib.import_module("deviloc.models.model")
    sys.modules["deviloc.models"].Dense2D3DMatcher = model.Dense2D3DMatcher
    spec = importlib.util.spec_from_file_location("deviloc_evaluate", upstream / "evaluate.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    mod.pycolmap = _pycolmap_04()
    return mod, classes


def original_outputs(upstream_dir, ckpt, scene: MiniScene, work: Path, mapped: bool,
                     match_thr: float = MATCH_THR, topicfm_dir=None) -> dict[str, QueryOutput]:
    """evaluate.py's loop on the scene (cambridge.yml but TopicFM's threshold match_thr; mapped:
    in the project's pixel conventions, module docstring). Returns query name -> QueryOutput."""
    import torch
    from yacs.config import CfgNode

    upstream = Path(upstream_dir).resolve()
    ev, classes = _import_evaluate(upstream, topicfm_dir)
    from deviloc.default_config import get_cfg_defaults
    from deviloc.utils.misc import update_config

    work.mkdir(parents=True, exist_ok=True)
    full = torch.load(str(ckpt), map_location="cpu")
    matcher_ckpt = work / "topicfm_from_ckpt.ckpt"
    torch.save({"state_dict": {k[len("model.matcher."):]: v for k, v in full["state_dict"].items()
                               if k.startswith("model.matcher.")}}, matcher_ckpt)
    config = get_cfg_defaults()
    with open(upstream / "configs" / "cambridge.yml") as f:
        update_config(config, CfgNode().load_cfg(f))
    config.model.matcher.pretrained_ckpt = str(matcher_ckpt)
    config.model.matcher.topicfm.match_coarse.thr = match_thr
    model = ev.Dense2D3DMatcher(config=config["model"])
    model.load_pretrained_model(str(ckpt))
    model = model.eval()
    name, kwargs = scene.upstream
    dataset = classes[name](**kwargs, mode="test", **config.dataset["test"])
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, num_workers=0)

    inliers = {}
    forward = ev.PoseEstimator.forward

    def pnp(self, matches, camera):
        if mapped:
            matches = (to_colmap(matches[0][0].unsqueeze(0)),) + tuple(matches[1:])
        qvec, tvec, n = forward(self, matches, camera)
        inliers.setdefault(len(inliers), n)
        return qvec, tvec, n

    def batches():
        for b in loader:
            if mapped:
                b = dict(b)
                b["db_pts2d"] = [from_colmap(p) for p in b["db_pts2d"]]
                b["db_Ks"] = [K - torch.tensor([[0, 0, 0.5], [0, 0, 0.5], [0, 0, 0]]) for K in b["db_Ks"]]
            yield b

    out_file = work / f"poses_{'mapped' if mapped else 'as_is'}.txt"
    ev.PoseEstimator.forward = pnp
    try:
        with torch.no_grad():
            ev.run_per_dataloader(types.SimpleNamespace(covis_clustering=False), config, model, batches(),
                                  torch.device("cpu"), str(out_file), log_path=str(out_file) + "_logs.h5")
    finally:
        ev.PoseEstimator.forward = forward
    import h5py

    from deviloc_jax.cameras import qvec_to_rotmat

    out = {}
    with h5py.File(str(out_file) + "_logs.h5", "r") as logs:
        for k, line in enumerate(out_file.read_text().splitlines()):
            e = line.split()
            q, t = np.array(e[1:5], float), np.array(e[5:8], float)
            T = None
            if inliers[k] > 0:
                T = np.eye(4)
                T[:3, :3], T[:3, 3] = qvec_to_rotmat(q), t
            m = np.asarray(logs[e[0]])
            out[e[0]] = QueryOutput(m[:, :2], m[:, 2:5], m[:, 5], int(inliers[k]), T)
    return out


def project_outputs(scene: MiniScene, ckpt, cache_dir, out_dir: Path,
                    match_thr: float = MATCH_THR) -> tuple[dict[str, QueryOutput], dict]:
    """The project on the scene as `deviloc-jax evaluate cambridge --matcher topicfm --method pin-cpa
    --n-matches N_MATCHES --match-thr MATCH_THR --no-subpixel` assembles it (`assembly.assemble`):
    its Localizer, for the matches PnP gets, then the run store the command writes (its results and
    log). Returns (query name -> QueryOutput, name -> the run's log record)."""
    from deviloc_jax.assembly import assemble
    from deviloc_jax.datasets.evalset import eval_dataset
    from deviloc_jax.runstore import localize_and_merge

    ds = eval_dataset(scene.dataset)
    protocol = ds.protocol.replace(n_matches=N_MATCHES, match_thr=match_thr, subpixel=False)
    evset = ds.load(scene.scene, protocol, cache_dir, **scene.options)
    pipe = assemble(protocol, "pin-cpa", "topicfm", evset.smap, cache_dir, matcher_weights=str(ckpt),
                    pin_weights=str(ckpt), progress=False)
    loc = pipe.localizer()
    out = {}
    for q in evset.queries:
        r = loc.localize(q)
        out[q.name] = QueryOutput(r.pts2d, r.pts3d, np.asarray(r.conf).reshape(-1), r.n_inliers, r.T)
    log = localize_and_merge(pipe.localizer(), evset.queries, out_dir, out_dir / "results.txt", progress=False,
                             restart=True, result_names=evset.result_names)
    return out, log


def _rows(o: QueryOutput, qt: float) -> dict[tuple[int, int], int]:
    """CPA cell (the quantized keypoint) -> row: the key both sides' rows are ordered by."""
    cells = np.round(o.pts2d / qt).astype(np.int64)
    return {(int(x), int(y)): i for i, (x, y) in enumerate(cells)}


def rotation_deg(Ta, Tb) -> float:
    R = Ta[:3, :3] @ Tb[:3, :3].T
    return float(np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))))


def compare_outputs(fixture: str, got: dict[str, QueryOutput], want: dict[str, QueryOutput], qt: float,
                    tol: dict) -> list[Check]:
    """Per query: the 2D-3D match cells (same set and order), pts2d, pts3d, conf, the inlier count
    and the pose (rotation and centre) against the original, within `tol`."""
    from deviloc_jax.cameras import camera_center

    checks = []
    for name in sorted(want):
        g, w = got.get(name), want[name]
        fx = f"{fixture} {name}"
        if g is None:
            checks.append(Check(fx, "query localized by the project", 1, 1, 0, 0, False, "missing"))
            continue
        cg, cw = _rows(g, qt), _rows(w, qt)
        same = list(cg) == list(cw)
        checks.append(Check(fx, "2D-3D match cells (set and order)", 0.0 if same else 1.0, 0.0, 0, 0, same,
                            f"{len(cw)} cells; the project has {len(set(cg) - set(cw))} more, "
                            f"{len(set(cw) - set(cg))} fewer"))
        common = [c for c in cw if c in cg]
        ig, iw = [cg[c] for c in common], [cw[c] for c in common]
        checks += [compare(fx, "pts2d (px)", g.pts2d[ig], w.pts2d[iw], atol=tol["pts2d"], rtol=0),
                   compare(fx, "pts3d (m)", g.pts3d[ig], w.pts3d[iw], atol=tol["pts3d"], rtol=tol["pts3d_rel"]),
                   compare(fx, "conf", g.conf[ig], w.conf[iw], atol=tol["conf"], rtol=0)]
        checks.append(Check(fx, "inliers", abs(g.n_inliers - w.n_inliers), 0.0, 0, 0, g.n_inliers == w.n_inliers,
                            f"{g.n_inliers} vs {w.n_inliers}"))
        if (g.T is None) != (w.T is None):
            checks.append(Check(fx, "pose", 1, 1, 0, 0, False, f"localized: project {g.T is not None}, "
                                                                f"original {w.T is not None}"))
        elif g.T is not None:
            r = rotation_deg(g.T, w.T)
            c = float(np.linalg.norm(camera_center(g.T) - camera_center(w.T)))
            checks += [Check(fx, "pose rotation (deg)", r, 0.0, tol["R_deg"], 0, r <= tol["R_deg"]),
                       Check(fx, "pose centre (m)", c, 0.0, tol["t_m"], 0, c <= tol["t_m"])]
    return checks


# (docs/crosscheck.md) pts2d: TopicFM's fine-keypoint tolerance (5x the original's own float32
# error of 1.2e-3 px), averaged by CPA; pts3d: observed points are the same float32 numbers, PIN's
# within its tolerance 5.5e-6 of the scale (here tens of metres) plus the keypoints' error along
# the rays: 1e-3 m + 2e-5 relative; conf: PIN's 2.1e-6 through CPA's mean, 1e-4; poses: the same
# inliers refined from matches that agree to these tolerances move the pose by far less than
# 1e-3 deg / 1 mm (measured: 1.4e-5 deg, 4.9e-6 m)
TOLERANCES = {"pts2d": 6e-3, "pts3d": 1e-3, "pts3d_rel": 2e-5, "conf": 1e-4, "R_deg": 1e-3, "t_m": 1e-3}


def run_eval_path(datasets, cache_dir, upstream_dir, ckpt, work: Path | None = None,
                  topicfm_dir=None) -> dict[str, list[Check]]:
    """Builds the mini Cambridge scene, runs the original (mapped and as is) and the project.
    Returns {"eval path cambridge": checks against the mapped original, "... as is": the
    unmapped original's pose and inlier differences (informational: always pass)}."""
    from deviloc_jax.datasets.evalset import eval_dataset

    scene = build("cambridge", datasets, cache_dir)
    work = Path(work or Path(cache_dir) / "crosscheck" / "eval_path")
    qt = eval_dataset("cambridge").protocol.qt_size
    mapped = original_outputs(upstream_dir, ckpt, scene, work / "original", mapped=True, topicfm_dir=topicfm_dir)
    as_is = original_outputs(upstream_dir, ckpt, build("cambridge", datasets, cache_dir), work / "original",
                             mapped=False, topicfm_dir=topicfm_dir)
    got, log = project_outputs(scene, ckpt, cache_dir, work / "project")
    checks = compare_outputs("eval path cambridge", got, mapped, qt, TOLERANCES)
    for name, r in log.items():               # the run's own results are the Localizer's
        g = got[name]
        same = r["n_inliers"] == g.n_inliers and ((r["T"] is None and g.T is None) or np.allclose(r["T"], g.T, atol=1e-9))
        checks.append(Check(f"eval path cambridge {name}", "the run's result = its pipeline's", 0.0 if same
                            else 1.0, 0.0, 0, 0, bool(same)))
    info = []
    for name, w in as_is.items():
        g = got.get(name)
        if g is None or g.T is None or w.T is None:
            continue
        from deviloc_jax.cameras import camera_center

        r, c = rotation_deg(g.T, w.T), float(np.linalg.norm(camera_center(g.T) - camera_center(w.T)))
        info.append(Check(f"eval path cambridge (original as is) {name}", "pose rotation (deg) / centre (m)", r, c,
                          0, 0, True, f"inliers {g.n_inliers} vs {w.n_inliers}, {len(g.pts2d)} vs {len(w.pts2d)} "
                                      f"matches"))
    return {"eval path cambridge": checks, "eval path cambridge (original as is)": info}

