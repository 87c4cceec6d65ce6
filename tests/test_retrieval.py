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


def test_pairs_from_poses_boundaries():
    refs = {"r60": _pose(60, [1, 0, 0]), "r61": _pose(61, [0.5, 0, 0]), "tie_b": _pose(0, [0, 2, 0]),
            "tie_a": _pose(0, [2, 0, 0]), "q": _pose(0, [0, 0, 0])}
    q = {"q": refs["q"]}
    # an axis exactly at max_angle_deg counts; equal distances keep the references' order
    assert pairs_from_poses(q, refs, k=10, max_angle_deg=60.0 + 1e-9) == {"q": ["r60", "tie_b", "tie_a"]}
    assert pairs_from_poses(q, refs, k=10, exclude_self=False, max_angle_deg=61 + 1e-9) == {
        "q": ["q", "r61", "r60", "tie_b", "tie_a"]}
    assert pairs_from_poses(q, refs, k=1) == {"q": ["r60"]}
    assert pairs_from_poses({"r60": refs["r60"]}, {"r60": refs["r60"]}, k=3) == {"r60": []}
    with pytest.raises(ValueError, match="no reference poses"):
        pairs_from_poses(q, {}, k=3)
    behind = pairs_from_poses(q, {"b": _pose(180, [0.1, 0, 0])}, k=1, max_angle_deg=180)
    assert behind == {"q": ["b"]}                        # arccos clipped: exactly opposite axes are 180 deg


def test_global_descriptor_is_a_signed_cubic_mean():
    g = global_descriptor(np.array([[2.0, 0], [3.0, 0], [0, 0.5]]))        # rows normalised first
    np.testing.assert_allclose(g[0] / g[1], 2 ** (1 / 3), rtol=1e-6)       # means 2/3 and 1/3, cube roots
    frac = global_descriptor(np.array([[0.6, 0.8], [1.0, 0]]))              # mean cubes 0.608 and 0.256
    np.testing.assert_allclose(frac[0] / frac[1], (0.608 / 0.256) ** (1 / 3), rtol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(g), 1, rtol=1e-6)
    signed = global_descriptor(np.array([[-1.0, 0], [0, 2.0]]))
    np.testing.assert_allclose(signed, [-np.sqrt(0.5), np.sqrt(0.5)], rtol=1e-6)
    grid = np.random.default_rng(3).normal(size=(4, 5, 8))
    np.testing.assert_allclose(global_descriptor(grid), global_descriptor(grid.reshape(20, 8)), rtol=1e-6)
    zero = global_descriptor(np.zeros((3, 4)))                               # no division by zero
    assert np.all(np.isfinite(zero)) and np.all(zero == 0)


def test_descriptor_pairs_exclude_self_and_keep_ties_in_order():
    d = {"a": np.array([1.0, 0]), "b": np.array([1.0, 0]), "c": np.array([0.0, 1])}
    assert pairs_from_descriptors({"a": d["a"]}, d, k=2) == {"a": ["b", "c"]}
    assert pairs_from_descriptors({"a": d["a"]}, d, k=2, exclude_self=False) == {"a": ["a", "b"]}
    assert pairs_from_descriptors({"q": np.array([0.0, 1])}, d, k=3) == {"q": ["c", "a", "b"]}


def test_retrieval_recall_counts_each_query_once():
    assert retrieval_recall({"q": ["a", "a", "b"]}, {"q": ["a", "c"], "empty": []}) == 0.5
    assert retrieval_recall({}, {"q": ["a"]}) == 0.0
    with pytest.raises(ValueError, match="empty ground-truth pairs"):
        retrieval_recall({"q": ["a"]}, {"q": []})


def test_pairs_from_matcher_reads_with_the_matchers_reader():
    from deviloc_jax.retrieval import pairs_from_matcher

    rng = np.random.default_rng(2)
    maps = {"a.png": rng.normal(size=(4, 4, 8)), "b.png": rng.normal(size=(4, 4, 8))}
    read = []

    class M:
        def read_image(self, path):
            read.append(path)
            return path

        def extract(self, image):
            return {"fine": maps[image]}

    assert pairs_from_matcher(M(), {"q": "a.png"}, {"ra": "a.png", "rb": "b.png"}, 2) == {"q": ["ra", "rb"]}
    assert read == ["a.png", "a.png", "b.png"]


def _posed(R, centre):
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = -R @ np.asarray(centre, float)
    return T


def test_axis_cosines_are_clipped_and_centres_compared_as_they_are():
    """A rotation whose optical axis has a squared norm of 1 + 2^-52 in float64: the same axis
    (cosine just above 1) and the opposite one (just below -1) still give angles, 0 and 180 deg."""
    R = qvec_to_rotmat([0.12573022, -0.13210486, 0.64042265, 0.10490012])
    assert R[2] @ R[2] > 1
    flip = np.diag([1.0, -1, -1]) @ R                    # the same camera turned half round its x axis
    q = {"q": _posed(R, [0, 0, -1])}
    assert pairs_from_poses(q, {"same": _posed(R, [0, 0, 1])}, k=1, max_angle_deg=0) == {"q": ["same"]}
    assert pairs_from_poses(q, {"flip": _posed(flip, [0, 0, 1])}, k=1, max_angle_deg=180) == {"q": ["flip"]}
    # distances between centres, not to their mirror image; the axis is R's third row only
    I = np.eye(3)
    yaw70 = qvec_to_rotmat([np.cos(np.radians(35)), 0, np.sin(np.radians(35)), 0])
    refs = {"ahead": _posed(I, [0, 0, 1]), "behind": _posed(I, [0, 0, -2.5]), "turned": _posed(yaw70, [0, 0, -1.5])}
    assert pairs_from_poses({"q": _posed(I, [0, 0, -1])}, refs, k=3) == {"q": ["behind", "ahead"]}   # 1.5 and 2 m


def test_many_equal_distances_keep_the_reference_order():
    """Past 16 entries NumPy's default sort is not stable: ties must still follow the references'
    order. 36 centres at exactly 3 or 5 from the query (signed permutations of (3, 0, 0), and of
    (3, 4, 0) and (5, 0, 0)), in a shuffled order; descriptors alike with cosines 1 and 0.6."""
    import itertools

    def signed_perms(*vs):
        return sorted({c for v in vs for p in itertools.permutations(v)
                       for c in itertools.product(*[(x, -x) if x else (0,) for x in p])})

    centres = signed_perms((3, 0, 0)) + signed_perms((3, 4, 0), (5, 0, 0))
    assert len(centres) == 36
    order = np.random.default_rng(6).permutation(36)
    refs = {f"r{i:02d}": _pose(0, centres[i]) for i in order}
    near = [n for n in refs if int(n[1:]) < 6]
    got = pairs_from_poses({"q": _pose(0, [0, 0, 0])}, refs, k=36)["q"]
    assert got == near + [n for n in refs if n not in near]
    desc = {n: np.array([1.0, 0]) if int(n[1:]) < 6 else np.array([0.6, 0.8]) for n in refs}
    assert pairs_from_descriptors({"q": np.array([1.0, 0])}, desc, k=36) == {"q": got}


def test_retrieval_messages_and_defaults(tmp_path):
    import cv2

    from deviloc_jax.retrieval import dense_map, pairs_from_matcher

    (tmp_path / "bad.txt").write_text("# header\nq r1\nq r1 r2\n")
    with pytest.raises(ValueError, match=r"bad.txt:3: expected 'query reference', got 'q r1 r2'"):
        read_pairs(tmp_path / "bad.txt")
    with pytest.raises(ValueError, match="^pairs_from_poses: no reference poses$"):
        pairs_from_poses({"q": np.eye(4)}, {}, k=1)
    with pytest.raises(ValueError, match="^retrieval_recall: empty ground-truth pairs$"):
        retrieval_recall({}, {})
    with pytest.raises(TypeError, match="^no dense descriptor map in features of type dict$"):
        dense_map({"coarse": np.zeros((2, 2, 4))})
    with pytest.raises(TypeError, match="of type ndarray$"):
        dense_map(np.zeros(3))
    rng = np.random.default_rng(4)
    for n in ("a", "b"):
        cv2.imwrite(str(tmp_path / f"{n}.png"), rng.integers(0, 255, (8, 8, 3), np.uint8))

    class NoReader:                                       # no read_image: read_rgb reads the files
        def extract(self, image):
            assert image.shape == (8, 8, 3) and image.dtype == np.uint8
            return {"fine": image.astype(np.float64) - 127}

    assert pairs_from_matcher(NoReader(), {"q": tmp_path / "a.png"}, {"ra": tmp_path / "a.png",
                                                                       "rb": tmp_path / "b.png"}, 1) == {"q": ["ra"]}
