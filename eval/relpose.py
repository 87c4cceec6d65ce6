"""Relative-pose accuracy of XFeat* matches on Strecha consecutive pairs, and XFeat's
keypoint-coordinate convention measured against the ground-truth cameras.

    deviloc-jax relpose                       # fountain-P11 + Herz-Jesus-P8, 17 pairs
    python -m deviloc_jax.eval.relpose --out relpose.json

For each consecutive pair (i, i+1) of a scene, image i is the query (refined side of
XFeat*) and i+1 the reference. The essential matrix is estimated with cv2 RANSAC on
K-normalised keypoints (threshold 0.5 px / mean focal, confidence 0.99999, seeded), the
pose recovered with cv2.recoverPose and compared with the ground truth: rotation error
and angle between translation directions; the pose error is their maximum;
AUC@5/10/20 deg of the pose-error curve as in LoFTR / XFeat.

Keypoint conventions compared (`VARIANTS`): XFeat* output as is ("as_is"); the refined
query keypoint moved by +1 network pixel per axis ("query+1", the offset an image
matched with itself shows); and "geometric" = models.xfeat.GEOMETRIC_SHIFT: the
reference (coarse) keypoint +3 (near the centre of its 8x8 cell) and the refined query
keypoint +4 (refinement offsets read as 0..7 inside the cell instead of -4..3), which is
what both measurements below find. Keypoints go to the cameras' COLMAP convention (`pixels.to_colmap`).
`fit_offsets` fits, by robust least squares on the Sampson distance to the
ground-truth epipolar geometry, a constant shift (in network pixels of each match's
scale) of the query keypoints (a) and of the reference keypoints (b). `warp_offsets`
measures the same a, b without any calibration: an image is matched with similarity-warped
copies of itself (known geometry, cv2.warpAffine, pixel centre at integer) and
kq + a * sq = A (kr + b * sr) + t is solved by least squares (a zoom or rotation makes a
and b separately observable; pure translation would give only a - b).
"""
from __future__ import annotations

import argparse
import functools
import json
import sys
from pathlib import Path
from deviloc_jax.cli_types import positive_int

import numpy as np

from deviloc_jax.atomic import atomic_write_text
from deviloc_jax.images import read_rgb
from deviloc_jax.pixels import to_colmap, to_original
from deviloc_jax.pose_errors import angular_errors, pose_auc

SCENES = ("fountain-P11", "Herz-Jesus-P8")
THRESHOLDS = (5.0, 10.0, 20.0)
# name -> (query, reference) shift in network pixels of each keypoint's XFeat* scale
VARIANTS = {"as_is": (0.0, 0.0), "query+1": (1.0, 0.0), "geometric": (4.0, 3.0)}
# similarity warps (zoom, rotation deg) of `warp_offsets`
WARPS = ((1.2, 0.0), (0.85, 0.0), (1.15, -10.0), (0.9, 8.0))


def relative_pose(T_q: np.ndarray, T_r: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera poses [4,4] of query and reference -> (R, t) mapping query to reference camera."""
    T = T_r @ np.linalg.inv(T_q)
    return T[:3, :3], T[:3, 3]


def estimate_relative_pose(kq, kr, Kq, Kr, thr_px: float = 0.5):
    """Essential-matrix RANSAC. kq, kr [N, 2] in the K's pixel convention.

    Returns (R [3,3], t [3], n_inliers) or None when fewer than 5 matches or no solution.
    """
    import cv2

    if len(kq) < 5:
        return None
    to_norm = lambda k, K: (k - K[[0, 1], [2, 2]][None]) / K[[0, 1], [0, 1]][None]
    nq, nr = to_norm(kq, Kq), to_norm(kr, Kr)
    thr = thr_px / np.mean([Kq[0, 0], Kq[1, 1], Kr[0, 0], Kr[1, 1]])
    cv2.setRNGSeed(0)
    E, mask = cv2.findEssentialMat(nq, nr, np.eye(3), threshold=thr, prob=0.99999, method=cv2.RANSAC)
    if E is None:
        return None
    best = None
    for Ei in np.split(E, len(E) // 3):
        n, R, t, _ = cv2.recoverPose(Ei, nq, nr, np.eye(3), 1e9, mask=mask.copy())
        if best is None or n > best[2]:
            best = (R, t[:, 0], int(n))
    return best


def fundamental(Kq, Kr, R, t) -> np.ndarray:
    """F with x_r^T F x_q = 0 for pixels of the K's convention."""
    tx = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(Kr).T @ tx @ R @ np.linalg.inv(Kq)


def sampson(F, kq, kr) -> np.ndarray:
    """Signed Sampson distance (pixels) of matches kq, kr [N, 2] to F."""
    xq = np.c_[kq, np.ones(len(kq))]
    xr = np.c_[kr, np.ones(len(kr))]
    Fx, Ftx = xq @ F.T, xr @ F
    num = np.sum(xr * Fx, axis=1)
    return num / np.sqrt(Fx[:, 0] ** 2 + Fx[:, 1] ** 2 + Ftx[:, 0] ** 2 + Ftx[:, 1] ** 2)


def fit_offsets(pairs: list[dict], gate_px: float = 4.0) -> dict:
    """Constant keypoint shifts that best explain the ground-truth epipolar geometry.

    pairs: dicts with F, kq, kr (COLMAP convention), sq, sr ([N, 2] original pixels per
    network pixel of each keypoint's XFeat* scale). Model: kq + a * sq, kr + b * sr.
    Matches within gate_px of their epipolar line (as is) are used; soft-L1 loss (1 px).
    Returns a, b, a - b (network px, x then y), their standard errors, and the RMS
    Sampson distance before and after.
    """
    from scipy.optimize import least_squares

    use = []
    for p in pairs:
        keep = np.abs(sampson(p["F"], p["kq"], p["kr"])) < gate_px
        use.append({k: (v[keep] if k != "F" else v) for k, v in p.items()})

    def residuals(x):
        a, b = x[:2], x[2:]
        return np.concatenate([sampson(p["F"], p["kq"] + a * p["sq"], p["kr"] + b * p["sr"]) for p in use])

    r0 = residuals(np.zeros(4))
    sol = least_squares(residuals, np.zeros(4), loss="soft_l1", f_scale=1.0)
    J, r = sol.jac, sol.fun
    sigma2 = np.sum(r ** 2) / max(len(r) - 4, 1)
    cov = np.linalg.pinv(J.T @ J) * sigma2
    a, b = sol.x[:2], sol.x[2:]
    d = np.array([[1, 0, -1, 0], [0, 1, 0, -1]], np.float64)
    return {"a": a.tolist(), "b": b.tolist(), "a_minus_b": (a - b).tolist(),
            "a_se": np.sqrt(np.diag(cov)[:2]).tolist(), "b_se": np.sqrt(np.diag(cov)[2:]).tolist(),
            "a_minus_b_se": np.sqrt(np.diag(d @ cov @ d.T)).tolist(), "n": int(len(r)),
            "rms_before_px": float(np.sqrt(np.mean(r0 ** 2))),
            "rms_after_px": float(np.sqrt(np.mean(residuals(sol.x) ** 2)))}


@functools.lru_cache(maxsize=4)
def _star_match(fine_conf: float):
    """The jitted XFeat* match with every feature refined (as the original), one per threshold."""
    import jax

    from deviloc_jax.models import xfeat as X

    return jax.jit(functools.partial(X.star_match, fine_conf=fine_conf))


def warp_offsets(matcher, image: np.ndarray, warps=WARPS, gate_px: float = 12.0) -> list[dict]:
    """a, b (network px, x y) of XFeat* matches between similarity-warped copies of `image`.

    image [H, W, 3] uint8 at the matcher's size. For each (zoom, rotation deg) the warped
    copy is the query: x_q = A x_r + (o - A o) about the image centre o. Matches within
    gate_px of the true position are used. Returns one dict per warp.
    """
    import cv2
    import jax

    h, w = image.shape[:2]
    o = np.array([w / 2, h / 2])
    star = _star_match(matcher.config.fine_conf)
    fr = matcher.extract(image)
    out = []
    for zoom, deg in warps:
        th = np.radians(deg)
        A = zoom * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
        t = o - A @ o
        warped = cv2.warpAffine(image, np.c_[A, t], (w, h), flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_REFLECT)
        fq = matcher.extract(warped)
        m = jax.device_get(star(matcher.params, fq, fr))
        v = m.valid
        kq, kr = m.kpts0[v], m.kpts1[v]
        sq, sr = np.asarray(fq.scales)[m.idx0[v]], np.asarray(fr.scales)[m.idx1[v]]
        r = kr @ A.T + t[None] - kq  # true minus measured query position
        good = np.linalg.norm(r, axis=1) < gate_px
        # unknowns (a_x, a_y, b_x, b_y): a * sq - A (b * sr) = r
        J = np.zeros((good.sum(), 2, 4))
        J[:, 0, 0], J[:, 1, 1] = sq[good, 0], sq[good, 1]
        J[:, :, 2] = -A[None, :, 0] * sr[good, 0:1]
        J[:, :, 3] = -A[None, :, 1] * sr[good, 1:2]
        sol, *_ = np.linalg.lstsq(J.reshape(-1, 4), r[good].reshape(-1), rcond=None)
        res = (r[good].reshape(-1) - J.reshape(-1, 4) @ sol).reshape(-1, 2)
        out.append({"zoom": zoom, "rotation_deg": deg, "n": int(good.sum()), "a": sol[:2].tolist(),
                    "b": sol[2:].tolist(), "median_err_before_px": float(np.median(np.linalg.norm(r[good], axis=1))),
                    "median_err_after_px": float(np.median(np.linalg.norm(res, axis=1)))})
    return out


def evaluate(strecha_dir: Path, matcher, scenes=SCENES) -> dict:
    """Runs every consecutive pair of `scenes`.

    Returns per-pair records, AUCs per variant, the XFeat* offset fit, the same fit for sparse
    XFeat matches (control: shifts in original pixels, expected ~0) and `warp_offsets` on the
    middle image of the first scene.
    """
    import jax
    import jax.numpy as jnp

    from deviloc_jax.datasets.strecha import load_scene
    from deviloc_jax.models import xfeat as X
    from deviloc_jax.xla_options import jit as xla_jit

    star = _star_match(matcher.config.fine_conf)
    detect = xla_jit(functools.partial(X.detect_and_compute, top_k=4096), options="conv")  # as the matcher's CNN
    sparse_mnn = jax.jit(functools.partial(X.mutual_nn, min_cossim=0.82))  # the original's match() default
    records, fit_pairs, sparse_pairs = [], [], []
    for scene_name in scenes:
        scene = load_scene(Path(strecha_dir) / scene_name)
        images = {n: read_rgb(scene.image_dir / n) for n in scene.names}
        feats = {n: matcher.extract(img) for n, img in images.items()}
        sparse = {}
        for n, img in images.items():
            small, ratio = matcher.fit_image(img)
            sparse[n] = (jax.device_get(detect(matcher.params, jnp.asarray(small, jnp.float32))), ratio)
        for q, r in zip(scene.names[:-1], scene.names[1:]):
            fq, fr = feats[q], feats[r]
            m = jax.device_get(star(matcher.params, fq, fr))
            v = m.valid
            kq, kr = to_colmap(m.kpts0[v]), to_colmap(m.kpts1[v])
            sq, sr = np.asarray(fq.scales)[m.idx0[v]], np.asarray(fr.scales)[m.idx1[v]]
            Kq, Kr = scene.cameras[q].K(), scene.cameras[r].K()
            R_gt, t_gt = relative_pose(scene.poses[q], scene.poses[r])
            F = fundamental(Kq, Kr, R_gt, t_gt)
            rec = {"scene": scene_name, "query": q, "ref": r, "n_matches": int(v.sum())}
            for name, (a, b) in VARIANTS.items():
                est = estimate_relative_pose(kq + a * sq, kr + b * sr, Kq, Kr)
                err_r, err_t = (180.0, 180.0) if est is None else angular_errors(est[0], est[1], R_gt, t_gt)
                d = np.abs(sampson(F, kq + a * sq, kr + b * sr))
                rec[name] = {"err_R": err_r, "err_t": err_t, "err": max(err_r, err_t),
                             "inliers": 0 if est is None else est[2],
                             "median_sampson_px": float(np.median(d)), "within_1px": float(np.mean(d < 1.0))}
            records.append(rec)
            fit_pairs.append({"F": F, "kq": kq, "kr": kr, "sq": sq, "sr": sr})
            (sp_q, rat_q), (sp_r, rat_r) = sparse[q], sparse[r]
            m01, _, ok = jax.device_get(sparse_mnn(sp_q.descriptors, sp_r.descriptors, sp_q.valid, sp_r.valid))
            # network pixels -> original pixels -> COLMAP
            skq = to_colmap(to_original(sp_q.keypoints[ok], rat_q[None]))
            skr = to_colmap(to_original(sp_r.keypoints[m01[ok]], rat_r[None]))
            sparse_pairs.append({"F": F, "kq": skq, "kr": skr, "sq": np.ones_like(skq), "sr": np.ones_like(skr)})
            print(f"{scene_name} {q}->{r}: {rec['n_matches']} matches, "
                  + ", ".join(f"{k} {rec[k]['err']:.2f} deg" for k in VARIANTS), flush=True)
    auc = {name: pose_auc([r[name]["err"] for r in records], THRESHOLDS) for name in VARIANTS}
    scene = load_scene(Path(strecha_dir) / scenes[0])
    middle, _ = matcher.fit_image(read_rgb(scene.image_dir / scene.names[len(scene.names) // 2]))
    return {"pairs": records, "auc": auc, "offset_fit": fit_offsets(fit_pairs),
            "sparse_offset_fit": fit_offsets(sparse_pairs), "warp_offsets": warp_offsets(matcher, middle),
            "matcher": {"image_size": matcher.config.image_size, "top_k": matcher.config.top_k,
                        "fine_conf": matcher.config.fine_conf}}


def format_summary(res: dict) -> str:
    n = np.array([r["n_matches"] for r in res["pairs"]])
    lines = [f"{len(n)} pairs, matches per pair: median {int(np.median(n))}, min {n.min()}, max {n.max()}",
             f"{'variant':12s} {'AUC@5':>7s} {'AUC@10':>7s} {'AUC@20':>7s} {'med err':>8s} {'inliers':>8s} "
             f"{'Sampson':>8s} {'<1px':>6s}"]
    for name in VARIANTS:
        a = res["auc"][name]
        err = np.median([r[name]["err"] for r in res["pairs"]])
        inl = np.median([r[name]["inliers"] for r in res["pairs"]])
        samp = np.median([r[name]["median_sampson_px"] for r in res["pairs"]])
        w1 = np.mean([r[name]["within_1px"] for r in res["pairs"]])
        lines.append(f"{name:12s} {100 * a['auc@5']:7.1f} {100 * a['auc@10']:7.1f} {100 * a['auc@20']:7.1f} "
                     f"{err:8.3f} {inl:8.0f} {samp:8.3f} {100 * w1:5.1f}%")
    f = res["offset_fit"]
    lines.append("offset fit (network px, x y): query a = {:+.3f} {:+.3f} (se {:.3f}), reference b = "
                 "{:+.3f} {:+.3f} (se {:.3f}), a-b = {:+.3f} {:+.3f} (se {:.3f}); RMS Sampson {:.3f} -> {:.3f} px "
                 "on {} matches".format(*f["a"], max(f["a_se"]), *f["b"], max(f["b_se"]), *f["a_minus_b"],
                                        max(f["a_minus_b_se"]), f["rms_before_px"], f["rms_after_px"], f["n"]))
    f = res["sparse_offset_fit"]
    lines.append("sparse XFeat control (original px): a = {:+.2f} {:+.2f} (se {:.2f}), b = {:+.2f} {:+.2f} "
                 "(se {:.2f}); RMS Sampson {:.3f} -> {:.3f} px on {} matches".format(
                     *f["a"], max(f["a_se"]), *f["b"], max(f["b_se"]), f["rms_before_px"], f["rms_after_px"], f["n"]))
    for wo in res["warp_offsets"]:
        lines.append("warp zoom {:.2f} rot {:+.0f} deg: a = {:+.2f} {:+.2f}, b = {:+.2f} {:+.2f} (network px), "
                     "median error {:.2f} -> {:.2f} px on {} matches".format(
                         wo["zoom"], wo["rotation_deg"], *wo["a"], *wo["b"], wo["median_err_before_px"],
                         wo["median_err_after_px"], wo["n"]))
    return "\n".join(lines)


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("relpose", help="XFeat* relative-pose AUC on Strecha consecutive pairs",
                       description="Match consecutive Strecha pairs with XFeat*, estimate the essential "
                                   "matrix (cv2 RANSAC), report AUC@5/10/20 deg against the ground-truth "
                                   "cameras and fit XFeat's keypoint offsets to the true epipolar geometry.")
    p.add_argument("--strecha", default=None,
                   help="Strecha folder (default: $DEVILOC_DATASETS/strecha or ../shared/datasets/strecha)")
    p.add_argument("--scenes", default=",".join(SCENES), help="comma-separated scene names")
    p.add_argument("--image-size", type=positive_int, default=1024, help="XFeat* image size (longer side, default 1024)")
    p.add_argument("--out", default=None, help="write the full results as JSON here")
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.models.xfeat import CONFIGS, XFeatStarMatcher
    import dataclasses

    from deviloc_jax.paths import default_datasets_dir

    root = Path(args.strecha) if args.strecha else default_datasets_dir() / "strecha"
    if not root.is_dir():
        print(f"Strecha folder not found: {root}", file=sys.stderr)
        return 2
    matcher = XFeatStarMatcher(config=dataclasses.replace(CONFIGS["xfeat_star_original"], image_size=args.image_size))
    res = evaluate(root, matcher, args.scenes.split(","))
    print(format_summary(res))
    if args.out:
        atomic_write_text(args.out, json.dumps(res, indent=1))
    return 0


if __name__ == "__main__":
    p = argparse.ArgumentParser(prog="python -m deviloc_jax.eval.relpose")
    register(p.add_subparsers(dest="command"))
    sys.exit(run(p.parse_args(["relpose"] + sys.argv[1:])))
