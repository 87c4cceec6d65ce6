"""Results files, pose errors, recalls, the metrics JSON."""
import json

import numpy as np
import pytest

from deviloc_jax.cameras import qvec_to_rotmat
from deviloc_jax.metrics import (THRESHOLDS, build_report, direction_error_deg, evaluate, format_table, pose_error,
                                 read_report, read_results, rotation_error_deg, summarize, write_report,
                                 write_results)


def _pose(q, c):
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat(q)
    T[:3, 3] = -T[:3, :3] @ np.asarray(c, float)
    return T


def test_results_roundtrip(tmp_path):
    poses = {"db/a.jpg": _pose([0.9, 0.1, 0.2, -0.3], [1, 2, 3]), "b.png": np.eye(4)}
    write_results(tmp_path / "r.txt", poses)
    lines = (tmp_path / "r.txt").read_text().splitlines()
    assert lines[1] == "b.png 1 0 0 0 0 0 0"
    back = read_results(tmp_path / "r.txt")
    assert list(back) == list(poses)
    for n in poses:
        np.testing.assert_allclose(back[n], poses[n], atol=1e-8)
    (tmp_path / "bad.txt").write_text("x 1 0 0\n")
    with pytest.raises(ValueError, match="expected 'name qw"):
        read_results(tmp_path / "bad.txt")
    # a pose worked out by hand: 90 deg about z, camera centre (1, 2, 3): q = (cos 45, 0, 0, sin 45),
    # t = -R c = -(-2, 1, 3)
    T = np.eye(4)
    T[:3, :3] = [[0, -1, 0], [1, 0, 0], [0, 0, 1]]
    T[:3, 3] = [2, -1, -3]
    write_results(tmp_path / "z.txt", {"z.jpg": T})
    name, *vals = (tmp_path / "z.txt").read_text().split()
    assert name == "z.jpg"
    np.testing.assert_allclose([float(v) for v in vals], [np.sqrt(0.5), 0, 0, np.sqrt(0.5), 2, -1, -3], atol=1e-9)
    (tmp_path / "f.txt").write_text("a 1 0 0 0 0 0 0\nb failed\n")
    assert list(read_results(tmp_path / "f.txt")) == ["a"]


def _axis_angle(axis, deg):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    h = np.radians(deg) / 2
    return qvec_to_rotmat([np.cos(h), *(np.sin(h) * axis)])


def test_pose_error_values():
    gt = _pose([1, 0, 0, 0], [0, 0, 0])
    est = _pose([np.cos(np.radians(5)), 0, np.sin(np.radians(5)), 0], [0.03, 0.04, 0])  # 10 deg about y
    t, r = pose_error(est, gt)
    assert t == pytest.approx(0.05) and r == pytest.approx(10.0)
    # away from the identity: centres, not translations, are compared, and R_gt^T R_est is used
    R_gt, c_gt = _axis_angle([1, 2, 3], 40), np.array([20.0, -10.0, 50.0])
    R_est, c_est = _axis_angle([1, 2, 3], 40) @ _axis_angle([0, 0, 1], 3), c_gt + [0.0, 0.3, -0.4]
    T_gt, T_est = np.eye(4), np.eye(4)
    T_gt[:3, :3], T_gt[:3, 3] = R_gt, -R_gt @ c_gt
    T_est[:3, :3], T_est[:3, 3] = R_est, -R_est @ c_est
    t, r = pose_error(T_est, T_gt)
    assert t == pytest.approx(0.5, abs=1e-12) and r == pytest.approx(3.0, abs=1e-9)
    assert np.linalg.norm(T_est[:3, 3] - T_gt[:3, 3]) > 1.0      # the translations differ far more
    # the same 3 deg applied on the world side
    R_est2 = _axis_angle([0, 0, 1], 3) @ R_gt
    T_est[:3, :3] = R_est2
    assert pose_error(T_est, T_gt)[1] == pytest.approx(3.0, abs=1e-9)
    T_est[:3, :3] = R_gt.T                                       # transposed: 80 deg, not 0
    assert pose_error(T_est, T_gt)[1] == pytest.approx(80.0, abs=1e-9)


def test_rotation_error_is_exact_for_small_and_large_angles():
    """Ground-truth rotations orthonormal only to ~1e-6 (Strecha) and 0.02 deg errors: arccos of
    the trace gives 0 or ~0.06 deg; the exact angle comes back."""
    rng = np.random.default_rng(0)
    R = _axis_angle([0.3, -1, 0.2], 70)
    R_noisy = R + rng.normal(0, 1e-6, (3, 3))
    for deg in (0.0, 0.002, 0.02, 0.5, 179.9):
        est = R @ _axis_angle([1, 1, 0], deg)
        assert rotation_error_deg(est, R_noisy) == pytest.approx(deg, abs=2e-4)
    assert rotation_error_deg(R @ _axis_angle([1, 0, 0], 180), R) == pytest.approx(180.0, abs=1e-9)
    assert direction_error_deg([1, 0, 0], [np.cos(1e-7), np.sin(1e-7), 0]) == pytest.approx(np.degrees(1e-7), rel=1e-6)
    assert direction_error_deg([1, 0, 0], [-1, 0, 0]) == pytest.approx(180.0)


def test_summary_with_failures_and_report_keys(tmp_path):
    t = [0.01, 0.07, 0.3, np.inf]
    R = [0.5, 1.5, 4.0, np.inf]
    s = summarize(t, R)
    assert s["median_t_cm"] == pytest.approx(18.5)
    assert s["recall"] == {"5cm_1deg": 0.25, "10cm_2deg": 0.5, "5cm_5deg": 0.25, "0.25m_2deg": 0.5,
                           "0.5m_5deg": 0.75, "5m_10deg": 0.75}
    gt = {"a": np.eye(4), "b": np.eye(4)}
    errs, summ = evaluate({"a": np.eye(4)}, gt)
    assert errs["b"] == (np.inf, np.inf) and summ["recall"]["5m_10deg"] == 0.5
    per_query = [{"name": n, "t_cm": 100 * a, "R_deg": b, "n_2d3d": 10 * i, "n_inliers": i, "seconds": 1.0}
                 for i, (n, a, b) in enumerate(zip("wxyz", t, R))]
    rep = build_report(dataset="strecha", scene="s", method="baseline", matcher="xfeat", topk=5, per_query=per_query)
    assert set(rep) == {"dataset", "scene", "method", "matcher", "topk", "n_queries", "n_failed", "median_t_cm",
                        "median_R_deg", "recall", "mean_2d3d_matches", "mean_inliers", "seconds_per_query",
                        "per_query"}
    assert set(rep["recall"]) == {k for k, _, _ in THRESHOLDS}
    assert rep["n_failed"] == 1 and rep["mean_2d3d_matches"] == 15.0
    write_report(tmp_path / "m.json", rep)
    raw = json.loads((tmp_path / "m.json").read_text())  # strict JSON (no Infinity tokens)
    assert raw["per_query"][3]["t_cm"] == "inf"
    back = read_report(tmp_path / "m.json")
    assert back["per_query"][3]["t_cm"] == np.inf and back["median_t_cm"] == pytest.approx(18.5)
    table = format_table([rep])
    assert "| strecha | s | baseline | xfeat | 5 | 4 | 1 | 18.50 |" in table


def test_similarity_alignment_recovers_a_known_transform():
    from deviloc_jax.metrics import similarity_from_centres, transform_pose

    rng = np.random.default_rng(0)
    R = _axis_angle([0.3, 1, -0.2], 35)
    s, t = 2.5, np.array([1.0, -2, 0.5])
    poses = [_pose(rng.normal(size=4), rng.normal(size=3) * 3) for _ in range(5)]
    moved = [transform_pose(T, s, R, t) for T in poses]
    from deviloc_jax.cameras import camera_center

    s2, R2, t2 = similarity_from_centres([camera_center(T) for T in poses], [camera_center(T) for T in moved])
    assert s2 == pytest.approx(s) and np.allclose(R2, R) and np.allclose(t2, t)
    for T, M in zip(poses, moved):      # the moved camera sees the moved world as the original saw it
        X = rng.normal(size=3)
        np.testing.assert_allclose(M[:3, :3] @ (s * R @ X + t) + M[:3, 3], s * (T[:3, :3] @ X + T[:3, 3]), atol=1e-9)
    with pytest.raises(ValueError, match=">= 3"):
        similarity_from_centres(np.zeros((2, 3)), np.zeros((2, 3)))


def test_lifting_report_and_reprojection_errors():
    from deviloc_jax.cameras import Camera
    from deviloc_jax.lifting import INFERRED, OBSERVED, TRIANGULATED
    from deviloc_jax.metrics import format_lifting, lifting_report, reprojection_errors

    cam = Camera("SIMPLE_RADIAL", 200, 100, (100.0, 100.0, 50.0, 0.1))
    T = _pose([1, 0, 0, 0], [0, 0, -2])                           # camera 2 m behind the origin
    X = np.array([[0.0, 0, 0], [0.2, -0.1, 1.0], [0, 0, -5.0]])   # the last one behind the camera
    uv = np.asarray(cam.to_pycolmap().img_from_cam((X + [0, 0, 2])[:2])) - 0.5
    err = reprojection_errors(np.r_[uv + [[3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0]]], X, cam, T)
    np.testing.assert_allclose(err[:2], [5.0, 0.0], atol=1e-9)
    assert np.isinf(err[2])
    kind = np.array([OBSERVED] * 2 + [TRIANGULATED] * 3 + [INFERRED] * 5)
    conf = np.array([1, 1, 1, 1, 1, 0.05, 0.2, 0.2, 0.95, 1.0])
    e = np.array([1.0, 3.0, 0.5, 1.5, 9.0, 30.0, 10.0, 20.0, 2.5, 1.0])
    rep = lifting_report(kind, conf, e)
    assert rep["observed"] == {"n": 2, "median_px": 2.0, "within_2px": 0.5, "within_8px": 1.0}
    assert rep["triangulated"] == {"n": 3, "median_px": 1.5, "within_2px": 2 / 3, "within_8px": 2 / 3}
    assert rep["inferred"]["n"] == 5 and rep["inferred"]["median_px"] == 10.0
    bins = {b["conf"]: (b["n"], b["median_px"]) for b in rep["inferred_by_conf"]}
    assert bins["0.0-0.1"] == (1, 30.0) and bins["0.1-0.3"] == (2, 15.0) and bins["0.9-1.0"] == (2, 1.75)
    assert bins["0.5-0.7"] == (0, None)
    # five equal-count bins of one point each, lowest confidence first (ties keep input order)
    assert [(b["conf"], b["n"], b["median_px"]) for b in rep["inferred_by_quantile"]] == [
        ("0.050-0.050", 1, 30.0), ("0.200-0.200", 1, 10.0), ("0.200-0.200", 1, 20.0), ("0.950-0.950", 1, 2.5),
        ("1.000-1.000", 1, 1.0)]
    assert rep["inferred_rank_corr"] == pytest.approx(-9.5 / np.sqrt(95.0), abs=1e-12)   # by hand, ties averaged
    text = format_lifting(rep)
    assert "  observed           2  median    2.00  <2 px  50.0%  <8 px 100.0%" in text
    assert "0.1-0.3: 15.0 px (n 2)" in text and "0.5-0.7" not in text
    assert "5-quantile (lowest first): 30.0, 10.0, 20.0, 2.5, 1.0 px; rank correlation -0.975" in text


def test_rank_correlation():
    from deviloc_jax.metrics import rank_correlation

    a = np.array([0.3, 0.1, 0.2, 0.9])
    assert rank_correlation(a, a ** 3) == pytest.approx(1.0) and rank_correlation(a, -a) == pytest.approx(-1.0)
    # ranks [1.5, 0, 1.5, 3] and [1, 0, 2, 3] (an infinite error ranks last): 4.5 / sqrt(4.5 * 5) by hand
    assert rank_correlation([2, 1, 2, 5], [1.0, 0.0, 2.0, np.inf]) == pytest.approx(4.5 / np.sqrt(4.5 * 5.0))
    assert rank_correlation([1, 1, 1], [1, 2, 3]) is None and rank_correlation([1], [2]) is None
    with pytest.raises(ValueError, match="3 values against 2"):
        rank_correlation([1, 2, 3], [1, 2])


def test_stage_seconds_and_report_timings():
    from deviloc_jax.metrics import stage_seconds

    recs = [{"timings": {"match": 1.0, "pnp": 0.5}}, {"timings": {"match": 3.0, "pin": 2.0}}]
    assert stage_seconds(recs) == {"match": 2.0, "pnp": 0.25, "pin": 1.0, "total": 3.25}


def test_alignment_from_three_float32_centres_is_computed_in_float64():
    """Three centres are enough; float32 inputs (poses read from files) are promoted, so the
    results agree with the float64 computation on the same values to float64 precision."""
    from deviloc_jax.metrics import direction_error_deg, similarity_from_centres, transform_pose

    rng = np.random.default_rng(3)
    R = _axis_angle([0.1, -0.4, 1.0], 20)
    src = rng.normal(size=(3, 3)).astype(np.float32) * 3
    dst = (1.7 * src.astype(np.float64) @ R.T + [0.5, 1.0, -2.0]).astype(np.float32)
    s, R2, t = similarity_from_centres(src, dst)
    s64, R64, t64 = similarity_from_centres(src.astype(np.float64), dst.astype(np.float64))
    assert s == s64 and np.array_equal(R2, R64) and np.array_equal(t, t64)
    assert s == pytest.approx(1.7, rel=1e-6)
    T = _pose(rng.normal(size=4), rng.normal(size=3)).astype(np.float32)
    M = transform_pose(T, s, R2, t)
    assert M.shape == (4, 4) and M.dtype == np.float64 and np.array_equal(M[3], [0, 0, 0, 1])
    np.testing.assert_array_equal(M, transform_pose(T.astype(np.float64), s, R2, t))
    a, b = np.float32([1, 2, 3]), np.float32([1, 2, 3.001])
    assert direction_error_deg(a, b) == direction_error_deg(a.astype(np.float64), b.astype(np.float64))
