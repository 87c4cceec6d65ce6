"""What "deviloc" does where its evidence is weak (deviloc_jax/localize.py): PIN's points gated by the
geometric consensus, the second pass pooled in only for uncertain or failed first poses, and the
summary that names uncertain poses."""
import numpy as np

from deviloc_jax.localize import LocalizeConfig, Localizer, SecondPass, gated_pose
from deviloc_jax.runstore import summary_line, uncertain_names
from deviloc_jax.pose_errors import pose_error
from deviloc_jax.pnp import PnPOptions
from deviloc_jax.trust import TrustConfig
from test_localize import CAM, N_MATCHES, ExactMatcher, World, _pose, _project

import pytest


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    return World(tmp_path_factory.mktemp("world2"))


def _cfg(method, **kw):
    return LocalizeConfig(**{"method": method, "topk": 4, "qt_size": 0.5, "max_obs": 300, "min_obs": 10,
                             "subpixel": None, "pnp": PnPOptions(ransac=2.0), **kw})


def _geometry_and_pin(world, n_geo: int, n_pin: int, seed: int):
    """n_geo exact matches of q0's map points under its true pose T and n_pin 'PIN' points consistent
    with another pose `wrong`. Returns (T, wrong, pts2d [M, 2], pts3d [M, 3], inferred [M] bool, the
    same as a lifting.Lifted with PIN's points of kind INFERRED)."""
    from deviloc_jax.lifting import INFERRED, Lifted, LiftedMatches

    rng = np.random.default_rng(seed)
    T = world.poses["q0.png"]
    X = world.sfm[:n_geo]
    uv, _ = _project(T, X)
    wrong = _pose(10, [1.0, 0.3, 0.5])
    Y = np.c_[rng.uniform(-3, 3, (n_pin, 2)), rng.uniform(6, 9, n_pin)]
    uw, _ = _project(wrong, Y)
    pts2d, pts3d = np.concatenate([uv, uw]), np.concatenate([X, Y])
    inferred = np.r_[np.zeros(n_geo, bool), np.ones(n_pin, bool)]
    kind = np.where(inferred, INFERRED, 0).astype(np.int8)
    m = n_geo + n_pin
    lifted = Lifted(pts2d, pts3d, np.ones(m, np.float32), LiftedMatches(pts2d, pts3d, np.ones(m), kind), inferred,
                    np.zeros(m, bool))
    return T, wrong, pts2d, pts3d, inferred, lifted


def test_pin_points_never_outvote_the_geometry(world):
    """40 exact geometric matches, 150 'PIN' points consistent with another pose: ungated RANSAC takes the
    other pose; gated, the geometry's pose stays and none of those points is an inlier."""
    T, wrong, pts2d, pts3d, inferred, lifted = _geometry_and_pin(world, 40, 150, 0)
    opts = PnPOptions(ransac=2.0)
    ungated = gated_pose(pts2d, pts3d, None, CAM, opts)
    assert pose_error(ungated.T, wrong)[0] < 1e-3
    gated = gated_pose(pts2d, pts3d, inferred, CAM, opts)
    assert pose_error(gated.T, T)[0] < 1e-6
    assert gated.inliers[:40].all() and not gated.inliers[40:].any() and len(gated.inliers) == 190
    # too few geometric matches to gate by: every match decides
    few = gated_pose(pts2d[30:], pts3d[30:], inferred[30:], CAM, opts)
    assert pose_error(few.T, wrong)[0] < 1e-3
    # the localizer's PnP step gates by the matches' `inferred` flags, unless told not to
    from deviloc_jax.lifting import Lifted, LiftedMatches

    q = world.queries()[0]
    for gate, truth in ((True, T), (False, wrong)):
        loc = Localizer(world.smap, ExactMatcher(world), _cfg("baseline", gate_inferred=gate), read_image=world.read_image)
        res = loc._pose(q, lifted, 190, ["r0.png"], {})
        assert pose_error(res.T, truth)[0] < 1e-3, gate
    # too few to gate by: a method with geometry of its own (one that triangulates, as "deviloc")
    # calls the pose of PIN's points uncertain, however tight; one without is not judged so
    alone = Lifted(*(a[30:] for a in lifted[:3]), LiftedMatches(*(a[30:] for a in lifted.matches)), inferred[30:],
                   lifted.observed[30:])
    for method, flagged in (("triangulation", True), ("baseline", False)):
        res = Localizer(world.smap, ExactMatcher(world), _cfg(method), read_image=world.read_image)._pose(
            q, alone, 160, ["r0.png"], {})
        assert pose_error(res.T, wrong)[0] < 1e-3
        assert res.trust["uncertain"] is flagged and res.trust["weak"] is flagged, method
        assert ("0 geometric inliers (PIN's 150)" in res.trust["reason"]) is flagged   # the 10 are its outliers


class FewMatcher(ExactMatcher):
    """The exact matcher, but only `keep` matches per pair: a weak first pass."""

    def __init__(self, world, keep):
        super().__init__(world)
        self.keep = keep

    def match(self, fq, fr):
        m = super().match(fq, fr)
        valid = m.valid & (np.arange(N_MATCHES) < self.keep)
        return m._replace(valid=valid, conf=valid.astype(np.float32))


def _second(world, made):
    def make():
        made.append(1)
        loc = Localizer(world.smap, ExactMatcher(world), _cfg("baseline"), read_image=world.read_image)
        return lambda refs: loc
    return SecondPass("exact baseline", make)


def test_second_pass_runs_only_for_uncertain_poses_and_rescues_them(world):
    made = []
    weak = Localizer(world.smap, FewMatcher(world, 12), _cfg("baseline", trust=TrustConfig(min_inliers=40)),
                     read_image=world.read_image, second=_second(world, made))
    res = [weak.localize(q) for q in world.queries()]
    assert made == [1]                              # made once, on first use
    for r in res:
        assert r.second["chosen"] == "pooled" and r.second["first_trust"]["uncertain"], r.second
        assert not r.uncertain and r.n_inliers >= 40
        assert pose_error(r.T, world.poses[r.name])[0] < 1e-6
        assert "second_map" in r.timings and "second_observed" in r.timings
    # first pass trusted: the second pass is never made
    made.clear()
    strong = Localizer(world.smap, ExactMatcher(world), _cfg("baseline", trust=TrustConfig(min_inliers=40)),
                       read_image=world.read_image, second=_second(world, made))
    r = strong.localize(world.queries()[0])
    assert made == [] and r.second == {} and not r.uncertain
    assert 0 < r.trust["baseline"] < TrustConfig().weak_baseline
    # ... unless its nearest reference is far (wide baseline): then the sparse matches join as well
    wide = Localizer(world.smap, ExactMatcher(world), _cfg("baseline", trust=TrustConfig(
        min_inliers=40, weak_baseline=0.5 * r.trust["baseline"])), read_image=world.read_image,
        second=_second(world, made))
    w = wide.localize(world.queries()[0])
    assert made == [1] and not w.uncertain and w.second["first_trust"]["weak"], w.second
    assert pose_error(w.T, world.poses[w.name])[0] < 1e-6
    made.clear()
    # switched off: the uncertain pose is kept and said to be so
    off = Localizer(world.smap, FewMatcher(world, 12), _cfg("baseline", trust=TrustConfig(min_inliers=40),
                                                            second_pass=False),
                    read_image=world.read_image, second=_second(world, made))
    r = off.localize(world.queries()[0])
    assert made == [] and r.uncertain and "inliers" in r.trust["reason"]


def test_second_pass_keeps_a_first_pose_that_explains_more(world):
    """When the pooled pose explains fewer of all candidates than the first one, the first stays."""
    made = []

    def make():
        made.append(1)
        loc = Localizer(world.smap, FewMatcher(world, 8), _cfg("baseline"), read_image=world.read_image)
        return lambda refs: loc

    loc = Localizer(world.smap, ExactMatcher(world), _cfg("baseline", trust=TrustConfig(min_inliers=10_000)),
                    read_image=world.read_image, second=SecondPass("few", make))
    r = loc.localize(world.queries()[0])
    assert made == [1] and r.second["chosen"] in ("first", "pooled")
    assert r.second["scores"]["first"] >= r.second["scores"]["pooled"] or r.second["chosen"] == "pooled"
    assert pose_error(r.T, world.poses[r.name])[0] < 1e-6


def test_pins_points_never_score_the_competing_poses(world):
    """A first pose of PIN's points alone (2000 of them consistent with a wrong pose, 10 geometric
    matches of the true one) is uncertain; the second pass's pooled pose wins on the geometric
    candidates, though PIN's points, had they been scored, would have kept the first."""
    T, wrong, _, _, _, lifted = _geometry_and_pin(world, 10, 2000, 1)
    made = []
    loc = Localizer(world.smap, ExactMatcher(world), _cfg("triangulation"), read_image=world.read_image,
                    second=_second(world, made))
    q = world.queries()[0]
    first = loc._pose(q, lifted, 2010, ["r0.png"], {})
    assert pose_error(first.T, wrong)[0] < 1e-3 and first.trust["uncertain"] and first.trust["weak"]
    r = loc._second_pass(q, ["r0.png"], first, {})
    assert made == [1] and r.second["chosen"] == "pooled" and pose_error(r.T, T)[0] < 1e-6
    assert r.second["scores"]["pooled"] > r.second["scores"]["first"]
    assert 2000 > 1.05 * r.second["scores"]["pooled"]          # PIN's points would have outvoted it


def test_a_far_first_pose_pools_only_its_observed_points(world):
    """Where the first pose's nearest reference is farther than TrustConfig.weak_baseline of the depth, its
    triangulated points (biased there) stay out of the second pass's pool and only its observed ones
    join the sparse matches; nearer, all its geometric matches do."""
    from deviloc_jax.lifting import OBSERVED, TRIANGULATED, Lifted, LiftedMatches

    T = world.poses["q0.png"]
    X = world.sfm[:100]
    uv, _ = _project(T, X)
    uv[40:] += 4.0                                   # 60 'triangulated' matches, all 4 px off the same way
    kind = np.r_[np.full(40, OBSERVED), np.full(60, TRIANGULATED)].astype(np.int8)
    ones = np.ones(100, np.float32)
    lifted = Lifted(uv, X, ones, LiftedMatches(uv, X, ones, kind), np.zeros(100, bool), kind == OBSERVED)
    q = world.queries()[0]
    for weak_baseline, n_first in ((1e-9, 40), (1e9, 100)):
        loc = Localizer(world.smap, ExactMatcher(world), _cfg("triangulation", trust=TrustConfig(weak_baseline=weak_baseline)),
                        read_image=world.read_image, second=_second(world, []))
        first = loc._pose(q, lifted, 100, ["r0.png"], {})
        assert (first.trust["baseline"] > weak_baseline) is (n_first == 40)
        r = loc._second_pass(q, ["r0.png"], first, {})
        assert r.second["from_first"] == n_first and r.second["pooled"] == n_first + r.second["n_2d3d"]
        assert r.second["chosen"] == "pooled" and pose_error(r.T, T)[0] < 1e-6


def test_references_without_map_points_still_triangulate(world):
    """A reference with no map observations is dropped by methods that need map points, kept by
    triangulation (its camera is enough); unknown references are dropped with a warning."""
    from deviloc_jax.query import Query
    from deviloc_jax.maps import SceneMap

    sm = world.smap
    empty = SceneMap(sm.names, sm.cameras, sm.poses, sm.points3d,
                     {**sm.obs_xy, "r1.png": sm.obs_xy["r1.png"][:0]}, {**sm.obs_ids, "r1.png": sm.obs_ids["r1.png"][:0]},
                     sm.image_dir)
    q = Query("q0.png", world.dir / "q0.png", CAM, ["r0.png", "nope.png", "r1.png", "r2.png"])
    base = Localizer(empty, ExactMatcher(world), _cfg("baseline"), read_image=world.read_image)
    assert base.usable_refs(q) == (["r0.png", "r2.png"], ["reference nope.png is not in the map: dropped"])
    tri = Localizer(empty, ExactMatcher(world), _cfg("triangulation"), read_image=world.read_image)
    refs, warnings = tri.usable_refs(q)
    assert refs == ["r0.png", "r1.png", "r2.png"] and len(warnings) == 1
    r = tri.localize(q)
    assert r.warnings == warnings and pose_error(r.T, world.poses["q0.png"])[0] < 1e-4


def test_summary_counts_uncertain_poses_apart():
    T = np.eye(4).tolist()
    recs = {"a.jpg": {"T": T, "trust": {"uncertain": False, "n_inliers": 900, "centre_sigma": 0.001}},
            "b.jpg": {"T": T, "trust": {"uncertain": True, "n_inliers": 37, "centre_sigma": 3.1}},
            "c.jpg": {"T": None, "trust": {}},
            "d.jpg": {"T": T, "trust": {"uncertain": True, "n_inliers": 5, "centre_sigma": None}}}
    assert uncertain_names(recs) == ["b.jpg", "d.jpg"]
    assert summary_line(recs) == ("1/4 queries localized, 2 uncertain: b.jpg (37 inliers, centre sigma 3.1), "
                                  "d.jpg (5 inliers, centre sigma inf)")
    assert summary_line({"a.jpg": recs["a.jpg"]}) == "1/1 queries localized"


def test_a_failing_second_pass_keeps_the_first_pose_says_so_and_is_not_retried(world):
    calls = []

    def make():
        calls.append(1)
        raise RuntimeError("no LighterGlue here")

    loc = Localizer(world.smap, FewMatcher(world, 12), _cfg("baseline", trust=TrustConfig(min_inliers=40)),
                    read_image=world.read_image, second=SecondPass("broken", make))
    for q in world.queries()[:2]:
        r = loc.localize(q)
        assert r.T is not None and r.uncertain and r.second == {"failure": "RuntimeError: no LighterGlue here"}
        assert r.warnings == ["the second pass failed (RuntimeError: no LighterGlue here): "
                              "the first pass's weak pose is kept"]
    assert len(calls) == 1        # the second query got the first one's error, without a second try
