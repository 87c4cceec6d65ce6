"""`deviloc-jax demo` on a reduced setting: outputs exist, numbers finite and plausible."""
import json
import math

from deviloc_jax.cli import main
from deviloc_jax.eval.demo import run_demo
from deviloc_jax.results import read_results


def test_demo_small(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path / "demo"), "--seed", "1", "--n-mapping", "5", "--n-queries", "2",
                 "--size", "360", "480", "--topk", "3", "--no-progress"]) == 0
    out = capsys.readouterr().out
    reports = {m: json.loads((tmp_path / "demo" / m / "metrics.json").read_text()) for m in ("deviloc", "baseline")}
    for method, rep in reports.items():
        run = tmp_path / "demo" / method
        poses = read_results(run / "results.txt")
        assert len(poses) == rep["n_queries"] - rep["n_failed"] >= 1
        assert rep["method"] == method and rep["n_queries"] == 2
        assert (run / "pictures" / "camera_positions.png").stat().st_size > 10_000
        assert any(p.name.endswith("_2d3d.png") for p in (run / "pictures").iterdir())
        assert math.isfinite(rep["median_t_cm"]) and rep["median_t_cm"] < 50, rep  # scene spans ~20 m
        assert math.isfinite(rep["median_R_deg"]) and rep["median_R_deg"] < 2, rep
        assert rep["mean_2d3d_matches"] >= 30 and rep["mean_inliers"] >= 12
    # map points + triangulation + PIN yield more 2D-3D matches than lifting onto the sparse map
    assert reports["deviloc"]["mean_2d3d_matches"] > reports["baseline"]["mean_2d3d_matches"]
    assert "Summary:" in out and "deviloc-jax evaluate strecha" in out
    assert "triangulated from the references" in out and "than the baseline" in out


def test_demo_reports_a_missing_output_folder_in_one_line(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert run_demo(blocker / "demo", n_mapping=3, n_queries=1, hw=(120, 160), progress=False) == {}
    lines = [ln for ln in capsys.readouterr().out.splitlines() if "failed" in ln]
    assert len(lines) == 1 and "creating the output folder failed" in lines[0]
