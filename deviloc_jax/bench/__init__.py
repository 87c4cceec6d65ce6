"""`deviloc-jax bench`: medians of repeated jitted runs, achieved GFLOP/s, JSON records.

Each benchmark is `fn(runs) -> Record` in a module of this package; BENCHES
lists them by record name. The command runs the registry `register` is given: the CLI's
(`cli.benches()`) is the training app's records, then these (the library names no app module).
With --original PY the PyTorch originals of the chosen records (`bench.torch_original`, run by
that Python) are timed right before and right after the port's, and the table gives original / port (the mean of the two original medians): only ratios
within one run mean anything on a shared machine.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import time
from dataclasses import asdict, dataclass
from typing import Callable
from deviloc_jax.cli_types import positive_int

import numpy as np

# record name -> "module:function"
BENCHES: dict[str, str] = {
    "topicfm_640x480": "deviloc_jax.bench.topicfm:topicfm_640x480",
    "topicfm_864x640": "deviloc_jax.bench.topicfm:topicfm_864x640",
    "pin_2048x1000": "deviloc_jax.bench.core:pin_2048x1000",
    "pin_4096x2000": "deviloc_jax.bench.core:pin_4096x2000",
    # the same with XLA's attention: what the fused kernel gains on this CPU
    "pin_2048x1000_xla": "deviloc_jax.bench.core:pin_2048x1000_xla",
    "pin_4096x2000_xla": "deviloc_jax.bench.core:pin_4096x2000_xla",
    "cpa_3x2048": "deviloc_jax.bench.core:cpa_3x2048",
    "cpa_10x2048": "deviloc_jax.bench.core:cpa_10x2048",
    "xfeat_star_768x512": "deviloc_jax.bench.xfeat:xfeat_star_768x512",
    "xfeat_star_1024x683": "deviloc_jax.bench.xfeat:xfeat_star_1024x683",
    "lighterglue_2048": "deviloc_jax.bench.lighterglue:lighterglue_2048",
    "lighterglue_4096": "deviloc_jax.bench.lighterglue:lighterglue_4096",
    # the original in the same process (torch, kornia and the wheel: bench/lighterglue.py)
    "lighterglue_2048_torch": "deviloc_jax.bench.lighterglue:lighterglue_2048_torch",
    "lighterglue_4096_torch": "deviloc_jax.bench.lighterglue:lighterglue_4096_torch",
    "pnp_2000": "deviloc_jax.bench.localize:pnp_2000",
    "lift_observed_5x8192": "deviloc_jax.bench.localize:lift_observed_5x8192",
    "infer_2d3d_5x2048x1024": "deviloc_jax.bench.localize:infer_2d3d_5x2048x1024",
}


@dataclass
class Record:
    name: str
    median_ms: float
    min_ms: float
    max_ms: float
    runs: int
    gflops: float | None  # achieved GFLOP/s (XLA cost analysis FLOPs / median time)
    device: str
    note: str = ""
    stages: dict[str, float] | None = None   # median ms per stage, for the records that time stages


def pin_inputs(nk: int, no: int, dim_feat: int, seed: int = 0) -> tuple:
    """Seeded inputs of one PIN view in PIN's argument order (numpy float32; the PyTorch side
    of `gpu-check` takes the same): obs_pts3d [no, 3], obs_feats [no, C], obs_valid [no],
    kpts2d [nk, 2], kpts_feats [nk, C], kpts_valid [nk], K [3, 3], T [4, 4]."""
    rng = np.random.default_rng(seed)
    K = np.array([[520.0, 0, 320], [0, 520, 240], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    T[:3, 3] = (0.1, -0.2, 0.3)
    cam = rng.uniform([-2, -2, 2], [2, 2, 8], (no, 3))
    return ((cam - T[:3, 3]).astype(np.float32), rng.normal(size=(no, dim_feat)).astype(np.float32),
            np.ones(no, bool), rng.uniform(0, 640, (nk, 2)).astype(np.float32),
            rng.normal(size=(nk, dim_feat)).astype(np.float32), np.ones(nk, bool), K, T)


def train_batch(B: int, V: int, N: int, No: int, C: int, seed: int = 0) -> dict:
    """Seeded numpy training batch (the train step's keys; the PyTorch side of `gpu-check` takes
    the same): B queries x V views, N matches, No observed points, C feature width; features
    and the query depth (constant 8, 480x640) in float16 as the feature cache stores them."""
    rng = np.random.default_rng(seed)
    K = np.array([[520.0, 0, 319.5], [0, 520, 239.5], [0, 0, 1]], np.float32)
    T = np.eye(4, dtype=np.float32)
    f = np.float32
    return {"kq": rng.uniform(0, 479, (B, V, N, 2)).astype(f), "kr": rng.uniform(0, 479, (B, V, N, 2)).astype(f),
            "kr_feats": rng.normal(size=(B, V, N, C)).astype(np.float16), "valid": np.ones((B, V, N), bool),
            "obs_pts2d": rng.uniform(0, 479, (B, V, No, 2)).astype(f),
            "obs_pts3d": rng.uniform([-3, -3, 4], [3, 3, 12], (B, V, No, 3)).astype(f),
            "obs_feats": rng.normal(size=(B, V, No, C)).astype(np.float16), "obs_valid": np.ones((B, V, No), bool),
            "K": np.broadcast_to(K, (B, V, 3, 3)).copy(), "T": np.broadcast_to(T, (B, V, 4, 4)).copy(),
            "q_K": np.broadcast_to(K, (B, 3, 3)).copy(), "q_T": np.broadcast_to(T, (B, 4, 4)).copy(),
            "q_depth": np.full((B, 480, 640), 8.0, np.float16)}


def _block(x):
    import jax

    return jax.block_until_ready(x)


def flops_of(jitted, *args, **kwargs) -> float | None:
    """FLOPs of one call from XLA's cost analysis (None if unavailable)."""
    try:
        cost = jitted.lower(*args, **kwargs).compile().cost_analysis()
        if isinstance(cost, (list, tuple)):
            cost = cost[0]
        return float(cost["flops"]) if cost and "flops" in cost else None
    except Exception:
        return None


def time_call(name: str, fn: Callable[[], object], runs: int = 10, warmup: int = 2,
              flops: float | None = None, note: str = "") -> Record:
    """Times `fn()` (blocking on its result) `runs` times after `warmup` calls."""
    import jax

    for _ in range(warmup):
        _block(fn())
    times = []
    for _ in range(runs):
        t0 = time.perf_counter()
        _block(fn())
        times.append((time.perf_counter() - t0) * 1e3)
    med = float(np.median(times))
    return Record(name, med, float(min(times)), float(max(times)), runs,
                  None if flops is None else flops / (med * 1e-3) / 1e9,
                  f"{jax.default_backend()}:{jax.devices()[0].device_kind}", note)


def sgemm_peak(runs: int = 10, n: int = 2048) -> Record:
    """Measured float32 matmul throughput on this device: the FLOP ceiling to compare with."""
    import jax
    import jax.numpy as jnp

    a = jax.random.normal(jax.random.PRNGKey(0), (n, n), jnp.float32)
    f = jax.jit(lambda x: x @ x)
    return time_call("sgemm_peak", lambda: f(a), runs=runs, flops=2.0 * n ** 3, note=f"{n}x{n} fp32 matmul")


def register(sub: argparse._SubParsersAction, benches: dict[str, str]) -> None:
    """The `bench` command over `benches` (record name -> "module:function")."""
    p = sub.add_parser("bench", help="benchmark jitted components (medians, GFLOP/s, JSON)",
                       description="Run benchmarks (median of repeated runs after warm-up) and "
                                   "print a table; --json writes the records.")
    p.add_argument("--only", default=None, help="comma-separated record names; known: " + ", ".join(benches))
    p.add_argument("--runs", type=positive_int, default=10, help="timed runs per benchmark (default 10)")
    p.add_argument("--json", default=None, help="write the records as a JSON list to this file")
    p.add_argument("--original", metavar="PY", default=None,
                   help="also time the PyTorch originals of these records in this Python (with torch), right "
                        "before and right after the port's, and print original / port")
    p.add_argument("--upstream", default=os.environ.get("DEVILOC_UPSTREAM"),
                   help="with --original: a TruongKhang/DeViLoc checkout, for PIN (default $DEVILOC_UPSTREAM)")
    p.add_argument("--topicfm", default=os.environ.get("DEVILOC_TOPICFM"),
                   help="with --original: a TruongKhang/TopicFM checkout, for TopicFM (default $DEVILOC_TOPICFM)")
    p.set_defaults(func=run, benches=benches)


def run(args) -> int:
    benches = args.benches
    names = args.only.split(",") if args.only else list(benches)
    unknown = [n for n in names if n not in benches and n != "sgemm_peak"]
    if unknown:
        raise SystemExit(f"unknown benchmark(s) {unknown}; known: {', '.join(benches)}")
    originals = []

    def original():
        from deviloc_jax.bench.original import original_records

        res = original_records(args.original, args.upstream, args.runs, names, args.topicfm)
        originals.append(res)
        for why in res["skipped"].values():
            print(f"original not timed: {why}", flush=True)

    if args.original:
        original()
    records = [sgemm_peak(args.runs)]
    print(f"{'name':24s} {'median ms':>10s} {'min':>9s} {'max':>9s} {'GFLOP/s':>8s}")
    print(_fmt(records[0]))
    for n in names:
        if n == "sgemm_peak":
            continue
        module, fn = benches[n].split(":")
        rec = getattr(importlib.import_module(module), fn)(args.runs)
        records.append(rec)
        print(_fmt(rec), flush=True)
    out = [asdict(r) | {"side": "port"} for r in records]
    if args.original:
        original()
        out += [r | {"run": i} for i, res in enumerate(originals) for r in res["records"]]
        print(f"\n{'name':24s} {'original ms':>24s} {'port ms':>9s} {'ratio':>6s}   (original: {originals[0]['device']})")
        for r in records:
            orig = [o["median_ms"] for res in originals for o in res["records"]
                    if o["name"] == r.name and o.get("precision", "fp32") == "fp32"]
            if len(orig) == 2:
                print(f"{r.name:24s} {orig[0]:11.1f} / {orig[1]:10.1f} {r.median_ms:9.1f} "
                      f"{(orig[0] + orig[1]) / 2 / r.median_ms:5.2f}x")
                print(_fmt_stages(r, [o for res in originals for o in res["records"] if o["name"] == r.name]), end="")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)
    return 0


def _fmt(r: Record) -> str:
    g = f"{r.gflops:8.1f}" if r.gflops is not None else f"{'-':>8s}"
    stages = "" if not r.stages else " [" + ", ".join(f"{k} {v:.1f}" for k, v in r.stages.items()) + "]"
    return f"{r.name:24s} {r.median_ms:10.2f} {r.min_ms:9.2f} {r.max_ms:9.2f} {g}  {r.note}{stages}"


def _fmt_stages(r: Record, originals: list[dict]) -> str:
    """Lines `  stage  original ms (both runs)  port ms  ratio` for the stages both sides timed."""
    lines = []
    for k, v in (r.stages or {}).items():
        orig = [o["stages"][k] for o in originals if k in (o.get("stages") or {})]
        if len(orig) == 2 and v > 0:
            lines.append(f"  {k:22s} {orig[0]:11.1f} / {orig[1]:10.1f} {v:9.1f} {(orig[0] + orig[1]) / 2 / v:5.2f}x\n")
    return "".join(lines)
