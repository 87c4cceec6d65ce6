"""`deviloc-jax evaluate DATASET --scene DIR`: localize a benchmark scene with a preset and
report accuracy (results file, metrics JSON, table, pictures)."""
from __future__ import annotations

import argparse
from pathlib import Path
from deviloc_jax.errors import UsageError, fraction, nonnegative_int, positive_float, positive_int, shard

from deviloc_jax.lifting import METHODS, METHODS_HELP, USES_PIN

from .presets import PRESETS


def register(sub) -> None:
    p = sub.add_parser(
        "evaluate", help="evaluate localization on a dataset scene with its preset",
        description="Localize every query of a dataset scene and report median errors and recalls. "
                    "Presets (image size, qt size, top-k, RANSAC px): "
                    + "; ".join(f"{k}: {v.image_size}, s={v.qt_size:g}, top-{v.topk}, {v.ransac:g} px"
                                for k, v in PRESETS.items())
                    + ". strecha: SIFT map from even images (GT poses), odd images are queries, "
                      "5 pose-closest references.",
        formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("dataset", choices=sorted(PRESETS))
    p.add_argument("--scene", required=True, help="scene folder (dataset root for aachen/robotcar/cmu)")
    p.add_argument("--method", default="deviloc", choices=METHODS, help=METHODS_HELP)
    p.add_argument("--matcher", default="xfeat", choices=["xfeat", "topicfm"])
    p.add_argument("--weights", help="PIN weights: converted-params folder or DeViLoc .ckpt "
                                     "(default deviloc_jax/weights/pin_<matcher>)")
    p.add_argument("--matcher-weights", help="TopicFM checkpoint (required for --matcher topicfm)")
    p.add_argument("--topk", type=positive_int, help="references per query (default: preset)")
    p.add_argument("--image-size", type=positive_int, help="matcher long side in px (default: preset)")
    p.add_argument("--qt-size", type=positive_float, help="observed snap / CPA cell in px (default: preset)")
    p.add_argument("--ransac", type=positive_float, help="PnP RANSAC max_error in px (default: preset)")
    p.add_argument("--n-matches", type=positive_int, help="matches kept per pair (default: preset)")
    p.add_argument("--n-features", type=positive_int, help="XFeat* features per image (default: preset)")
    p.add_argument("--sfm", help="SfM model folder (7scenes: hloc triangulated; cambridge: model_train; "
                                 "aachen: 3D model)")
    p.add_argument("--pairs", help="hloc pairs file (default: dataset default or pose-based)")
    p.add_argument("--query-model", help="cambridge: model holding the test images (empty_all) for intrinsics")
    p.add_argument("--slice", type=nonnegative_int, help="cmu: slice number")
    p.add_argument("--map-fraction", type=fraction, default=1.0,
                   help="keep this random fraction of the map's 3D points (a dropped point loses all its "
                        "observations): localization against sparser maps")
    p.add_argument("--map-seed", type=int, default=0, help="seed of --map-fraction's choice")
    p.add_argument("--covis-clustering", action="store_true", help="localize per covisible reference cluster")
    p.add_argument("--json", help="metrics JSON path (default OUT_DIR/metrics.json)")
    p.add_argument("--out-dir", help="run folder (default outputs/DATASET-SCENE-METHOD-MATCHER[-mapF])")
    p.add_argument("--cache-dir", help="maps/matches cache (default $DEVILOC_CACHE or ~/.cache/deviloc_jax)")
    p.add_argument("--overwrite", action="store_true",
                   help="start over in --out-dir when it holds a run made with other settings (else refused)")
    p.add_argument("--shard", type=shard, default=(1, 1), help="K/N: run every N-th query from the K-th; merged when all are done")
    p.add_argument("--pictures", type=nonnegative_int, default=2, help="queries to draw (2D-3D matches), plus camera plot")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def _check_args(args) -> None:
    """Every argument checked before any heavy work (maps take seconds to build)."""
    from deviloc_jax.errors import UsageError

    if not Path(args.scene).is_dir():
        raise UsageError(f"--scene {args.scene}: not a folder")
    need = {"cambridge": ("sfm", "the scene's model_train"), "cmu": ("slice", "the slice number")}
    if args.dataset in need and getattr(args, need[args.dataset][0]) is None:
        flag, what = need[args.dataset]
        raise UsageError(f"{args.dataset} needs --{flag} ({what})")
    if args.matcher == "topicfm" and not args.matcher_weights:
        raise UsageError("--matcher topicfm needs --matcher-weights (topicfm_fast.ckpt or the DeViLoc .ckpt)")
    for flag in ("matcher_weights", "weights", "sfm", "pairs", "query_model"):
        path = getattr(args, flag)
        if path is not None and not Path(path).exists():
            raise UsageError(f"--{flag.replace('_', '-')} {path}: not found")


def run(args) -> int:
    from deviloc_jax.io import default_cache_dir

    from .presets import get_preset
    from .runner import load_dataset, load_pin, make_matcher, run_evaluation

    _check_args(args)
    preset = get_preset(args.dataset, topk=args.topk, image_size=args.image_size, qt_size=args.qt_size,
                        ransac=args.ransac, n_matches=args.n_matches, n_features=args.n_features)
    cache = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    kw = {"7scenes": {"sfm_dir": args.sfm, "pairs": args.pairs, "topk": preset.topk},
          "cambridge": {"sfm_dir": args.sfm, "pairs": args.pairs, "topk": preset.topk,
                        "query_model_dir": args.query_model},
          "aachen": {"sfm_dir": args.sfm, "pairs": args.pairs}, "robotcar": {"pairs": args.pairs},
          "cmu": {"slice_id": args.slice}}.get(args.dataset, {})
    pin = load_pin(args.weights, args.matcher) if args.method in USES_PIN else None
    matcher = make_matcher(args.matcher, preset, args.matcher_weights)
    evset = load_dataset(args.dataset, args.scene, preset, cache_dir=cache, **kw)
    if not evset.queries:
        raise UsageError(f"{args.scene}: the {args.dataset} scene has no queries")
    if args.map_fraction != 1.0:
        evset.smap = evset.smap.thinned(args.map_fraction, args.map_seed)
    thin = "" if args.map_fraction == 1.0 else f"-map{args.map_fraction:g}"
    out = Path(args.out_dir or f"outputs/{args.dataset}-{evset.scene}-{args.method}-{args.matcher}{thin}")
    run_evaluation(evset, method=args.method, matcher=matcher, matcher_name=args.matcher, preset=preset,
                   out_dir=out, pin=pin, shard=args.shard, cache_dir=cache,
                   covis_clustering=args.covis_clustering, json_path=args.json, pictures=args.pictures,
                   progress=not args.no_progress, restart=args.overwrite)
    return 0
