"""Localization metrics and reports: per-query errors summarised at THRESHOLDS, the metrics JSON of a
run, failure counts, stage timings, the lifting diagnostics and markdown tables.

Results files are `results`; the pose maths is `pose_errors`.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .atomic import atomic_write_text
from .pose_errors import pose_error

# (name, metres, degrees), in the order tables print them.
THRESHOLDS = (("5cm_1deg", 0.05, 1.0), ("10cm_2deg", 0.10, 2.0), ("5cm_5deg", 0.05, 5.0),
              ("0.25m_2deg", 0.25, 2.0), ("0.5m_5deg", 0.5, 5.0), ("5m_10deg", 5.0, 10.0))


def summarize(errors_t_m, errors_R_deg) -> dict:
    """Median errors (cm, deg) and recalls at THRESHOLDS; failures are np.inf."""
    t = np.asarray(errors_t_m, np.float64)
    R = np.asarray(errors_R_deg, np.float64)
    if len(t) == 0:
        raise ValueError("no queries to summarize")
    return {"median_t_cm": float(np.median(t) * 100), "median_R_deg": float(np.median(R)),
            "recall": {k: float(np.mean((t < tm) & (R < rd))) for k, tm, rd in THRESHOLDS}}


def evaluate(results: dict[str, np.ndarray], gt: dict[str, np.ndarray], queries: list[str] | None = None):
    """Per-query errors against ground truth; queries without a result are failures (inf).

    results, gt: name -> [4,4] world-to-camera. Returns (errors {name: (t_m, R_deg)}, summary).
    """
    names = list(gt) if queries is None else list(queries)
    missing_gt = [n for n in names if n not in gt]
    if missing_gt:
        raise KeyError(f"{len(missing_gt)} queries have no ground truth, e.g. {missing_gt[:3]}")
    errs = {n: pose_error(results[n], gt[n]) if n in results else (np.inf, np.inf) for n in names}
    return errs, summarize([e[0] for e in errs.values()], [e[1] for e in errs.values()])


# a number standing alone (not inside a name such as "2D-3D" or "ref3.jpg")
_NUMBER = r"(?<![\w.])\d+(?:\.\d+)?(?!\w)"


def failure_counts(reasons) -> dict[str, int]:
    """Failed queries by reason, most frequent first; reasons: one string per failed query (empty or
    None: "unknown"). Reasons alike but for their standalone numbers count together, under the
    message with each number that varies shown as its range: "PnP needs at least 4 finite 2D-3D
    matches, got 0 to 3"; names (files, "2D-3D") and constant numbers stay as they are."""
    import re

    groups: dict[tuple[str, ...], list[list[str]]] = {}
    for why in reasons:
        why = why or "unknown"
        groups.setdefault(tuple(re.split(_NUMBER, why)), []).append(re.findall(_NUMBER, why))
    counts = {}
    for text, numbers in groups.items():
        shown = [text[0]]
        for k, part in enumerate(text[1:]):
            values = sorted({row[k] for row in numbers}, key=float)
            shown += [values[0] if len(values) == 1 else f"{values[0]} to {values[-1]}", part]
        counts["".join(shown)] = len(numbers)
    return dict(sorted(counts.items(), key=lambda kv: -kv[1]))


def build_report(*, dataset: str, scene: str, method: str, matcher: str, topk: int,
                 per_query: list[dict]) -> dict:
    """The metrics JSON of a run (keys fixed by issue 5).

    per_query: dicts with name, t_cm, R_deg (inf when failed), n_2d3d, n_inliers, seconds and,
    for failed queries, failure (the reason).
    """
    t = [q["t_cm"] / 100 for q in per_query]
    R = [q["R_deg"] for q in per_query]
    s = summarize(t, R)
    failed = [q for q in per_query if not np.isfinite(q["t_cm"])]
    return {"dataset": dataset, "scene": scene, "method": method, "matcher": matcher, "topk": int(topk),
            "n_queries": len(per_query), "n_failed": len(failed),
            "failures": failure_counts(q.get("failure") for q in failed),
            "median_t_cm": s["median_t_cm"], "median_R_deg": s["median_R_deg"], "recall": s["recall"],
            "mean_2d3d_matches": float(np.mean([q["n_2d3d"] for q in per_query])),
            "mean_inliers": float(np.mean([q["n_inliers"] for q in per_query])),
            "seconds_per_query": float(np.mean([q["seconds"] for q in per_query])),
            "per_query": per_query}


def stage_seconds(records) -> dict[str, float]:
    """Mean seconds per query of each logged stage, and their total (records: query log records)."""
    records = list(records)
    stages: dict[str, float] = {}
    for r in records:
        for k, v in r["timings"].items():
            stages[k] = stages.get(k, 0.0) + v / len(records)
    return {**stages, "total": sum(stages.values())}


CONF_BINS = (0.0, 0.1, 0.3, 0.5, 0.7, 0.9, 1.0)


def rank_correlation(a, b) -> float | None:
    """Spearman's rank correlation of a [M] and b [M] (tied values share their mean rank;
    infinite values rank last). None when M < 2 or either is constant."""
    a, b = np.ravel(a), np.ravel(b)         # ranks do not depend on the dtype
    if len(a) != len(b):
        raise ValueError(f"rank_correlation: {len(a)} values against {len(b)}")

    def ranks(x):
        _, inv, counts = np.unique(x, return_inverse=True, return_counts=True)
        ends = np.cumsum(counts)
        return ((ends - counts + ends - 1) / 2)[inv]

    if len(a) < 2:
        return None
    ra, rb = ranks(a), ranks(b)
    ra, rb = ra - ra.mean(), rb - rb.mean()
    den = np.sqrt(np.sum(ra * ra) * np.sum(rb * rb))
    return float(np.sum(ra * rb) / den) if den > 0 else None


CONF_QUANTILES = 5


def lifting_report(kind, conf, err) -> dict:
    """How far each kind of lifted match lands from its query keypoint under the true pose.

    kind: [M] int (lifting.OBSERVED / TRIANGULATED / INFERRED); conf: [M]; err: [M] px.
    Returns {kind name: {n, median_px, within_2px, within_8px}, "inferred_by_conf": [{conf,
    n, median_px}, ...] over CONF_BINS, "inferred_by_quantile": the same over CONF_QUANTILES
    equal-count confidence bins (lowest first), "inferred_rank_corr": Spearman's correlation of
    PIN's confidence with its error}: does PIN's confidence rank its errors (then the medians
    fall from bin to bin and the correlation is negative)?
    """
    from .lifting import INFERRED, KIND_NAMES

    kind, conf, err = np.asarray(kind), np.asarray(conf), np.asarray(err, np.float64)   # medians in float64

    def stats(m):
        e = err[m]
        return {"n": int(m.sum()), "median_px": float(np.median(e)) if m.any() else None,
                "within_2px": float(np.mean(e < 2)) if m.any() else None,
                "within_8px": float(np.mean(e < 8)) if m.any() else None}

    out = {name: stats(kind == k) for k, name in KIND_NAMES.items()}
    inf = kind == INFERRED
    out["inferred_by_conf"] = [{"conf": f"{lo:.1f}-{hi:.1f}", **{k: v for k, v in
                                stats(inf & (conf >= lo) & ((conf < hi) | (hi == 1.0) & (conf <= hi))).items()
                                if k in ("n", "median_px")}}
                               for lo, hi in zip(CONF_BINS[:-1], CONF_BINS[1:])]
    order = np.argsort(conf[inf], kind="stable")
    c, e = conf[inf][order], err[inf][order]
    out["inferred_by_quantile"] = [
        {"conf": f"{cq[0]:.3f}-{cq[-1]:.3f}", "n": len(cq), "median_px": float(np.median(eq))}
        for cq, eq in zip(np.array_split(c, CONF_QUANTILES), np.array_split(e, CONF_QUANTILES)) if len(cq)]
    out["inferred_rank_corr"] = rank_correlation(c, e)
    return out


def format_lifting(rep: dict) -> str:
    """`lifting_report` as text: per kind, then PIN's confidence bins."""
    lines = ["lifted matches under the true pose (px from their query keypoint):"]
    for name in ("observed", "triangulated", "inferred"):
        r = rep[name]
        if r["n"]:
            lines.append(f"  {name:12s} {r['n']:7d}  median {r['median_px']:7.2f}  <2 px {100 * r['within_2px']:5.1f}%"
                         f"  <8 px {100 * r['within_8px']:5.1f}%")
    bins = [b for b in rep["inferred_by_conf"] if b["n"]]
    if bins:
        lines.append("  inferred by confidence: " + ", ".join(f"{b['conf']}: {b['median_px']:.1f} px (n {b['n']})"
                                                             for b in bins))
    if rep.get("inferred_by_quantile"):
        corr = rep["inferred_rank_corr"]
        lines.append(f"  inferred by confidence {CONF_QUANTILES}-quantile (lowest first): "
                     + ", ".join(f"{b['median_px']:.1f}" for b in rep["inferred_by_quantile"])
                     + f" px; rank correlation {'n/a' if corr is None else f'{corr:+.3f}'}")
    return "\n".join(lines)


def _json_safe(x):
    if isinstance(x, dict):
        return {k: _json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_safe(v) for v in x]
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None      # JSON numbers stay numbers, or null
    if isinstance(x, np.integer):
        return int(x)
    return x


def write_report(path, report: dict) -> None:
    """Writes the metrics JSON atomically (non-finite numbers, e.g. the errors of failed
    queries, are written as null)."""
    atomic_write_text(Path(path), json.dumps(_json_safe(report), indent=1) + "\n")


def format_table(reports: list[dict]) -> str:
    """A markdown table of reports (one row each)."""
    head = ("| dataset | scene | method | matcher | top-k | queries | failed | median t (cm) | median R (deg) | "
            + " | ".join(k for k, _, _ in THRESHOLDS) + " | 2D-3D | inliers | s/query |")
    sep = "|" + "---|" * (head.count("|") - 1)
    rows = [head, sep]
    for r in reports:
        rec = " | ".join(f"{100 * r['recall'][k]:.1f}" for k, _, _ in THRESHOLDS)
        rows.append(f"| {r['dataset']} | {r['scene']} | {r['method']} | {r['matcher']} | {r['topk']} | "
                    f"{r['n_queries']} | {r['n_failed']} | {r['median_t_cm']:.2f} | {r['median_R_deg']:.3f} | "
                    f"{rec} | {r['mean_2d3d_matches']:.0f} | {r['mean_inliers']:.0f} | {r['seconds_per_query']:.2f} |")
    return "\n".join(rows)
