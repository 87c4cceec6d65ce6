"""`deviloc-jax evaluate DATASET --scene DIR`: localize a benchmark scene with its protocol and
report accuracy (results file, metrics JSON with a per-stage time breakdown and lifting
errors, table, pictures). Datasets come from `datasets.evalset.EVAL_DATASETS`."""
from __future__ import annotations

from pathlib import Path

from deviloc_jax.datasets.evalset import EVAL_DATASETS, eval_dataset
from deviloc_jax.cli_types import nonnegative_int, positive_float, positive_int, unit_interval
from deviloc_jax.errors import UsageError
from deviloc_jax.lifting import METHODS

from .cli_localize import NONE_LOCALIZED, add_run_arguments, run_switches

# per-dataset options: flag -> (argparse type, metavar)
OPTIONS = {"sfm": (str, "DIR"), "pairs": (str, "FILE"), "query_model": (str, "DIR"), "slice": (nonnegative_int, "N")}


def register(sub) -> None:
    datasets = {n: eval_dataset(n) for n in EVAL_DATASETS}
    p = sub.add_parser(
        "evaluate", help="evaluate localization on a dataset scene with its protocol",
        description="Localize every query of a dataset scene and report median errors and recalls. "
                    "Datasets (protocol: image size, qt size, top-k, RANSAC px): "
                    + "; ".join(f"{n}: {d.about} ({d.protocol.image_size} px, s={d.protocol.qt_size:g}, "
                                f"top-{d.protocol.topk}, {d.protocol.ransac:g} px)" for n, d in datasets.items()) + ".")
    p.add_argument("dataset", choices=sorted(datasets))
    p.add_argument("--scene", required=True, help="scene folder (dataset root for aachen/robotcar/cmu)")
    p.add_argument("--topk", type=positive_int, help="references per query (default: protocol)")
    p.add_argument("--image-size", type=positive_int, help="matcher long side in px (default: protocol)")
    p.add_argument("--qt-size", type=positive_float, help="observed snap / CPA cell in px (default: protocol)")
    p.add_argument("--ransac", type=positive_float, help="PnP-RANSAC inlier threshold in px (default: protocol)")
    p.add_argument("--n-matches", type=positive_int, help="matches kept per pair (default: protocol)")
    p.add_argument("--n-features", type=positive_int, help="XFeat* features per image (default: protocol)")
    p.add_argument("--match-thr", type=unit_interval, help="TopicFM's coarse-matching threshold (default: protocol)")
    for opt, (kind, metavar) in OPTIONS.items():
        helps = "; ".join(f"{n}: {d.options[opt]}" for n, d in datasets.items() if opt in d.options)
        p.add_argument("--" + opt.replace("_", "-"), type=kind, metavar=metavar, help=helps)
    p.add_argument("--sparse-pairs", type=positive_int, metavar="N",
                   help="--method sparse: its map matches each map image with its N pose-nearest ones "
                        "(default: every pair up to 60 images; LighterGlue's pairs dominate its cost on a CPU)")
    p.add_argument("--json", help="metrics JSON path (default OUT_DIR/metrics.json)")
    p.add_argument("--out-dir", help="run folder (default outputs/DATASET-SCENE-METHOD-MATCHER[-mapF])")
    add_run_arguments(p)
    p.set_defaults(func=run)


def _check_args(args, ds) -> None:
    """Every argument checked before any heavy work (maps take seconds to build)."""
    if not Path(args.scene).is_dir():
        raise UsageError(f"--scene {args.scene}: not a folder")
    given = {o for o in OPTIONS if getattr(args, o) is not None}
    missing = [o for o in ds.required if o not in given]
    if missing:
        raise UsageError(f"{ds.name} needs --{missing[0].replace('_', '-')} ({ds.options[missing[0]]})")
    unused = sorted(given - set(ds.options))
    if unused:
        raise UsageError(f"{ds.name} takes no --{unused[0].replace('_', '-')}")
    if args.sparse_pairs is not None and not METHODS[args.method].sparse_map:
        raise UsageError("--sparse-pairs sets the map of --method "
                         + " or ".join(s.name for s in METHODS.values() if s.sparse_map) + " only")
    for flag in ("matcher_weights", "weights", "sfm", "pairs", "query_model"):
        path = getattr(args, flag)
        if path is not None and not Path(path).exists():
            raise UsageError(f"--{flag.replace('_', '-')} {path}: not found")


def run(args) -> int:
    from deviloc_jax.assembly import Parts, assemble, check_matcher
    from deviloc_jax.paths import default_cache_dir
    from deviloc_jax.sparse import SparseMapOptions

    from .runner import run_evaluation

    ds = eval_dataset(args.dataset)
    args.matcher = check_matcher(args.method, args.matcher, args.matcher_weights)
    _check_args(args, ds)
    protocol = ds.protocol.replace(topk=args.topk, image_size=args.image_size, qt_size=args.qt_size, ransac=args.ransac,
                               n_matches=args.n_matches, n_features=args.n_features, pin_below=args.pin_below,
                               match_thr=args.match_thr, subpixel=False if args.no_subpixel else None,
                               **run_switches(args))
    cache = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    parts = Parts()
    if METHODS[args.method].pin:     # the weights and the matcher before the scene: its map takes seconds
        parts.pin(args.weights, args.matcher)
    parts.matcher(protocol, args.matcher, args.matcher_weights)
    evset = ds.load(args.scene, protocol, cache, **{o: getattr(args, o) for o in ds.options if getattr(args, o)
                                                   is not None})
    if not evset.queries:
        raise UsageError(f"{args.scene}: the {args.dataset} scene has no queries")
    # --sparse-pairs: the sparse map matches each map image with its N pose-nearest ones only
    options = (None if args.sparse_pairs is None
               else SparseMapOptions(exhaustive_max=0, pairs_per_image=args.sparse_pairs))
    pipe = assemble(protocol, args.method, args.matcher, evset.smap, cache, matcher_weights=args.matcher_weights,
                    pin_weights=args.weights, map_fraction=args.map_fraction, map_seed=args.map_seed,
                    sparse_options=options, covis_clustering=args.covis_clustering, parts=parts,
                    progress=not args.no_progress)
    thin = "" if args.map_fraction == 1.0 else f"-map{args.map_fraction:g}"
    out = Path(args.out_dir or f"outputs/{args.dataset}-{evset.scene}-{args.method}-{args.matcher}{thin}")
    report = run_evaluation(evset, pipeline=pipe, out_dir=out, shard=args.shard, json_path=args.json,
                            pictures=args.pictures, progress=not args.no_progress, restart=args.overwrite)
    return NONE_LOCALIZED if report is not None and report["n_failed"] == report["n_queries"] else 0
