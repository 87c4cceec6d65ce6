"""`deviloc-jax gt-check`: how consistent a posed scene's ground-truth cameras are with its images.

Localization errors are measured against ground-truth poses, so the ground truth's own error
bounds what an error, or a difference between two, means: on a scene whose cameras agree with its
images to 0.3 cm, a 0.1 cm difference between two methods is not measured. Nothing learned takes
part.

Leave-one-out: a SIFT map of all the scene's images is triangulated with the ground-truth poses
(`sfm.build_sift_map`). For each image, the points it observes that at least 2 (and 3) of the
other images observe are triangulated from those others alone, under their ground-truth poses, and
the image's pose is estimated by PnP from its own SIFT observations of them. Its distance to the
image's ground truth (camera centre in scene units, rotation in degrees) is how well that camera
agrees with the rest.

With --case (a hard-set case of the scene, `deviloc-jax hard-set`): each query is resected the
same way from points triangulated from its references only (the top-k references `evaluate hard`
gives it): the level SIFT reaches from those references, with the median residual of those
points in the query under its ground truth (projection minus observation, pixels), to compare an
evaluation that lifts from the same references with.

Distances are in the scene's units; the scene's depth (the median distance from a camera to the
points it is resected from) gives their scale.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

MIN_VIEWS = (2, 3)        # leave-one-out: a point is triangulated from at least this many other images


def resection_points(smap, cameras: dict, poses: dict, name: str, refs: list[str], min_views: int):
    """The points of `smap` that image `name` observes and at least min_views of `refs` observe too,
    triangulated from the refs' observations alone (linear + Gauss-Newton, `triangulate_rays`).

    smap: a SceneMap with observations of name and refs; cameras: name -> Camera; poses: name ->
    [4, 4] world-to-camera the refs are triangulated under.
    Returns (xy [M, 2] name's observations, matcher convention; X [M, 3] world points), float64.
    """
    from deviloc_jax.triangulation import TriangulationConfig, triangulate_rays

    ids = smap.obs_ids[name]
    use = np.zeros((len(ids), len(refs)), bool)
    ref_xy = np.zeros((len(ids), len(refs), 2))
    for j, r in enumerate(refs):
        if len(smap.obs_ids[r]) == 0:
            continue
        order = np.argsort(smap.obs_ids[r], kind="stable")
        seen = smap.obs_ids[r][order]
        k = np.minimum(np.searchsorted(seen, ids), len(seen) - 1)
        use[:, j] = seen[k] == ids
        ref_xy[use[:, j], j] = smap.obs_xy[r][order[k[use[:, j]]]]
    rows = use.sum(1) >= min_views
    use, ref_xy = use[rows], ref_xy[rows]
    rays = np.zeros_like(ref_xy)
    for j, r in enumerate(refs):
        if use[:, j].any():
            rays[use[:, j], j] = cameras[r].cam_from_img(ref_xy[use[:, j], j])
    P = np.array([np.asarray(poses[r], np.float64)[:3] for r in refs]).reshape(-1, 3, 4)
    X = triangulate_rays(rays, P, use, TriangulationConfig().refine_iters)
    return np.asarray(smap.obs_xy[name], np.float64)[rows], X


def resect(smap, cameras: dict, poses: dict, name: str, refs: list[str], min_views: int) -> dict:
    """Image `name`'s pose by PnP (`pnp.estimate_pose`, default options) from `resection_points`,
    against its pose in `poses` (the ground truth).

    Returns one row: name, refs, n_points, n_inliers, centre (distance of the camera centres, scene
    units), rotation_deg, depth (median distance of the points from the true centre), dx_px, dy_px
    (median residual of the points in the image under the true pose, projection minus observation)
    and failure (why there is no pose; None when there is). Numbers are None where not measured.
    """
    from deviloc_jax.cameras import camera_center
    from deviloc_jax.pnp import PnPError, estimate_pose
    from deviloc_jax.pose_errors import pose_error, reprojection_residuals

    xy, X = resection_points(smap, cameras, poses, name, refs, min_views)
    row = {"name": name, "refs": list(refs), "n_points": len(X), "n_inliers": None, "centre": None,
           "rotation_deg": None, "depth": None, "dx_px": None, "dy_px": None, "failure": None}
    try:
        est = estimate_pose(xy, X, cameras[name])
    except PnPError as e:
        return row | {"failure": str(e)}
    centre, rotation = pose_error(est.T, poses[name])
    res = reprojection_residuals(xy, X, cameras[name], poses[name])
    front = np.isfinite(res).all(1)
    dx, dy = (float(v) for v in np.median(res[front], axis=0)) if front.any() else (None, None)
    depth = float(np.median(np.linalg.norm(X - camera_center(poses[name]), axis=1)))
    return row | {"n_inliers": est.num_inliers, "centre": centre, "rotation_deg": rotation, "depth": depth,
                  "dx_px": dx, "dy_px": dy}


def summary(rows: list[dict]) -> dict:
    """Median and worst centre distance and rotation of the rows with a pose (None where none has
    one), and how many have none."""
    posed = [r for r in rows if r["failure"] is None]
    out = {"n_failed": len(rows) - len(posed)}
    for key in ("centre", "rotation_deg"):
        v = [r[key] for r in posed]
        out[f"median_{key}"] = float(np.median(v)) if v else None
        out[f"worst_{key}"] = float(np.max(v)) if v else None
    return out


def leave_one_out(smap, cameras: dict, poses: dict, progress: bool = True) -> list[dict]:
    """Each image of smap resected from the others (module docstring), for each of MIN_VIEWS.
    Returns [{"min_views": m, "images": [row per image (`resect`)], **summary}] in MIN_VIEWS' order."""
    from tqdm import tqdm

    rows = {m: [] for m in MIN_VIEWS}
    for n in tqdm(smap.names, desc="leave-one-out", unit="image", disable=not progress):
        others = [r for r in smap.names if r != n]
        for m in MIN_VIEWS:
            rows[m].append(resect(smap, cameras, poses, n, others, m))
    return [{"min_views": m, "images": rows[m], **summary(rows[m])} for m in MIN_VIEWS]


def case_check(smap, cameras: dict, poses: dict, case_dir, progress: bool = True) -> dict:
    """Each query of a hard-set case resected from its references' points only (module docstring).
    smap: the SIFT map of the case's source scene (all its images). Returns {"case", "kind", "topk",
    "queries": [row per query (`resect`)], **summary}."""
    from tqdm import tqdm

    from deviloc_jax.datasets.hard import EVAL, case_refs, read_case
    from deviloc_jax.errors import MapError
    from deviloc_jax.triangulation import TriangulationConfig

    case = read_case(case_dir)
    unknown = [n for n in case["map"] + case["queries"] if n not in smap.obs_ids]
    if unknown:
        raise MapError(f"{case_dir}: {unknown[:3]} are not images of the scene")
    topk = EVAL.protocol.topk
    refs = case_refs(case, {q: poses[q] for q in case["queries"]}, {n: poses[n] for n in sorted(case["map"])}, topk)
    min_views = TriangulationConfig().min_views           # as the evaluation triangulates
    rows = [resect(smap, cameras, poses, q, refs[q], min_views)
            for q in tqdm(case["queries"], desc=Path(case_dir).name, unit="query", disable=not progress)]
    return {"case": Path(case_dir).name, "kind": case["kind"], "topk": topk, "queries": rows, **summary(rows)}


def _num(v, spec: str = "#.3g") -> str:
    return "-" if v is None else format(v, spec)


def _centres(s: dict, depth) -> str:
    """A summary's median / worst centre distance, also as percentages of the depth."""
    text = f"centre {_num(s['median_centre'])} / {_num(s['worst_centre'])}"
    if s["worst_centre"] is None or not depth:
        return text
    return text + f" ({100 * s['median_centre'] / depth:#.2g} / {100 * s['worst_centre'] / depth:#.2g} % of the depth)"


def _rotations(s: dict) -> str:
    text = f"rotation {_num(s['median_rotation_deg'])} / {_num(s['worst_rotation_deg'])} deg"
    return text + (f", {s['n_failed']} without a pose" if s["n_failed"] else "")


def format_leave_one_out(scene: str, loo: list[dict], depth) -> str:
    """The leave-one-out table: a row per image (points, centre distance, rotation at each of
    MIN_VIEWS), then the median and worst."""
    by = {r["min_views"]: r for r in loo}
    lines = [(f"{scene}: each image resected from the points of the other images (ground-truth poses); "
              f"depth {_num(depth)} scene units"),
             f"{'':<16}" + "".join(f" | {f'>= {m} other views':<25}" for m in MIN_VIEWS),
             f"{'image':<16}" + f" | {'points':>6} {'centre':>9} {'rot deg':>8}" * len(MIN_VIEWS)]
    for k, name in enumerate(r["name"] for r in by[MIN_VIEWS[0]]["images"]):
        cells, failures = "", []
        for m in MIN_VIEWS:
            r = by[m]["images"][k]
            cells += f" | {r['n_points']:>6} {_num(r['centre']):>9} {_num(r['rotation_deg']):>8}"
            if r["failure"]:
                failures.append(f">= {m}: {r['failure']}")
        lines.append(f"{name:<16}{cells}" + (f"  ({'; '.join(failures)})" if failures else ""))
    lines.append("median / worst: " + "; ".join(f">= {m} views {_centres(by[m], depth)}, {_rotations(by[m])}"
                                                for m in MIN_VIEWS))
    return "\n".join(lines)


def format_case(check: dict, depth) -> str:
    """The case table: a row per query (points, inliers, centre distance, rotation, median
    residuals), then the median and worst."""
    lines = [(f"{check['case']} ({check['kind']}): each query resected from the points of its references only "
              f"(top {check['topk']}, ground-truth poses)"),
             (f"{'query':<16} | {'points':>6} {'inliers':>7} {'centre':>9} {'rot deg':>8} {'dx px':>7} {'dy px':>7}"
              " | references")]
    for r in check["queries"]:
        lines.append(f"{r['name']:<16} | {r['n_points']:>6} {_num(r['n_inliers'], 'd'):>7} {_num(r['centre']):>9} "
                     f"{_num(r['rotation_deg']):>8} {_num(r['dx_px'], '+.3f'):>7} {_num(r['dy_px'], '+.3f'):>7} | "
                     + ",".join(r["refs"]) + (f"  ({r['failure']})" if r["failure"] else ""))
    lines.append(f"median / worst: {_centres(check, depth)}, {_rotations(check)}")
    return "\n".join(lines)


def register(sub) -> None:
    p = sub.add_parser("gt-check", help="how consistent a posed scene's ground-truth cameras are with its images",
                       description=" ".join(__doc__.split("\n\n")[1:]).replace("`", ""))
    p.add_argument("--scene", required=True, help="a posed image set (the layouts of `evaluate posed`, e.g. Strecha)")
    p.add_argument("--case", help="a hard-set case folder of this scene (deviloc-jax hard-set): its queries "
                                  "resected from their references only")
    p.add_argument("--out", help="write the rows and the summaries as JSON here")
    p.add_argument("--cache-dir", help="SIFT map cache (default $DEVILOC_CACHE or ~/.cache/deviloc_jax)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.atomic import atomic_write_text
    from deviloc_jax.datasets.hard import read_case
    from deviloc_jax.datasets.posed import read_posed
    from deviloc_jax.errors import UsageError
    from deviloc_jax.sfm import SiftMapOptions, build_sift_map

    scene_dir = Path(args.scene)
    source = Path(read_case(args.case)["source"]) if args.case else scene_dir
    if source.resolve() != scene_dir.resolve():
        raise UsageError(f"--case {args.case} is a case of {source}, not of --scene {scene_dir}")
    scene = read_posed(scene_dir)
    smap = build_sift_map(scene.image_dir, scene.names, scene.cameras, scene.poses, SiftMapOptions(),
                          cache_dir=args.cache_dir)
    loo = leave_one_out(smap, scene.cameras, scene.poses, progress=not args.no_progress)
    depths = [r["depth"] for r in loo[0]["images"] if r["depth"] is not None]
    depth = float(np.median(depths)) if depths else None
    print(format_leave_one_out(scene_dir.resolve().name, loo, depth))
    check = None
    if args.case:
        check = case_check(smap, scene.cameras, scene.poses, args.case, progress=not args.no_progress)
        print(format_case(check, depth))
    if args.out:
        report = {"scene": str(scene_dir.resolve()), "n_images": len(smap.names), "depth": depth,
                  "leave_one_out": loo, "case": check}
        atomic_write_text(args.out, json.dumps(report, indent=1, allow_nan=False))
    return 0
