"""The main path of the commands no other test runs end to end through `deviloc-jax` itself, on
tiny inputs: evaluate, map-density and relpose on a five-image Strecha scene at a quarter of its
size (the `strecha` fixture, conftest.py), fetch-data from a local git repository, bench on one record.
(demo: test_demo; convert: test_convert; crosscheck: test_crosscheck_*; gpu-check: test_gpu_check;
map and localize: test_sfm_map; train: test_train, which shares its compiled step; gt-check: test_gt_check.)"""
import json
import re
import subprocess

import cv2
import numpy as np
import pytest

from deviloc_jax.cli import main


def test_evaluate_runs_a_scene_end_to_end(strecha, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["evaluate", "strecha", "--scene", str(strecha), "--topk", "2", "--n-features", "1024",
                 "--n-matches", "512", "--out-dir", str(out), "--cache-dir", str(tmp_path / "cache"),
                 "--pictures", "1", "--no-progress"]) == 0
    rep = json.loads((out / "metrics.json").read_text())
    assert rep["dataset"] == "strecha" and rep["method"] == "deviloc" and rep["n_queries"] == 2
    assert rep["n_failed"] == 0 and rep["median_t_cm"] < 50 and rep["median_R_deg"] < 2, rep
    assert [ln.split()[0] for ln in (out / "results.txt").read_text().splitlines()] == ["0001.jpg", "0003.jpg"]
    assert any(p.suffix == ".png" for p in (out / "pictures").iterdir())
    assert "median" in capsys.readouterr().out


def test_hard_set_case_evaluates_and_names_uncertain_poses(strecha, tmp_path, capsys):
    """`hard-set` writes the cases the scene allows; `evaluate hard` on one whose references keep almost no
    map points localizes (triangulation needs only their cameras), and with an inlier bar no pose meets,
    the second pass runs, the summary names every pose as uncertain and the JSON says why."""
    out = tmp_path / "hard"
    assert main(["hard-set", "--strecha", str(strecha.parent), "--out", str(out)]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["fountain-dark", "fountain-night", "fountain-nomap",
                                                     "fountain-poormap", "fountain-wide"]  # no ends: 0005-0010 missing
    day, night, dark = (cv2.imread(str(p)).astype(np.float32) for p in (
        strecha / "images" / "0001.jpg", out / "fountain-night" / "images" / "0001.jpg",
        out / "fountain-dark" / "images" / "0001.jpg"))
    assert night.mean() < 0.7 * day.mean()
    noise = lambda im: np.std(im - cv2.GaussianBlur(im, (0, 0), 2))      # noqa: E731
    # the darker night: a third of the light at the same brightness, so the gain shows more noise
    assert abs(dark.mean() - night.mean()) < 0.1 * night.mean() and noise(dark) > 1.3 * noise(night)
    capsys.readouterr()
    run = tmp_path / "run"
    assert main(["evaluate", "hard", "--scene", str(out / "fountain-nomap"), "--topk", "2", "--image-size", "384",
                 "--n-features", "1024", "--n-matches", "512", "--min-inliers", "100000", "--out-dir", str(run),
                 "--cache-dir", str(tmp_path / "cache"), "--pictures", "0", "--no-progress"]) == 0
    printed = capsys.readouterr().out
    line = next(ln for ln in printed.splitlines() if "queries localized" in ln)
    assert re.match(r"0/2 queries localized, 2 uncertain: 0001\.jpg \(\d+ inliers, centre sigma [\d.e-]+\), "
                    r"0003\.jpg \(\d+ inliers, centre sigma [\d.e-]+\) -> ", line), line
    rep = json.loads((run / "metrics.json").read_text())
    assert rep["uncertain"] == ["0001.jpg", "0003.jpg"] and rep["n_failed"] == 0
    for q in rep["per_query"]:
        assert q["trust"]["uncertain"] and "inliers" in q["trust"]["reason"]
        assert q["trust"]["n_inliers"] == q["n_inliers"] and 0 < q["trust"]["inlier_ratio"] <= 1
        assert q["second"]["chosen"] in ("first", "pooled") and q["second"]["n_2d3d"] > 0
        assert q["t_cm"] < 100, q


def test_evaluate_exits_3_when_no_query_is_localized(strecha, tmp_path, capsys):
    """A map thinned to nothing leaves the baseline no reference: every query fails, with its reason
    in the summary, and the command says so in its exit status."""
    assert main(["evaluate", "strecha", "--scene", str(strecha), "--method", "baseline", "--map-fraction", "0.001",
                 "--topk", "2", "--n-features", "1024", "--n-matches", "512", "--out-dir", str(tmp_path / "run"),
                 "--cache-dir", str(tmp_path / "cache"), "--pictures", "0", "--no-progress"]) == 3
    out = capsys.readouterr().out
    assert "0/2 queries localized" in out and "2 failed: 2 x no reference of" in out, out


def test_map_density_runs_every_fraction(strecha, tmp_path):
    out = tmp_path / "density"
    assert main(["map-density", "strecha", "--scene", str(strecha), "--methods", "baseline", "--fractions", "1,0.5",
                 "--topk", "2", "--out", str(out), "--cache-dir", str(tmp_path / "cache"), "--no-progress"]) == 0
    rows = json.loads((out / "map_density.json").read_text())
    assert [(r["method"], r["fraction"]) for r in rows] == [("baseline", 1.0), ("baseline", 0.5)]
    assert rows[1]["points"] == round(0.5 * rows[0]["points"])
    assert (out / "table.md").read_text().count("| fountain-P11 | baseline |") == 2
    assert (out / "map_density.png").stat().st_size > 1000


def test_map_density_sparse_thins_its_own_map(strecha, tmp_path):
    """--methods sparse: the map triangulated from XFeat keypoints (at --n-features per image) is the
    one thinned; the matcher's settings are the run's."""
    out = tmp_path / "density"
    assert main(["map-density", "strecha", "--scene", str(strecha), "--methods", "sparse", "--fractions", "1,0.5",
                 "--topk", "2", "--n-features", "512", "--out", str(out), "--cache-dir", str(tmp_path / "cache"),
                 "--no-progress"]) == 0
    rows = json.loads((out / "map_density.json").read_text())
    assert [(r["method"], r["fraction"]) for r in rows] == [("sparse", 1.0), ("sparse", 0.5)]
    # measured: 115 points, 4.1 cm / 0.28 deg at the full map (384x256 images, 512 keypoints)
    assert rows[0]["points"] >= 50 and rows[1]["points"] == round(0.5 * rows[0]["points"])
    assert rows[0]["median_t_cm"] < 50 and rows[0]["median_R_deg"] < 2, rows
    run = json.loads((out / "fountain-P11" / "sparse-1" / "run.json").read_text())
    assert run["matcher"]["name"] == "xfeat-lg" and "top_k=512," in run["matcher"]["config"]
    assert len(list((tmp_path / "cache" / "sparse_maps").glob("*.npz"))) == 1


def test_relpose_runs_and_writes_json(strecha, tmp_path, capsys):
    out = tmp_path / "relpose.json"
    assert main(["relpose", "--strecha", str(strecha.parent), "--scenes", "fountain-P11", "--image-size", "384",
                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert [(p["query"], p["ref"]) for p in res["pairs"]] == [(f"{i:04d}.jpg", f"{i + 1:04d}.jpg")
                                                           for i in range(4)]
    assert set(res["auc"]) == {"as_is", "query+1", "geometric"} and res["matcher"]["image_size"] == 384
    assert all(p["n_matches"] > 50 for p in res["pairs"])
    assert "AUC@5" in capsys.readouterr().out


def _stand_in(tmp_path, spec):
    """(repository, scene folder) of an empty stand-in for a public scene's repository, its
    images/ folder made."""
    repo = tmp_path / "repo"
    scene = repo / spec.path
    (scene / "images").mkdir(parents=True)
    return repo, scene


def _commit(repo):
    """A git repository of the files under repo, in one commit."""
    git = ["git", "-C", str(repo), "-c", "user.name=t", "-c", "user.email=t@t"]
    subprocess.run(["git", "init", "-q", str(repo)], check=True)
    subprocess.run(git + ["add", "."], check=True)
    subprocess.run(git + ["commit", "-q", "-m", "scene"], check=True)


def test_fetch_data_from_a_local_git_repository(tmp_path, capsys):
    from deviloc_jax.datasets.posed import read_posed
    from deviloc_jax.train.public_data import SCENES

    repo, scene = _stand_in(tmp_path, SCENES["fox"])
    frames = []
    for i in range(2):
        cv2.imwrite(str(scene / "images" / f"{i:04d}.jpg"), np.full((24, 32, 3), 40 * i, np.uint8))
        c2w = np.eye(4)
        c2w[0, 3] = i
        frames.append({"file_path": f"images/{i:04d}.jpg", "transform_matrix": c2w.tolist()})
    (scene / "transforms.json").write_text(json.dumps({"w": 32, "h": 24, "fl_x": 30.0, "fl_y": 30.0, "cx": 16.0,
                                                       "cy": 12.0, "frames": frames}))
    _commit(repo)
    assert main(["fetch-data", "fox", "--from-git", str(repo), "--cache", str(tmp_path / "cache")]) == 0
    got = tmp_path / "cache" / "public_data" / "fox"
    assert f"fox: {got}" in capsys.readouterr().out
    posed = read_posed(got)
    assert posed.names == ["images/0000.jpg", "images/0001.jpg"]
    np.testing.assert_allclose(-posed.poses["images/0001.jpg"][:3, 3] @ posed.poses["images/0001.jpg"][:3, :3],
                               [1, 0, 0], atol=1e-12)       # camera centre, back from OpenGL axes
    with pytest.raises(SystemExit, match="unknown scenes"):
        main(["fetch-data", "nope", "--cache", str(tmp_path / "cache")])


def test_fetch_data_llff_scene_and_the_posed_reader(tmp_path):
    """horns' path offline: a stand-in of its repository folder (LLFF poses_bounds.npy with the
    full-size h, w, focal and images at half that size), fetched from a local clone, read by
    the reader `evaluate posed` calls: cameras at the images' size, poses back from LLFF's axes."""
    from deviloc_jax.datasets.posed import detect_layout, read_posed
    from deviloc_jax.errors import MapError
    from deviloc_jax.train.public_data import SCENES

    spec = SCENES["horns"]
    repo, scene = _stand_in(tmp_path, spec)
    rows = []
    for i in range(3):
        cv2.imwrite(str(scene / "images" / f"IMG_{i}.png"), np.full((24, 32, 3), 40 * i, np.uint8))
        # OpenCV camera looking down world +z from (i, 0, -5); LLFF columns: down, right, back
        R_cv, centre = np.eye(3), np.array([i, 0.0, -5.0])
        m = np.column_stack([R_cv[:, 1], R_cv[:, 0], -R_cv[:, 2], centre, [48.0, 64.0, 60.0]])
        rows.append(np.concatenate([m.ravel(), [1.0, 10.0]]))
    np.save(scene / "poses_bounds.npy", np.array(rows))
    _commit(repo)
    assert main(["fetch-data", "horns", "--from-git", str(repo), "--cache", str(tmp_path / "cache")]) == 0
    got = tmp_path / "cache" / "public_data" / "horns"
    assert detect_layout(got) == spec.layout == "llff"
    posed = read_posed(got)
    assert posed.names == ["IMG_0.png", "IMG_1.png", "IMG_2.png"] and posed.image_dir == got / "images"
    cam = posed.cameras["IMG_2.png"]
    assert (cam.width, cam.height) == (32, 24) and cam.params == pytest.approx((30.0, 30.0, 16.0, 12.0))
    T = posed.poses["IMG_2.png"]
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)
    np.testing.assert_allclose(T[:3, :3] @ [2.0, 0.0, 0.0] + T[:3, 3], [0, 0, 5], atol=1e-12)  # 5 in front
    x = T[:3, :3] @ [3.0, 1.0, 0.0] + T[:3, 3]
    assert x[0] > 0 and x[1] > 0              # world +x right, +y down in the image, as OpenCV
    np.save(got / "poses_bounds.npy", np.array(rows[:2]))
    with pytest.raises(MapError, match="3 images in images/ but 2 poses"):
        read_posed(got)


def test_bench_writes_the_chosen_record(tmp_path, capsys):
    out = tmp_path / "bench.json"
    assert main(["bench", "--only", "cpa_3x2048", "--runs", "1", "--json", str(out)]) == 0
    recs = json.loads(out.read_text())
    assert [r["name"] for r in recs] == ["sgemm_peak", "cpa_3x2048"]       # the peak always comes first
    assert all(r["runs"] == 1 and r["median_ms"] > 0 for r in recs)
    assert "cpa_3x2048" in capsys.readouterr().out


def test_every_command_has_a_test_running_it():
    """Each subcommand of `deviloc-jax` is run, returning 0, by some test: `main(["NAME", ...]) == 0`."""
    from pathlib import Path

    from deviloc_jax.cli import COMMANDS

    text = "".join(p.read_text() for p in Path(__file__).parent.glob("test_*.py"))
    calls = set(re.findall(r'main\(\["([a-z-]+)"[^\]]*\]\) == 0', text.replace("\n", " ")))
    assert {name for name, _ in COMMANDS} - calls == set()
