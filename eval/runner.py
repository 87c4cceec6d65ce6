"""Runs a localization evaluation: an assembled pipeline (`assembly.assemble`) on an EvalSet ->
results file, metrics JSON, table, pictures, and the lifting errors under the true pose.

    ds = eval_dataset("strecha")
    evset = ds.load(scene_dir, ds.protocol, cache)
    report = run_evaluation(evset, pipeline=assemble(ds.protocol, "deviloc", None, evset.smap, cache), out_dir=...)
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from deviloc_jax.assembly import Pipeline
from deviloc_jax.atomic import atomic_savez
from deviloc_jax.metrics import (build_report, evaluate, format_lifting, format_table, lifting_report,
                                 stage_seconds, write_report)
from deviloc_jax.pose_errors import reprojection_errors
from deviloc_jax.runstore import localize_and_merge, uncertain_names


def _diag_name(query: str) -> str:
    return query.replace("/", "__") + ".npz"


def run_evaluation(evset, *, pipeline: Pipeline, out_dir, shard=(1, 1), json_path=None, pictures: int = 0,
                   progress: bool = True, restart: bool = False, results_path=None, pictures_dir=None) -> dict | None:
    """Localizes this shard of evset's queries with the pipeline (against its map, `Pipeline.smap`);
    when every shard is done, merges them into out_dir/results.txt (+ metrics JSON and a table when
    ground truth exists). `localize` runs here too, on an EvalSet without ground truth.

    pictures: draw the first n queries' 2D-3D matches and, with ground truth, the camera-position
    plot. restart: start over in an out_dir that holds a run with other settings (see
    `runstore.run_queries`). results_path, pictures_dir: where the results file and pictures go
    (default out_dir/results.txt, out_dir/pictures).
    Returns the metrics report (None while other shards are unfinished or without ground truth).
    """
    out = Path(out_dir)
    results_path = Path(results_path) if results_path else out / "results.txt"
    pictures_dir = Path(pictures_dir) if pictures_dir else out / "pictures"
    method, matcher_name, smap = pipeline.method, pipeline.matcher.name, pipeline.smap
    loc = pipeline.localizer()
    by_name = {q.name: q for q in evset.queries}
    drawn = []
    diag = out / "lifting"

    def on_result(res):
        q = by_name[res.name]
        path = diag / _diag_name(res.name)
        if res.lifted is not None and res.name in evset.gt:       # lifting errors under the true pose
            m = res.lifted
            atomic_savez(path, kind=m.kind, conf=m.conf,
                         err=reprojection_errors(m.kq, m.pts3d, q.camera, evset.gt[res.name]))
        else:
            path.unlink(missing_ok=True)      # none of an earlier run's
        if len(drawn) < pictures and res.pts2d is not None:
            from deviloc_jax.images import read_rgb
            from deviloc_jax.viz import plot_query_matches

            plot_query_matches(read_rgb(q.image_path), res.pts2d, res.conf, res.inliers,
                               pictures_dir / f"{Path(res.name).stem}_2d3d.png", title=res.name)
            drawn.append(res.name)

    records = localize_and_merge(loc, evset.queries, out, results_path, shard=shard, progress=progress,
                                 on_result=on_result, restart=restart, result_names=evset.result_names)
    if records is None:
        return None
    if not evset.gt:
        if pictures:                      # without ground truth: the map's cameras and the localized queries
            from deviloc_jax.viz import plot_map_and_queries

            located = {n: np.array(r["T"]) for n, r in records.items() if r["T"] is not None}
            plot_map_and_queries(smap.poses, located, smap.points3d, pictures_dir / "camera_positions.png",
                                 title=f"{len(located)}/{len(records)} queries localized ({method})")
            print(f"pictures in {pictures_dir}")
        print(f"no ground truth here: the poses are in {results_path} (for a benchmark: submit that file)")
        return None
    poses = {n: np.array(r["T"]) for n, r in records.items() if r["T"] is not None}
    errs, _ = evaluate(poses, evset.gt, [q.name for q in evset.queries])
    per_query = [{"name": n, "t_cm": errs[n][0] * 100, "R_deg": errs[n][1], "n_2d3d": r["n_2d3d"],
                  "n_inliers": r["n_inliers"], "seconds": r["seconds"], "timings": r["timings"],
                  "counts": r.get("counts", {}), "trust": r.get("trust", {}), "second": r.get("second", {}),
                  **({"failure": r.get("failure")} if r["T"] is None else {})}
                 for n, r in records.items()]
    report = build_report(dataset=evset.dataset, scene=evset.scene, method=method, matcher=matcher_name,
                          topk=loc.cfg.topk, per_query=per_query)
    report["uncertain"] = uncertain_names(records)
    report["stage_seconds"] = stage_seconds(records.values())
    files = [f for f in (diag / _diag_name(n) for n in records) if f.is_file()]   # failed queries may have none
    if files:
        arrays = [np.load(f) for f in files]
        report["lifting"] = lifting_report(*(np.concatenate([a[k] for a in arrays]) for k in ("kind", "conf", "err")))
    write_report(json_path or out / "metrics.json", report)
    if pictures:
        from deviloc_jax.viz import plot_camera_positions

        plot_camera_positions(evset.gt, poses, pictures_dir / "camera_positions.png",
                              title=f"{evset.dataset}/{evset.scene} {method} {matcher_name}")
    print(format_table([report]))
    print("seconds per query by stage: " + ", ".join(f"{k} {v:.2f}" for k, v in report["stage_seconds"].items()))
    if "lifting" in report:
        print(format_lifting(report["lifting"]))
    return report
