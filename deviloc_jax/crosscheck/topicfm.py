"""Cross-checks of the TopicFM port against the PyTorch golden outputs.

topicfm_pair.npz: whole forward on a real pair (backbone, TopicFormer, dual-softmax,
coarse and fine matches, static top-k MatchSet, sampled fine features).
topicfm_matching.npz: coarse + fine stages on given features.
deviloc_forward.npz: the whole DeViLoc forward (TopicFM + observed assignment + PIN + CPA).

Tolerances, and why. A fixture holds the float32 original only, so the port may differ from it
by its own error against float64 plus the fixture's: up to 5x the float32 original's largest
error against float64, measured with `crosscheck --live ... --seeds 20 --topicfm DIR` (20
seeded pairs and weight perturbations plus the inputs of topicfm_pair.npz and
tests/data/topicfm_border.npz; docs/crosscheck.md), in absolute units:
- backbone maps and sampled fine features: the original's error reached 2.3e-5 -> 1.2e-4;
- TopicFormer outputs: 1.6e-5 -> 8e-5;
- dual-softmax row / column maxima: 1.7e-4 (near-1 values carry float32 summation error;
  topicfm_pair.npz itself is 7.2e-5 from float64) -> 8.5e-4;
- fine keypoints: the detector softmax at temperature 0.1 amplifies every earlier stage's
  rounding; the original's largest per-match error on the fixtures' inputs was 1.2e-3 px (on the
  seeds, compared there by root mean square: 2.8e-4 px) -> 6e-3 px; mconf: 1.7e-4 -> 9e-4;
- coarse confidences of topicfm_matching.npz (given features, not in the float64 study):
  near-1 dual-softmax values, atol 3e-5, and the order of matches is checked up to confidence
  ties within that tolerance; the set of matches as the coarse decisions below;
- coarse decisions: a cell whose membership in the match set (a mutual maximum above thr) is
  decided by a relative margin within DECISION_RTOL (`decision_gaps`, on the float64 dual-softmax
  of the fixture's TopicFormer outputs) may be a match on one side only: 5x the original's largest
  relative float32 error on the dual-softmax maxima (1.7e-4). Every other cell must agree; the
  per-match comparisons run on the shared cells, and deviloc_forward's PIN and CPA on the
  reference's decisions for view 0;
- matches re-sorted by mconf (the MatchSet, deviloc_forward's view 0): rows whose reference mconf
  tie within 2 x MCONF_ATOL may come in either order (`compare.compare_ranked`), values as above;
- deviloc_forward.npz mpts3d: PIN at the fine keypoints, atol 1e-3 (not re-derived);
- row argmax: rows whose two best dual-softmax values are within DECISION_RTOL (random weights
  give near-uniform rows) are ties; the others must agree exactly.
"""
from __future__ import annotations

import functools
from pathlib import Path

import numpy as np

from deviloc_jax.crosscheck.compare import Check, compare, compare_exact, compare_ranked

CONF_ATOL = 3e-5
BACKBONE_ATOL = 1.2e-4
TRANSFORMER_ATOL = 8e-5
DUAL_SOFTMAX_ATOL = 8.5e-4
FINE_PX_ATOL = 6e-3
MCONF_ATOL = 9e-4
# 5x the original's largest relative float32 error on the dual-softmax maxima that decide coarse
# matches (1.7e-4 over the float64 study's 22 cases): a cell whose membership is decided by less
# may be a match on one side only
DECISION_RTOL = 8.5e-4
FINE_REACH_PX = 4.0     # a fine keypoint's reach from its coarse cell: (window 5 // 2) x stride 2, resized px


@functools.lru_cache(maxsize=4)
def converted(ref_dir: str, thr: float, border_rm: int):
    """(cfg, params, TopicFMMatcher, jitted dense match, jitted match_stages) for deviloc_random.ckpt,
    shared by the checkers (and the tests) so that each function compiles once."""
    import jax

    from deviloc_jax.checkpoint import load_torch_checkpoint
    from deviloc_jax.models.topicfm import TopicFM, TopicFMConfig, TopicFMMatcher, params_from_checkpoint

    cfg = TopicFMConfig(match_thr=thr, border_rm=border_rm)
    params, _ = params_from_checkpoint(load_torch_checkpoint(Path(ref_dir) / "deviloc_random.ckpt"), cfg)
    matcher = TopicFMMatcher(params, cfg)
    model = TopicFM(cfg)
    match = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=TopicFM.match))
    stages = jax.jit(lambda p, *a: model.apply({"params": p}, *a, method=TopicFM.match_stages),
                     static_argnums=(3, 4))
    return cfg, matcher.params, matcher, match, stages


def sorted_matches(out: dict, b: int = 0):
    """Valid cells of pair b, ordered as the original lists them (coarse conf descending)."""
    valid = np.asarray(out["valid"][b])
    conf = np.asarray(out["conf_c"][b])
    i = np.nonzero(valid)[0]
    return i[np.argsort(-conf[i], kind="stable")]


def _match_list_checks(fx: str, out: dict, feats, i_ref, j_ref, conf_ref, thr: float) -> tuple[list[Check], np.ndarray]:
    """The original's coarse match list (i_ref, j_ref, conf_ref [m], by confidence descending)
    against the port's `out`: the same set but for cells whose membership rounding decides
    (`decision_gaps` within DECISION_RTOL, on the float64 dual-softmax of `feats`, the two images'
    TopicFormer outputs [L, C], [S, C]); on the shared cells, the order up to confidence ties and
    the confidences. Returns (checks, reference rows whose cell the port shares [m] bool)."""
    i = sorted_matches(out)
    j = np.asarray(out["j_ids"][0])
    conf = np.asarray(out["conf_c"][0])
    port, want = set(zip(i.tolist(), j[i].tolist())), set(zip(np.asarray(i_ref).tolist(), np.asarray(j_ref).tolist()))
    differ = np.array(sorted(port ^ want), int).reshape(-1, 2)
    gaps = decision_gaps(dual_softmax64(*feats), differ[:, 0], differ[:, 1], thr) if len(differ) else np.zeros(0)
    worst = float(gaps.max(initial=0.0))
    checks = [Check(fx, "coarse match set (i_ids, j_ids)", worst, worst, DECISION_RTOL, 0.0, worst <= DECISION_RTOL,
                    f"port {len(port)}, reference {len(want)} cells; {len(differ)} in one only, decided by relative "
                    f"margins up to {worst:.2g}")]
    shared = np.array([c in port for c in zip(np.asarray(i_ref).tolist(), np.asarray(j_ref).tolist())], bool)
    # order of the shared cells: where ours differs from the reference, the confidences must tie
    mine = np.array([k for k in i if (k, j[k]) in want], int)
    theirs = np.asarray(i_ref)[shared]
    bad = [k for k in range(len(mine)) if mine[k] != theirs[k] and abs(conf[mine[k]] - conf[theirs[k]]) > 2 * CONF_ATOL]
    checks.append(Check(fx, "coarse match order (b_ids, i_ids sorted by conf)", float(len(bad)), float(len(bad)), 0.0,
                        0.0, not bad, f"{int(np.sum(mine != theirs))} of {len(mine)} shared swapped within conf ties; "
                                      f"{len(bad)} not ties"))
    checks.append(compare(fx, "coarse mconf", conf[theirs], np.asarray(conf_ref)[shared], atol=CONF_ATOL))
    return checks, shared


def window_cells(k, scale, hw_c: tuple[int, int], res_c: int = 8) -> list[int]:
    """Coarse cells whose fine window holds keypoint k: [2] (x, y) original pixels, scale [2]
    (original / resized), hw_c: the coarse grid's (height, width). A fine keypoint lies within FINE_REACH_PX
    (resized pixels) of its cell, as far as FINE_PX_ATOL; on a window's edge two cells per axis.
    Returns the row-major cell indices (possibly none)."""
    k, scale = np.asarray(k, np.float64), np.asarray(scale, np.float64)
    reach = FINE_REACH_PX * scale + FINE_PX_ATOL
    axes = [[c for c in {int(np.floor(v)), int(np.ceil(v))} if abs(kk - c * res_c * sc) <= r]
            for v, kk, sc, r in zip(k / scale / res_c, k, scale, reach)]
    return [y * hw_c[1] + x for y in axes[1] for x in axes[0] if 0 <= x < hw_c[1] and 0 <= y < hw_c[0]]


def _coarse_decision_check(fx: str, what: str, got, want, ref, order) -> tuple[Check, np.ndarray, np.ndarray]:
    """Which matches the port and the reference share, and whether the others are rounding's choice.

    got [n, 4], want [m, 4]: (kq, kr) of the port's and of the reference's matches `ref` (a
    topicfm_pair dict) taken in `order`. A match of one side without a counterpart within
    FINE_PX_ATOL on the other must lie in a cell whose membership (`decision_gaps`, on the float64
    dual-softmax of the reference's own TopicFormer outputs) is decided within DECISION_RTOL: the
    original's own float32 rounding could have decided it either way (a near-tie of two cells of a
    row or column, or a value at the threshold). A port match counts for the least decided cell its
    keypoints' fine windows allow. Returns (check, got rows with a counterpart [n] bool, want rows
    with one [m] bool).
    """
    fits = np.all(np.abs(got[:, None] - want[None]) <= FINE_PX_ATOL, axis=-1)
    got_kept, want_kept = fits.any(1), fits.any(0)
    lone_got, lone_want = np.flatnonzero(~got_kept), np.flatnonzero(~want_kept)
    gaps = np.zeros(0)
    if len(lone_got) or len(lone_want):
        conf = dual_softmax64(ref["transformer_coarse0"], ref["transformer_coarse1"])
        thr = float(ref["match_thr"])
        i, j = ref["i_ids"][order][lone_want], ref["j_ids"][order][lone_want]
        gaps = [decision_gaps(conf, i, j, thr)]
        hw0, hw1 = (tuple(s // 8 for s in ref[k].shape[-2:]) for k in ("image0", "image1"))
        for g in got[lone_got]:
            cells = [(a, b) for a in window_cells(g[:2], ref["scale0"], hw0)
                     for b in window_cells(g[2:], ref["scale1"], hw1)]
            c = np.array(cells, int).reshape(-1, 2)
            gaps.append([decision_gaps(conf, c[:, 0], c[:, 1], thr).min(initial=np.inf)])
        gaps = np.concatenate(gaps)
    worst = float(gaps.max(initial=0.0))
    check = Check(fx, f"{what} coarse decisions", worst, worst, DECISION_RTOL, 0.0, worst <= DECISION_RTOL,
                  f"port {len(got)}, reference {len(want)} matches; {len(lone_got)} and {len(lone_want)} without a "
                  f"counterpart, in cells decided by relative margins up to {worst:.2g}")
    return check, got_kept, want_kept


def _ranked_match_checks(fx: str, what: str, kq, kr, conf, ref, order) -> tuple[list[Check], np.ndarray, np.ndarray]:
    """The port's valid matches sorted by mconf (kq, kr [n, 2], conf [n]) against the reference's
    fine matches `ref` (a topicfm_pair dict) taken in `order` (its mconf descending). Matches only
    one side has must be rounding's choice (`_coarse_decision_check`); the shared ones compare in
    order, where equal confidences may sort either way: rows whose reference mconf tie within
    2 x MCONF_ATOL (the port's and the fixture's own error each) may come in either order
    (`compare_ranked`); a match's two keypoints move together. Returns (checks, port rows with a
    counterpart [n] bool, reference rows with one [len(order)] bool)."""
    got = np.concatenate([kq, kr], axis=-1).astype(np.float64)
    want = np.concatenate([ref["mkpts0_f"][order], ref["mkpts1_f"][order]], axis=-1).astype(np.float64)
    decided, g, w = _coarse_decision_check(fx, what, got, want, ref, order)
    key = ref["mconf"][order][w]
    conf = np.asarray(conf)[g]
    return ([decided,
             compare_ranked(fx, f"{what} kq, kr (by mconf)", got[g], want[w], key, 2 * MCONF_ATOL, atol=FINE_PX_ATOL,
                            rtol=0),
             compare_ranked(fx, f"{what} mconf", conf, key, key, 2 * MCONF_ATOL, atol=MCONF_ATOL, rtol=0)], g, w)


def check_pair(ref: Path, fixture: str | Path = "topicfm_pair.npz") -> list[Check]:
    """topicfm_pair.npz: the whole TopicFM forward on a real ScanNet pair. fixture: another file in
    that format (relative to ref, or a path; e.g. tests/data/topicfm_border.npz), with the weights
    of ref's deviloc_random.ckpt."""
    import jax.numpy as jnp

    from deviloc_jax.models.topicfm import sample_fine, select_matches

    fx = Path(fixture).name
    d = np.load(Path(ref) / fixture)
    # README: thr 1e-4, border_rm 0 (the file's border_rm field holds the config default)
    cfg, params, matcher, match, _ = converted(str(ref), float(d["match_thr"]), 0)
    feats = [matcher.extract_grey(d[k][0][..., None], d[s]) for k, s in (("image0", "scale0"), ("image1", "scale1"))]
    (c0, f0, s0), (c1, f1, s1) = ((x["coarse"][None], x["fine"][None], x["scale"][None]) for x in feats)
    out = match(params, c0, c1, f0, f1, s0, s1)
    checks = [
        compare(fx, "backbone_coarse0", c0[0], d["backbone_coarse0"].transpose(1, 2, 0), atol=BACKBONE_ATOL, rtol=0),
        compare(fx, "backbone_fine0_corner", f0[0, :16, :16], d["backbone_fine0_corner"].transpose(1, 2, 0),
                atol=BACKBONE_ATOL, rtol=0),
        compare(fx, "backbone_fine1_corner", f1[0, -16:, -16:], d["backbone_fine1_corner"].transpose(1, 2, 0),
                atol=BACKBONE_ATOL, rtol=0),
        compare(fx, "transformer_coarse0", out["feat_c0"][0], d["transformer_coarse0"], atol=TRANSFORMER_ATOL, rtol=0),
        compare(fx, "transformer_coarse1", out["feat_c1"][0], d["transformer_coarse1"], atol=TRANSFORMER_ATOL, rtol=0),
        compare(fx, "coarse_row_max", out["row_max"][0], d["coarse_row_max"], atol=DUAL_SOFTMAX_ATOL, rtol=0),
        compare(fx, "coarse_col_max", out["col_max"][0], d["coarse_col_max"], atol=DUAL_SOFTMAX_ATOL, rtol=0),
    ]
    checks.append(_argmax_check(fx, out, d["coarse_row_argmax"]))
    checks.append(compare_exact(fx, "b_ids", d["b_ids"], np.zeros_like(d["b_ids"])))
    listed, shared = _match_list_checks(fx, out, (d["transformer_coarse0"], d["transformer_coarse1"]), d["i_ids"],
                                        d["j_ids"], np.asarray(out["conf_c"][0])[d["i_ids"]], float(d["match_thr"]))
    checks += listed[:2]
    checks += _shared_cell_checks(fx, out, d, shared)

    # static-shape selection == the variable list re-sorted by mconf, cut to n_matches
    ms = select_matches(out, cfg.n_matches)
    order = np.argsort(-d["mconf"], kind="stable")[:cfg.n_matches]
    n = int(np.sum(ms.valid[0]))
    checks.append(compare_exact(fx, "MatchSet valid count (= the port's matches)", n,
                                min(int(np.sum(out["valid"][0])), cfg.n_matches)))
    checks += _ranked_match_checks(fx, "MatchSet", ms.kq[0, :n], ms.kr[0, :n], ms.conf[0, :n], d, order)[0]
    # The reference sampled at sample_xy / (scale1 * 2), i.e. as DeViLoc's get_features_from_coords
    # with rscale_f for sample_xy in original pixels (its README says "/ 2"; the numbers say this).
    xy = jnp.asarray(d["sample_xy"])
    checks.append(compare(fx, "sampled_feat_map1", sample_fine(f1[0], s1[0], xy), d["sampled_feat_map1"],
                          atol=BACKBONE_ATOL, rtol=0))
    return checks


def dual_softmax64(feat0, feat1) -> np.ndarray:
    """Float64 dual-softmax confidence matrix [L, S] of one pair's transformed features."""
    f0, f1 = np.asarray(feat0, np.float64), np.asarray(feat1, np.float64)
    sim = f0 @ f1.T / np.sqrt(f0.shape[-1])
    e0 = np.exp(sim - sim.max(0, keepdims=True))
    e1 = np.exp(sim - sim.max(1, keepdims=True))
    return e0 / e0.sum(0, keepdims=True) * (e1 / e1.sum(1, keepdims=True))


def decision_gaps(conf, i, j, thr: float) -> np.ndarray:
    """How far rounding must move each cell's dual-softmax value to change whether it is a coarse
    match (a mutual maximum above thr).

    conf: [L, S] float64 dual-softmax confidences; i, j: [n] cells (image0 row, image1 column).
    Returns [n]: |min(c - thr, c - best other of its row, c - best other of its column)| / c with
    c = conf[i, j]: for a match its smallest lead, for another cell its largest shortfall.
    """
    i, j = np.asarray(i, int), np.asarray(j, int)
    c, n = conf[i, j], np.arange(len(i))
    row, col = conf[i], conf[:, j].T
    row[n, j] = col[n, i] = -np.inf
    return np.abs(np.minimum(np.minimum(c - thr, c - row.max(1, initial=-np.inf)),
                             c - col.max(1, initial=-np.inf))) / c


def _argmax_check(fx: str, out: dict, want: np.ndarray, tie_rtol: float = DECISION_RTOL) -> Check:
    """Row argmax of the dual-softmax: exact, except rows where the two candidates' confidences
    (float64, from our transformer outputs) tie within tie_rtol (what rounding decides)."""
    ours = np.asarray(out["j_ids"][0])
    diff = np.nonzero(ours != want)[0]
    if len(diff) == 0:
        return Check(fx, "coarse_row_argmax", 0.0, 0.0, 0.0, 0.0, True, "exact")
    conf = dual_softmax64(out["feat_c0"][0], out["feat_c1"][0])
    a, b = conf[diff, ours[diff]], conf[diff, want[diff]]
    rel = np.abs(a - b) / np.maximum(a, b)
    return Check(fx, "coarse_row_argmax", float(len(diff)), float(rel.max()), 0.0, tie_rtol,
                 bool(np.all(rel <= tie_rtol)),
                 f"{len(diff)} of {len(ours)} rows differ, all ties within rel {rel.max():.1g}")


def check_matching(ref: Path) -> list[Check]:
    """topicfm_matching.npz: coarse matching + fine stages on given features (thr 0.2, border 2)."""
    import jax.numpy as jnp

    fx = "topicfm_matching.npz"
    d = np.load(ref / fx)
    cfg, params, _, _, stages = converted(str(ref), float(d["thr"]), int(d["border_rm"]))
    hw = tuple(int(v) for v in d["hw_c"])
    if tuple(int(v) for v in d["hw_i"]) != (hw[0] * 8, hw[1] * 8):
        raise ValueError(f"{fx}: image size {d['hw_i']} is not 8 x the coarse grid {hw}")
    fine0 = jnp.asarray(d["feat_f0"]).transpose(0, 2, 3, 1)
    fine1 = jnp.asarray(d["feat_f1"]).transpose(0, 2, 3, 1)
    out = stages(params, jnp.asarray(d["feat_c0"]), jnp.asarray(d["feat_c1"]), hw, hw, fine0, fine1,
                 jnp.asarray(d["scale0"]), jnp.asarray(d["scale1"]))
    checks = [compare_exact(fx, "b_ids", d["b_ids"], np.zeros_like(d["b_ids"]))]
    listed, shared = _match_list_checks(fx, out, (d["feat_c0"][0], d["feat_c1"][0]), d["i_ids"], d["j_ids"],
                                        d["coarse_mconf"], float(d["thr"]))
    return checks + listed + _shared_cell_checks(fx, out, d, shared)


def _shared_cell_checks(fx: str, out: dict, d, shared) -> list[Check]:
    """Coarse and fine keypoints and mconf of the port's `out` at the reference's matches d (i_ids,
    mkpts*, mconf) whose cells the port shares (shared [m] bool)."""
    i_ref = d["i_ids"][shared]
    checks = [compare(fx, k, np.asarray(out[k][0])[i_ref], d[k][shared], atol=1e-4) for k in ("mkpts0_c", "mkpts1_c")]
    checks += [compare(fx, k, np.asarray(out[k][0])[i_ref], d[k][shared], atol=FINE_PX_ATOL, rtol=0)
               for k in ("mkpts0_f", "mkpts1_f")]
    return checks + [compare(fx, "mconf", np.asarray(out["mconf"][0])[i_ref], d["mconf"][shared], atol=MCONF_ATOL,
                             rtol=0)]


def _with_reference_decisions(ms, kept, ref, extra):
    """MatchSet ms (one pair, host arrays) with its matches that lack a counterpart in the reference
    dropped (kept [n] bool over its valid rows) and the reference's matches `extra` (indices into
    ref, a topicfm_pair dict) added, all by mconf descending, padded as before."""
    from deviloc_jax.matching import MatchSet

    n = len(kept)
    kq = np.concatenate([ms.kq[:n][kept], ref["mkpts0_f"][extra]])
    kr = np.concatenate([ms.kr[:n][kept], ref["mkpts1_f"][extra]])
    conf = np.concatenate([ms.conf[:n][kept], ref["mconf"][extra]])
    rank = np.argsort(-conf, kind="stable")
    pad = len(ms.conf) - len(rank)
    return MatchSet(np.pad(kq[rank], ((0, pad), (0, 0))), np.pad(kr[rank], ((0, pad), (0, 0))),
                    np.pad(conf[rank], (0, pad)), np.arange(len(ms.conf)) < len(rank))


def check_deviloc_forward(ref: Path) -> list[Check]:
    """deviloc_forward.npz: TopicFM (query vs 2 reference views) -> top-n_matches -> fine features
    of the references -> observed assignment + PIN per view -> CPA, against the original forward.

    Also checks the intermediate view-0 matches against topicfm_pair.npz (same query and view-0
    image): they must be that fixture's matches re-sorted by mconf.
    """
    import json

    import jax
    import jax.numpy as jnp

    from deviloc_jax.checkpoint import load_torch_checkpoint
    from deviloc_jax.lifting import infer_2d3d
    from deviloc_jax.models import pin as pin_model

    fx = "deviloc_forward.npz"
    d = np.load(ref / fx)
    top = json.loads((ref / "configs.json").read_text())
    cfg, params, matcher, *_ = converted(str(ref), 1e-4, 0)
    if matcher.n_matches != top["n_matches"]:
        raise ValueError(f"configs.json n_matches {top['n_matches']} != TopicFMConfig's {matcher.n_matches}")
    pin_params, pin_cfg = pin_model.params_from_checkpoint(load_torch_checkpoint(ref / "deviloc_random.ckpt"))
    pin_cfg = pin_model.PINConfig(**pin_cfg)

    fq = matcher.extract_grey(d["query_img"][0][..., None], d["query_scale"])
    fr = [matcher.extract_grey(d[f"db{r}_img"][0][..., None], d[f"db{r}_scale"]) for r in range(2)]
    sets = [matcher.match(fq, f) for f in fr]

    checks = []
    pair = np.load(ref / "topicfm_pair.npz")
    if np.array_equal(pair["image0"], d["query_img"]) and np.array_equal(pair["image1"], d["db0_img"]):
        order = np.argsort(-pair["mconf"], kind="stable")
        ms = jax.device_get(sets[0])
        n = int(ms.valid.sum())
        view0, kept, ref_kept = _ranked_match_checks(fx, "view 0 (= topicfm_pair's)", ms.kq[:n], ms.kr[:n],
                                                     ms.conf[:n], pair, order)
        checks += view0
        if view0[0].passed and not (kept.all() and ref_kept.all()):
            # matches rounding decided the other way: the rest of the forward runs on the
            # reference's decisions, so that it is compared like for like
            sets[0] = _with_reference_decisions(ms, kept, pair, order[~ref_kept])

    views = {k: [] for k in ("kq", "kr", "conf", "feats", "valid", "obs2d", "obs3d", "obs_feats", "K", "T")}
    for r, (f, ms) in enumerate(zip(fr, sets)):
        views["conf"].append(ms.conf)
        views["kq"].append(ms.kq)
        views["kr"].append(ms.kr)
        views["valid"].append(ms.valid)
        views["feats"].append(matcher.sample(f, ms.kr))
        views["obs2d"].append(jnp.asarray(d[f"db{r}_pts2d"]))
        views["obs3d"].append(jnp.asarray(d[f"db{r}_pts3d"]))
        views["obs_feats"].append(matcher.sample(f, d[f"db{r}_pts2d"]))
        views["K"].append(jnp.asarray(d[f"db{r}_K"]))
        views["T"].append(jnp.asarray(d[f"db{r}_T"]))
    v = {k: jnp.stack(a) for k, a in views.items()}

    n_obs = v["obs2d"].shape[1]
    out = infer_2d3d(pin_params, pin_cfg, v["kq"], v["kr"], v["feats"], v["valid"], v["obs2d"], v["obs3d"],
                     v["obs_feats"], jnp.ones((2, n_obs), bool), v["K"], v["T"], qt_size=float(2),
                     conf_thr=float(top["conf_thr"]), max_cells=2 * matcher.n_matches)
    m = out.merged
    n_cells = int(m.n_cells)
    checks.append(compare_exact(fx, "merged match count", n_cells, len(d["mpts2d"])))
    n = min(n_cells, len(d["mpts2d"]))
    checks.append(compare(fx, "mpts2d", np.asarray(m.pts2d)[:n], d["mpts2d"][:n], atol=FINE_PX_ATOL, rtol=0))
    checks.append(compare(fx, "mpts3d", np.asarray(m.pts3d)[:n], d["mpts3d"][:n], atol=1e-3))
    checks.append(compare(fx, "mconf", np.asarray(m.conf)[:n], d["mconf"][:n, 0]))
    return checks
