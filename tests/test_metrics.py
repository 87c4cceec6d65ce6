"""Results files, pose errors, recalls, the metrics JSON."""
import json
from pathlib import Path

import numpy as np
import pytest

from deviloc_jax.cameras import qvec_to_rotmat
from deviloc_jax.metrics import THRESHOLDS, build_report, evaluate, format_table, summarize, write_report
from deviloc_jax.pose_errors import direction_error_deg, pose_error, rotation_error_deg
from deviloc_jax.results import read_results, write_results


def read_report(path) -> dict:
    """A metrics JSON (`metrics.write_report`) with its null errors (failed queries) as float inf again."""
    rep = json.loads(Path(path).read_text())
    for q in rep.get("per_query", []):
        for k in ("t_cm", "R_deg"):
            if k in q and q[k] is None:
                q[k] = np.inf
    for k in ("median_t_cm", "median_R_deg"):
        if k in rep and rep[k] is None:
            rep[k] = np.inf
    return rep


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
    assert set(rep) == {"dataset", "scene", "method", "matcher", "topk", "n_queries", "n_failed", "failures", "median_t_cm",
                        "median_R_deg", "recall", "mean_2d3d_matches", "mean_inliers", "seconds_per_query",
                        "per_query"}
    assert set(rep["recall"]) == {k for k, _, _ in THRESHOLDS}
    assert rep["n_failed"] == 1 and rep["mean_2d3d_matches"] == 15.0
    write_report(tmp_path / "m.json", rep)
    raw = json.loads((tmp_path / "m.json").read_text())  # strict JSON (no Infinity tokens)
    assert raw["per_query"][3]["t_cm"] is None and raw["failures"] == {"unknown": 1}
    back = read_report(tmp_path / "m.json")
    assert back["per_query"][3]["t_cm"] == np.inf and back["median_t_cm"] == pytest.approx(18.5)
    table = format_table([rep])
    assert "| strecha | s | baseline | xfeat | 5 | 4 | 1 | 18.50 |" in table


def test_similarity_alignment_recovers_a_known_transform():
    from deviloc_jax.pose_errors import similarity_from_centres, transform_pose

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
    from deviloc_jax.metrics import format_lifting, lifting_report
    from deviloc_jax.pose_errors import reprojection_errors, reprojection_residuals

    cam = Camera("SIMPLE_RADIAL", 200, 100, (100.0, 100.0, 50.0, 0.1))
    T = _pose([1, 0, 0, 0], [0, 0, -2])                           # camera 2 m behind the origin
    X = np.array([[0.0, 0, 0], [0.2, -0.1, 1.0], [0, 0, -5.0]])   # the last one behind the camera
    uv = np.asarray(cam.to_pycolmap().img_from_cam((X + [0, 0, 2])[:2])) - 0.5
    err = reprojection_errors(np.r_[uv + [[3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0]]], X, cam, T)
    np.testing.assert_allclose(err[:2], [5.0, 0.0], atol=1e-9)
    assert np.isinf(err[2])
    res = reprojection_residuals(np.r_[uv + [[3.0, 4.0], [0.0, 0.0]], [[0.0, 0.0]]], X, cam, T)
    np.testing.assert_allclose(res[:2], [[-3.0, -4.0], [0.0, 0.0]], atol=1e-9)    # projection minus observation
    assert np.isinf(res[2]).all()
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
    from deviloc_jax.pose_errors import direction_error_deg, similarity_from_centres, transform_pose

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


def test_pose_auc():
    from deviloc_jax.pose_errors import pose_auc

    auc = pose_auc([3.0, np.inf, 1.0], (2, 5, 10, 1.5))
    assert list(auc) == ["auc@2", "auc@5", "auc@10", "auc@1.5"]
    # recall 0, 1/3, 2/3 at errors 0, 1, 3 (sorted), held flat to the threshold; trapezoids by hand
    assert auc["auc@2"] == pytest.approx((1 * (1 / 3) / 2 + 1 * 1 / 3) / 2, abs=1e-12)
    assert auc["auc@10"] == pytest.approx((0.5 / 3 + 2 * 0.5 + 7 * 2 / 3) / 10, abs=1e-12)
    assert auc["auc@1.5"] == pytest.approx((1 / 6 + 0.5 / 3) / 1.5, abs=1e-12)
    # an error exactly at the threshold is not yet recalled there
    assert pose_auc([1.0, 1.0], (1,)) == {"auc@1": 0.0}
    assert pose_auc([0.0, 2.0], (1, 4)) == {"auc@1": 0.5, "auc@4": pytest.approx((2 * 0.75 + 2 * 1.0) / 4)}
    assert pose_auc([np.inf], (1,)) == {"auc@1": 0.0}
    with pytest.raises(ValueError) as e:
        pose_auc([], (1,))
    assert str(e.value) == "pose_auc of no errors"


def test_results_file_details(tmp_path):
    T = _pose([0.5, 0.5, -0.5, 0.5], [0.1, -2.0, 1e-12])
    write_results(tmp_path / "r.txt", {"q/1.jpg": T})
    text = (tmp_path / "r.txt").read_text()
    assert text == "q/1.jpg " + " ".join(f"{v:.10g}" for v in [0.5, 0.5, -0.5, 0.5, *T[:3, 3]]) + "\n"
    write_results(tmp_path / "empty.txt", {})
    assert (tmp_path / "empty.txt").read_text() == ""
    (tmp_path / "c.txt").write_text("# hloc-style comment\n\n" + text + "b failed\n")
    assert list(read_results(tmp_path / "c.txt")) == ["q/1.jpg"]
    for bad, k in (("a 1 0 0 0 0 0 0\n\nb c\n", 3), ("a failed x\n", 1), ("a 1 0 0 0 0 0 0 9\n", 1),
                   ("a 1 0 0 0 x 0 0\n", 1)):
        (tmp_path / "bad.txt").write_text(bad)
        with pytest.raises(ValueError) as e:
            read_results(tmp_path / "bad.txt")
        line = bad.splitlines()[k - 1]
        assert str(e.value) == f"{tmp_path / 'bad.txt'}:{k}: expected 'name qw qx qy qz tx ty tz', got {line!r}"


def test_summary_and_evaluation_edges():
    # recalls are strict: an error exactly at a threshold is not within it
    s = summarize([0.05, 0.1, 0.25], [0.5, 2.0, 1.0])
    assert s["recall"] == {"5cm_1deg": 0.0, "10cm_2deg": 1 / 3, "5cm_5deg": 0.0, "0.25m_2deg": 1 / 3,
                           "0.5m_5deg": 1.0, "5m_10deg": 1.0}
    assert s["median_t_cm"] == pytest.approx(10.0) and s["median_R_deg"] == 1.0
    with pytest.raises(ValueError) as e:
        summarize([], [])
    assert str(e.value) == "no queries to summarize"
    gt = {"a": np.eye(4), "b": _pose([1, 0, 0, 0], [0, 0, 1])}
    errs, summ = evaluate({"a": np.eye(4), "b": np.eye(4), "x": np.eye(4)}, gt, queries=["b"])
    assert list(errs) == ["b"] and errs["b"] == (1.0, 0.0) and summ["median_t_cm"] == 100.0
    with pytest.raises(KeyError) as e:
        evaluate({}, gt, queries=["b", "c", "d", "e", "f"])
    assert e.value.args[0] == "4 queries have no ground truth, e.g. ['c', 'd', 'e']"


def test_report_json_and_table_exact(tmp_path):
    per_query = [{"name": "a", "t_cm": 2.0, "R_deg": 0.5, "n_2d3d": 100, "n_inliers": 40, "seconds": 1.5},
                 {"name": "b", "t_cm": np.inf, "R_deg": np.inf, "n_2d3d": 7, "n_inliers": 0, "seconds": 0.5},
                 {"name": "c", "t_cm": 4.0, "R_deg": 1.5, "n_2d3d": 13, "n_inliers": 5, "seconds": 2.5}]
    rep = build_report(dataset="d", scene="s", method="m", matcher="x", topk=np.int64(3), per_query=per_query)
    assert type(rep["topk"]) is int and rep["n_queries"] == 3 and rep["n_failed"] == 1
    assert (rep["median_t_cm"], rep["median_R_deg"]) == (4.0, 1.5)
    assert (rep["mean_2d3d_matches"], rep["mean_inliers"], rep["seconds_per_query"]) == (40.0, 15.0, 1.5)
    assert rep["per_query"] is per_query
    table = format_table([rep, {**rep, "scene": "t"}]).splitlines()
    assert table[0] == ("| dataset | scene | method | matcher | top-k | queries | failed | median t (cm) | "
                        "median R (deg) | 5cm_1deg | 10cm_2deg | 5cm_5deg | 0.25m_2deg | 0.5m_5deg | 5m_10deg | "
                        "2D-3D | inliers | s/query |")
    assert table[1] == "|" + "---|" * 18
    assert table[2] == "| d | s | m | x | 3 | 3 | 1 | 4.00 | 1.500 | 33.3 | 66.7 | 66.7 | 66.7 | 66.7 | 66.7 | 40 | 15 | 1.50 |"
    assert table[3].startswith("| d | t |") and len(table) == 4
    extra = {"neg": -np.inf, "nan": np.nan, "i": np.int64(4), "f": np.float32(0.5), "nest": ({"x": np.inf},),
             "median_R_deg": np.inf, "median_t_cm": np.inf}
    write_report(tmp_path / "m.json", {**rep, **extra})
    text = (tmp_path / "m.json").read_text()
    assert text.endswith("}\n") and text.startswith('{\n "dataset": "d",\n')
    raw = json.loads(text)
    assert (raw["neg"], raw["nan"], raw["i"], raw["f"], raw["nest"]) == (None, None, 4, 0.5, [{"x": None}])
    back = read_report(tmp_path / "m.json")
    assert back["median_R_deg"] == np.inf and back["median_t_cm"] == np.inf
    assert [q["t_cm"] for q in back["per_query"]] == [2.0, np.inf, 4.0]
    assert [q["R_deg"] for q in back["per_query"]] == [0.5, np.inf, 1.5]
    (tmp_path / "bare.json").write_text('{"scene": "s"}')
    assert read_report(tmp_path / "bare.json") == {"scene": "s"}


def test_float32_inputs_are_evaluated_in_float64():
    """Poses, points and errors often arrive as float32 (features, caches): every metric gives
    exactly what it gives for the same values in float64."""
    from deviloc_jax.cameras import Camera
    from deviloc_jax.metrics import lifting_report
    from deviloc_jax.pose_errors import nearest_rotation, pose_auc, reprojection_errors

    rng = np.random.default_rng(5)
    t, R = rng.uniform(0, 0.3, 6).astype(np.float32), rng.uniform(0, 3, 6).astype(np.float32)
    assert summarize(t, R) == summarize(t.astype(np.float64), R.astype(np.float64))
    assert summarize(t, R)["median_t_cm"] != float(np.median(t) * 100)        # float32 arithmetic differs
    e = rng.uniform(0, 20, 7).astype(np.float32)
    assert pose_auc(e, (5, 10)) == pose_auc(e.astype(np.float64), (5, 10))
    M = (_axis_angle([1, 2, 3], 30) + rng.normal(0, 1e-3, (3, 3))).astype(np.float32)
    np.testing.assert_array_equal(nearest_rotation(M), nearest_rotation(M.astype(np.float64)))
    cam = Camera("SIMPLE_RADIAL", 200, 100, (100.0, 100.0, 50.0, 0.1))
    T = _pose([0.9, 0.1, 0.2, -0.3], [1, 2, -3]).astype(np.float32)
    X = (rng.normal(size=(5, 3)) + [1, 2, 3]).astype(np.float32)
    uv = rng.uniform(0, 100, (5, 2)).astype(np.float32)
    np.testing.assert_array_equal(reprojection_errors(uv, X, cam, T),
                                  reprojection_errors(uv.astype(np.float64), X.astype(np.float64), cam,
                                                      T.astype(np.float64)))
    # any leading shape: [1, M, 3] points and [1, M, 2] keypoints are M matches
    np.testing.assert_array_equal(reprojection_errors(uv[None], X[None], cam, T), reprojection_errors(uv, X, cam, T))
    err = np.float32([1.0, 2.0000002, 3.0, 4.0000005])             # medians of an even count average
    rep32 = lifting_report(np.full(4, 3), np.full(4, 0.5, np.float32), err)
    assert rep32 == lifting_report(np.full(4, 3), np.full(4, 0.5), err.astype(np.float64))


def test_reprojection_errors_at_the_camera_plane():
    from deviloc_jax.cameras import Camera
    from deviloc_jax.pose_errors import reprojection_errors

    cam = Camera("PINHOLE", 100, 100, (100.0, 100.0, 50.0, 50.0))
    T = np.eye(4)
    X = np.array([[0.0, 0, 1e-9], [0.0, 0, 0.5], [0.0, 0, 2e-9]])   # at the 1e-9 limit (not in front), beyond
    err = reprojection_errors(np.full((3, 2), 49.5), X, cam, T)
    assert np.isinf(err[0]) and err[1] == 0.0 and err[2] == 0.0


def test_rank_correlation_of_two():
    from deviloc_jax.metrics import rank_correlation

    assert rank_correlation([1, 2], [3, 4]) == 1.0 and rank_correlation([1, 2], [4, 3]) == -1.0


def test_lifting_report_edges_and_format():
    from deviloc_jax.lifting import INFERRED, OBSERVED
    from deviloc_jax.metrics import format_lifting, lifting_report

    # errors exactly at 2 and 8 px are not within them; confidences exactly at a bin edge go up
    kind = np.array([OBSERVED] * 4 + [INFERRED] * 4)
    err = np.array([2.0, 2.5, 8.0, 8.5, 1.0, 2.0, 3.0, 4.0])
    conf = np.array([1, 1, 1, 1, 0.3, 0.5, 0.9, 1.0])
    rep = lifting_report(kind, conf, err)
    assert rep["observed"] == {"n": 4, "median_px": 5.25, "within_2px": 0.0, "within_8px": 0.5}
    assert rep["triangulated"] == {"n": 0, "median_px": None, "within_2px": None, "within_8px": None}
    assert [(b["conf"], b["n"]) for b in rep["inferred_by_conf"]] == [
        ("0.0-0.1", 0), ("0.1-0.3", 0), ("0.3-0.5", 1), ("0.5-0.7", 1), ("0.7-0.9", 0), ("0.9-1.0", 2)]
    assert format_lifting(rep) == "\n".join([
        "lifted matches under the true pose (px from their query keypoint):",
        "  observed           4  median    5.25  <2 px   0.0%  <8 px  50.0%",
        "  inferred           4  median    2.50  <2 px  25.0%  <8 px 100.0%",
        "  inferred by confidence: 0.3-0.5: 1.0 px (n 1), 0.5-0.7: 2.0 px (n 1), 0.9-1.0: 3.5 px (n 2)",
        "  inferred by confidence 5-quantile (lowest first): 1.0, 2.0, 3.0, 4.0 px; rank correlation +1.000"])
    # one confidence for all: no rank correlation; ties keep their input order in the quantiles
    rep = lifting_report(np.full(100, INFERRED), np.full(100, 0.5), np.arange(100.0))
    assert [b["median_px"] for b in rep["inferred_by_quantile"]] == [9.5, 29.5, 49.5, 69.5, 89.5]
    assert format_lifting(rep).endswith("9.5, 29.5, 49.5, 69.5, 89.5 px; rank correlation n/a")
    # two alternating confidences: stable order puts errors 1, 3, .., 19 first, then 0, 2, .., 18
    rep = lifting_report(np.full(20, INFERRED), np.tile([0.5, 0.4], 10), np.arange(20.0))
    assert [b["median_px"] for b in rep["inferred_by_quantile"]] == [4.0, 12.0, 9.5, 7.0, 15.0]


def test_failure_counts_keep_names_and_numbers():
    from deviloc_jax.metrics import failure_counts

    pnp = "PnP needs at least 4 finite 2D-3D matches, got {}"
    missing = "[Errno 2] No such file or directory: 'map/ref{}.jpg'"
    counts = failure_counts([pnp.format(3), pnp.format(0), pnp.format(3), missing.format(7), missing.format(12),
                             None, "LinAlgError: Singular matrix"])
    # alike messages count together, their varying number as its range; names and fixed numbers stay
    assert counts == {"PnP needs at least 4 finite 2D-3D matches, got 0 to 3": 3, missing.format(7): 1,
                      missing.format(12): 1, "unknown": 1, "LinAlgError: Singular matrix": 1}
    assert list(counts)[0].startswith("PnP") and failure_counts([pnp.format(2)] * 2) == {pnp.format(2): 2}
    assert failure_counts(["angle 0.5 deg", "angle 12.25 deg"]) == {"angle 0.5 to 12.25 deg": 2}


def test_read_results_refuses_a_zero_quaternion(tmp_path):
    (tmp_path / "z.txt").write_text("a 1 0 0 0 0 0 0\nb 0 0 0 0 1 2 3\n")
    with pytest.raises(ValueError, match=r"z\.txt:2: the quaternion qw qx qy qz of b has norm 0, not 1: expected"):
        read_results(tmp_path / "z.txt")
