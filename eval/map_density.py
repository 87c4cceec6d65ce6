"""`deviloc-jax map-density`: localization against ever sparser maps.

For each scene, lifting method and map fraction F, the queries are localized against the
map with a seeded random fraction F of its 3D points kept (`SceneMap.thinned`: a dropped
point loses all its observations); one matcher and match cache serve every run. Writes
OUT/table.md, OUT/map_density.json and OUT/map_density.png (recall at 10 cm / 2 deg and
median centre error against F), and each run's folder (OUT/<scene>/<method>-<F>).
"""
from __future__ import annotations

import json
from pathlib import Path

from deviloc_jax.cli_types import positive_int


def _fractions(text: str) -> list[float]:
    from deviloc_jax.cli_types import fraction

    return [fraction(t) for t in text.split(",")]


def register(sub) -> None:
    from deviloc_jax.lifting import METHODS

    p = sub.add_parser("map-density", help="localization accuracy against the fraction of map points kept",
                       description="Evaluates lifting methods on dataset scenes with maps thinned to each fraction "
                                   "(seeded); writes a table, a JSON and a figure.")
    p.add_argument("dataset", help="an evaluation dataset (see `evaluate --help`)")
    p.add_argument("--scene", action="append", required=True, help="scene folder (repeat for several)")
    p.add_argument("--methods", default="baseline,pin-cpa,triangulation,deviloc",
                   help=f"comma-separated, of {', '.join(METHODS)}")
    p.add_argument("--fractions", type=_fractions, default=[1.0, 0.3, 0.1, 0.03], help="comma-separated, in (0, 1]")
    p.add_argument("--map-seed", type=int, default=0)
    p.add_argument("--weights", help="PIN weights (default: the shipped PIN for the matcher)")
    p.add_argument("--topk", type=positive_int, help="references per query (default: protocol)")
    p.add_argument("--n-features", type=positive_int,
                   help="XFeat* features (sparse: XFeat keypoints) per image (default: protocol)")
    p.add_argument("--out", required=True, help="output folder")
    p.add_argument("--cache-dir", help="maps/matches cache (default $DEVILOC_CACHE or ~/.cache/deviloc_jax)")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.assembly import Parts, assemble
    from deviloc_jax.datasets.evalset import eval_dataset
    from deviloc_jax.errors import UsageError
    from deviloc_jax.atomic import atomic_write_text
    from deviloc_jax.paths import default_cache_dir
    from deviloc_jax.lifting import METHODS

    from .runner import run_evaluation

    methods = args.methods.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        raise UsageError(f"unknown methods {bad}; known: {tuple(METHODS)}")
    for s in args.scene:
        if not Path(s).is_dir():
            raise UsageError(f"--scene {s}: not a folder")
    ds = eval_dataset(args.dataset)
    protocol = ds.protocol.replace(topk=args.topk, n_features=args.n_features)
    cache = Path(args.cache_dir) if args.cache_dir else default_cache_dir()
    parts = Parts()         # one matcher (and its match cache) and one PIN serve every run
    out = Path(args.out)
    rows = []
    for scene in args.scene:
        full = ds.load(scene, protocol, cache)
        for f in args.fractions:
            for m in methods:
                pipe = assemble(protocol, m, None, full.smap, cache, pin_weights=args.weights, map_fraction=f,
                                map_seed=args.map_seed, parts=parts, progress=not args.no_progress)
                rep = run_evaluation(full, pipeline=pipe, out_dir=out / full.scene / f"{m}-{f:g}",
                                     progress=not args.no_progress, restart=True)
                rows.append({"scene": full.scene, "method": m, "fraction": f, "points": len(pipe.smap.points3d),
                             "median_t_cm": rep["median_t_cm"], "median_R_deg": rep["median_R_deg"],
                             "recall_10cm_2deg": rep["recall"]["10cm_2deg"], "mean_2d3d": rep["mean_2d3d_matches"],
                             "seconds_per_query": rep["seconds_per_query"]})
    atomic_write_text(out / "map_density.json", json.dumps(rows, indent=1) + "\n")
    table = ["| scene | method | map fraction | 3D points | median t (cm) | median R (deg) | 10cm_2deg (%) | 2D-3D |",
             "|---|---|---|---|---|---|---|---|"]
    table += [f"| {r['scene']} | {r['method']} | {r['fraction']:g} | {r['points']} | {r['median_t_cm']:.2f} | "
              f"{r['median_R_deg']:.3f} | {100 * r['recall_10cm_2deg']:.0f} | {r['mean_2d3d']:.0f} |" for r in rows]
    atomic_write_text(out / "table.md", "\n".join(table) + "\n")
    plot(rows, out / "map_density.png")
    print("\n".join(table))
    return 0


def plot(rows: list[dict], path: Path) -> Path:
    """Recall(10 cm, 2 deg) and median centre error against the map fraction, per scene and method."""
    from deviloc_jax.viz import pyplot, save_figure

    plt = pyplot()
    scenes = list(dict.fromkeys(r["scene"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    fig, axes = plt.subplots(2, len(scenes), figsize=(5 * len(scenes), 7), squeeze=False)
    for j, s in enumerate(scenes):
        for m in methods:
            rs = sorted((r for r in rows if r["scene"] == s and r["method"] == m), key=lambda r: r["fraction"])
            fr = [r["fraction"] for r in rs]
            axes[0, j].plot(fr, [100 * r["recall_10cm_2deg"] for r in rs], "o-", label=m)
            axes[1, j].plot(fr, [r["median_t_cm"] for r in rs], "o-", label=m)
        axes[0, j].set_title(s)
        axes[0, j].set_ylabel("recall 10 cm / 2 deg (%)")
        axes[1, j].set_ylabel("median centre error (cm)")
        axes[1, j].set_yscale("log")
        for ax in axes[:, j]:
            ax.set_xscale("log")
            ax.set_xlabel("fraction of map points kept")
            ax.grid(True, which="both", alpha=0.3)
    axes[0, 0].legend(fontsize=8)
    path = save_figure(fig, path)
    plt.close(fig)
    return path
