"""The localization pipeline on a synthetic scene with an exact stand-in matcher:
methods, view padding, match cache, feature reuse, resume, shards, evaluation outputs."""
import json
from pathlib import Path

import numpy as np
import pytest

from deviloc_jax.query import Query
from deviloc_jax.localize import LocalizeConfig, Localizer
from deviloc_jax.runstore import merge_shards, poses_of, run_queries
from deviloc_jax.cameras import Camera, qvec_to_rotmat
from deviloc_jax.maps import SceneMap
from deviloc_jax.matching import MatchSet
from deviloc_jax.pose_errors import pose_error
from deviloc_jax.pnp import PnPOptions

CAM = Camera("PINHOLE", 320, 240, (260.0, 260.0, 160.0, 120.0))
N_MATCHES = 512


def _pose(yaw, centre):
    a = np.radians(yaw) / 2
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat([np.cos(a), 0.05, np.sin(a), 0.02])
    T[:3, 3] = -T[:3, :3] @ np.asarray(centre, float)
    return T


def _project(T, X):
    c = X @ T[:3, :3].T + T[:3, 3]
    K = CAM.K_center()
    uv = c[:, :2] / c[:, 2:] * [K[0, 0], K[1, 1]] + K[:2, 2]
    ok = (c[:, 2] > 0) & (uv[:, 0] >= 0) & (uv[:, 0] <= 319) & (uv[:, 1] >= 0) & (uv[:, 1] <= 239)
    return uv, ok


class World:
    def __init__(self, tmp: Path):
        rng = np.random.default_rng(0)
        self.sfm = np.c_[rng.uniform(-3, 3, (250, 2)), rng.uniform(6, 9, 250)]    # map points
        self.extra = np.c_[rng.uniform(-3, 3, (150, 2)), rng.uniform(6, 9, 150)]  # matchable, not in the map
        self.poses = {"r0.png": _pose(0, [0, 0, 0]), "r1.png": _pose(5, [0.6, 0, 0]), "r2.png": _pose(-5, [-0.6, 0.1, 0]),
                      "q0.png": _pose(2, [0.3, 0.05, 0.2]), "q1.png": _pose(-3, [-0.3, 0, -0.2])}
        from scipy.spatial import cKDTree

        keep = np.ones(len(self.extra), bool)  # no extra point may project near a map point: exact lifting
        for T in self.poses.values():
            d, _ = cKDTree(_project(T, self.sfm)[0]).query(_project(T, self.extra)[0])
            keep &= d > 1.5
        self.extra = self.extra[keep]
        self.ids = {n: i for i, n in enumerate(self.poses)}
        self.dir = tmp
        for n, i in self.ids.items():           # files exist (the match cache hashes their contents)
            (tmp / n).write_bytes(bytes([i]) * 16)
        obs_xy, obs_ids = {}, {}
        for n in ("r0.png", "r1.png", "r2.png"):
            uv, ok = _project(self.poses[n], self.sfm)
            obs_xy[n], obs_ids[n] = uv[ok], np.flatnonzero(ok)
        self.smap = SceneMap(["r0.png", "r1.png", "r2.png"], {n: CAM for n in obs_xy},
                             {n: self.poses[n] for n in obs_xy}, self.sfm, obs_xy, obs_ids, tmp)

    def read_image(self, path):
        return np.full((4, 4, 3), self.ids[Path(path).name], np.uint8)

    def queries(self, refs=("r0.png", "r1.png", "r2.png")):
        return [Query(n, self.dir / n, CAM, list(refs)) for n in ("q0.png", "q1.png")]


class ExactMatcher:
    """Matches = projections of every scene point visible in both images (padded)."""

    name, dim_feat, n_matches = "exact", 8, N_MATCHES
    config, weights_digest = ("exact", N_MATCHES), "none"

    def __init__(self, world):
        self.world, self.calls = world, {"extract": 0, "match": 0}
        self.names = {i: n for n, i in world.ids.items()}

    def extract(self, image):
        self.calls["extract"] += 1
        return self.names[int(image[0, 0, 0])]

    def match(self, fq, fr):
        self.calls["match"] += 1
        X = np.concatenate([self.world.sfm, self.world.extra])
        uq, okq = _project(self.world.poses[fq], X)
        ur, okr = _project(self.world.poses[fr], X)
        ok = np.flatnonzero(okq & okr)[:N_MATCHES]
        kq, kr = np.zeros((N_MATCHES, 2), np.float32), np.zeros((N_MATCHES, 2), np.float32)
        kq[:len(ok)], kr[:len(ok)] = uq[ok], ur[ok]
        valid = np.arange(N_MATCHES) < len(ok)
        return MatchSet(kq, kr, valid.astype(np.float32), valid)

    def sample(self, fr, xy):
        xy = np.asarray(xy, np.float32)
        return np.concatenate([np.sin(xy / 17.0 * k) for k in (1, 2, 3, 4)], axis=1)


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return World(tmp_path_factory.mktemp("world"))


@pytest.fixture(scope="module")
def pin():
    from deviloc_jax.models.pin import PINConfig, init_params

    cfg = PINConfig(dim_point=16, dim_model=32, nhead=2, n_propa_layers=1, n_infer_layers=1, dim_feat=8)
    return init_params(cfg), cfg


def _cfg(method, **kw):
    return LocalizeConfig(**{"method": method, "topk": 4, "qt_size": 0.5, "max_obs": 300, "min_obs": 10, "subpixel": None,
                             "pnp": PnPOptions(ransac=2.0), **kw})


def test_baseline_exact_pose_and_view_padding(world):
    loc = Localizer(world.smap, ExactMatcher(world), _cfg("baseline"), read_image=world.read_image)
    for q in world.queries():
        res = loc.localize(q)
        t, r = pose_error(res.T, world.poses[q.name])
        assert t < 1e-3 and r < 1e-2, (t, r)  # float32 keypoints, pycolmap refinement tolerance
        assert res.refs == ["r0.png", "r1.png", "r2.png"]  # topk 4: the 4th view is padding
        assert res.n_2d3d == res.n_inliers > 100
        assert res.n_matches > res.n_2d3d
        assert set(res.timings) >= {"extract", "match", "observed", "pnp"}
        assert res.counts == {"observed": res.n_2d3d, "triangulated": 0, "inferred": 0}


@pytest.mark.parametrize("method", ["pin-cpa", "pin-only"])
def test_pin_methods_localize(world, pin, method):
    q = world.queries()[0]
    uv, ok = _project(world.poses[q.name], world.sfm)
    seen = ok & np.any([_project(world.poses[r], world.sfm)[1] for r in world.smap.names], axis=0)

    def exact(res):  # 2D-3D matches that are exactly right: a map point at its true query pixel
        from scipy.spatial import cKDTree

        d, _ = cKDTree(world.sfm).query(res.pts3d.astype(np.float64))
        uv3, _ = _project(world.poses[q.name], res.pts3d.astype(np.float64))
        return int(np.sum((d < 1e-4) & (np.linalg.norm(uv3 - res.pts2d, axis=1) < 1e-2)))

    # conf_thr 0.9 keeps only observed points (conf 1): random-weight PIN points (conf < 0.9) drop out
    strict = Localizer(world.smap, ExactMatcher(world), _cfg(method, conf_thr=0.9), *pin,
                       read_image=world.read_image).localize(q)
    t, r = pose_error(strict.T, world.poses[q.name])
    assert t < 1e-3 and r < 1e-2, (t, r)
    n_views = 3 if method == "pin-only" else 1  # CPA merges a point's copies from the 3 references
    assert exact(strict) == strict.n_2d3d
    assert (n_views == 1 and strict.n_2d3d == seen.sum()) or strict.n_2d3d > seen.sum()
    loose = Localizer(world.smap, ExactMatcher(world), _cfg(method), *pin, read_image=world.read_image).localize(q)
    assert loose.n_2d3d > strict.n_2d3d and exact(loose) == strict.n_2d3d and "sample" in loose.timings
    assert loose.conf.min() > 0.1 and np.sum(loose.conf == 1.0) == strict.n_2d3d
    assert "triangulated" not in loose.timings and loose.counts["triangulated"] == 0


def test_deviloc_triangulates_what_the_map_lacks(world, pin):
    """Exact matches: points not in the map but seen by >= 2 references come out of the
    triangulation at their true positions; so do the map points they see (triangulated first)."""
    q = world.queries()[0]
    X = np.concatenate([world.sfm, world.extra])
    in_q = _project(world.poses[q.name], X)[1]
    n_refs = np.sum([_project(world.poses[r], X)[1] for r in world.smap.names], axis=0)
    strict = Localizer(world.smap, ExactMatcher(world), _cfg("deviloc", conf_thr=0.9, pin_below=0), *pin,
                       read_image=world.read_image).localize(q)
    assert {"observed", "triangulate", "cpa"} <= set(strict.timings)
    from scipy.spatial import cKDTree

    d, idx = cKDTree(X).query(strict.pts3d.astype(np.float64))
    assert np.all(d < 1e-3 * 8)                                   # 1e-4 relative at depth ~8
    found = set(idx.tolist())
    extra_seen = {len(world.sfm) + i for i in np.flatnonzero(in_q[len(world.sfm):] & (n_refs[len(world.sfm):] >= 2))}
    assert len(extra_seen) > 20 and extra_seen <= found
    assert strict.counts["triangulated"] > 0 and set(np.flatnonzero(in_q & (n_refs >= 2))) <= found
    t, r = pose_error(strict.T, world.poses[q.name])
    assert t < 1e-3 and r < 1e-2, (t, r)


def test_deviloc_runs_pin_only_where_geometry_is_short(world, pin):
    from deviloc_jax.triangulation import TriangulationConfig

    q = world.queries()[0]
    no_tri = TriangulationConfig(min_angle_deg=89.0)      # no point triangulates: the rest is PIN's
    run = lambda below: Localizer(world.smap, ExactMatcher(world),  # noqa: E731
                                  _cfg("deviloc", pin_below=below, triangulation=no_tri), *pin,
                                  read_image=world.read_image).localize(q)
    rich = run(10)
    geometric = rich.counts["observed"] + rich.counts["triangulated"]
    assert geometric >= 10 and rich.counts["inferred"] == 0 and "pin" not in rich.timings
    assert np.all(rich.conf == 1.0)
    short = run(geometric + 1)
    assert "pin" in short.timings and short.counts["inferred"] > 0
    assert short.counts["observed"] + short.counts["triangulated"] == geometric
    # PIN's points fill only query cells without an observed or triangulated point: every cell is
    # pure (conf 1) or PIN's (conf < 1), and the geometric cells are those of the rich run
    assert np.sum(short.conf == 1.0) == len(rich.conf)
    np.testing.assert_array_equal(short.pts2d[short.conf == 1.0], rich.pts2d)


def test_pin_dim_mismatch_is_an_error(world, pin):
    m = ExactMatcher(world)
    m.dim_feat = 64
    with pytest.raises(ValueError, match="8-d features but matcher exact gives 64-d"):
        Localizer(world.smap, m, _cfg("deviloc"), *pin)
    with pytest.raises(ValueError, match="needs PIN weights"):
        Localizer(world.smap, m, _cfg("deviloc"))


def test_cache_features_once_resume_and_shards(world, tmp_path):
    m = ExactMatcher(world)
    loc = Localizer(world.smap, m, _cfg("baseline"), cache_dir=tmp_path / "cache", read_image=world.read_image)
    queries = world.queries()
    recs = run_queries(loc, queries, tmp_path / "run", progress=False)
    assert m.calls == {"extract": 5, "match": 6}     # 2 queries + 3 refs, each extracted once
    again = run_queries(loc, queries, tmp_path / "run", progress=False)
    assert again == recs and m.calls["match"] == 6    # resumed: nothing recomputed
    m2 = ExactMatcher(world)
    loc2 = Localizer(world.smap, m2, _cfg("baseline"), cache_dir=tmp_path / "cache", read_image=world.read_image)
    for k in (1, 2):
        run_queries(loc2, queries, tmp_path / "sharded", shard=(k, 2), progress=False)
    assert m2.calls["match"] == 0                      # all pairs came from the disk cache
    merged = merge_shards(tmp_path / "sharded", queries)
    assert list(merged) == ["q0.png", "q1.png"]
    for n in merged:
        np.testing.assert_allclose(merged[n]["T"], recs[n]["T"], atol=1e-9)
        assert merged[n]["n_inliers"] == recs[n]["n_inliers"]
    log = [json.loads(x) for x in (tmp_path / "run" / "log_1-of-1.jsonl").read_text().splitlines()]
    assert set(log[0]) == {"name", "T", "refs", "n_matches", "n_2d3d", "n_inliers", "timings", "counts", "seconds",
                           "failure", "trust", "second", "warnings"}
    assert set(log[0]["trust"]) == {"n_inliers", "inlier_ratio", "centre_sigma", "rotation_sigma_deg", "depth",
                                    "uncertain", "reason", "weak", "baseline", "geometric_inlier_ratio"}
    assert log[0]["trust"]["n_inliers"] == log[0]["n_inliers"]
    from argparse import ArgumentTypeError

    from deviloc_jax.cli_types import shard

    assert shard("2/3") == (2, 3)
    with pytest.raises(ArgumentTypeError, match="K/N"):
        shard("2")
    run_queries(loc, queries[:1], tmp_path / "partial", shard=(1, 2), progress=False)
    with pytest.raises(RuntimeError, match="unfinished shards"):
        merge_shards(tmp_path / "partial", queries)


def test_covisibility_clustering_keeps_best_cluster(world):
    lonely = SceneMap(world.smap.names + ["r3.png"], {**world.smap.cameras, "r3.png": CAM},
                      {**world.smap.poses, "r3.png": world.poses["q1.png"]},
                      np.concatenate([world.sfm, world.extra[:20]]),
                      {**world.smap.obs_xy, "r3.png": _project(world.poses["q1.png"], world.extra[:20])[0]},
                      {**world.smap.obs_ids, "r3.png": np.arange(250, 270)}, world.dir)
    world.poses["r3.png"] = world.poses["q1.png"]
    world.ids["r3.png"] = len(world.ids)
    (world.dir / "r3.png").write_bytes(bytes([world.ids["r3.png"]]) * 16)
    loc = Localizer(lonely, ExactMatcher(world), _cfg("baseline", covis_clustering=True), read_image=world.read_image)
    q = world.queries(refs=("r3.png", "r0.png", "r1.png"))[0]
    assert lonely.covisibility_clusters(q.refs) == [["r0.png", "r1.png"], ["r3.png"]]
    res = loc.localize(q)
    assert res.refs == ["r0.png", "r1.png"] and pose_error(res.T, world.poses[q.name])[0] < 1e-3


def test_run_evaluation_writes_results_metrics_pictures(world, tmp_path):
    from deviloc_jax.datasets.evalset import EvalSet
    from test_metrics import read_report
    from deviloc_jax.results import read_results
    from deviloc_jax.datasets.evalset import Protocol
    from deviloc_jax.eval.runner import run_evaluation

    ev = EvalSet("synthetic", "toy", world.smap, world.queries(), {n: world.poses[n] for n in ("q0.png", "q1.png")})
    protocol = Protocol(image_size=None, qt_size=0.5, topk=3, ransac=2.0, min_obs=10, max_obs=300, n_matches=N_MATCHES,
                    subpixel=False)       # 4x4 stand-in images: no patches to refine
    m = ExactMatcher(world)
    import deviloc_jax.assembly as assembly

    orig = assembly.Localizer
    assembly.Localizer = lambda *a, **k: orig(*a, **k, read_image=world.read_image)
    try:
        with pytest.MonkeyPatch.context() as mp:
            mp.setattr("deviloc_jax.images.read_rgb", lambda p: np.zeros((240, 320, 3), np.uint8))
            rep = run_evaluation(ev, pipeline=assembly.assemble(protocol, "baseline", m, ev.smap), out_dir=tmp_path,
                                 pictures=1, progress=False)
    finally:
        assembly.Localizer = orig
    assert rep["n_queries"] == 2 and rep["n_failed"] == 0 and rep["recall"]["5cm_1deg"] == 1.0
    assert read_report(tmp_path / "metrics.json")["median_t_cm"] < 0.1
    res = read_results(tmp_path / "results.txt")
    np.testing.assert_allclose(res["q1.png"], world.poses["q1.png"], atol=1e-3)
    assert (tmp_path / "pictures" / "camera_positions.png").stat().st_size > 1000
    assert (tmp_path / "pictures" / "q0_2d3d.png").stat().st_size > 1000
    assert poses_of(merge_shards(tmp_path)).keys() == {"q0.png", "q1.png"}


def test_observed_padding_bucket(world):
    loc = Localizer(world.smap, ExactMatcher(world), _cfg("baseline"), read_image=world.read_image)
    n = max(len(world.smap.obs_ids[r]) for r in world.smap.names)
    assert 128 < n <= 256 and loc.obs_size(world.smap.names) == 256
    capped = Localizer(world.smap, ExactMatcher(world), LocalizeConfig(method="baseline", max_obs=200, subpixel=None),
                       read_image=world.read_image)
    assert capped.obs_size(world.smap.names) == 200


def test_match_padding_is_trimmed_losslessly(world):
    class Wide(ExactMatcher):  # the same matches padded to 2048
        n_matches = 2048

        def match(self, fq, fr):
            m = super().match(fq, fr)
            return MatchSet(*(np.concatenate([a, np.zeros((2048 - N_MATCHES,) + a.shape[1:], a.dtype)]) for a in m))

    loc = Localizer(world.smap, Wide(world), _cfg("baseline"), read_image=world.read_image)
    q = world.queries()[0]
    kq, kr, valid, conf, *_ = loc._views(q, world.smap.names, {})
    full = [ExactMatcher(world).match(q.name, r) for r in world.smap.names]
    n = max(int(m.valid.sum()) for m in full)
    assert kq.shape == (4, 1 << (n - 1).bit_length(), 2) and kq.shape[1] <= 512
    assert valid.sum() == sum(int(m.valid.sum()) for m in full)
    np.testing.assert_array_equal(kr[1][valid[1]], full[1].kr[full[1].valid])


def test_features_extracted_once_with_many_references(world, pin):
    m = ExactMatcher(world)
    loc = Localizer(world.smap, m, _cfg("pin-only"), *pin, feature_cache_size=1, read_image=world.read_image)
    loc.localize(world.queries()[0])
    assert m.calls["extract"] == 4  # query + 3 references, none re-extracted for PIN sampling


def test_resume_only_with_the_same_settings(world, tmp_path):
    from deviloc_jax.runstore import RunMismatch

    def run(cfg, cache="cache", restart=False):
        loc = Localizer(world.smap, ExactMatcher(world), cfg, cache_dir=tmp_path / cache, read_image=world.read_image)
        return run_queries(loc, world.queries(), tmp_path / "run", progress=False, restart=restart)

    first = run(_cfg("baseline"))
    assert json.loads((tmp_path / "run" / "run.json").read_text())["localize"]["pnp"]["ransac"] == 2.0
    assert run(_cfg("baseline")) == first                          # same settings: resumed as is
    other = _cfg("baseline", pnp=PnPOptions(ransac=8.0))
    with pytest.raises(RunMismatch, match=r"other settings \(localize\)"):
        run(other)
    with pytest.raises(RunMismatch, match="match_cache"):
        run(_cfg("baseline"), cache="fresh")
    redone = run(other, restart=True)
    assert set(redone) == set(first)
    assert json.loads((tmp_path / "run" / "run.json").read_text())["localize"]["pnp"]["ransac"] == 8.0
    # a query image replaced by another file is a different run too
    (world.dir / "q0.png").write_bytes(b"\x07" * 16)
    try:
        with pytest.raises(RunMismatch, match="queries"):
            run(other)
    finally:
        (world.dir / "q0.png").write_bytes(bytes([world.ids["q0.png"]]) * 16)


def test_match_cache_keys_on_content_and_matcher_settings(world, tmp_path):
    from deviloc_jax.caches import match_cache_name

    class Configured(ExactMatcher):
        def __init__(self, world, config=("exact", N_MATCHES), weights="w0"):
            super().__init__(world)
            self.config, self.weights_digest = config, weights

    def matched(m):
        loc = Localizer(world.smap, m, _cfg("baseline"), cache_dir=tmp_path, read_image=world.read_image)
        loc.match(world.queries()[0], "r0.png", {})
        return m.calls["match"]

    assert matched(Configured(world)) == 1
    assert matched(Configured(world)) == 0                                   # cached
    assert matched(Configured(world, config=("exact", 256))) == 1            # another match count
    assert matched(Configured(world, config=("exact", N_MATCHES, 0.5))) == 1  # another threshold
    assert matched(Configured(world, weights="w1")) == 1                     # another weights file
    (world.dir / "r0.png").write_bytes(b"\x09" * 16)                       # the reference image replaced
    try:
        assert matched(Configured(world)) == 1
    finally:
        (world.dir / "r0.png").write_bytes(bytes([world.ids["r0.png"]]) * 16)
    assert matched(Configured(world)) == 0                                   # the original content again
    from deviloc_jax.models.xfeat import CONFIGS, XFeatStarMatcher

    xf = XFeatStarMatcher.__new__(XFeatStarMatcher)
    xf.config, xf.n_matches, xf.weights_digest = CONFIGS["xfeat_star"], 8192, "abc"
    assert match_cache_name(xf).startswith("xfeat-s1024-n8192-")


class FailingMatcher(ExactMatcher):
    """Exact matches, except that matching one query raises what a degenerate solve raises."""

    def __init__(self, world, bad):
        super().__init__(world)
        self.bad = bad

    def match(self, fq, fr):
        if fq == self.bad:
            raise np.linalg.LinAlgError("Singular matrix")
        return super().match(fq, fr)


def test_one_failing_query_is_recorded_and_the_run_goes_on(world, tmp_path, capsys):
    from deviloc_jax.datasets.evalset import EvalSet, Protocol
    from deviloc_jax.eval.runner import run_evaluation
    import deviloc_jax.assembly as assembly

    ev = EvalSet("synthetic", "toy", world.smap, world.queries(), {n: world.poses[n] for n in ("q0.png", "q1.png")})
    protocol = Protocol(image_size=None, qt_size=0.5, topk=3, ransac=2.0, min_obs=10, max_obs=300, n_matches=N_MATCHES,
                    subpixel=False)       # 4x4 stand-in images: no patches to refine
    orig = assembly.Localizer
    assembly.Localizer = lambda *a, **k: orig(*a, **k, read_image=world.read_image)
    try:
        pipe = assembly.assemble(protocol, "triangulation", FailingMatcher(world, "q0.png"), ev.smap)
        rep = run_evaluation(ev, pipeline=pipe, out_dir=tmp_path, pictures=0, progress=False)
    finally:
        assembly.Localizer = orig
    out = capsys.readouterr().out
    assert "q0.png: failed: LinAlgError: Singular matrix" in out
    assert "1 failed: 1 x LinAlgError: Singular matrix" in out
    assert rep["n_queries"] == 2 and rep["n_failed"] == 1
    assert rep["failures"] == {"LinAlgError: Singular matrix": 1}
    raw = json.loads((tmp_path / "metrics.json").read_text())
    q0, q1 = (next(q for q in raw["per_query"] if q["name"] == n) for n in ("q0.png", "q1.png"))
    assert q0["t_cm"] is None and q0["R_deg"] is None and q0["failure"] == "LinAlgError: Singular matrix"
    assert q1["t_cm"] < 0.1 and "failure" not in q1
    assert raw["median_t_cm"] is None and isinstance(raw["mean_inliers"], float) and q0["seconds"] >= 0  # 1 of 2 failed
    from test_metrics import read_report

    assert read_report(tmp_path / "metrics.json")["median_t_cm"] == np.inf
    log = [json.loads(x) for x in (tmp_path / "log_1-of-1.jsonl").read_text().splitlines()]
    bad = next(r for r in log if r["name"] == "q0.png")
    assert bad["T"] is None and "Traceback" in bad["traceback"] and "LinAlgError" in bad["traceback"]


def test_a_query_without_usable_geometry_fails_with_its_reason(world):
    class Collapsed(ExactMatcher):       # every match on one pixel pair: no pose can come out
        def match(self, fq, fr):
            m = super().match(fq, fr)
            return m._replace(kq=np.broadcast_to(m.kq[:1], m.kq.shape).copy(),
                              kr=np.broadcast_to(m.kr[:1], m.kr.shape).copy())

    for method in ("baseline", "triangulation"):
        res = Localizer(world.smap, Collapsed(world), _cfg(method), read_image=world.read_image).localize(
            world.queries()[0])
        assert res.T is None and res.failure and not res.traceback, (method, res.failure, res.traceback)


def test_deviloc_with_one_reference_is_weak_and_gets_the_second_pass(world, pin):
    """With one usable reference nothing triangulates: the pose rests on the map's points and PIN
    alone, so it is weak (not uncertain) and the second pass runs; with several it is not."""
    from deviloc_jax.localize import SecondPass

    q = world.queries()[0]
    made = []

    def make():
        made.append(1)
        loc = Localizer(world.smap, ExactMatcher(world), _cfg("baseline"), read_image=world.read_image)
        return lambda refs: loc

    def run(topk, second=None):
        return Localizer(world.smap, ExactMatcher(world), _cfg("deviloc", topk=topk), *pin,
                         read_image=world.read_image, second=second).localize(q)

    many, one = run(4), run(1)
    assert many.counts["triangulated"] >= 12 and not many.trust["weak"]
    assert one.counts["triangulated"] == 0 and one.trust["weak"] and not one.trust["uncertain"]
    rescued = run(1, SecondPass("exact baseline", make))
    assert made == [1] and rescued.second["first_trust"]["weak"] and rescued.second["chosen"] in ("first", "pooled")
    assert pose_error(rescued.T, world.poses[q.name])[0] < 1e-3
