"""`deviloc-jax localize`: poses of query images against a map, written as a results file."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from deviloc_jax.cli_types import fraction, nonnegative_int, positive_float, positive_int, shard, unit_interval
from deviloc_jax.lifting import METHODS, METHODS_HELP, PIN_BELOW, TRIANGULATES, USES_PIN
from deviloc_jax.mapformats import FORMATS
from deviloc_jax.matchers import MATCHERS
from deviloc_jax.trust import TrustConfig


def add_run_arguments(p: argparse.ArgumentParser) -> None:
    """The options `localize` and `evaluate` share: method and weights, map thinning, caches,
    run folders, shards, pictures."""
    p.add_argument("--method", default="deviloc", choices=METHODS, help=METHODS_HELP)
    p.add_argument("--pin-below", type=nonnegative_int, default=PIN_BELOW,
                   help="deviloc: run PIN only when observed + triangulated matches are fewer (0: always)")
    p.add_argument("--no-subpixel", action="store_true",
                   help="lift the matcher's keypoints as they are (default: Lucas-Kanade refinement of every "
                        "match's query keypoint, the poorly placed matches dropped; never for baseline or sparse)")
    p.add_argument("--no-second-pass", action="store_true",
                   help="deviloc: no second pass (the second pass: where the first pose is weak - uncertain, its centre "
                        "sigma above 0.1 %% of the depth, or its nearest reference beyond 0.4 of it - or missing, "
                        "XFeat + LighterGlue matches on the same references are pooled in and compete with it)")
    p.add_argument("--no-pin-gate", action="store_true",
                   help="deviloc: PIN's points go to PnP as they are (else only those that agree with the pose "
                        "of the observed and triangulated matches)")
    p.add_argument("--min-inliers", type=positive_int, default=TrustConfig.min_inliers,
                   help="a pose with fewer PnP inliers is uncertain (reported, and deviloc's second pass runs)")
    p.add_argument("--matcher", default=None, choices=MATCHERS,
                   help="default: xfeat-lg (XFeat + LighterGlue) for --method sparse, else xfeat (XFeat*)")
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


def resolve_matcher(args) -> str:
    """The matcher of a run: --matcher, else xfeat-lg for --method sparse and xfeat otherwise. Refuses
    (UsageError) what cannot work: sparse with another matcher, xfeat-lg with a method that runs PIN."""
    from deviloc_jax.errors import UsageError

    name = args.matcher or ("xfeat-lg" if args.method == "sparse" else "xfeat")
    if args.method == "sparse" and name != "xfeat-lg":
        raise UsageError("--method sparse matches the map's own XFeat keypoints with LighterGlue: "
                         "--matcher xfeat-lg (the default for it)")
    if name == "xfeat-lg" and args.method in USES_PIN:
        raise UsageError(f"--method {args.method} runs PIN, and --matcher xfeat-lg has no features for it: use "
                         "--method sparse, baseline or triangulation")
    return name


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
    from deviloc_jax.datasets.evalset import (EvalSet, Protocol, check_query_images, pair_references, queries_from_pairs,
                                              read_query_list)
    from deviloc_jax.errors import UsageError
    from deviloc_jax.paths import default_cache_dir
    from deviloc_jax.mapformats import read_map, write_kapture
    from deviloc_jax.results import read_results
    from deviloc_jax.retrieval import read_pairs
    from deviloc_jax.weights import load_pin

    from .runner import run_evaluation

    args.matcher = resolve_matcher(args)
    for flag in ("map", "images", "queries", "pairs", "weights", "matcher_weights", "query_images"):
        path = getattr(args, flag)
        if path is not None and not Path(path).exists():
            raise UsageError(f"--{flag.replace('_', '-')} {path}: not found")
    if args.matcher == "topicfm" and not args.matcher_weights:
        raise UsageError("--matcher topicfm needs --matcher-weights (topicfm_fast.ckpt or the DeViLoc .ckpt)")
    cams = read_query_list(args.queries)
    if not cams:
        raise UsageError(f"--queries {args.queries}: the query list is empty")
    check_query_images(list(cams), Path(args.query_images or args.images))  # before the weights, map, matching
    pairs = read_pairs(args.pairs) if args.pairs else None
    pin = load_pin(args.weights, args.matcher) if args.method in USES_PIN else None
    cache = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    m = Path(args.map)
    smap = read_map(m, args.images, args.map_format, cache_dir=cache)
    smap.image_dir = Path(args.images)
    if not any(len(ids) for ids in smap.obs_ids.values()):
        why = (f"--map {m}: the map has no per-image observations of its points (OpenSfM's reconstruction.json has "
               "none, nor a kapture without reconstruction/observations.txt)")
        if args.method not in TRIANGULATES + ("sparse",):     # sparse triangulates its own map
            raise UsageError(f"{why}: --method {args.method} needs them; use --method deviloc or triangulation "
                             "(they triangulate from the map's cameras), --method sparse (it re-triangulates the map), or build "
                             f"a map from its poses: deviloc-jax map --images {args.images} --poses {m} --out MODEL")
        print(f"warning: {why}: {args.method} lifts by triangulation from the references' cameras only", file=sys.stderr)
    if pairs is not None and args.method != "sparse":     # sparse re-triangulates every map image
        smap = pair_references(smap, pairs, cams)
    qdir = Path(args.query_images or args.images)
    protocol = Protocol(image_size=args.image_size, qt_size=args.qt_size, topk=args.topk, ransac=args.ransac,
                    conf_thr=args.conf_thr, max_obs=args.max_obs, min_obs=args.min_obs, n_matches=args.n_matches,
                    n_features=args.n_features, pin_below=args.pin_below,
                    subpixel=False if args.no_subpixel else None, **run_switches(args))
    matcher = protocol.matcher(args.matcher, args.matcher_weights)
    if args.method == "sparse":    # the map's poses, its points triangulated from the matcher's keypoints (cached)
        from deviloc_jax.sparse import sparse_map_like

        smap = sparse_map_like(smap, matcher, cache, progress=not args.no_progress)
    if args.map_fraction != 1.0:
        smap = smap.thinned(args.map_fraction, args.map_seed)
    if pairs is None:
        from deviloc_jax.retrieval import pairs_from_matcher

        # retrieval by dense XFeat* descriptors (sparse keypoints have none)
        retrieval = matcher if args.matcher != "xfeat-lg" else protocol.matcher("xfeat")
        pairs = pairs_from_matcher(retrieval, {n: qdir / n for n in cams},
                                   {n: smap.image_path(n) for n in smap.names}, args.topk)
    evset = EvalSet("localize", m.name, smap, queries_from_pairs(cams, pairs, qdir))
    out = Path(args.out)
    before = out.stat().st_mtime_ns if out.is_file() else None     # a results file of an earlier run
    run_evaluation(evset, method=args.method, matcher=matcher, matcher_name=args.matcher, protocol=protocol,
                   out_dir=out.with_name(out.stem + "_logs"), pin=pin, shard=args.shard,
                   cache_dir=cache, covis_clustering=args.covis_clustering, pictures=args.pictures, progress=not args.no_progress,
                   restart=args.overwrite, results_path=out, pictures_dir=out.with_name(out.stem + "_pictures"))
    written = out.is_file() and out.stat().st_mtime_ns != before       # all shards done
    if args.out_format == "kapture" and written:
        write_kapture(out.with_name(out.stem + "_kapture"), cams, read_results(out))
        print(f"kapture of the poses in {out.with_name(out.stem + '_kapture')}")
    return NONE_LOCALIZED if written and not read_results(out) else 0
