"""`crosscheck --loaders`: the mini scenes in the five benchmark layouts, this project's loaders
against the files (always) and against the original's dataset classes (with DEVILOC_UPSTREAM)."""
import json
import os

import cv2
import numpy as np
import pytest

from deviloc_jax.cli import main
from deviloc_jax.crosscheck.loaders import run_loaders
from deviloc_jax.crosscheck.mini_scenes import LAYOUTS, THIN_OBS, build

# what every layout's check must cover (a check that compares nothing cannot fail)
QUANTITIES = {"query names", "query camera (model, size)", "query camera parameters", "query K, distortion (float32)",
              "references kept, in order", "reference K, distortion (float32)", "reference pose (1 float32 rounding)",
              "observed points: count", "observed 2D (COLMAP px, 1 float32 rounding)", "observed 3D (float32)"}


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    return tmp_path_factory.mktemp("mini")


def test_loaders_read_what_the_files_hold(datasets, cache):
    results = run_loaders(datasets, cache)
    assert set(results) == {f"loaders {x}" for x in LAYOUTS}
    for name, checks in results.items():
        assert {c.quantity for c in checks} == QUANTITIES, name
        assert all(c.passed for c in checks), [c for c in checks if not c.passed]


def test_every_scene_has_hard_and_shifted_queries_and_a_reference_at_the_limit(datasets, cache):
    for layout in LAYOUTS:
        scene = build(layout, datasets, cache)
        assert len(scene.queries) >= 2, layout
        counts = {n: len(r.xy) for n, r in scene.refs.items()}
        assert THIN_OBS in counts.values() and max(counts.values()) > 300, (layout, counts)
        for q in scene.queries.values():          # the reference observing exactly n_pts[0] is never kept
            assert q.refs and all(counts[r] > THIN_OBS for r in q.refs), (layout, q.name)
            assert q.image.is_file()


def test_the_reference_rule_is_the_originals(datasets, cache, monkeypatch):
    """A reference observing exactly n_pts[0] points is dropped (the original keeps `> n_pts[0]`);
    the old `>=` rule fails the check."""
    from deviloc_jax.localize import Localizer

    monkeypatch.setattr(Localizer, "usable_refs", lambda self, q: ([
        r for r in q.refs if len(self.smap.obs_ids[r]) >= self.cfg.min_obs][: self.cfg.topk], []))
    checks = run_loaders(datasets, cache, layouts=("cambridge",))["loaders cambridge"]
    bad = [c for c in checks if not c.passed]
    assert [c.quantity for c in bad] == ["references kept, in order"] and "frame00003" in bad[0].note


def test_topicfm_reads_grey_as_the_original(datasets, cache):
    """TopicFM's input is the file decoded to grey (cv2.IMREAD_GRAYSCALE, the original's
    read_img_gray), not RGB2GRAY of the colour decode: on the Cambridge PNGs the two differ."""
    from deviloc_jax.images import read_rgb
    from deviloc_jax.models.topicfm import TopicFMMatcher

    path = next(iter(build("cambridge", datasets, cache).queries.values())).image
    grey = TopicFMMatcher.read_image(path)
    assert grey.dtype == np.uint8 and np.array_equal(grey, cv2.imread(str(path), cv2.IMREAD_GRAYSCALE))
    assert not np.array_equal(grey, cv2.cvtColor(read_rgb(path), cv2.COLOR_RGB2GRAY))


def test_command_runs_the_loader_checks(datasets, tmp_path, capsys):
    out = tmp_path / "loaders.json"
    assert main(["crosscheck", "--loaders", "--layouts", "cmu", "--datasets", str(datasets), "--cache-dir",
                 str(tmp_path), "--json", str(out)]) == 0
    doc = json.loads(out.read_text())
    assert doc["pass"] is True and list(doc["fixtures"]) == ["loaders cmu"]
    text = capsys.readouterr().out
    assert "against the files only" in text and "all checks passed" in text
    assert main(["crosscheck", "--loaders", "--layouts", "nope"]) == 2


@pytest.mark.skipif(not os.environ.get("DEVILOC_UPSTREAM"), reason="set DEVILOC_UPSTREAM to a DeViLoc checkout "
                    "(with its TopicFM submodule; and install torch) to compare with the original's dataset classes")
def test_loaders_match_the_original(datasets, cache):
    pytest.importorskip("torch")
    results = run_loaders(datasets, cache, os.environ["DEVILOC_UPSTREAM"], os.environ.get("DEVILOC_TOPICFM"))
    for layout in LAYOUTS:
        checks = results[f"loaders {layout}"]
        original = {c.quantity for c in checks if c.fixture.endswith("vs original")}
        assert QUANTITIES | {"query image pixels", "reference image pixels"} <= original, layout
        assert any(c.quantity.startswith("selection above max_obs") for c in checks), layout
        assert all(c.passed for c in checks), [c for c in checks if not c.passed]
    protocols = results["presets vs original"]
    assert len(protocols) == 3 * len(LAYOUTS) and all(c.passed for c in protocols), [c for c in protocols if not c.passed]


@pytest.mark.skipif(not os.environ.get("DEVILOC_UPSTREAM"), reason="set DEVILOC_UPSTREAM to a DeViLoc checkout "
                    "(and install torch, yacs) to compare the presets with the original's configs")
def test_a_preset_off_the_original_config_fails(monkeypatch):
    """Aachen's CPA cell was 4 px (configs/aachen.yml: qt_size 3), CMU's RANSAC 20 px (cmu.yml: 15)."""
    import dataclasses

    from deviloc_jax.crosscheck import loaders
    from deviloc_jax.datasets import aachen, cmu

    pytest.importorskip("torch")
    loaders.import_upstream_datasets(os.environ["DEVILOC_UPSTREAM"], os.environ.get("DEVILOC_TOPICFM"))
    monkeypatch.setattr(aachen, "EVAL", dataclasses.replace(aachen.EVAL, protocol=aachen.EVAL.protocol.replace(qt_size=4)))
    monkeypatch.setattr(cmu, "EVAL", dataclasses.replace(cmu.EVAL, protocol=cmu.EVAL.protocol.replace(ransac=20.0)))
    bad = [c for c in loaders.protocol_checks(os.environ["DEVILOC_UPSTREAM"]) if not c.passed]
    assert [(c.fixture, c.note) for c in bad] == [("presets vs original aachen", "qt_size 4 != 3"),
                                                  ("presets vs original cmu", "ransac 20.0 != 15")]
