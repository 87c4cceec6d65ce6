"""`deviloc-jax gpu-check`: one command that times the port and the PyTorch original on the same
accelerator and writes one JSON; on a machine without one it runs on the CPU (the dry run the
tests make).

    deviloc-jax gpu-check --out gpu_check.json [--upstream DEVILOC_DIR] [--torch-python PY]

Port side (this process): the bench records of GPU_RECORDS at fp32 (matmul precision
"highest") and, for REDUCED, at TF32 ("tensorfloat32"); train_step_bf16 and TopicFM's bfloat16
backbone (`bench.topicfm.bf16_drift`) are the bf16 figures. Accuracy of the reduced precisions:
PIN 2048x1000 at TF32 and bf16 against fp32 (`pin_precision_errors`), and TopicFM's bf16 match
drift; a precision "keeps accuracy" for PIN when its points stay within KEEP_REL of fp32
relative to their scale and its confidences within KEEP_CONF.

Original side: `bench.torch_original` in `--torch-python` (default: this interpreter), so a
separate PyTorch environment works too; without torch it is listed as skipped.

Output JSON: {"device", "jax", "records": [port records + original records, each with
"side" and "precision"], "accuracy": {...}, "skipped": {record: reason}, "seconds"}.
Sized for under 8 minutes on one H100-class GPU with --runs 10 (compilation included).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from dataclasses import asdict
from pathlib import Path

from deviloc_jax.bench.original import original_records
from deviloc_jax.cli_types import positive_int
from deviloc_jax.atomic import atomic_write_text

GPU_RECORDS = ("pin_2048x1000", "pin_4096x2000", "cpa_3x2048", "cpa_10x2048", "topicfm_640x480",
               "xfeat_star_1024x683", "infer_2d3d_5x2048x1024", "train_step_f32", "train_step_bf16")
REDUCED = ("pin_2048x1000", "pin_4096x2000", "topicfm_640x480", "xfeat_star_1024x683", "infer_2d3d_5x2048x1024")
PRECISIONS = {"fp32": "highest", "tf32": "tensorfloat32"}
KEEP_REL = 1e-3    # PIN points: 1 mm at 1 m, far below a pixel at the lifting's depths
KEEP_CONF = 1e-3


def pin_precision_errors(nk: int = 2048, no: int = 1000) -> dict:
    """PIN (TopicFM config, random init) at TF32 and bf16 matmul precision against fp32.

    Returns {precision: {"pts_rel": max |d kpts3d| / max |kpts3d|, "conf_abs": max |d conf|,
    "keeps_accuracy": bool}}.
    """
    import jax
    import numpy as np

    from deviloc_jax.bench import pin_inputs
    from deviloc_jax.models.pin import PIN, CONFIGS, init_params

    cfg = CONFIGS["topicfm"]
    params = init_params(cfg)
    args = pin_inputs(nk, no, cfg.dim_feat)
    out = {}
    for tag, prec in (("fp32", "highest"), ("tf32", "tensorfloat32"), ("bf16", "bfloat16")):
        with jax.default_matmul_precision(prec):
            fn = jax.jit(lambda p, *a: PIN(cfg, attention_impl="xla").apply({"params": p}, *a))
            out[tag] = [np.asarray(x) for x in fn(params, *args)]
    ref_pts, ref_conf = out.pop("fp32")
    res = {}
    for tag, (pts, conf) in out.items():
        rel = float(np.abs(pts - ref_pts).max() / np.abs(ref_pts).max())
        cab = float(np.abs(conf - ref_conf).max())
        res[tag] = {"pts_rel": rel, "conf_abs": cab, "keeps_accuracy": rel <= KEEP_REL and cab <= KEEP_CONF}
    return res


def port_records(names, runs: int, benches: dict[str, str]) -> list[dict]:
    """The bench records `names` (resolved in `benches`, record name -> "module:function") at fp32
    and (those in REDUCED) TF32, as dicts with "precision"."""
    import importlib

    import jax

    out = []
    for name in names:
        module, fn = benches[name].split(":")
        for tag, prec in PRECISIONS.items():
            if tag != "fp32" and name not in REDUCED:
                continue
            with jax.default_matmul_precision(prec):
                rec = getattr(importlib.import_module(module), fn)(runs)
            out.append(asdict(rec) | {"precision": "bf16" if name.endswith("bf16") else tag, "side": "port"})
            print(f"port {name:26s} {out[-1]['precision']:5s} {rec.median_ms:10.2f} ms", flush=True)
    return out


def run(args) -> int:
    import jax

    names = args.only.split(",") if args.only else list(GPU_RECORDS)
    unknown = [n for n in names if n not in GPU_RECORDS]
    if unknown:
        raise SystemExit(f"unknown gpu-check record(s) {unknown}; known: {', '.join(GPU_RECORDS)}")
    t0 = time.perf_counter()
    from deviloc_jax.bench import sgemm_peak

    device = f"{jax.default_backend()}:{jax.devices()[0].device_kind}"
    print(f"gpu-check on {device}", flush=True)
    records = [asdict(sgemm_peak(args.runs)) | {"precision": "fp32", "side": "port"}]
    records += port_records(names, args.runs, args.benches)
    accuracy = {"pin_2048x1000": pin_precision_errors()} if any(n.startswith("pin_") for n in names) else {}
    if "topicfm_640x480" in names:
        from deviloc_jax.bench.topicfm import bf16_drift

        accuracy["topicfm_640x480_bf16"] = bf16_drift(runs=min(args.runs, 3))
    orig = original_records(args.torch_python, args.upstream, args.runs, names)
    records += orig["records"]
    for r in orig["records"]:
        print(f"orig {r['name']:26s} {r['precision']:5s} {r['median_ms']:10.2f} ms", flush=True)
    result = {"device": device, "jax": jax.__version__, "original_device": orig["device"], "records": records,
              "accuracy": accuracy, "skipped": orig["skipped"], "seconds": time.perf_counter() - t0}
    out = Path(args.out)
    atomic_write_text(out, json.dumps(result, indent=1))      # makes the parent folders
    print(f"wrote {out} ({result['seconds']:.0f} s); skipped: {sorted(orig['skipped'])}")
    return 0


def register(sub: argparse._SubParsersAction, benches: dict[str, str]) -> None:
    """The `gpu-check` command, its records resolved in `benches` (the CLI's `cli.benches()`)."""
    p = sub.add_parser("gpu-check", help="time the port and the PyTorch original on this accelerator (one JSON)",
                       description="Times PIN, CPA, TopicFM, XFeat*, the lifting of 5 views and a train step "
                                   "at fp32 and TF32/bf16, and the PyTorch originals on the same device; "
                                   "writes one JSON. Runs on the CPU when there is no accelerator.")
    p.add_argument("--out", default="gpu_check.json", help="output JSON (default gpu_check.json)")
    p.add_argument("--upstream", default=os.environ.get("DEVILOC_UPSTREAM"),
                   help="a TruongKhang/DeViLoc checkout for the original PIN and loss (default $DEVILOC_UPSTREAM)")
    p.add_argument("--torch-python", default=sys.executable,
                   help="the Python with torch that runs the originals (default: this one)")
    p.add_argument("--only", default=None, help="comma-separated records; known: " + ", ".join(GPU_RECORDS))
    p.add_argument("--runs", type=positive_int, default=10, help="timed runs per record (default 10)")
    p.set_defaults(func=run, benches=benches)
