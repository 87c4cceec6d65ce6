"""`deviloc-jax demo`: the whole pipeline on an embedded synthetic scene, no dataset needed.

Generates a street-corner scene from a fixed seed (mapping views with a noisy sparse
point cloud, query views with ground truth), then localizes every query with DeViLoc
(XFeat*, then map points, multi-view triangulation and the shipped PIN, CPA, pycolmap PnP)
and with the hloc-style baseline on the same matches, and prints a side-by-side table. Writes results files, metrics JSON and
pictures into an output folder. Each failure on the way is reported in one line and the
demo goes on where it can.
"""
from __future__ import annotations

import argparse
import json
import traceback
from pathlib import Path
from deviloc_jax.cli_types import positive_int

import numpy as np

DEFAULT_OUT = "outputs/demo"
METHODS = ("deviloc", "baseline")


def _fail(step: str, err: BaseException) -> None:
    msg = str(err).strip().splitlines()[0] if str(err).strip() else type(err).__name__
    print(f"[demo] {step} failed: {type(err).__name__}: {msg}", flush=True)


def make_demo_scene(out_dir: Path, seed: int, n_mapping: int, n_queries: int, hw: tuple[int, int]) -> Path:
    """Generates and writes the demo scene into out_dir/scene (reused when already there)."""
    from deviloc_jax.datasets.synthetic import make_scene

    scene_dir = out_dir / "scene"
    stamp = scene_dir / "demo_scene.json"
    spec = {"seed": seed, "n_mapping": n_mapping, "n_queries": n_queries, "hw": list(hw)}
    if stamp.is_file() and json.loads(stamp.read_text()) == spec:
        return scene_dir
    scene = make_scene(seed=seed, n_mapping=n_mapping, n_queries=n_queries, hw=hw)
    scene.write(scene_dir)
    stamp.write_text(json.dumps(spec))
    return scene_dir


def summary(reports: dict[str, dict]) -> str:
    """One paragraph comparing the methods that ran."""
    parts = []
    for m, r in reports.items():
        ok = r["n_queries"] - r["n_failed"]
        parts.append(f"{m} localized {ok}/{r['n_queries']} queries (median error {r['median_t_cm']:.1f} cm, "
                     f"{r['median_R_deg']:.2f} deg; {100 * r['recall']['10cm_2deg']:.0f}% within 10 cm / 2 deg) "
                     f"from {r['mean_2d3d_matches']:.0f} 2D-3D matches per query on average, "
                     f"{r['mean_inliers']:.0f} of them PnP inliers, {r['seconds_per_query']:.1f} s per query")
    text = "; ".join(parts) + "."
    if "deviloc" in reports and "baseline" in reports:
        d, b = reports["deviloc"], reports["baseline"]
        ratio = d["mean_2d3d_matches"] / max(b["mean_2d3d_matches"], 1.0)
        kinds = {k: np.mean([q["counts"].get(k, 0) for q in d["per_query"]]) for k in ("observed", "triangulated",
                                                                                      "inferred")}
        err_d, err_b = d["median_t_cm"], b["median_t_cm"]
        verdict = (f"DeViLoc was {err_b / max(err_d, 1e-9):.1f}x more accurate than the baseline" if err_d < err_b
                   else f"DeViLoc was not more accurate than the baseline ({err_d:.2f} vs {err_b:.2f} cm)")
        text += (f" On the same XFeat* matches DeViLoc turned {ratio:.1f}x as many of them into 2D-3D "
                 f"correspondences as lifting onto the sparse map does (per query {kinds['observed']:.0f} on map "
                 f"points, {kinds['triangulated']:.0f} triangulated from the references, {kinds['inferred']:.0f} "
                 f"from PIN, before CPA); {verdict}.")
    return "Summary: " + text


NEXT_STEPS = """Next, on real data:
  deviloc-jax evaluate strecha --scene ../shared/datasets/strecha/fountain-P11 --method deviloc
  deviloc-jax evaluate strecha --scene ../shared/datasets/strecha/Herz-Jesus-P8 --method baseline
  deviloc-jax convert deviloc_weights.ckpt converted/      # the released PyTorch checkpoint, no torch needed
  deviloc-jax evaluate 7scenes --scene DIR --matcher topicfm --matcher-weights deviloc_weights.ckpt \\
      --weights converted/pin
  deviloc-jax crosscheck                                   # the port against the PyTorch golden outputs"""


def run_demo(out_dir: str | Path = DEFAULT_OUT, *, seed: int = 0, n_mapping: int = 10, n_queries: int = 6,
             hw: tuple[int, int] = (480, 640), topk: int = 3, methods=METHODS, pictures: int = 2,
             progress: bool = True) -> dict[str, dict]:
    """Runs the demo. Returns {method: metrics report} for the methods that completed."""
    from deviloc_jax.assembly import Parts, assemble
    from deviloc_jax.datasets.evalset import Protocol
    from deviloc_jax.datasets.synthetic_eval import load_eval
    from deviloc_jax.eval.runner import run_evaluation
    from deviloc_jax.lifting import METHODS as LIFTING
    from deviloc_jax.metrics import format_table

    out = Path(out_dir).resolve()
    print(f"[demo] output folder: {out}", flush=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        _fail("creating the output folder", e)
        return {}
    protocol = Protocol(image_size=max(hw), qt_size=2, topk=topk, ransac=8.0, min_obs=10)

    parts = Parts()             # the matcher and PIN, loaded here so that a failure is reported as such
    print("[demo] loading XFeat* (weights are fetched and converted on first use)", flush=True)
    try:
        parts.matcher(protocol, "xfeat")
    except Exception as e:  # no network, no disk, ...
        _fail("loading XFeat* weights", e)
        return {}

    print(f"[demo] generating the scene (seed {seed}: {n_mapping} mapping views, {n_queries} queries, "
          f"{hw[1]}x{hw[0]})", flush=True)
    try:
        evset = load_eval(make_demo_scene(out, seed, n_mapping, n_queries, hw), topk=topk)
    except Exception as e:
        _fail("generating the scene", e)
        return {}

    if any(LIFTING[m].pin for m in methods):
        try:
            parts.pin(None, "xfeat")
        except Exception as e:
            _fail("loading the shipped PIN weights (running the baseline only)", e)
            methods = [m for m in methods if not LIFTING[m].pin]

    reports = {}
    for method in methods:
        print(f"[demo] localizing {len(evset.queries)} queries with {method}", flush=True)
        try:
            pipe = assemble(protocol, method, "xfeat", evset.smap, out / method / "cache",  # own matches: fair timings
                            parts=parts, progress=progress)
            rep = run_evaluation(evset, pipeline=pipe, out_dir=out / method, pictures=pictures, progress=progress,
                                 restart=True)  # the demo's own folder: other settings start it over
        except Exception as e:
            _fail(f"localization with {method}", e)
            traceback.print_exc(limit=2)
            continue
        if rep is not None:
            reports[method] = rep
            failed = [q["name"] for q in rep["per_query"] if not np.isfinite(q["t_cm"])]
            for name in failed:
                print(f"[demo] {method}: query {name} was not localized (see {out / method}/log.jsonl)")

    if reports:
        print("\n" + format_table(list(reports.values())))
        print("\n" + summary(reports))
        print(f"\nResults (name qw qx qy qz tx ty tz, world-to-camera), metrics.json and pictures/ are in "
              f"{', '.join(str(out / m) for m in reports)}")
    print("\n" + NEXT_STEPS)
    return reports


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("demo", help="run the whole pipeline on an embedded synthetic scene",
                       description="Generate a synthetic scene (fixed seed), localize its queries with "
                                   "DeViLoc (XFeat*; map points, triangulation and the shipped PIN; CPA; PnP) and "
                                   "with the baseline, print a side-by-side table and write results and pictures.")
    p.add_argument("--out", default=DEFAULT_OUT, help="output folder")
    p.add_argument("--seed", type=int, default=0, help="scene seed")
    p.add_argument("--n-mapping", type=positive_int, default=10, help="mapping views")
    p.add_argument("--n-queries", type=positive_int, default=6, help="query views")
    p.add_argument("--size", type=positive_int, nargs=2, default=(480, 640), metavar=("H", "W"), help="view size")
    p.add_argument("--topk", type=positive_int, default=3, help="references per query")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args) -> int:
    reports = run_demo(args.out, seed=args.seed, n_mapping=args.n_mapping, n_queries=args.n_queries,
                       hw=tuple(args.size), topk=args.topk, progress=not args.no_progress)
    return 0 if reports else 1
