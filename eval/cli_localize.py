"""`deviloc-jax localize`: poses of query images against a map, written as a results file."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deviloc_jax.cli_types import fraction, nonnegative_int, positive_float, positive_int, shard, unit_interval
from deviloc_jax.lifting import DEFAULT_METHOD, METHODS, PIN_BELOW
from deviloc_jax.mapformats import FORMATS
from deviloc_jax.matchers import DEFAULT_MATCHER, MATCHERS
from deviloc_jax.trust import TrustConfig


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options `localize` and `evaluate` share: method and weights, map thinning, caches,
    run folders, shards, pictures."""
    p.add_argument("--method", default=DEFAULT_METHOD, choices=METHODS,
                   help="; ".join(f"{s.name}: {s.help}" for s in METHODS.values()))
    p.add_argument("--pin-below", type=nonnegative_int, default=PIN_BELOW,
                   help="deviloc: run PIN only when observed + triangulated matches are fewer (0: always)")
    p.add_argument("--no-subpixel", action="store_true",
                   help="lift the matcher's keypoints as they are (default: Lucas-Kanade refinement of every "
                        "match's query keypoint, the poorly placed matches dropped; never for "
                        + " or ".join(s.name for s in METHODS.values() if not s.subpixel) + ")")
    p.add_argument("--no-second-pass", action="store_true",
                   help="deviloc: no second pass (the second pass: where the first pose is weak - uncertain, its centre "
                        "sigma above 0.1 %% of the depth, or its nearest reference beyond 0.4 of it - or missing, "
                        "XFeat + LighterGlue matches on the same references, lifted on a map of them and the images "
                        "nearest them, 20 in all, are pooled in and compete with it)")
    p.add_argument("--no-pin-gate", action="store_true",
                   help="deviloc: PIN's points go to PnP as they are (else only those that agree with the pose "
                        "of the observed and triangulated matches)")
    p.add_argument("--min-inliers", type=positive_int, default=TrustConfig.min_inliers,
                   help="a pose with fewer PnP inliers is uncertain (reported, and deviloc's second pass runs)")
    own = [s for s in METHODS.values() if s.matcher]
    p.add_argument("--matcher", default=None, choices=MATCHERS,
                   help="default: " + ", ".join(f"{s.matcher} ({MATCHERS[s.matcher]}) for --method {s.name}"
                                                for s in own)
                        + f", else {DEFAULT_MATCHER} ({MATCHERS[DEFAULT_MATCHER]})")
    p.add_argument("--weights", help="PIN weights: converted-params folder or DeViLoc .ckpt "
                                     "(default deviloc_jax/weights/pin_<matcher>)")
    p.add_argument("--matcher-weights", help="TopicFM checkpoint (required for --matcher topicfm); for xfeat-lg "
                                             "xfeat-lighterglue.pt (default: fetched with XFeat's weights)")
    p.add_argument("--map-fraction", type=fraction, default=1.0,
                   help="keep this random fraction of the map's 3D points (a dropped point loses all its "
                        "observations): localization against sparser maps")
    p.add_argument("--map-seed", type=int, default=0, help="seed of --map-fraction's choice")
    p.add_argument("--covis-clustering", action="store_true", help="localize per covisible reference cluster")
    p.add_argument("--cache-dir", help="maps/matches cache (default $DEVILOC_CACHE or ~/.cache/deviloc_jax)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in the run folder when it holds a run made with other settings (else refused)")
    p.add_argument("--shard", type=shard, default=(1, 1),
                   help="K/N: run every N-th query from the K-th; results are written when every shard is done")
    p.add_argument("--pictures", type=nonnegative_int, default=2,
                   help="draw the first N queries' 2D-3D matches, and the camera positions")
    p.add_argument("--no-progress", action="store_true")


# exit status of `localize` and `evaluate` when no query got a pose (the results file is written, empty)
NONE_LOCALIZED = 3


def run_switches(args) -> dict:
    """The Protocol fields of the switches `add_run_arguments` defines (None: the protocol's own)."""
    return {"second_pass": False if args.no_second_pass else None,
            "gate_inferred": False if args.no_pin_gate else None, "min_inliers": args.min_inliers}


def register(sub) -> None:
    from deviloc_jax.localize import LocalizeConfig
    from deviloc_jax.pnp import PnPOptions

    d = LocalizeConfig()              # the pipeline's defaults, the ones `evaluate`'s protocols start from
    p = sub.add_parser(
        "localize", help="localize query images against a map (COLMAP, kapture, NVM, ...) -> results file",
        description="For each query in an hloc query list (`name MODEL W H params`), match it to its "
                    "references from --pairs, lift the matches to 2D-3D (--method) "
                    "and solve PnP. Writes `name qw qx qy qz tx ty tz` (world-to-camera) to --out. "
                    "Runs as `evaluate` does, on an evaluation set without ground truth.")
    p.add_argument("--map", required=True,
                   help="the map: a COLMAP model folder (bin or txt), a SceneMap .npz, a kapture folder, a VisualSFM "
                        ".nvm, Bundler's bundle.out (with list.txt), OpenMVG's sfm_data.json or OpenSfM's "
                        "reconstruction.json (docs/own_photos.md); a COLMAP model's conversion is cached in "
                         "--cache-dir/maps, `deviloc-jax convert-map` writes it as a .npz")
    p.add_argument("--map-format", choices=FORMATS, help="the --map format (default: found from its files)")
    p.add_argument("--images", required=True, help="folder of the map images")
    p.add_argument("--queries", required=True, help="query list with intrinsics (hloc format)")
    p.add_argument("--query-images", help="folder of the query images (default: --images)")
    p.add_argument("--pairs", help="hloc pairs file: `query reference` per line, best first (default: "
                                   "global-descriptor retrieval from the matcher's dense features)")
    p.add_argument("--out", required=True, help="results file (its run log goes to OUT_logs/, pictures to "
                                                "OUT_pictures/)")
    p.add_argument("--out-format", default="txt", choices=["txt", "kapture"],
                   help="kapture: the poses also as a kapture in OUT_kapture/ (sensors/sensors.txt, "
                        "records_camera.txt, trajectories.txt; one record per query, timestamps in query-list order)")
    p.add_argument("--topk", type=positive_int, default=d.topk, help="references per query")
    p.add_argument("--image-size", type=positive_int, help="matcher long side in px (default: the matcher's, "
                                                           "XFeat* 1024, TopicFM 640)")
    p.add_argument("--n-matches", type=positive_int, help="matches kept per pair (default: the matcher's, 2048)")
    p.add_argument("--n-features", type=positive_int, help="XFeat* features per image (default 4000)")
    p.add_argument("--qt-size", type=positive_float, default=d.qt_size, help="observed snap / CPA cell (px)")
    p.add_argument("--ransac", type=positive_float, default=PnPOptions.ransac, help="PnP-RANSAC inlier threshold (px)")
    p.add_argument("--conf-thr", type=unit_interval, default=d.conf_thr, help="PIN confidence threshold")
    p.add_argument("--max-obs", type=positive_int, default=d.max_obs, help="observed points per reference")
    p.add_argument("--min-obs", type=nonnegative_int, default=d.min_obs,
                   help="references observing this many points or fewer are skipped")
    add_run_arguments(p)
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.assembly import Parts, assemble, check_matcher
    from deviloc_jax.datasets.evalset import (EvalSet, Protocol, check_query_images, pair_references, queries_from_pairs,
                                              read_query_list)
    from deviloc_jax.errors import UsageError
    from deviloc_jax.paths import default_cache_dir
    from deviloc_jax.mapformats import read_map, write_kapture
    from deviloc_jax.results import read_results
    from deviloc_jax.retrieval import read_pairs

    from .runner import run_evaluation

    spec = METHODS[args.method]
    args.matcher = check_matcher(args.method, args.matcher, args.matcher_weights)
    for flag in ("map", "images", "queries", "pairs", "weights", "matcher_weights", "query_images"):
        path = getattr(args, flag)
        if path is not None and not Path(path).exists():
            raise UsageError(f"--{flag.replace('_', '-')} {path}: not found")
    cams = read_query_list(args.queries)
    if not cams:
        raise UsageError(f"--queries {args.queries}: the query list is empty")
    check_query_images(list(cams), Path(args.query_images or args.images))  # before the weights, map, matching
    pairs = read_pairs(args.pairs) if args.pairs else None
    parts = Parts()
    if spec.pin:                # the weights before the map: a bad file is named before the map takes seconds
        parts.pin(args.weights, args.matcher)
    cache = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    m = Path(args.map)
    smap = read_map(m, args.images, args.map_format, cache_dir=cache)
    smap.image_dir = Path(args.images)
    if not any(len(ids) for ids in smap.obs_ids.values()):
        why = (f"--map {m}: the map has no per-image observations of its points (OpenSfM's reconstruction.json has "
               "none, nor a kapture without reconstruction/observations.txt)")
        if spec.needs_observations:
            tri = [s.name for s in METHODS.values() if s.triangulates]
            own = [s.name for s in METHODS.values() if s.sparse_map]
            raise UsageError(f"{why}: --method {args.method} needs them; use --method {' or '.join(tri)} "
                             f"(they triangulate from the map's cameras), --method {' or '.join(own)} (it re-triangulates "
                             f"the map), or build a map from its poses: deviloc-jax map --images {args.images} "
                             f"--poses {m} --out MODEL")
        print(f"warning: {why}: {args.method} lifts by triangulation from the references' cameras only", file=sys.stderr)
    if pairs is not None and not spec.sparse_map:     # a sparse map re-triangulates every map image
        smap = pair_references(smap, pairs, cams)
    qdir = Path(args.query_images or args.images)
    protocol = Protocol(image_size=args.image_size, qt_size=args.qt_size, topk=args.topk, ransac=args.ransac,
                    conf_thr=args.conf_thr, max_obs=args.max_obs, min_obs=args.min_obs, n_matches=args.n_matches,
                    n_features=args.n_features, pin_below=args.pin_below,
                    subpixel=False if args.no_subpixel else None, **run_switches(args))
    pipe = assemble(protocol, args.method, args.matcher, smap, cache, matcher_weights=args.matcher_weights,
                    pin_weights=args.weights, map_fraction=args.map_fraction, map_seed=args.map_seed,
                    covis_clustering=args.covis_clustering, parts=parts, progress=not args.no_progress)
    if pairs is None:
        from deviloc_jax.retrieval import pairs_from_matcher

        pairs = pairs_from_matcher(pipe.retrieval_matcher(), {n: qdir / n for n in cams},
                                   {n: pipe.smap.image_path(n) for n in pipe.smap.names}, args.topk)
    evset = EvalSet("localize", m.name, pipe.smap, queries_from_pairs(cams, pairs, qdir))
    out = Path(args.out)
    before = out.stat().st_mtime_ns if out.is_file() else None     # a results file of an earlier run
    run_evaluation(evset, pipeline=pipe, out_dir=out.with_name(out.stem + "_logs"), shard=args.shard,
                   pictures=args.pictures, progress=not args.no_progress, restart=args.overwrite, results_path=out,
                   pictures_dir=out.with_name(out.stem + "_pictures"))
    written = out.is_file() and out.stat().st_mtime_ns != before       # all shards done
    if args.out_format == "kapture" and written:
        write_kapture(out.with_name(out.stem + "_kapture"), cams, read_results(out))
        print(f"kapture of the poses in {out.with_name(out.stem + '_kapture')}")
    return NONE_LOCALIZED if written and not read_results(out) else 0
