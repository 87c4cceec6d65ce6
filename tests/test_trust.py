"""The pose's reliability (deviloc_jax/trust.py): the Jacobian, the covariance against the spread of
poses over noise draws, and the rule that calls a pose uncertain."""
import json

import numpy as np
import pytest

from deviloc_jax.cameras import Camera
from deviloc_jax.pnp import estimate_pose
from deviloc_jax.trust import TrustConfig, assess, pose_covariance, residual_jacobian

CAM = Camera("PINHOLE", 1600, 1200, (1000.0, 1000.0, 800.0, 600.0))


def _rot(w):
    import cv2

    return cv2.Rodrigues(np.asarray(w, np.float64))[0]


def _scene(n=300, seed=0):
    rng = np.random.default_rng(seed)
    R, c = _rot([0.1, -0.2, 0.05]), np.array([0.5, -0.3, -8.0])
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, -R @ c
    X = rng.uniform(-3, 3, (n, 3)) * [1, 1, 0.5]
    cam = X @ R.T + T[:3, 3]
    K = CAM.K_center()
    uv = cam @ K.T
    return T, X, uv[:, :2] / uv[:, 2:]


def test_jacobian_matches_finite_differences():
    T, X, _ = _scene(50)
    proj, J, _ = residual_jacobian(T, X, 1000.0)
    eps = 1e-6
    for k in range(6):
        d = np.zeros(6)
        d[k] = eps
        R2 = _rot(d[:3]) @ T[:3, :3]
        c2 = -T[:3, :3].T @ T[:3, 3] + d[3:]
        T2 = np.eye(4)
        T2[:3, :3], T2[:3, 3] = R2, -R2 @ c2
        numeric = (residual_jacobian(T2, X, 1000.0)[0] - proj) / eps
        np.testing.assert_allclose(numeric, J[:, :, k], rtol=0, atol=2e-3 * np.abs(J[:, :, k]).max())


def test_centre_sigma_predicts_the_spread_of_poses_over_noise():
    T, X, uv = _scene()
    rng = np.random.default_rng(1)
    centres, sigmas, rots = [], [], []
    for _ in range(150):
        obs = uv + rng.normal(0, 1.0, uv.shape)
        pnp = estimate_pose(obs, X, CAM)
        centres.append(-pnp.T[:3, :3].T @ pnp.T[:3, 3])
        t = assess(pnp.T, obs, X, CAM, pnp.inliers)
        sigmas.append(t.centre_sigma)
        rots.append(t.rotation_sigma_deg)
    spread = np.sqrt(np.linalg.eigvalsh(np.cov(np.array(centres).T)).max())
    assert 0.75 < np.median(sigmas) / spread < 1.33, (np.median(sigmas), spread)
    assert not t.uncertain and t.reason == "" and t.inlier_ratio == 1.0
    assert 0 < np.median(rots) < 0.1


def test_covariance_scales_with_the_noise_and_is_infinite_when_unfixed():
    T, X, uv = _scene()
    rng = np.random.default_rng(2)
    noise = rng.normal(0, 1.0, uv.shape)
    c1, s1 = pose_covariance(T, uv + noise, X, CAM)
    c4, s4 = pose_covariance(T, uv + 4 * noise, X, CAM)
    assert s4 == pytest.approx(4 * s1, rel=1e-6)
    np.testing.assert_allclose(c4, 16 * c1, rtol=1e-6)
    cov, _ = pose_covariance(T, uv[:3], X[:3], CAM)
    assert np.isinf(cov).all()


def test_the_rule_names_what_failed():
    T, X, uv = _scene(300)
    obs = uv + np.random.default_rng(3).normal(0, 1.0, uv.shape)
    inl = np.ones(len(X), bool)
    good = assess(T, obs, X, CAM, inl)
    assert not good.uncertain
    few = assess(T, obs[:20], X[:20], CAM, inl[:20])
    assert few.uncertain and "20 inliers" in few.reason
    loose = assess(T, obs, X, CAM, inl, TrustConfig(max_centre_sigma=1e-6))
    assert loose.uncertain and loose.reason.startswith("centre sigma")
    rot = assess(T, obs, X, CAM, inl, TrustConfig(max_rotation_sigma_deg=1e-6))
    assert rot.uncertain and "rotation sigma" in rot.reason
    weak = assess(T, obs, X, CAM, inl, TrustConfig(weak_centre_sigma=1e-6))
    assert weak.weak and not weak.uncertain
    assert not assess(T, obs, X, CAM, inl, TrustConfig(weak_centre_sigma=1.0)).weak and few.weak
    half = inl.copy()
    half[::2] = False
    assert assess(T, obs, X, CAM, half).inlier_ratio == 0.5 and not assess(T, obs, X, CAM, half).uncertain
    # most of the evidence disagrees (the same 75 inliers of 300 matches, then of 500): uncertain, and says so
    quarter = np.arange(len(X)) % 4 == 0
    assert not assess(T, obs, X, CAM, quarter).uncertain
    more = np.r_[quarter, np.zeros(200, bool)]
    crowd = assess(T, np.r_[obs, obs[:200]], np.r_[X, X[:200] + 1.0], CAM, more)
    assert crowd.inlier_ratio == 0.15 and crowd.uncertain and crowd.reason == "inlier ratio 0.15"


def test_a_far_nearest_reference_makes_the_pose_weak():
    """The nearest reference's distance over the depth is the baseline; beyond weak_baseline the pose is
    weak (the second pass runs) though not uncertain; no references given, no baseline."""
    from deviloc_jax.cameras import camera_center

    T, X, uv = _scene(300)
    obs = uv + np.random.default_rng(3).normal(0, 1.0, uv.shape)
    inl = np.ones(len(X), bool)
    c = camera_center(T)
    depth = assess(T, obs, X, CAM, inl).depth
    refs = c + np.array([[0.3 * depth, 0, 0], [0, -0.5 * depth, 0]])
    near = assess(T, obs, X, CAM, inl, ref_centres=refs)
    assert near.baseline == pytest.approx(0.3) and not near.weak
    far = assess(T, obs, X, CAM, inl, TrustConfig(weak_baseline=0.25), ref_centres=refs)
    assert far.weak and not far.uncertain and far.reason == ""
    assert np.isnan(assess(T, obs, X, CAM, inl).baseline)
    assert json.loads(json.dumps(far.record()))["baseline"] == pytest.approx(0.3)


def test_a_pose_of_pins_points_alone_is_uncertain():
    """Given PIN's points (inferred), a pose whose other inliers number fewer than min_geometric rests
    on PIN's regression alone: uncertain (and weak), however tight; min_geometric of them suffice, an
    outlier among them does not count, and without inferred (methods without geometry) the rule is off."""
    T, X, uv = _scene(300)
    obs = uv + np.random.default_rng(3).normal(0, 1.0, uv.shape)
    inl = np.ones(len(X), bool)
    inferred = np.ones(len(X), bool)
    inferred[:12] = False
    enough = assess(T, obs, X, CAM, inl, inferred=inferred)
    assert not enough.uncertain and enough.reason == ""
    short = inl.copy()
    short[0] = False                                   # one of the 12 is an outlier: 11 geometric inliers
    alone = assess(T, obs, X, CAM, short, inferred=inferred)
    assert alone.uncertain and alone.weak and alone.reason == "11 geometric inliers (PIN's 288)"
    assert alone.centre_sigma == pytest.approx(enough.centre_sigma, rel=0.05)    # as tight as the other
    assert not assess(T, obs, X, CAM, short).uncertain
    assert not assess(T, obs, X, CAM, short, inferred=np.zeros(len(X), bool)).uncertain    # no PIN in it
    assert assess(T, obs, X, CAM, inl, TrustConfig(min_geometric=13), inferred=inferred).uncertain


def test_a_pose_most_of_its_geometry_disagrees_with_is_uncertain():
    """Given PIN's points, a pose that fewer than min_geometric_ratio of its geometric matches agree
    with is what PIN's points carried, however many of the geometric ones agree and however tight:
    uncertain. At the ratio it is not, nor where no PIN point is an inlier (nothing outvoted them)."""
    T, X, uv = _scene(400)
    obs = uv + np.random.default_rng(3).normal(0, 1.0, uv.shape)
    inferred = np.zeros(len(X), bool)
    inferred[100:] = True                              # 100 geometric matches, 300 of PIN's
    inl = np.ones(len(X), bool)
    inl[26:100] = False                                # 26 of the geometric ones agree
    carried = assess(T, obs, X, CAM, inl, inferred=inferred)
    assert carried.geometric_inlier_ratio == pytest.approx(0.26) and carried.inlier_ratio > 0.8
    assert carried.uncertain and carried.weak and carried.reason == "geometric inlier ratio 0.26 (PIN's 300 inliers)"
    inl[26] = True                                     # 27 of 100: at the ratio
    assert not assess(T, obs, X, CAM, inl, inferred=inferred).uncertain
    only_geo = np.arange(len(X)) < 26                  # PIN's points all outliers (the other rules relaxed)
    low = assess(T, obs, X, CAM, only_geo, TrustConfig(min_inliers=1, min_inlier_ratio=0.0), inferred=inferred)
    assert low.reason == "" and low.geometric_inlier_ratio == pytest.approx(0.26)
    assert np.isnan(assess(T, obs, X, CAM, inl).geometric_inlier_ratio)
    assert json.loads(json.dumps(carried.record()))["geometric_inlier_ratio"] == pytest.approx(0.26)


def test_record_is_json_with_null_for_infinite_sigmas():
    T, X, uv = _scene(10)
    t = assess(T, uv[:3], X[:3], CAM, np.ones(3, bool))
    rec = json.loads(json.dumps(t.record(), allow_nan=False))
    assert rec["centre_sigma"] is None and rec["rotation_sigma_deg"] is None and rec["uncertain"] is True
    assert rec["n_inliers"] == 3


def test_too_few_triangulated_points_make_the_pose_weak():
    """For a method that triangulates, a pose with fewer than min_geometric triangulated matches (one
    usable reference) is weak, though not uncertain; min_geometric of them, or no count given, are not."""
    T, X, uv = _scene(300)
    obs = uv + np.random.default_rng(3).normal(0, 1.0, uv.shape)
    inl = np.ones(len(X), bool)
    none = assess(T, obs, X, CAM, inl, triangulated=0)
    assert none.weak and not none.uncertain and none.reason == ""
    assert assess(T, obs, X, CAM, inl, triangulated=11).weak
    assert not assess(T, obs, X, CAM, inl, triangulated=12).weak
    assert not assess(T, obs, X, CAM, inl).weak
