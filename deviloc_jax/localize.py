"""Localization of query images against a SceneMap.

Per query: top-k references -> matcher (query vs each reference) -> observed points of
each reference -> 2D-3D matches by one of the lifting methods -> pycolmap PnP-RANSAC (PIN's
points gated by the pose of the geometric ones, `gated_pose`) -> the pose's trust (`trust`);
a weak or missing pose (far references included) gets a second pass (`SecondPass`: sparse matches pooled in).
The methods (`lifting.METHODS`) are described in deviloc_jax/lifting.py: "deviloc"
(observed + triangulated + PIN, CPA; the default), "pin-cpa" (the paper's), "pin-only",
"triangulation" and the hloc-style "baseline".

Every image's features are extracted once per run (kept in a bounded in-memory cache) and
matches are cached on disk per pair (npz; both in `caches`). Runs of many queries (settings,
resume, shards, the merged results) are `runstore`'s.
"""
from __future__ import annotations

import dataclasses
import hashlib
import os
import time
import traceback
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from .caches import LRU, load_matches, match_cache_name, save_matches
from .errors import DevilocError
from .images import ImageReadError, read_rgb
from .lifting import DEFAULT_METHOD, METHODS, PIN_BELOW
from .cameras import camera_center
from .maps import SceneMap
from .matching import MatchSet
from .pnp import PnPError, PnPOptions, estimate_pose
from .query import Query
from .subpixel import SubpixelConfig, SubpixelRefiner, grey
from .trust import TrustConfig, assess, centre_sigma_text
from .triangulation import TriangulationConfig


# the second pass keeps the first pose only when it explains this many times the candidates the pooled
# pose does: within a few percent the two explain the same (every candidate within the RANSAC threshold),
# and the pooled one rests on more, independent evidence (docs/results.md, "Hard queries")
SECOND_MARGIN = 1.05


@dataclass(frozen=True)
class LocalizeConfig:
    """Settings of the per-query pipeline.

    method: one of METHODS. topk: references per query (views padded to topk: one compile).
    qt_size: observed-assignment radius and CPA cell size, pixels (upstream qt_size).
    conf_thr: drop PIN matches with confidence <= conf_thr (methods with PIN).
    max_obs: observed points per reference (subsampled above). Views are padded to the
      smallest power of two (>= 256) holding the largest reference of the query, capped at
      max_obs: few distinct shapes (compiles), little padding for PIN's attention.
    min_obs: references observing min_obs points or fewer are skipped (upstream n_pts[0]: it keeps
      those with `len(pts3d_ids) > n_pts[0]`).
    pin_obs: observed points PIN attends to per reference (a seeded subsample beyond it; the
      observed assignment always sees max_obs). PIN's cost grows with keypoints x observed
      points, and the shipped PIN was trained with 1024.
    covis_clustering: localize against each covisible cluster of references, keep the
      pose with most inliers (upstream --covis_clustering).
    pnp: PnP-RANSAC options (the inlier threshold per dataset).
    triangulation: multi-view triangulation settings ("deviloc", "triangulation").
    pin_below: "deviloc" runs PIN only when the observed and triangulated matches of a query
      are fewer than this (0: always): where geometry alone gives that many, PIN's points,
      a few pixels off, cost accuracy (docs/results.md) and time.
    subpixel: Lucas-Kanade refinement of every match's query keypoint before lifting, the
      poorly placed matches dropped (`subpixel.SubpixelConfig`; None: matches as the matcher
      gives them).
    gate_inferred: "deviloc": PIN's points join the pose only where they agree with the pose of the
      geometric matches alone (observed, triangulated), when those number at least trust.min_geometric.
    trust: the rule that calls a pose uncertain (`trust.TrustConfig`).
    snap_affine: "deviloc": an observed match's query keypoint moves to where its map point is seen
      (`lifting.snapped_query_keypoints`): the 4 px snap alone lifted them 2.8-3.3 px off, the moved
      ones 0.6 px (fountain-wide, docs/results.md "Hard queries").
    second_pass: where the first pass gives no pose or a weak one (`trust.Trust.weak`), the query's robust sparse
      matches (XFeat + LighterGlue on the same references, lifted on a map of their neighbourhood,
      `assembly.second_pass`) are pooled with its
      geometric matches (its observed ones only, where its nearest reference is farther than
      trust.weak_baseline) and compete with the first pose (needs the Localizer's `second`, which
      `assembly.assemble` gives the methods with `lifting.MethodSpec.second_pass`).
    """

    method: str = DEFAULT_METHOD
    topk: int = 10
    qt_size: float = 4.0
    conf_thr: float = 0.1
    max_obs: int = 8192
    min_obs: int = 50
    pin_obs: int = 1024
    covis_clustering: bool = False
    pnp: PnPOptions = field(default_factory=PnPOptions)
    triangulation: TriangulationConfig = field(default_factory=TriangulationConfig)
    pin_below: int = PIN_BELOW
    subpixel: SubpixelConfig | None = field(default_factory=SubpixelConfig)
    gate_inferred: bool = True
    trust: TrustConfig = field(default_factory=TrustConfig)
    second_pass: bool = True
    snap_affine: bool = True

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {tuple(METHODS)}, got {self.method!r}")
        if self.topk < 1:
            raise ValueError(f"topk must be >= 1, got {self.topk}")


@dataclass
class QueryResult:
    """Outcome of one query. T is None when localization failed (failure says why).

    timings: seconds per stage: read (image files), extract, match (the matcher), subpixel,
      observed, triangulate, sample (PIN's features), pin, cpa, pnp; second_* the second pass's
      (second_map: making its map, paid by the first query that needs it).
    counts: matches lifted by each kind before CPA (observed, triangulated, inferred).
    pts2d/pts3d/conf/inliers: the final 2D-3D matches given to PnP (for pictures; not logged);
      inferred/observed: their `lifting.Lifted` flags (for the second pass; not logged).
    lifted: lifting.LiftedMatches before CPA (for diagnostics; not logged).
    traceback: of an unexpected error (not a DevilocError), for bug reports; logged.
    trust: `trust.Trust.record()` of the pose (empty when failed): inliers, inlier ratio, centre and
      rotation sigmas, uncertain and why.
    second: what the second pass did ({} when it did not run): n_2d3d (its sparse matches), pooled
      (matches given to its PnP), from_first (those of the first pass), chosen ("first" or "pooled"),
      first_trust, or failure.
    warnings: problems of this query that did not stop it (e.g. a reference dropped).
    """

    name: str
    T: np.ndarray | None
    refs: list[str]
    n_matches: int
    n_2d3d: int
    n_inliers: int
    timings: dict[str, float]
    counts: dict[str, int] = field(default_factory=dict)
    failure: str = ""
    traceback: str = ""
    pts2d: np.ndarray | None = None
    pts3d: np.ndarray | None = None
    conf: np.ndarray | None = None
    inliers: np.ndarray | None = None
    lifted: Any = None
    inferred: np.ndarray | None = None
    observed: np.ndarray | None = None
    trust: dict = field(default_factory=dict)
    second: dict = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)

    @property
    def uncertain(self) -> bool:
        """Localized, but its pose fails the reliability rule."""
        return self.T is not None and bool(self.trust.get("uncertain"))

    def log_record(self) -> dict:
        return {"name": self.name, "T": None if self.T is None else np.asarray(self.T).tolist(),
                "refs": self.refs, "n_matches": self.n_matches, "n_2d3d": self.n_2d3d,
                "n_inliers": self.n_inliers, "timings": self.timings, "counts": self.counts,
                "seconds": float(sum(self.timings.values())), "failure": self.failure,
                "trust": self.trust, "second": self.second, "warnings": self.warnings,
                **({"traceback": self.traceback} if self.traceback else {})}

    def progress_line(self) -> str:
        """One line for the terminal: matches -> 2D-3D -> inliers, seconds, sigma, verdict."""
        secs = sum(self.timings.values())
        head = f"{self.name}: {self.n_matches} matches -> {self.n_2d3d} 2D-3D -> {self.n_inliers} inliers, {secs:.1f} s"
        if self.T is None:
            return f"{head}: failed: {self.failure}"
        extra = f", second pass: {self.second['chosen']}" if self.second.get("chosen") else ""
        verdict = f"uncertain ({self.trust['reason']})" if self.uncertain else "ok"
        return f"{head}, centre sigma {centre_sigma_text(self.trust)}{extra}: {verdict}"


# ----------------------------------------------------------------- 2D-3D steps
def _lift_fn(pin_cfg, qt_size: float):
    from .lifting import lift_views
    from .xla_options import jit as xla_jit

    return xla_jit(lambda p, *a, dist=None: lift_views(p, pin_cfg, *a, qt_size=qt_size, dist=dist), options="attention")


def _add(timings: dict, stage: str, t0: float) -> None:
    """Adds the seconds since t0 to timings[stage]."""
    timings[stage] = timings.get(stage, 0.0) + time.perf_counter() - t0


class Localizer:
    """Localizes queries against `smap` with `matcher` (deviloc_jax.matching.Matcher).

    pin_params/pin_cfg: PIN weights and PINConfig (needed for deviloc and pin-only).
    cache_dir: folder for per-pair match caches (None: no disk cache).
    feature_cache_size: images whose features stay in memory (at least topk + 1, so that a
      query's references are still there when PIN samples them after matching).
    features: an LRU to keep them in instead, shared with whoever extracted them with this matcher
      (`sfm.sparse_features`: the second pass's maps), keyed by the image's resolved path.
    read_image: path -> image for matcher.extract (default: the matcher's own `read_image`).
    second: the sparse Localizer of cfg.second_pass (`SecondPass`; None: no second pass).
    """

    def __init__(self, smap: SceneMap, matcher, cfg: LocalizeConfig, pin_params=None, pin_cfg=None,
                 cache_dir: str | os.PathLike | None = None, feature_cache_size: int = 32, features: LRU | None = None,
                 read_image: Callable[[Path], np.ndarray] | None = None, second: "SecondPass | None" = None):
        uses_pin = METHODS[cfg.method].pin
        if uses_pin and (pin_params is None or pin_cfg is None):
            raise ValueError(f"method {cfg.method!r} needs PIN weights (pin_params, pin_cfg)")
        if pin_cfg is not None and uses_pin and pin_cfg.dim_feat != matcher.dim_feat:
            raise ValueError(f"PIN expects {pin_cfg.dim_feat}-d features but matcher {matcher.name} gives "
                             f"{matcher.dim_feat}-d: use PIN weights trained for this matcher")
        self.smap, self.matcher, self.cfg, self.second = smap, matcher, cfg, second
        self.pin_params, self.pin_cfg = pin_params, pin_cfg
        self.read_image = read_image or getattr(matcher, "read_image", read_rgb)
        self.cache_dir = None if cache_dir is None else Path(cache_dir) / "matches" / match_cache_name(matcher)
        self._digests: dict[Path, str] = {}
        self._feats = LRU(max(feature_cache_size, cfg.topk + 1)) if features is None else features
        self._grey = LRU(max(feature_cache_size, cfg.topk + 1))
        self._subpixel = (None if cfg.subpixel is None else
                          SubpixelRefiner(cfg.subpixel, getattr(matcher.config, "image_size", None)))
        # refined matches beside the matcher's own, keyed by the refinement's settings too
        self.subpixel_dir = (None if self.cache_dir is None or cfg.subpixel is None else self.cache_dir /
                             f"subpixel-{hashlib.sha256(repr(cfg.subpixel).encode()).hexdigest()[:10]}")
        self._obs = LRU(256)
        self._lift = _lift_fn(pin_cfg, cfg.qt_size) if uses_pin else None

    # ------------------------------------------------------------ features, matches
    def features(self, path: Path, timings: dict):
        """Matcher features of one image, extracted once and kept (LRU, keyed by the resolved path);
        the seconds of reading and extracting go to timings["read"] and timings["extract"]."""
        import jax

        key = str(Path(path).resolve())

        def make():
            t0 = time.perf_counter()
            image = self.read_image(path)
            _add(timings, "read", t0)
            if self._subpixel is not None:       # read once for both
                self._grey.get_or(key, lambda: grey(image, self._subpixel.image_size))
            t0 = time.perf_counter()
            out = jax.block_until_ready(self.matcher.extract(image))
            _add(timings, "extract", t0)
            return out

        return self._feats.get_or(key, make)

    def grey(self, path: Path, timings: dict):
        """The image `subpixel.grey` makes for the refinement, kept like the features (LRU)."""
        def make():
            t0 = time.perf_counter()
            out = grey(self.read_image(path), self._subpixel.image_size)
            _add(timings, "read", t0)
            return out

        return self._grey.get_or(str(Path(path).resolve()), make)

    def digest(self, path: Path) -> str:
        """Content hash of an image file, computed once per Localizer (names repeat across
        scenes, and a replaced file must not reuse the old file's matches)."""
        path = Path(path).resolve()
        if path not in self._digests:
            try:
                self._digests[path] = hashlib.sha256(path.read_bytes()).hexdigest()[:20]
            except OSError as e:
                raise ImageReadError(f"cannot read image {path}: {e}") from None
        return self._digests[path]

    def _pair_key(self, query: Query, rname: str) -> str:
        """Identifies a pair by both images' contents."""
        return f"{self.digest(query.image_path)}-{self.digest(self.smap.image_path(rname))}"

    def _match_path(self, key: str) -> Path | None:
        return None if self.cache_dir is None else self.cache_dir / f"{key}.npz"

    def match(self, query: Query, rname: str, timings: dict) -> MatchSet:
        """Matches query vs reference (numpy MatchSet), refined by cfg.subpixel, from the disk
        cache when there."""
        key = self._pair_key(query, rname)
        path = None if self.subpixel_dir is None else self.subpixel_dir / f"{key}.npz"
        m = None if self._subpixel is None else load_matches(path, key)
        if m is not None:
            return m
        m = load_matches(self._match_path(key), key)
        if m is None:
            fq = self.features(query.image_path, timings)
            fr = self.features(self.smap.image_path(rname), timings)
            t0 = time.perf_counter()
            m = self.matcher.match(fq, fr)
            m = MatchSet(*(np.asarray(x) for x in m))
            _add(timings, "match", t0)
            save_matches(self._match_path(key), key, m)
        if self._subpixel is None:
            return m
        gq, gr = self.grey(query.image_path, timings), self.grey(self.smap.image_path(rname), timings)
        t0 = time.perf_counter()
        m = self._subpixel(gq, gr, m)
        _add(timings, "subpixel", t0)
        save_matches(path, key, m)
        return m

    def observed(self, rname: str, size: int):
        return self._obs.get_or((rname, size), lambda: self.smap.observed(rname, size))

    def obs_size(self, refs: list[str]) -> int:
        """Padded observed-point count for these references (power-of-two bucket)."""
        n = max(len(self.smap.obs_ids[r]) for r in refs)
        return min(self.cfg.max_obs, max(256, 1 << (n - 1).bit_length()))

    # --------------------------------------------------------------- 2D-3D per method
    def _views(self, query: Query, refs: list[str], timings: dict):
        """Stacked, view-padded matcher outputs and observed points for `refs` (V = topk).

        Returns kq, kr [V, n, 2], valid, conf [V, n], o2d [V, P, 2], o3d [V, P, 3], ovalid [V, P]
        with n <= matcher.n_matches the power-of-two bucket of the largest valid count (the
        padding PIN would otherwise process) and P from `obs_size`.
        """
        V, N = self.cfg.topk, self.matcher.n_matches
        kq = np.zeros((V, N, 2), np.float32)
        kr = np.zeros((V, N, 2), np.float32)
        valid = np.zeros((V, N), bool)
        conf = np.zeros((V, N), np.float32)
        P = self.obs_size(refs)
        o2d = np.zeros((V, P, 2), np.float32)
        o3d = np.zeros((V, P, 3), np.float32)
        ovalid = np.zeros((V, P), bool)
        for v, r in enumerate(refs):
            m = self.match(query, r, timings)
            if m.kq.shape != (N, 2):
                raise ValueError(f"matcher returned {m.kq.shape} keypoints, expected ({N}, 2)")
            kq[v], kr[v], valid[v], conf[v] = m.kq, m.kr, m.valid, m.conf
            obs = self.observed(r, P)
            o2d[v], o3d[v], ovalid[v] = obs.xy, obs.xyz, obs.valid
        # MatchSets put valid entries first: cut the common padding to a power-of-two bucket
        counts = valid.sum(1)
        if all(valid[v, :c].all() for v, c in enumerate(counts)):
            n = min(N, max(256, 1 << (max(int(counts.max()), 1) - 1).bit_length()))
            kq, kr, valid, conf = kq[:, :n], kr[:, :n], valid[:, :n], conf[:, :n]
        return kq, kr, valid, conf, o2d, o3d, ovalid

    def _pin_inputs(self, refs: list[str], kr, o2d, timings: dict):
        """PIN's per-view inputs: features at kr [V, n, 2] and at the observed points, cameras."""
        V, C = self.cfg.topk, self.matcher.dim_feat
        kr_feats = np.zeros(kr.shape[:2] + (C,), np.float32)
        o_feats = np.zeros(o2d.shape[:2] + (C,), np.float32)
        K = np.tile(np.eye(3, dtype=np.float32), (V, 1, 1))
        T = np.tile(np.eye(4, dtype=np.float32), (V, 1, 1))
        dist = np.zeros((V, 8), np.float32)
        for v, r in enumerate(refs):
            fr = self.features(self.smap.image_path(r), timings)
            t0 = time.perf_counter()
            kr_feats[v] = np.asarray(self.matcher.sample(fr, kr[v]))
            o_feats[v] = np.asarray(self.matcher.sample(fr, o2d[v]))
            _add(timings, "sample", t0)
            cam = self.smap.cameras[r]
            _, dist[v] = cam.opencv()
            K[v], T[v] = cam.K_center(), self.smap.poses[r]
        return kr_feats, o_feats, K, T, (dist if np.any(dist) else None)

    def _pin(self, refs, kr, mask, timings: dict):
        """PIN's points for the keypoints in `mask` [V, N] only, compacted to a power-of-two
        bucket first (few shapes, no work on the rest), from at most cfg.pin_obs observed points
        per reference. Returns (pts3d [V, N, 3], conf [V, N])."""
        import jax

        V, N = mask.shape
        Q = min(self.cfg.pin_obs, self.obs_size(refs))
        o2d = np.zeros((V, Q, 2), np.float32)
        o3d = np.zeros((V, Q, 3), np.float32)
        ovalid = np.zeros((V, Q), bool)
        for v, r in enumerate(refs):
            obs = self.observed(r, Q)
            o2d[v], o3d[v], ovalid[v] = obs.xy, obs.xyz, obs.valid
        n = min(N, max(256, 1 << (max(int(mask.sum(1).max()), 1) - 1).bit_length()))
        order = np.argsort(~mask, axis=1, kind="stable")[:, :n]        # masked entries first
        sub_valid = np.take_along_axis(mask, order, 1)
        sub_kr = np.take_along_axis(kr, order[..., None], 1)
        kr_feats, o_feats, K, T, dist = self._pin_inputs(refs, sub_kr, o2d, timings)
        t0 = time.perf_counter()
        views = jax.block_until_ready(self._lift(self.pin_params, sub_kr, kr_feats, sub_valid, o2d, o3d, o_feats,
                                                 ovalid, K, T, dist=dist))
        _add(timings, "pin", t0)
        pts3d = np.zeros((V, N, 3), np.float32)
        conf = np.zeros((V, N), np.float32)
        rows = np.arange(V)[:, None]
        pts3d[rows, order] = np.where(sub_valid[..., None], np.asarray(views.pts3d), 0)
        conf[rows, order] = np.where(sub_valid, np.asarray(views.conf), 0)
        return pts3d, conf

    def matches_2d3d(self, query: Query, refs: list[str], timings: dict):
        """2D-2D matches of a query against `refs`, lifted by cfg.method (`lifting.lift_query`).

        Returns (lifting.Lifted, n_matches: valid 2D-2D matches over all references).
        """
        from .lifting import lift_query

        kq, kr, valid, _, o2d, o3d, ovalid = self._views(query, refs, timings)
        # PIN infers from a view's map points: views with min_obs or fewer get none of its points
        rich = np.zeros((len(kq), 1), bool)
        rich[: len(refs), 0] = [len(self.smap.obs_ids[r]) > self.cfg.min_obs for r in refs]
        lifted = lift_query(self.cfg.method, kq, kr, valid, o2d, o3d, ovalid, [self.smap.cameras[r] for r in refs],
                            np.stack([self.smap.poses[r] for r in refs]),
                            pin=lambda mask: self._pin(refs, kr, mask & rich, timings),
                            qt_size=self.cfg.qt_size, conf_thr=self.cfg.conf_thr,
                            triangulation=self.cfg.triangulation, pin_below=self.cfg.pin_below,
                            snap_affine=self.cfg.snap_affine,
                            timings=timings)
        return lifted, int(valid.sum())

    # ------------------------------------------------------------------- one query
    def usable_refs(self, query: Query) -> tuple[list[str], list[str]]:
        """The query's references this run can use, at most topk, and a warning for each one dropped: not
        in the map, its image missing, or (methods that need map points) observing min_obs points or
        fewer. "deviloc" and "triangulation" keep references without map points: triangulation needs
        only their cameras (PIN skips them)."""
        needs_points = not METHODS[self.cfg.method].triangulates
        refs, warnings = [], []
        for r in query.refs:
            if len(refs) == self.cfg.topk:
                break
            if r not in self.smap.obs_ids:
                warnings.append(f"reference {r} is not in the map: dropped")
            elif not self.smap.image_path(r).is_file():
                warnings.append(f"reference image {self.smap.image_path(r)} not found: dropped")
            elif needs_points and len(self.smap.obs_ids[r]) <= self.cfg.min_obs:
                continue          # upstream's rule: silently, as its evaluate.py does
            else:
                refs.append(r)
        return refs, warnings

    def localize(self, query: Query) -> QueryResult:
        """Pose of one query. Never raises for a problem of this query: a failed localization or
        any error in its matching, lifting or PnP is a QueryResult with T None and `failure`
        saying why (the seconds spent so far stay in its timings)."""
        timings: dict[str, float] = {}
        try:
            return self._localize(query, timings)
        except Exception as e:      # one query's trouble never ends a run
            expected = isinstance(e, DevilocError)
            return QueryResult(query.name, None, [], 0, 0, 0, timings,
                               failure=str(e) if expected else f"{type(e).__name__}: {e}",
                               traceback="" if expected else traceback.format_exc())

    def _pose(self, query: Query, lifted, n_matches: int, group: list[str], timings: dict) -> QueryResult:
        """PnP on one set of 2D-3D matches (`lifting.Lifted`), PIN's points gated (cfg.gate_inferred),
        and the pose's trust."""
        pts2d, pts3d, conf, matches, inferred, observed = lifted
        t0 = time.perf_counter()
        kw = dict(pts2d=pts2d, pts3d=pts3d, conf=conf, lifted=matches, inferred=inferred, observed=observed)
        counts = matches.counts()
        try:
            pnp = gated_pose(pts2d, pts3d, inferred if self.cfg.gate_inferred else None, query.camera, self.cfg.pnp,
                             self.cfg.trust.min_geometric)
            # a method with geometry of its own ("deviloc") does not trust a pose of PIN's points alone,
            # and calls one without triangulated points (a single usable reference) weak
            own = METHODS[self.cfg.method].triangulates
            trust = assess(pnp.T, pts2d, pts3d, query.camera, pnp.inliers, self.cfg.trust,
                           [camera_center(self.smap.poses[r]) for r in group], inferred if own else None,
                           counts["triangulated"] if own else None)
            res = QueryResult(query.name, pnp.T, group, n_matches, len(pts2d), pnp.num_inliers, timings,
                              counts, inliers=pnp.inliers, trust=trust.record(), **kw)
        except PnPError as e:
            res = QueryResult(query.name, None, group, n_matches, len(pts2d), 0, timings, counts,
                              failure=str(e), **kw)
        _add(timings, "pnp", t0)
        return res

    def _localize(self, query: Query, timings: dict) -> QueryResult:
        refs, warnings = self.usable_refs(query)
        groups = self.smap.covisibility_clusters(refs) if self.cfg.covis_clustering else [refs]
        best: QueryResult | None = None
        for group in groups:
            if not group:
                continue
            lifted, n_matches = self.matches_2d3d(query, group, timings)
            res = self._pose(query, lifted, n_matches, group, timings)
            if best is None or res.n_inliers > best.n_inliers:
                best = res
        if best is None:
            why = (f"none of its references {query.refs[:3]}... is usable" if warnings else
                   f"no reference of {query.refs[:3]}... observes more than {self.cfg.min_obs} points")
            best = QueryResult(query.name, None, refs, 0, 0, 0, timings, failure=why)
        if self.second is not None and self.cfg.second_pass and refs and (best.T is None or best.trust.get("weak")):
            best = self._second_pass(query, refs, best, timings)
        best.timings = timings
        best.warnings = warnings + best.warnings
        return best

    def _second_pass(self, query: Query, refs: list[str], first: QueryResult, timings: dict) -> QueryResult:
        """The query's sparse matches (the `second` Localizer on the same references) pooled with the
        first pass's geometric 2D-3D matches (PIN's left out; where the first pose's nearest reference is
        farther than TrustConfig.weak_baseline of the depth, its observed ones only: the triangulated
        points are biased there, docs/results.md "Hard queries"); its pose competes with the first one on
        every geometric candidate of both (inliers at the RANSAC threshold; PIN's points left out too):
        the first stays only when it explains SECOND_MARGIN times as many."""
        from .lifting import Lifted, LiftedMatches
        from .pose_errors import reprojection_errors

        sub: dict[str, float] = {}
        try:
            t0 = time.perf_counter()
            second = self.second(refs)       # the map of these references: made (or read) here
            _add(sub, "map", t0)
            sparse, n_sparse = second.matches_2d3d(query, refs, sub)
        except Exception as e:     # the second pass's trouble never costs the first pose, and is said
            why = str(e) if isinstance(e, DevilocError) else f"{type(e).__name__}: {e}"
            first.second = {"failure": why}
            first.warnings.append(f"the second pass failed ({why})" + ("" if first.T is None else
                                                                        ": the first pass's weak pose is kept"))
            return first
        finally:
            for k, v in sub.items():
                timings[f"second_{k}"] = timings.get(f"second_{k}", 0.0) + v
        # the first pass's geometric matches (PIN's left out) with their observed flags
        if first.pts2d is None:
            kq, p3, obs = np.zeros((0, 2), np.float32), np.zeros((0, 3), np.float32), np.zeros(0, bool)
        else:
            geo = ~first.inferred
            kq, p3, obs = first.pts2d[geo], first.pts3d[geo], first.observed[geo]
        # where the nearest reference is far (TrustConfig.weak_baseline) their triangulated points are biased
        # towards the references' side: only the observed ones are pooled
        pool = obs if self.cfg.trust.far(first.trust.get("baseline")) else np.ones(len(kq), bool)
        pts2d = np.concatenate([kq[pool], sparse.pts2d]).astype(np.float32)
        pts3d = np.concatenate([p3[pool], sparse.pts3d]).astype(np.float32)
        # for diagnostics: every match lifted before pooling, of both passes, with its kind
        raw = sparse.matches if first.lifted is None else LiftedMatches(
            *(np.concatenate([a, b]) for a, b in zip(first.lifted, sparse.matches)))
        pooled = self._pose(query, Lifted(pts2d, pts3d, np.ones(len(pts2d), np.float32), raw,
                                          np.zeros(len(pts2d), bool), np.concatenate([obs[pool], sparse.observed])),
                            first.n_matches + n_sparse, refs, timings)
        info = {"n_2d3d": int(len(sparse.pts2d)), "pooled": int(len(pts2d)), "from_first": int(pool.sum()),
                "first_trust": first.trust}
        if pooled.T is None:
            first.second = {**info, "chosen": "first", "failure": pooled.failure}
            return first
        if first.T is not None:    # both poses on every geometric candidate: the first pass's and the sparse ones
            # (PIN's points left out: they are what a pose of PIN's alone rests on, and they never outvote geometry)
            cand2d = np.concatenate([kq, sparse.pts2d])
            cand3d = np.concatenate([p3, sparse.pts3d])
            score = [int((reprojection_errors(cand2d, cand3d, query.camera, T) <= self.cfg.pnp.ransac).sum())
                     for T in (first.T, pooled.T)]
            info["scores"] = {"first": score[0], "pooled": score[1]}
            if score[0] > SECOND_MARGIN * score[1]:
                first.second = {**info, "chosen": "first"}
                return first
        pooled.second = {**info, "chosen": "pooled"}
        pooled.counts = {**(first.counts or {}), "sparse": int(len(sparse.pts2d))}
        return pooled


def gated_pose(pts2d, pts3d, inferred, camera, options: PnPOptions = PnPOptions(),
               min_geometric: int = TrustConfig.min_geometric):
    """PnP where PIN's points never outvote the geometry they disagree with.

    pts2d: [M, 2], pts3d: [M, 3] 2D-3D matches; inferred: [M] bool, PIN's (None: no gating); camera:
    the query's. With at least min_geometric other (observed, triangulated) matches that give a pose
    (fewer: no gate, and for a method that triangulates `trust.assess` calls such a pose uncertain), it comes first;
    PIN's points that reproject within the RANSAC threshold under it join them, and PnP runs on both.
    Returns pnp.PnPResult, its inlier mask over all M matches.
    """
    from .pose_errors import reprojection_errors

    geo = None if inferred is None else ~np.asarray(inferred, bool)
    if geo is None or geo.all() or geo.sum() < min_geometric:
        return estimate_pose(pts2d, pts3d, camera, options)
    try:
        first = estimate_pose(pts2d[geo], pts3d[geo], camera, options)
    except PnPError:        # the geometry alone gives no pose: nothing to gate by
        return estimate_pose(pts2d, pts3d, camera, options)
    agree = geo | (reprojection_errors(pts2d, pts3d, camera, first.T) <= options.ransac)
    pnp = estimate_pose(pts2d[agree], pts3d[agree], camera, options)
    inliers = np.zeros(len(pts2d), bool)
    inliers[np.flatnonzero(agree)] = pnp.inliers
    return dataclasses.replace(pnp, inliers=inliers)


class SecondPass:
    """The sparse Localizers of "deviloc"'s second pass, made on first use (runs whose queries never need
    it never pay).

    key: what identifies it in a run's settings (its matcher and maps); make: () -> (refs -> Localizer),
    the Localizer (method "sparse") for a weak query's references, on a map of their images and poses
    (`assembly.second_pass`: their neighbourhood's). A failed make (the matcher, its weights) is not
    retried: every later call raises the same error (a weights fetch that failed once would cost every
    weak query again); a failed map of one query's references fails that query's second pass only.
    """

    def __init__(self, key: str, make: Callable[[], Callable[[list[str]], "Localizer"]]):
        self.key, self._make, self._for_refs, self._error = key, make, None, None

    def __call__(self, refs: list[str]) -> "Localizer":
        if self._error is not None:      # afresh: re-raising the kept error would lengthen its traceback each time
            raise self._error.with_traceback(None)
        if self._for_refs is None:
            try:
                self._for_refs = self._make()
            except Exception as e:
                self._error = e
                raise
        return self._for_refs(refs)
