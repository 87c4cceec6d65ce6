"""`deviloc-jax gt-check` (eval/gt_check.py): leave-one-out resection on exact synthetic observations,
and the command's main path on the quarter-size Strecha scene (conftest.py) with a hard-set case."""
import json

import numpy as np
import pytest

from deviloc_jax.cli import main


@pytest.fixture(scope="module")
def exact():
    """(SceneMap, cameras, poses) of six synthetic views (120x160) whose observations are the exact
    projections of the true points under the poses (no noise, no outliers)."""
    from deviloc_jax.cameras import Camera
    from deviloc_jax.datasets.synthetic import make_scene
    from deviloc_jax.maps import SceneMap

    s = make_scene(3, n_mapping=6, n_queries=0, hw=(120, 160), obs_noise_px=0.0, outlier_ratio=0.0)
    names = [m.name for m in s.mapping]
    cameras = {m.name: Camera.from_K_center(m.K, 160, 120) for m in s.mapping}
    poses = {m.name: m.T.astype(np.float64) for m in s.mapping}
    smap = SceneMap(names, cameras, poses, s.points_true.astype(np.float64),
                    {m.name: xy.astype(np.float64) for m, xy in zip(s.mapping, s.obs_xy)},
                    {m.name: ids for m, ids in zip(s.mapping, s.obs_ids)}, None)
    return smap, cameras, poses


def test_leave_one_out_is_tight_on_exact_poses_and_finds_a_moved_camera(exact):
    """Exact observations: every camera comes back to its pose (measured ~1e-7 of a 10-unit depth).
    One camera's ground-truth centre moved by 0.037 units: that camera is resected that far from its
    (wrong) ground truth, farther than any other (its neighbours, which it helps triangulate, move
    less: measured 0.009-0.026)."""
    from deviloc_jax.eval.gt_check import MIN_VIEWS, leave_one_out

    smap, cameras, poses = exact
    loo = leave_one_out(smap, cameras, poses, progress=False)
    assert [r["min_views"] for r in loo] == list(MIN_VIEWS)
    for r in loo:
        assert [row["name"] for row in r["images"]] == smap.names and r["n_failed"] == 0
        for row in r["images"]:
            assert row["n_points"] >= 100 and row["n_inliers"] == row["n_points"]
            assert row["centre"] < 1e-5 and row["rotation_deg"] < 1e-4, row
            assert 5 < row["depth"] < 20 and abs(row["dx_px"]) < 1e-3 and abs(row["dy_px"]) < 1e-3
        assert r["worst_centre"] == max(row["centre"] for row in r["images"])

    moved = smap.names[2]
    offset = np.array([0.03, -0.02, 0.01])
    T = poses[moved].copy()
    T[:3, 3] -= T[:3, :3] @ offset                        # camera centre + offset, same rotation
    loo = leave_one_out(smap, cameras, {**poses, moved: T}, progress=False)
    for r in loo:
        centres = [row["centre"] for row in r["images"]]
        assert centres[2] == pytest.approx(np.linalg.norm(offset), rel=0.05), centres
        assert max(centres[:2] + centres[3:]) < 0.8 * centres[2], centres


def test_gt_check_command_writes_the_tables_and_json(strecha, tmp_path, capsys):
    """`gt-check --scene --case --out` on the quarter-size scene: every image and query has a row, the
    tables are printed, numbers are numbers; a query left one reference (fountain-wide) has no pose,
    its numbers and the case's summary are null and the reason is given; a case of another scene is
    refused (exit 2)."""
    from deviloc_jax.eval.hard_set import cases, write_case

    hard = cases(strecha.parent)
    poormap = write_case(tmp_path / "hard", "fountain-poormap", hard["fountain-poormap"])
    out = tmp_path / "gt.json"
    assert main(["gt-check", "--scene", str(strecha), "--case", str(poormap), "--out", str(out),
                 "--cache-dir", str(tmp_path / "cache"), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    assert "fountain-P11: each image resected" in printed and "fountain-poormap (poor-map)" in printed
    assert printed.count("median / worst:") == 2
    rep = json.loads(out.read_text())
    assert rep["scene"] == str(strecha.resolve()) and rep["n_images"] == 5 and 5 < rep["depth"] < 15
    names = [f"{i:04d}.jpg" for i in range(5)]
    # measured: 0.3-1.3 cm from the other images, 0.4 cm from the references (SIFT on 384x256 images
    # of a scene 8.6 m deep)
    for r in rep["leave_one_out"]:
        assert [row["name"] for row in r["images"]] == names and r["n_failed"] == 0
        for row in r["images"]:
            assert row["refs"] == [n for n in names if n != row["name"]] and row["failure"] is None
            assert row["n_inliers"] >= 100 and 0 < row["centre"] < 0.05 and row["rotation_deg"] < 0.3, row
        assert r["worst_centre"] >= r["median_centre"] > 0
    check = rep["case"]
    assert (check["case"], check["kind"], check["topk"], check["n_failed"]) == ("fountain-poormap", "poor-map", 5, 0)
    assert [q["name"] for q in check["queries"]] == ["0001.jpg", "0003.jpg"]
    for q in check["queries"]:
        assert sorted(q["refs"]) == ["0000.jpg", "0002.jpg", "0004.jpg"] and q["failure"] is None
        assert q["n_points"] >= 100 and 0 < q["centre"] < 0.02 and q["rotation_deg"] < 0.2, q
        assert abs(q["dx_px"]) < 0.5 and abs(q["dy_px"]) < 0.5

    wide = write_case(tmp_path / "hard", "fountain-wide", hard["fountain-wide"])
    assert main(["gt-check", "--scene", str(strecha), "--case", str(wide), "--out", str(out),
                 "--cache-dir", str(tmp_path / "cache"), "--no-progress"]) == 0
    check = json.loads(out.read_text())["case"]
    assert [q["refs"] for q in check["queries"]] == [["0004.jpg"], ["0000.jpg"]]    # the two nearest withheld
    for q in check["queries"]:
        assert q["n_points"] == 0 and "at least 4" in q["failure"]
        assert q["centre"] is q["rotation_deg"] is q["dx_px"] is None
    assert check["n_failed"] == 2 and check["median_centre"] is check["worst_rotation_deg"] is None
    assert "2 without a pose" in capsys.readouterr().out
    assert main(["gt-check", "--scene", str(tmp_path), "--case", str(poormap), "--no-progress"]) == 2
