"""Runs a localization evaluation: matcher + PIN weights + dataset preset -> results file,
metrics JSON, table, pictures.

    evset = load_dataset("strecha", scene_dir)
    report = run_evaluation(evset, method="baseline", matcher="xfeat", out_dir=...)
"""
from __future__ import annotations

import dataclasses
import os
from pathlib import Path

from deviloc_jax.localize import LocalizeConfig, Localizer, merge_shards, poses_of, run_queries
import numpy as np

from deviloc_jax.io import atomic_savez
from deviloc_jax.metrics import (build_report, evaluate, format_lifting, format_table, lifting_report,
                                 reprojection_errors, write_report, write_results)
from deviloc_jax.pnp import PnPOptions

from .presets import Preset

DATASETS = ("strecha", "7scenes", "cambridge", "aachen", "robotcar", "cmu")


def load_dataset(dataset: str, scene: str | os.PathLike, preset: Preset, cache_dir=None, **kw):
    """EvalSet of `dataset` at `scene` (a scene folder or the dataset root, per loader)."""
    if dataset == "strecha":
        from deviloc_jax.datasets.strecha import load_eval

        return load_eval(scene, topk=preset.topk, cache_dir=cache_dir)
    if dataset == "7scenes":
        from deviloc_jax.datasets.sevenscenes import load_eval

        return load_eval(scene, cache_dir=cache_dir, **kw)
    if dataset == "cambridge":
        from deviloc_jax.datasets.cambridge import load_eval

        return load_eval(scene, **kw)
    if dataset == "aachen":
        from deviloc_jax.datasets.aachen import load_eval

        return load_eval(scene, **kw)
    if dataset == "robotcar":
        from deviloc_jax.datasets.robotcar import load_eval

        return load_eval(scene, **kw)
    if dataset == "cmu":
        from deviloc_jax.datasets.cmu import load_eval

        return load_eval(scene, **kw)
    raise KeyError(f"unknown dataset {dataset!r}; known: {DATASETS}")


def make_matcher(name: str, preset: Preset, weights: str | None = None):
    """The matcher `name` ("xfeat" | "topicfm") at the preset's image size and match count.

    weights: TopicFM checkpoint (DeViLoc or TopicFM .ckpt; required for topicfm); XFeat
    fetches its own weights (see deviloc_jax.models.xfeat.load_xfeat_params)."""
    if name == "xfeat":
        from deviloc_jax.models.xfeat import PRESETS, XFeatStarMatcher

        cfg = PRESETS["xfeat_star"]
        cfg = dataclasses.replace(cfg, n_matches=preset.n_matches, max_side=preset.image_size or cfg.max_side,
                                  top_k=preset.n_features or cfg.top_k)
        return XFeatStarMatcher(config=cfg)
    if name == "topicfm":
        from deviloc_jax.checkpoint import load_torch_checkpoint
        from deviloc_jax.models.topicfm import TopicFMConfig, TopicFMMatcher

        if weights is None:
            raise ValueError("--matcher topicfm needs --matcher-weights (topicfm_fast.ckpt or the DeViLoc .ckpt)")
        cfg = dataclasses.replace(TopicFMConfig.fast(), n_matches=preset.n_matches, image_size=preset.image_size)
        return TopicFMMatcher.from_checkpoint(load_torch_checkpoint(weights), cfg)
    raise ValueError(f"unknown matcher {name!r}; known: xfeat, topicfm")


def load_pin(weights: str | os.PathLike | None, matcher: str):
    """(params, PINConfig) from a converted-params folder (`deviloc-jax convert`'s pin/ or
    `weights.export_pin`), a torch checkpoint (.ckpt), or, when weights is None, the PIN
    shipped for `matcher` (deviloc_jax/weights)."""
    from deviloc_jax.weights import load_pin as load_pin_folder

    path = Path(weights) if weights is not None else None
    if path is not None and path.is_file():
        from deviloc_jax.checkpoint import load_torch_checkpoint
        from deviloc_jax.models.pin import PINConfig, params_from_checkpoint

        params, config = params_from_checkpoint(load_torch_checkpoint(path))
        return params, PINConfig.from_dict(config)
    if path is not None and not path.is_dir():
        raise FileNotFoundError(f"PIN weights not found: {path}")
    return load_pin_folder(matcher, path)


def localize_config(method: str, preset: Preset, covis_clustering: bool = False) -> LocalizeConfig:
    return LocalizeConfig(method=method, topk=preset.topk, qt_size=preset.qt_size, conf_thr=preset.conf_thr,
                          max_obs=preset.max_obs, min_obs=preset.min_obs, covis_clustering=covis_clustering,
                          pnp=PnPOptions(max_error=preset.ransac))


def _diag_name(query: str) -> str:
    return query.replace("/", "__") + ".npz"


def run_evaluation(evset, *, method: str, matcher, matcher_name: str, preset: Preset, out_dir,
                   pin=None, shard=(1, 1), cache_dir=None, covis_clustering: bool = False,
                   json_path=None, pictures: int = 0, progress: bool = True, restart: bool = False) -> dict | None:
    """Localizes this shard's queries; when every shard is done, merges them into
    out_dir/results.txt (+ metrics JSON and a table when ground truth exists).

    pin: (params, PINConfig) for the methods with PIN. pictures: draw the first n queries'
    2D-3D matches and, with ground truth, the camera-position plot. restart: start over in
    an out_dir that holds a run with other settings (see `localize.run_queries`).
    Returns the metrics report (None while other shards are unfinished).
    """
    out = Path(out_dir)
    cfg = localize_config(method, preset, covis_clustering)
    params, pin_cfg = pin if pin is not None else (None, None)
    loc = Localizer(evset.smap, matcher, cfg, params, pin_cfg, cache_dir=cache_dir)
    drawn = []
    diag = out / "lifting"

    def on_result(res):
        if res.lifted is not None and res.name in evset.gt:       # lifting errors under the true pose
            q = next(q for q in evset.queries if q.name == res.name)
            m = res.lifted
            atomic_savez(diag / _diag_name(res.name), kind=m.kind, conf=m.conf,
                         err=reprojection_errors(m.kq, m.pts3d, q.camera, evset.gt[res.name]))
        if len(drawn) < pictures and res.pts2d is not None:
            from deviloc_jax.io import read_rgb
            from deviloc_jax.viz import plot_query_matches

            q = next(q for q in evset.queries if q.name == res.name)
            plot_query_matches(read_rgb(q.image_path), res.pts2d, res.conf, res.inliers,
                               out / "pictures" / f"{Path(res.name).stem}_2d3d.png", title=res.name)
            drawn.append(res.name)

    run_queries(loc, evset.queries, out, shard=shard, progress=progress, on_result=on_result, restart=restart)
    try:
        records = merge_shards(out, evset.queries)
    except RuntimeError as e:
        print(f"shard {shard[0]}/{shard[1]} done; not merging yet: {e}")
        return None
    poses = poses_of(records)
    names = evset.result_names
    write_results(out / "results.txt", {names.get(n, n): T for n, T in poses.items()})
    if not evset.gt:
        print(f"{len(poses)}/{len(records)} queries localized; results in {out / 'results.txt'} "
              "(no ground truth here: submit them to the benchmark)")
        return None
    errs, _ = evaluate(poses, evset.gt, [q.name for q in evset.queries])
    per_query = [{"name": n, "t_cm": errs[n][0] * 100, "R_deg": errs[n][1], "n_2d3d": r["n_2d3d"],
                  "n_inliers": r["n_inliers"], "seconds": r["seconds"]}
                 for n, r in records.items()]
    report = build_report(dataset=evset.dataset, scene=evset.scene, method=method, matcher=matcher_name,
                          topk=preset.topk, per_query=per_query)
    files = [diag / _diag_name(n) for n in records]
    if all(f.is_file() for f in files):
        arrays = [np.load(f) for f in files]
        report["lifting"] = lifting_report(*(np.concatenate([a[k] for a in arrays]) for k in ("kind", "conf", "err")))
    write_report(json_path or out / "metrics.json", report)
    if pictures:
        from deviloc_jax.viz import plot_camera_positions

        plot_camera_positions(evset.gt, poses, out / "pictures" / "camera_positions.png",
                              title=f"{evset.dataset}/{evset.scene} {method} {matcher_name}")
    print(format_table([report]))
    if "lifting" in report:
        print(format_lifting(report["lifting"]))
    return report


def stage_breakdown(records: dict[str, dict]) -> dict[str, float]:
    """Mean seconds per query of each logged stage (records: `merge_shards` output)."""
    stages: dict[str, float] = {}
    for r in records.values():
        for k, v in r["timings"].items():
            stages[k] = stages.get(k, 0.0) + v
    return {k: v / len(records) for k, v in stages.items()}
