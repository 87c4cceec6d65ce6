"""Pairs files, pose-based pairs, global-descriptor retrieval."""
import numpy as np
import pytest

from deviloc_jax.cameras import qvec_to_rotmat
from deviloc_jax.retrieval import (global_descriptor, pairs_from_descriptors, pairs_from_poses, read_pairs,
                                   retrieval_recall, write_pairs)


def _pose(yaw_deg, centre):
    a = np.radians(yaw_deg) / 2
    T = np.eye(4)
    T[:3, :3] = qvec_to_rotmat([np.cos(a), 0, np.sin(a), 0])
    T[:3, 3] = -T[:3, :3] @ np.asarray(centre, float)
    return T


def test_pairs_file_roundtrip(tmp_path):
    pairs = {"q1.jpg": ["r3.jpg", "r1.jpg"], "sub/q2.jpg": ["r2.jpg"]}
    write_pairs(tmp_path / "p.txt", pairs)
    assert (tmp_path / "p.txt").read_text() == "q1.jpg r3.jpg\nq1.jpg r1.jpg\nsub/q2.jpg r2.jpg\n"
    (tmp_path / "p2.txt").write_text("# comment\nq r1\nq r1\nq r0\n\n")
    assert read_pairs(tmp_path / "p2.txt") == {"q": ["r1", "r0"]}
    (tmp_path / "bad.txt").write_text("q r1 r2\n")
    with pytest.raises(ValueError, match="expected 'query reference'"):
        read_pairs(tmp_path / "bad.txt")


def test_pairs_from_poses_distance_and_angle():
    refs = {"near": _pose(0, [0.5, 0, 0]), "mid": _pose(10, [1, 0, 0]), "far": _pose(0, [5, 0, 0]),
            "behind": _pose(180, [0.1, 0, 0]), "q": _pose(0, [0, 0, 0])}
    pairs = pairs_from_poses({"q": _pose(0, [0, 0, 0])}, refs, k=3)
    assert pairs == {"q": ["near", "mid", "far"]}  # 'behind' looks the other way, 'q' itself excluded
    assert pairs_from_poses({"q": refs["q"]}, refs, k=2, max_angle_deg=5) == {"q": ["near", "far"]}


def test_global_descriptor_retrieval():
    rng = np.random.default_rng(0)
    bases = {k: rng.normal(size=(40, 16)) for k in "abc"}
    ref = {k: global_descriptor(b[rng.integers(0, 40, (30, 30))]) for k, b in bases.items()}
    qry = {f"q{k}": global_descriptor(b[rng.integers(0, 40, (20, 20))] + 0.1 * rng.normal(size=(20, 20, 16)))
           for k, b in bases.items()}
    for d in list(ref.values()) + list(qry.values()):
        assert d.shape == (16,) and d.dtype == np.float32 and abs(np.linalg.norm(d) - 1) < 1e-5
    pairs = pairs_from_descriptors(qry, ref, k=1)
    assert pairs == {"qa": ["a"], "qb": ["b"], "qc": ["c"]}
    assert retrieval_recall(pairs, {"qa": ["a"], "qb": ["b", "c"]}) == 0.75


def test_pairs_from_matcher_pools_dense_maps(tmp_path):
    from types import SimpleNamespace

    from deviloc_jax.retrieval import dense_map, pairs_from_matcher

    rng = np.random.default_rng(1)
    maps = {k: rng.normal(size=(6, 8, 16)) for k in ("a", "b")}

    class M:
        def extract(self, image):
            return SimpleNamespace(desc_map=maps[image])

    pairs = pairs_from_matcher(M(), {"q": "a"}, {"ra": "a", "rb": "b"}, 1, read_image=lambda p: p)
    assert pairs == {"q": ["ra"]}
    assert dense_map({"fine": maps["a"]}).shape == (6, 8, 16)
    with pytest.raises(TypeError, match="no dense descriptor map"):
        dense_map(np.zeros(3))
