"""Runs of many queries: the settings a run's results depend on (`run_settings`, recorded in
out_dir/run.json), one JSONL log per shard that makes a run resumable (`run_queries`), shards
(`--shard K/N`: `shard_queries`, `merge_shards`), and the merged results file with its summary
(`localize_and_merge`, `summary_line`).

    records = localize_and_merge(localizer, queries, out_dir, out_dir / "results.txt", shard=(1, 2))
"""
from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from pathlib import Path
from typing import Callable

import numpy as np

from .atomic import atomic_write_text
from .errors import DevilocError
from .localize import Localizer, QueryResult
from .query import Query
from .trust import centre_sigma_text


def shard_queries(queries: list[Query], k: int, n: int) -> list[Query]:
    """Every n-th query starting at k-1 (round-robin, so shards get similar work)."""
    return queries[k - 1::n]


def _read_log(path: Path) -> dict[str, dict]:
    """name -> record of the JSONL log at `path` ({} when there is none)."""
    done = {}
    if path.exists():
        for line in path.read_text().splitlines():
            if line.strip():
                try:
                    rec = json.loads(line)
                except json.JSONDecodeError:
                    continue  # a line cut by an interrupted run: redo that query
                done[rec["name"]] = rec
    return done


class RunMismatch(DevilocError):
    """A run folder holds results made with other settings or inputs."""


def _json_digest(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()[:20]


def run_settings(localizer: Localizer, queries: list[Query]) -> dict:
    """Everything a run's results depend on: the localization config, matcher (config and
    weights), PIN weights, the map, the queries (names, image contents, cameras,
    references) and the match cache folder. `run_queries` resumes only under equal settings."""

    smap = localizer.smap
    pin = None
    if localizer.pin_params is not None:
        from .matching import params_digest

        pin = {"config": repr(localizer.pin_cfg), "weights": params_digest(localizer.pin_params)}
    return {
        "localize": json.loads(json.dumps(dataclasses.asdict(localizer.cfg), default=str)),
        "matcher": {"name": localizer.matcher.name, "config": repr(localizer.matcher.config),
                    "weights": localizer.matcher.weights_digest},
        "pin": pin,
        "map": _json_digest([smap.names, [smap.cameras[n].to_line(n) for n in smap.names],
                             [np.round(smap.poses[n], 12).tolist() for n in smap.names],
                             hashlib.sha256(np.ascontiguousarray(smap.points3d).tobytes()).hexdigest(),
                             [hashlib.sha256(np.ascontiguousarray(smap.obs_ids[n]).tobytes()).hexdigest()
                              for n in smap.names]]),
        "queries": _json_digest([(q.name, localizer.digest(q.image_path), q.camera.to_line(q.name), q.refs)
                                 for q in queries]),
        "match_cache": str(localizer.cache_dir),
        "second_pass": None if localizer.second is None else localizer.second.key,
    }


def _check_run_folder(out: Path, settings: dict, restart: bool) -> None:
    """Records `settings` in out/run.json, or checks them against the recorded ones: a folder
    made with other settings is refused (RunMismatch naming what changed) or, with restart,
    emptied of its logs first."""
    run_file = out / "run.json"
    logs = sorted(out.glob("log_*-of-*.jsonl"))
    saved = json.loads(run_file.read_text()) if run_file.is_file() else None
    if (saved is not None and saved != settings) or (saved is None and logs):
        if not restart:
            what = (sorted(k for k in set(saved) | set(settings) if saved.get(k) != settings.get(k))
                    if saved is not None else ["no record of the settings (made by an older version)"])
            raise RunMismatch(f"{out} holds results made with other settings ({', '.join(what)}); pass --overwrite "
                              "to start over there, or choose another --out-dir")
        for p in logs:
            p.unlink()
    atomic_write_text(run_file, json.dumps(settings, indent=1, sort_keys=True))


def run_queries(localizer: Localizer, queries: list[Query], out_dir: str | os.PathLike,
                shard: tuple[int, int] = (1, 1), progress: bool = True,
                on_result: Callable[[QueryResult], None] | None = None, restart: bool = False) -> dict[str, dict]:
    """Localizes this shard's queries, appending one JSON line per query to
    out_dir/log_K-of-N.jsonl; queries already logged are skipped (resume).

    The run's settings (`run_settings`) are recorded in out_dir/run.json; a folder holding a
    run with other settings raises RunMismatch, unless restart (then its logs are deleted).
    on_result: called with each new QueryResult (e.g. to draw pictures).
    Returns name -> log record for all of this shard's queries.
    """
    from tqdm import tqdm

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    _check_run_folder(out, run_settings(localizer, queries), restart)
    log_path = out / f"log_{shard[0]}-of-{shard[1]}.jsonl"
    done = _read_log(log_path)
    mine = shard_queries(queries, *shard)
    todo = [q for q in mine if q.name not in done]
    with open(log_path, "a") as log:
        for q in tqdm(todo, desc=f"localize {shard[0]}/{shard[1]}", disable=not progress, unit="query"):
            res = localizer.localize(q)
            rec = res.log_record()
            log.write(json.dumps(rec) + "\n")
            log.flush()
            done[q.name] = rec
            if progress:
                tqdm.write(res.progress_line())
            elif res.failure:
                tqdm.write(f"{q.name}: failed: {res.failure}")
            for w in res.warnings:
                tqdm.write(f"{q.name}: warning: {w}")
            if on_result is not None:
                try:
                    on_result(res)
                except Exception as e:     # pictures and diagnostics never end a run either
                    tqdm.write(f"{q.name}: its pictures / diagnostics failed: {type(e).__name__}: {e}")
    return {q.name: done[q.name] for q in mine}


class ShardsUnfinished(RuntimeError):
    """Some queries have no record yet: a shard has not run or not finished."""


def merge_shards(out_dir: str | os.PathLike, queries: list[Query] | None = None) -> dict[str, dict]:
    """All shard logs in out_dir -> name -> record, in query order (queries given) or by name.

    Raises ShardsUnfinished if `queries` is given and some have no record.
    """
    recs: dict[str, dict] = {}
    logs = sorted(Path(out_dir).glob("log_*-of-*.jsonl"))
    if not logs:
        raise FileNotFoundError(f"no shard logs (log_K-of-N.jsonl) in {out_dir}")
    for p in logs:
        recs.update(_read_log(p))
    if queries is None:
        return dict(sorted(recs.items()))
    missing = [q.name for q in queries if q.name not in recs]
    if missing:
        raise ShardsUnfinished(f"{len(missing)} queries have no result in {out_dir} (unfinished shards?), "
                               f"e.g. {missing[:3]}")
    return {q.name: recs[q.name] for q in queries}


def poses_of(records: dict[str, dict]) -> dict[str, np.ndarray]:
    """Localized poses (failed queries left out) from log records."""
    return {n: np.array(r["T"]) for n, r in records.items() if r["T"] is not None}


def localize_and_merge(localizer: Localizer, queries: list[Query], log_dir, results_path, *,
                       shard: tuple[int, int] = (1, 1), progress: bool = True,
                       on_result: Callable[[QueryResult], None] | None = None, restart: bool = False,
                       result_names: dict[str, str] | None = None) -> dict[str, dict] | None:
    """`run_queries` for this shard into log_dir; once every shard is done, the merged poses go to
    results_path (`results.write_results`; result_names renames queries for benchmarks).

    Returns name -> log record of every query, or None while other shards are unfinished.
    """
    from .metrics import failure_counts
    from .results import write_results

    run_queries(localizer, queries, log_dir, shard=shard, progress=progress, on_result=on_result, restart=restart)
    try:
        records = merge_shards(log_dir, queries)
    except ShardsUnfinished as e:
        print(f"shard {shard[0]}/{shard[1]} done; the results file is written once every shard is ({e})")
        return None
    poses = poses_of(records)
    names = result_names or {}
    write_results(results_path, {names.get(n, n): T for n, T in poses.items()})
    print(summary_line(records) + f" -> {results_path}")
    failures = failure_counts(r.get("failure") for r in records.values() if r["T"] is None)
    if failures:
        print(f"{sum(failures.values())} failed: " + "; ".join(f"{n} x {why}" for why, n in failures.items()))
    return records


def uncertain_names(records: dict[str, dict]) -> list[str]:
    """The localized queries whose pose fails the reliability rule (`trust`), in record order."""
    return [n for n, r in records.items() if r["T"] is not None and (r.get("trust") or {}).get("uncertain")]


def summary_line(records: dict[str, dict], show: int = 3) -> str:
    """"9/10 queries localized, 1 uncertain: q.jpg (37 inliers, centre sigma 3.1)" from log records; the
    uncertain ones are not counted as localized."""
    unc = uncertain_names(records)
    good = sum(r["T"] is not None for r in records.values()) - len(unc)
    line = f"{good}/{len(records)} queries localized"
    if unc:
        def one(n):
            return f"{n} ({records[n]['trust']['n_inliers']} inliers, centre sigma {centre_sigma_text(records[n]['trust'])})"
        line += f", {len(unc)} uncertain: " + ", ".join(one(n) for n in unc[:show]) + (", ..." if len(unc) > show else "")
    return line
