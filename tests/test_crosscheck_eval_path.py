"""`crosscheck --eval-path`: the parts that need no upstream code (the pycolmap 0.4 stand-in that
serves the original's PoseEstimator against the project's PnP, the per-query comparison), and the
whole path against the original where a DeViLoc checkout is named by DEVILOC_UPSTREAM."""
import os
from pathlib import Path

import numpy as np
import pytest

from deviloc_jax.cameras import Camera, qvec_to_rotmat
from deviloc_jax.crosscheck.eval_path import (TOLERANCES, QueryOutput, _pycolmap_04, compare_outputs,
                                              run_eval_path)
from deviloc_jax.pnp import PnPOptions, estimate_pose

# evaluate.py's PoseEstimator.forward options with configs/cambridge.yml (ransac_thr 20)
EVAL_OPTIONS = {"ransac": {"max_error": 20, "max_num_trials": 10000, "confidence": 0.99999}}
EVAL_REFINEMENT = {"refine_focal_length": False, "refine_extra_params": False}


def _scene(seed: int = 3, n: int = 400, outliers: float = 0.6):
    """A SIMPLE_RADIAL query seeing n world points, a fraction of the 2D points replaced by
    uniform outliers. Returns (camera line, Camera, pts2d [M, 2] matcher convention, pts3d)."""
    rng = np.random.default_rng(seed)
    line = "q SIMPLE_RADIAL 1920 1080 1600 960 540 0.01"
    _, cam = Camera.from_line(line)
    R = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    R *= np.sign(np.linalg.det(R))
    t = np.array([0.3, -0.2, 4.0])
    X = rng.uniform(-3, 3, (n, 3))
    Xc = X @ R.T + t
    X, Xc = X[Xc[:, 2] > 0.5], Xc[Xc[:, 2] > 0.5]
    xy = Xc[:, :2] / Xc[:, 2:]
    xy = xy * (1 + 0.01 * (xy ** 2).sum(1, keepdims=True))
    uv = xy * 1600 + [960, 540] + rng.normal(0, 1.0, xy.shape)
    bad = rng.random(len(uv)) < outliers
    uv[bad] = rng.uniform([0, 0], [1920, 1080], (int(bad.sum()), 2))
    return line, cam, uv - 0.5, X


def test_the_project_pnp_runs_the_originals_ransac_and_refinement(monkeypatch):
    """The original's call (pycolmap 0.4 defaults under evaluate.py's options, through the
    stand-in) and `pnp.estimate_pose` with the preset's threshold hand pycolmap the same options
    and get the same pose and inliers; with today's pycolmap defaults the options differ."""
    import pycolmap

    line, cam, pts2d, pts3d = _scene()
    seen = []
    real = pycolmap.estimate_and_refine_absolute_pose

    def spy(p2, p3, camera, est, ref):
        seen.append((est.ransac.todict(), ref.todict(), np.array(p2)))
        return real(p2, p3, camera, est, ref)

    monkeypatch.setattr(pycolmap, "estimate_and_refine_absolute_pose", spy)
    pc = _pycolmap_04()
    e = line.split()
    orig = pc.absolute_pose_estimation(pts2d + 0.5, pts3d, pc.Camera(e[1], int(e[2]), int(e[3]),
                                                                     np.array(e[4:], float)),
                                       estimation_options=EVAL_OPTIONS, refinement_options=EVAL_REFINEMENT)
    port = estimate_pose(pts2d, pts3d, cam, PnPOptions(ransac=20))
    (est_o, ref_o, p2_o), (est_p, ref_p, p2_p) = seen
    assert est_o == est_p
    assert ref_o.keys() == ref_p.keys() and all(np.array_equal(ref_o[k], ref_p[k]) for k in ref_o)
    np.testing.assert_array_equal(p2_o, p2_p)          # the project adds COLMAP's 0.5 itself
    assert orig["success"] and orig["num_inliers"] == port.num_inliers > 50
    np.testing.assert_array_equal(orig["tvec"], port.T[:3, 3])
    np.testing.assert_allclose(qvec_to_rotmat(orig["qvec"]), port.T[:3, :3], atol=1e-12)
    today = pycolmap.AbsolutePoseEstimationOptions().ransac.todict()
    assert {k: today[k] for k in ("min_inlier_ratio", "min_num_trials")} != \
           {k: est_p[k] for k in ("min_inlier_ratio", "min_num_trials")}


def test_a_failed_pose_is_the_originals_failure():
    line, _, pts2d, pts3d = _scene(outliers=1.0, n=12)
    pc = _pycolmap_04()
    e = line.split()
    ret = pc.absolute_pose_estimation(pts2d[:2] + 0.5, pts3d[:2], pc.Camera(e[1], 1920, 1080, np.array(e[4:], float)),
                                      estimation_options=EVAL_OPTIONS, refinement_options=EVAL_REFINEMENT)
    assert ret == {"success": False}


def _output(rng, n=40, qt=4.0, T=None):
    cells = rng.choice(200, n, replace=False)
    pts2d = np.stack([cells % 20, cells // 20], 1) * qt + rng.uniform(-1, 1, (n, 2))
    T = np.eye(4) if T is None else T
    return QueryOutput(pts2d.astype(np.float32), rng.normal(size=(n, 3)).astype(np.float32),
                       rng.uniform(0.2, 1, n).astype(np.float32), 30, T)


def _failed(checks):
    return sorted(c.quantity for c in checks if not c.passed)


def test_compare_outputs_passes_equal_runs_and_names_each_difference():
    rng = np.random.default_rng(0)
    w = _output(rng)
    same = QueryOutput(w.pts2d.copy(), w.pts3d.copy(), w.conf.copy(), w.n_inliers, w.T.copy())
    checks = compare_outputs("t", {"a": same}, {"a": w}, 4.0, TOLERANCES)
    assert _failed(checks) == [] and len(checks) == 7

    moved = QueryOutput(w.pts2d, w.pts3d + np.float32(5 * TOLERANCES["pts3d"]), w.conf, w.n_inliers, w.T)
    assert _failed(compare_outputs("t", {"a": moved}, {"a": w}, 4.0, TOLERANCES)) == ["pts3d (m)"]

    fewer = QueryOutput(w.pts2d[1:], w.pts3d[1:], w.conf[1:], w.n_inliers - 1, w.T)
    assert _failed(compare_outputs("t", {"a": fewer}, {"a": w}, 4.0, TOLERANCES)) == [
        "2D-3D match cells (set and order)", "inliers"]

    order = np.roll(np.arange(len(w.pts2d)), 1)
    shuffled = QueryOutput(w.pts2d[order], w.pts3d[order], w.conf[order], w.n_inliers, w.T)
    assert _failed(compare_outputs("t", {"a": shuffled}, {"a": w}, 4.0, TOLERANCES)) == [
        "2D-3D match cells (set and order)"]   # values compared cell by cell still agree

    T = np.eye(4)
    T[:3, 3] = [0, 0, 2 * TOLERANCES["t_m"]]
    c, s = np.cos(np.radians(3 * TOLERANCES["R_deg"])), np.sin(np.radians(3 * TOLERANCES["R_deg"]))
    T[:2, :2] = [[c, -s], [s, c]]
    posed = QueryOutput(w.pts2d, w.pts3d, w.conf, w.n_inliers, T)
    assert _failed(compare_outputs("t", {"a": posed}, {"a": w}, 4.0, TOLERANCES)) == [
        "pose centre (m)", "pose rotation (deg)"]

    lost = QueryOutput(w.pts2d, w.pts3d, w.conf, w.n_inliers, None)
    assert _failed(compare_outputs("t", {"a": lost}, {"a": w}, 4.0, TOLERANCES)) == ["pose"]
    assert _failed(compare_outputs("t", {}, {"a": w}, 4.0, TOLERANCES)) == ["query localized by the project"]


def test_eval_path_needs_the_original():
    from deviloc_jax.cli import main

    assert main(["crosscheck", "--eval-path"]) == 2


@pytest.mark.skipif(not os.environ.get("DEVILOC_UPSTREAM"),
                    reason="DEVILOC_UPSTREAM is unset: the whole evaluation path against the original's evaluate.py "
                           "needs a TruongKhang/DeViLoc checkout (and DEVILOC_TOPICFM, its TopicFM submodule)")
def test_the_whole_evaluation_path_equals_the_original(tmp_path):
    from deviloc_jax.crosscheck import reference_dir
    from deviloc_jax.paths import default_datasets_dir

    results = run_eval_path(default_datasets_dir(), tmp_path, os.environ["DEVILOC_UPSTREAM"],
                            Path(reference_dir()) / "deviloc_random.ckpt",
                            topicfm_dir=os.environ.get("DEVILOC_TOPICFM"))
    checks = results["eval path cambridge"]
    assert checks and [(c.fixture, c.quantity, c.note) for c in checks if not c.passed] == []
