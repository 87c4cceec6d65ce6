"""`deviloc-jax map --images DIR --out MODEL_DIR`: a map from photos, for `localize --map`; and
`deviloc-jax convert-map MODEL --out MAP.npz`: a COLMAP model as a SceneMap .npz (`register_convert`).

Unposed photos go through structure-from-motion (`sfm.build_sfm_map`); with `--poses` the poses are
known and the points are triangulated with them (`sfm.build_sift_map`, or `sparse.build_sparse_map` for
`--features xfeat-lg`): a file of `name qw qx qy qz tx ty tz` lines with `--cameras`, or a kapture
trajectories.txt or any map `mapformats` reads, which carry their intrinsics. Either way MODEL_DIR holds a
COLMAP model and summary.json.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from deviloc_jax.cli_types import positive_int
from deviloc_jax.mapformats import FORMATS, QUATERNION_TOL

IMAGE_EXTS = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff")
FEW_POINTS = 100        # a map with fewer 3D points is written, with a warning


def register(sub) -> None:
    p = sub.add_parser("map", help="build a map (COLMAP model) from a folder of photos with pycolmap",
                       description="Structure-from-motion of the photos in --images (SIFT or XFeat + LighterGlue, matching, incremental "
                                   "mapping by pycolmap), or triangulation with known poses (--poses: a poses file with "
                                   "--cameras, a kapture, NVM, Bundler, OpenMVG, OpenSfM or COLMAP map). "
                                   "Writes a COLMAP model that `deviloc-jax localize --map` reads, and a summary.",
                       )
    p.add_argument("--images", required=True, help="folder of the photos (searched recursively)")
    p.add_argument("--out", required=True, help="output folder for the COLMAP model (must not hold one yet)")
    p.add_argument("--poses", help="known poses, then the map is triangulated, not reconstructed: a file of "
                                   "`name qw qx qy qz tx ty tz` per line (world-to-camera, a unit quaternion: "
                                   f"a norm off 1 by more than {QUATERNION_TOL:g} is refused), a kapture "
                                   "sensors/trajectories.txt or folder, or a map of the formats `localize --map` reads "
                                   "(their intrinsics come with them)")
    p.add_argument("--poses-format", choices=("results",) + FORMATS,
                   help="the --poses format (default: found from its files; results: `name qw qx qy qz tx ty tz`)")
    p.add_argument("--cameras", help="intrinsics, `name MODEL W H params...` per line: needed with a --poses file of "
                                     "`name qw ...` lines, else overriding those of the --poses map")
    p.add_argument("--features", default="sift", choices=["sift", "xfeat-lg"],
                   help="sift: pycolmap's SIFT and matching; xfeat-lg: XFeat sparse keypoints matched by LighterGlue "
                        "(1024 px, 4096 keypoints), imported into pycolmap (hloc's way); see docs/own_photos.md")
    p.add_argument("--matching", default="auto", choices=["auto", "exhaustive", "retrieval"],
                   help="pairs to match: every pair, or each photo with its --neighbours most similar (XFeat* "
                        "global descriptors); auto = exhaustive up to 60 photos")
    p.add_argument("--neighbours", type=positive_int, default=20, help="retrieval: pairs per photo")
    p.add_argument("--camera-model", default="SIMPLE_RADIAL", help="COLMAP camera model to estimate")
    p.add_argument("--single-camera", action="store_true", help="one camera for all photos (same device and zoom)")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--verbose", action="store_true", help="pycolmap's own log on stderr (silent otherwise)")
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.errors import UsageError

    images = Path(args.images)
    if not images.is_dir():
        raise UsageError(f"--images {images}: not a folder")
    out = Path(args.out)
    if out.exists() and any(out.glob("images.*")):
        raise UsageError(f"--out {out} already holds a COLMAP model; choose another folder")
    if args.cameras is not None and args.poses is None:
        raise UsageError("--cameras goes with --poses (the intrinsics of known poses)")
    if args.poses is None:
        _check_camera_model(args.camera_model)
    for flag in ("poses", "cameras"):
        if getattr(args, flag) is not None and not Path(getattr(args, flag)).exists():
            raise UsageError(f"--{flag} {getattr(args, flag)}: not found")
    names = sorted(str(p.relative_to(images)) for p in images.rglob("*") if p.suffix.lower() in IMAGE_EXTS)
    if args.poses:
        summary = _from_poses(images, names, Path(args.poses), args.poses_format,
                              Path(args.cameras) if args.cameras else None, out, args.features, args.verbose)
    else:
        from deviloc_jax.sfm import SfmOptions, build_sfm_map

        opts = SfmOptions(features=args.features, matching=args.matching, neighbours=args.neighbours,
                          camera_model=args.camera_model, single_camera=args.single_camera)
        _, summary = build_sfm_map(images, names, out, opts, progress=not args.no_progress, verbose=args.verbose)
    summary["warnings"] = _warnings(summary)
    (out / "summary.json").write_text(json.dumps(summary, indent=1) + "\n")
    for line in summary["warnings"]:
        print(f"deviloc-jax map: warning: {line}", file=sys.stderr)
    print(f"map of {images}: {summary['registered']}/{summary['images']} images registered, {summary['points']} "
          f"points, mean track length {summary['mean_track_length']:.2f}, mean reprojection error "
          f"{summary['mean_reprojection_error_px']:.2f} px -> {out}")
    return 0


def register_convert(sub) -> None:
    p = sub.add_parser("convert-map", help="a COLMAP model as a SceneMap .npz, which `localize --map` loads at once",
                       description="Converts the COLMAP model in MODEL (cameras, images, points3D; .bin or .txt) "
                                   "into one SceneMap .npz: every registered image's camera, pose and observations "
                                   "(matcher convention, COLMAP xy - 0.5) and the 3D points they observe. "
                                   "`localize --map OUT` reads it without converting "
                                   "(a COLMAP model given to `localize --map` is converted once and cached in "
                                   "--cache-dir/maps; this file can be copied to other machines).")
    p.add_argument("model", metavar="MODEL", help="folder of the COLMAP model")
    p.add_argument("--out", required=True, help="the .npz to write (replaced if it exists)")
    p.add_argument("--images", default=".", help="folder of the map images, recorded in the file (`localize "
                                                 "--images` overrides it)")
    p.set_defaults(func=run_convert)


def run_convert(args) -> int:
    from deviloc_jax.errors import UsageError
    from deviloc_jax.maps import SceneMap

    out = Path(args.out)
    if out.suffix != ".npz":
        raise UsageError(f"--out {out}: a SceneMap file ends in .npz (what `localize --map` loads as one)")
    if not Path(args.model).is_dir():
        raise UsageError(f"MODEL {args.model}: not a folder")
    smap = SceneMap.from_colmap(args.model, args.images)
    smap.save(out)
    print(f"{args.model}: {len(smap.names)} images, {len(smap.points3d)} points, "
          f"{sum(len(v) for v in smap.obs_ids.values())} observations -> {out} "
          f"({out.stat().st_size / 2 ** 20:.1f} MiB)")
    return 0


def _warnings(summary: dict) -> list[str]:
    """What is wrong with a map that was still written (a `map` summary): too few points, and why."""
    from deviloc_jax.sfm import no_baseline

    if summary["points"] >= FEW_POINTS:
        return []
    why = ""
    if no_baseline(summary.get("verified_pairs", 0), summary.get("homography_pairs", 0)):
        why = (f"; every one of the {summary['verified_pairs']} matched pairs of photos is related by a homography, "
               "as when the camera only rotates between shots: take them from different positions")
    return [f"the map has only {summary['points']} 3D points (fewer than {FEW_POINTS}): localize skips references "
            f"that observe few of them (--min-obs), so most queries will fail{why}"]


def _check_camera_model(model: str) -> None:
    """UsageError, up front, for a --camera-model that is not a COLMAP model or that `localize` cannot use."""
    from deviloc_jax.cameras import MODELS, UNDISTORT_ADVICE
    from deviloc_jax.errors import UsageError

    if model not in MODELS:
        raise UsageError(f"--camera-model {model}: not one of {', '.join(MODELS)}")
    if MODELS[model].opencv is None:
        raise UsageError(f"--camera-model {model}: `localize` cannot undistort a fisheye map; build the map with "
                         f"a radial model (e.g. OPENCV), or {UNDISTORT_ADVICE}")


def _from_poses(images: Path, names: list[str], poses_file: Path, poses_format: str | None,
                cameras_file: Path | None, out: Path, features: str, verbose: bool) -> dict:
    import numpy as np

    from deviloc_jax.cameras import check_pose
    from deviloc_jax.datasets.evalset import read_query_list
    from deviloc_jax.errors import UsageError
    from deviloc_jax.mapformats import read_poses
    from deviloc_jax.pose_errors import reprojection_errors
    from deviloc_jax.sfm import build_sift_map

    poses, cams = read_poses(poses_file, images, poses_format)
    if cameras_file is not None:
        cams = read_query_list(cameras_file)
    elif cams is None:
        raise UsageError(f"--poses {poses_file} (`name qw qx qy qz tx ty tz` lines) has no intrinsics: add --cameras")
    names = [n for n in names if n in poses]
    missing = [n for n in names if n not in cams]
    if missing:
        raise UsageError(f"{'--cameras ' + str(cameras_file) if cameras_file else '--poses ' + str(poses_file)} "
                         f"has no intrinsics for {missing[:3]}")
    if len(names) < 2:
        raise UsageError(f"--poses {poses_file} names fewer than 2 of the photos in {images} (its image names must be "
                         f"paths relative to --images, e.g. {next(iter(poses), '?')!r}; for a kapture: "
                         "--images KAPTURE/sensors/records_data)")
    known = {n: check_pose(poses[n], f"{poses_file}: {n}") for n in names}
    if features == "xfeat-lg":
        from deviloc_jax.matchers import make_matcher
        from deviloc_jax.sparse import build_sparse_map

        smap = build_sparse_map(images, names, cams, known, make_matcher("xfeat-lg"), verbose=verbose)
    else:
        smap = build_sift_map(images, names, cams, known, verbose=verbose)
    smap.to_colmap(out)
    # the points' errors under the known poses (the model's own are never computed by triangulation)
    errors = np.concatenate([reprojection_errors(smap.obs_xy[n], smap.points3d[smap.obs_ids[n]], smap.cameras[n],
                                                 smap.poses[n]) for n in names])
    return {"images": len(names), "registered": len(names), "points": len(smap.points3d),
            "mean_track_length": len(errors) / len(smap.points3d),
            "mean_reprojection_error_px": float(errors.mean()), "matching": "exhaustive",
            "features": features, "models": 1}
