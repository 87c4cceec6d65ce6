"""PIN training: data sources and loaders, the jitted step, checkpoints/resume, sharding."""
import dataclasses
import json
import os
import shutil
import subprocess
import sys
import textwrap
import types
from pathlib import Path

import jax
import numpy as np
import pytest

from deviloc_jax.datasets.megadepth_train import MegaDepth2D3D, MegaDepthError, read_depth_h5
from deviloc_jax.npfiles import Record
from deviloc_jax.train import data, features, sources, step
from deviloc_jax.train.config import TrainConfig, load_config
from deviloc_jax.train.loop import fit

ROOT = Path(__file__).resolve().parents[1]


# ----------------------------------------------------------------------------- MegaDepth layout

class ImageInfo:
    """Stands for the preprocessing script's per-image record (pickled under a foreign module)."""

    def __init__(self, **kw):
        self.__dict__.update(kw)


def _write_megadepth_layout(root: Path, datasets: Path) -> dict:
    """A tiny copy of the upstream preprocessed layout with the two real MegaDepth images."""
    src = datasets / "megadepth_sample"
    info = np.load(src / "sample.npz", allow_pickle=True)
    names = ["5122787062_7ef463a806_o", "8583256543_96562c14f2_o"]
    img_dir = root / "Undistorted_SfM" / "0015" / "images"
    dep_dir = root / "phoenix" / "S6" / "zl548" / "MegaDepth_v1" / "0015" / "dense0" / "depths"
    img_dir.mkdir(parents=True)
    dep_dir.mkdir(parents=True)
    cams = []
    for n, idx in zip(names, (1474, 1462)):
        shutil.copy(src / f"{n}.jpg", img_dir / f"{n}.jpg")
        shutil.copy(src / f"{n}.h5", dep_dir / f"{n}.h5")
        cams.append((np.asarray(info["intrinsics"][idx], np.float64), np.asarray(info["poses"][idx], np.float64)))
    # scene points: depth of image 0 back-projected on a grid; image 1 observes the visible ones
    d0 = read_depth_h5(dep_dir / f"{names[0]}.h5")
    d1 = read_depth_h5(dep_dir / f"{names[1]}.h5")
    ys, xs = np.mgrid[20:d0.shape[0] - 20:45, 20:d0.shape[1] - 20:45].reshape(2, -1)
    ok = d0[ys, xs] > 0
    xy0 = np.stack([xs[ok], ys[ok]], 1).astype(np.float64)
    (K0, T0), (K1, T1) = cams
    cam0 = np.c_[xy0, np.ones(len(xy0))] @ np.linalg.inv(K0).T * d0[ys[ok], xs[ok], None]
    world = (cam0 - T0[:3, 3]) @ T0[:3, :3]
    c1 = world @ T1[:3, :3].T + T1[:3, 3]
    uv1 = (c1 / c1[:, 2:]) @ K1.T
    xi, yi = np.round(uv1[:, 0]).astype(int), np.round(uv1[:, 1]).astype(int)
    inside = (c1[:, 2] > 0) & (xi >= 0) & (xi < d1.shape[1]) & (yi >= 0) & (yi < d1.shape[0])
    vis = np.zeros(len(world), bool)
    vis[inside] = np.abs(d1[yi[inside], xi[inside]] - c1[inside, 2]) < 0.05 * c1[inside, 2]
    points = {1000 + i: np.r_[p, 128, 128, 128, 0.5] for i, p in enumerate(world)}
    ids = np.array(sorted(points))

    def rec(k, name, pids, pts2d, topk):
        K, T = cams[k]
        d = (d0, d1)[k]
        return ImageInfo(img_path=f"Undistorted_SfM/0015/images/{name}.jpg",
                         depth_path=f"phoenix/S6/zl548/MegaDepth_v1/0015/dense0/depths/{name}.h5",
                         K=K, R=T[:3, :3], t=T[:3, 3], h=d.shape[0], w=d.shape[1],
                         pt3d_ids=pids, pts2d=pts2d, topk=topk)

    ims = {
        0: rec(0, names[0], ids, xy0, [3, 1, 2]),
        1: rec(1, names[1], ids[vis], uv1[vis, :2], [0, 2]),
        2: rec(0, names[0], ids[:120], xy0[:120], [0, 1]),      # a duplicate entry with fewer points
        3: rec(0, names[0], ids[:10], xy0[:10], [0]),           # below n_pts[0]: never a reference
    }
    index = {"0015": {"ims": ims, "qids": [0, 1]}}
    pre = root / "preprocessed"
    (pre / "scene_points3d").mkdir(parents=True)
    fake = types.ModuleType("megadepth_preprocess")
    fake.ImageInfo = ImageInfo
    ImageInfo.__module__ = "megadepth_preprocess"
    sys.modules["megadepth_preprocess"] = fake
    try:
        np.save(pre / "megadepth_2d3d_q500ov0.2-1.0covis3-15.npy", np.array(index, dtype=object), allow_pickle=True)
    finally:
        del sys.modules["megadepth_preprocess"]
        ImageInfo.__module__ = __name__
    np.save(pre / "scene_points3d" / "0015.npy", np.array(points, dtype=object), allow_pickle=True)
    return {"n_points": len(world), "n_visible_1": int(vis.sum())}


def test_megadepth_layout_loader(tmp_path, datasets):
    counts = _write_megadepth_layout(tmp_path, datasets)
    assert counts["n_points"] > 250 and 60 < counts["n_visible_1"] < counts["n_points"]
    pre = tmp_path / "preprocessed"
    ds = MegaDepth2D3D(tmp_path, "preprocessed/megadepth_2d3d_q500ov0.2-1.0covis3-15.npy", pre / "scene_points3d",
                       topk=2, n_pts=(50, 200))
    assert len(ds) == 2
    assert isinstance(ds.images["0015"][0], Record)          # foreign class loaded inertly
    assert ds.reference_ids("0015", 0, None) == [1, 2]        # image 3 has too few points
    s = ds.load(0, np.random.default_rng(0))
    assert s.image.shape == (1600, 1194, 3) and s.image.dtype == np.uint8
    assert s.depth.shape == (1600, 1194) and s.depth.max() > 0
    assert [r.name for r in s.refs] == ["0015/1", "0015/2"]
    assert len(s.refs[0].obs_pts2d) == min(200, counts["n_visible_1"]) and len(s.refs[1].obs_pts2d) == 120
    for r in s.refs:                                          # observations are projections of the points
        cam = r.obs_pts3d.astype(np.float64) @ r.T[:3, :3].T + r.T[:3, 3]
        uv = (cam / cam[:, 2:]) @ r.K.T
        np.testing.assert_allclose(uv[:, :2], r.obs_pts2d, atol=0.05)
    p2, p3, mask = ds.observed_arrays(s)
    assert p2.shape == (2, 200, 2) and p3.shape == (2, 200, 3) and mask.shape == (2, 200)
    assert mask.sum(1).tolist() == [len(s.refs[0].obs_pts2d), 120]
    assert not p3[1, 120:].any() and mask[1, :120].all()
    # query 0 has more than n_pts[1] points in ref 0 only when it is a reference: query 1's ref is image 0
    s1 = ds.load(1, np.random.default_rng(0))
    assert [r.name for r in s1.refs] == ["0015/0", "0015/2"] and len(s1.refs[0].obs_pts2d) == 200
    # random top-k: both valid references get drawn
    rnd = MegaDepth2D3D(tmp_path, pre / "megadepth_2d3d_q500ov0.2-1.0covis3-15.npy", pre / "scene_points3d",
                        topk=1, random_topk=True, n_pts=(50, 200))
    drawn = {rnd.reference_ids("0015", 1, np.random.default_rng(i))[0] for i in range(20)}
    assert drawn == {0, 2}
    (pre / "scene_points3d" / "0015.npy").unlink()
    with pytest.raises(MegaDepthError, match="0015.npy"):
        MegaDepth2D3D(tmp_path, pre / "megadepth_2d3d_q500ov0.2-1.0covis3-15.npy", pre / "scene_points3d").load(0)


def test_real_rgbd_sources(datasets):
    seven = sources.sevenscenes_samples(datasets / "7scenes_stairs_sample", topk=2)
    assert len(seven) == 12
    s = seven[0]
    assert s.image.shape == (480, 640, 3) and s.depth.shape == (480, 640)
    assert 0.3 < (s.depth > 0).mean() <= 1 and 0.2 < np.median(s.depth[s.depth > 0]) < 10
    assert len(s.refs) == 2 and all(r.name != s.name for r in s.refs)
    r = s.refs[0]
    cam = r.obs_pts3d.astype(np.float64) @ r.T[:3, :3].T + r.T[:3, 3]
    uv = (cam / cam[:, 2:]) @ r.K.T
    assert len(r.obs_pts2d) > 100 and np.median(np.linalg.norm(uv[:, :2] - r.obs_pts2d, axis=1)) < 2.0
    pair = sources.megadepth_pair_samples(datasets / "megadepth_sample")
    assert len(pair) == 2 and max(pair[0].image.shape[:2]) == 640
    assert pair[0].depth.shape == pair[0].image.shape[:2] and pair[0].refs[0].name == pair[1].name


# ----------------------------------------------------------------------------- training

TINY = load_config("tiny")


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    root = tmp_path_factory.mktemp("cache")
    return root, features.build_cache(TINY, "train", root, None, progress=False)


def test_cached_features_and_batches(cache):
    _, files = cache
    assert len(files) == 16                                   # 2 scenes x (5 mapping + 3 query)
    s = data.load_sample(files[0])
    V, N, No = 4, TINY.n_matches, TINY.max_obs                  # 2 x topk candidates (random top-k)
    assert s["kq"].shape == (V, N, 2) and s["kr_feats"].shape == (V, N, 64)
    assert s["obs_pts3d"].shape == (V, No, 3) and s["obs_valid"].dtype == bool and s["q_depth"].shape == (96, 128)
    assert s["valid"].sum() > N // 2 and not s["kq"][~s["valid"]].any()
    b = data.Batches(files, 2, 2, True, seed=5)
    first = [next(b) for _ in range(3)]
    assert b.position == (0, 3) and first[0]["kq"].shape == (2, 2, N, 2)
    again = data.Batches(files, 2, 2, True, seed=5)
    again.position = (0, 1)
    nb = next(again)
    for k in nb:
        np.testing.assert_array_equal(nb[k], first[1][k])
    b.position = (0, b.steps_per_epoch)
    assert b.position == (0, 8) and next(b) is not None and b.position == (1, 1)


@pytest.fixture(scope="module")
def fixed_batch_run(cache):
    """6 single-device steps on batch (0, 0): losses, params after step 2, the step function."""
    _, files = cache
    b = data.Batches(files, TINY.batch_size, TINY.topk, True, TINY.seed)
    fn = step.make_train_step(TINY, b.steps_per_epoch)
    state = step.init_state(TINY, b.steps_per_epoch)
    batch = step.put_batch(b.batch(0, 0), None)
    losses, norms, after2 = [], [], None
    for i in range(6):
        state, m = fn(state, batch)
        losses.append(float(m["loss"]))
        norms.append(float(m["grad_norm"]))
        if i == 1:
            after2 = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state.params)
    return losses, (norms, after2), fn, state, m


def test_tiny_training_lowers_loss_on_fixed_batch(fixed_batch_run):
    losses, _, fn, state, m = fixed_batch_run
    assert np.all(np.isfinite(losses)) and losses[-1] < 0.85 * losses[0], losses
    assert int(state.step) == 6 and float(m["lr"]) == pytest.approx(TINY.lr)
    assert fn._cache_size() == 1                              # no retrace across steps
    other = dataclasses.replace(TINY, max_steps=99, log_every=7)   # bookkeeping only: same compiled step
    assert step.make_train_step(other, 8) is fn


def test_step_decay_schedule():
    cfg = dataclasses.replace(TINY, lr_milestones=(1, 3))
    sched = step.lr_schedule(cfg, steps_per_epoch=10)
    assert [float(sched(s)) for s in (0, 9, 10, 29, 30, 100)] == pytest.approx([1e-3, 1e-3, 5e-4, 5e-4, 2.5e-4, 2.5e-4])


def _params(workdir: Path):
    from deviloc_jax.checkpoint import load_params

    return load_params(workdir / "pin_final")[0]


def test_checkpoint_resume_equals_uninterrupted(cache, tmp_path):
    root, _ = cache
    cfg = dataclasses.replace(TINY, max_steps=4, val_every=100, ckpt_every=1, keep_checkpoints=2)
    full = fit(cfg, tmp_path / "full", None, cache_root=root, progress=False)
    assert full["step"] == 4 and np.isfinite(full["loss"]) and 0 <= full["auc@10"] <= 1
    assert sorted(int(p.name) for p in (tmp_path / "full" / "checkpoints").iterdir() if p.name.isdigit()) == [3, 4]

    part = dataclasses.replace(cfg, max_steps=2)
    fit(part, tmp_path / "split", None, cache_root=root, progress=False)
    with pytest.raises(ValueError, match="--resume"):
        fit(cfg, tmp_path / "split", None, cache_root=root, progress=False)
    with pytest.raises(ValueError, match="lr"):
        fit(dataclasses.replace(cfg, lr=5e-4), tmp_path / "split", None, resume=True, cache_root=root, progress=False)
    resumed = fit(cfg, tmp_path / "split", None, resume=True, cache_root=root, progress=False)
    assert resumed["step"] == 4
    a, b = _params(tmp_path / "full"), _params(tmp_path / "split")
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)):
        np.testing.assert_array_equal(x, y)
    logs = [json.loads(line) for line in (tmp_path / "split" / "metrics.jsonl").read_text().splitlines()]
    full_logs = [json.loads(line) for line in (tmp_path / "full" / "metrics.jsonl").read_text().splitlines()]
    step4 = [r for r in logs if r["event"] == "train" and r["step"] == 4][0]
    full4 = [r for r in full_logs if r["event"] == "train" and r["step"] == 4][0]
    assert step4["loss"] == full4["loss"]
    # a damaged newest checkpoint: resume falls back to the one before and says so
    files = sorted((p for p in (tmp_path / "split" / "checkpoints" / "4").rglob("*") if p.is_file()),
                   key=lambda p: p.stat().st_size)
    files[-1].write_bytes(files[-1].read_bytes()[: files[-1].stat().st_size // 2])
    from deviloc_jax.train.checkpoints import Checkpoints

    ck = Checkpoints(tmp_path / "split" / "checkpoints", 2)
    template = step.init_state(cfg, 2)
    _, meta, at, skipped = ck.restore_intact(template)
    assert at == 3 and [s for s, _ in skipped] == [4] and meta["config"]["max_steps"] == 4
    ck.close()
    again = fit(cfg, tmp_path / "split", None, resume=True, cache_root=root, progress=False)
    assert again["step"] == 4
    for x, y in zip(jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(_params(tmp_path / "split"))):
        np.testing.assert_array_equal(x, y)


def test_train_command_runs_and_exports(cache, tmp_path, capsys):
    """`deviloc-jax train` end to end on the tiny preset (the compiled step and validation are
    the ones the tests above built, so this takes seconds), then `--export` loads back."""
    from deviloc_jax.cli import main
    from deviloc_jax.weights import load_pin

    root, _ = cache
    work, export = tmp_path / "run", tmp_path / "pin"
    assert main(["train", "--config", "tiny", "--max-steps", "2", "--datasets", "none", "--workdir", str(work),
                 "--cache", str(root), "--export", str(export), "--no-progress"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[out.index("{\n"):])
    assert summary["step"] == 2 and np.isfinite(summary["loss"]) and summary["exported"] == str(export)
    params, cfg = load_pin(export)
    assert cfg.dim_feat > 0 and all(np.isfinite(v).all() for v in jax.tree_util.tree_leaves(params))


_SHARDED = textwrap.dedent("""
    import os, sys
    import jax, numpy as np
    jax.config.update("jax_default_matmul_precision", "highest")
    if "RANK" in os.environ:              # one of 2 processes with one CPU device each
        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(f"localhost:{os.environ['PORT']}", num_processes=2,
                                   process_id=int(os.environ["RANK"]))
        assert jax.process_count() == 2 and jax.local_device_count() == 1
    from deviloc_jax.train import data, step
    from deviloc_jax.train.config import load_config
    assert jax.device_count() == 2, jax.devices()
    cfg = load_config("tiny")
    out, files = sys.argv[1], sys.argv[2:]
    b = data.Batches(files, cfg.batch_size, cfg.topk, True, cfg.seed)
    mesh = step.data_mesh()
    state = step.replicate(step.init_state(cfg, b.steps_per_epoch), mesh)
    fn = step.make_train_step(cfg, b.steps_per_epoch, mesh)
    batch = step.put_batch(b.batch(0, 0), mesh)
    assert batch["kq"].sharding.spec[0] == "data" and len(batch["kq"].addressable_shards) == jax.local_device_count()
    losses, norms = [], []
    for _ in range(2):
        state, m = fn(state, batch)
        losses.append(float(m["loss"]))
        norms.append(float(m["grad_norm"]))
    leaves = jax.tree_util.tree_leaves(state.params)
    assert leaves[0].sharding.is_fully_replicated
    if jax.process_index() == 0:
        np.savez(out, losses=losses, norms=norms, *[np.asarray(x.addressable_data(0)) for x in leaves])
""")


def _free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("localhost", 0))
        return s.getsockname()[1]


@pytest.mark.parametrize("processes", [1, 2])
def test_sharded_step_equals_single_device(cache, fixed_batch_run, tmp_path, processes):
    """Two steps with the batch sharded over 2 CPU devices == two single-device steps: in one
    process with 2 devices, and in 2 processes (jax.distributed on localhost, gloo collectives)
    with one device each, as on a cluster."""
    _, files = cache
    losses, (norms, after2), *_ = fixed_batch_run
    out = tmp_path / "sharded.npz"
    cmd = [sys.executable, "-c", _SHARDED, str(out), *map(str, files)]
    env = os.environ | {"JAX_PLATFORMS": "cpu"}
    if processes == 1:
        procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                  env=env | {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"})]
    else:
        port = str(_free_port())
        procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
                                  env=env | {"RANK": str(r), "PORT": port}) for r in range(2)]
    for p in procs:
        _, err = p.communicate(timeout=600)
        assert p.returncode == 0, err[-3000:]
    with np.load(out) as z:
        np.testing.assert_allclose(z["losses"], losses[:2], rtol=1e-5)
        np.testing.assert_allclose(z["norms"], norms[:2], rtol=1e-5)      # the gradients agree
        sharded = [z[f"arr_{i}"] for i in range(len(z.files) - 2)]
    single = jax.tree_util.tree_leaves(after2)
    assert len(sharded) == len(single)
    diff = np.concatenate([np.abs(b - a).ravel() for a, b in zip(single, sharded)])
    # Adam's first steps are ~ lr * sign(g): entries whose gradient is ~eps may flip on
    # float-rounding noise, so allow a few of them, bounded by the step size
    assert np.mean(diff <= 1e-6) > 0.999 and diff.max() <= 2 * 2 * TINY.lr


def test_config_files_and_presets(tmp_path):
    assert load_config("megadepth").max_obs == 8000 and load_config("megadepth").image_size == 864
    assert load_config("megadepth").lr_milestones == (5, 10, 15, 20, 25, 30)
    f = tmp_path / "run.json"
    f.write_text(json.dumps({"base": "tiny", "lr": 5e-4, "pin_overrides": {"dim_model": 64, "dim_point": 32}}))
    cfg = load_config(str(f))
    assert cfg.lr == 5e-4 and dict(cfg.pin_overrides) == {"dim_model": 64, "dim_point": 32}
    assert step.pin_config(cfg).dim_model == 64 and hash(cfg)
    with pytest.raises(ValueError, match="unknown training config keys"):
        TrainConfig.from_dict({"learning_rate": 1})
    with pytest.raises(ValueError, match="neither a preset"):
        load_config("nope")
    f.write_text(json.dumps({"base": "tiny", "lr": "fast"}))
    with pytest.raises(ValueError, match="'lr' must be float, got 'fast'"):
        load_config(str(f))
    with pytest.raises(ValueError, match="batch_size"):
        TrainConfig(batch_size=0)


def test_shipped_pin_loads_and_fits_its_preset():
    from deviloc_jax.models.pin import CONFIGS, param_template
    from deviloc_jax.weights import WEIGHTS_DIR, load_pin

    params, cfg = load_pin(matcher="xfeat")
    assert cfg == CONFIGS["xfeat-prior-conf"]
    want = param_template(cfg)
    assert jax.tree_util.tree_structure(params) == jax.tree_util.tree_structure(want)
    for g, w in zip(jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(want)):
        assert g.shape == w.shape and g.dtype == np.float32 and np.isfinite(g).all()
    assert (WEIGHTS_DIR / "pin_xfeat" / "MODEL_CARD.md").exists()
    size = sum(f.stat().st_size for f in (WEIGHTS_DIR / "pin_xfeat").rglob("*") if f.is_file())
    assert size < 10e6


def test_padding_values_never_change_the_loss(cache, fixed_batch_run):
    """Garbage in masked-out matches / observed points leaves the loss bit-identical."""
    from deviloc_jax.train.validate import _loss

    _, files = cache
    *_, state, _m = fixed_batch_run
    b = data.Batches(files, TINY.batch_size, TINY.topk, False, TINY.seed).batch(0, 1)
    b["obs_valid"][..., 40:] = False
    b["valid"][..., 60:] = False
    rng = np.random.default_rng(0)
    noisy = {k: v.copy() for k, v in b.items()}
    for key, mask in (("obs_pts2d", "obs_valid"), ("obs_pts3d", "obs_valid"), ("obs_feats", "obs_valid"),
                      ("kq", "valid"), ("kr", "valid"), ("kr_feats", "valid")):
        pad = ~noisy[mask]
        noisy[key][pad] = rng.uniform(-500, 500, noisy[key][pad].shape).astype(noisy[key].dtype)
    pin_cfg = step.pin_config(TINY)
    kw = dict(pin_cfg=pin_cfg, qt_size=TINY.qt_size, label_px=TINY.conf_label_px)
    clean = float(_loss(state.params, step.put_batch(b, None), **kw))
    dirty = float(_loss(state.params, step.put_batch(noisy, None), **kw))
    assert np.isfinite(clean) and clean == dirty


def test_fit_on_megadepth_layout(tmp_path, datasets):
    """The megadepth source end to end (oracle matches): cache, 2 steps, validation, export."""
    _write_megadepth_layout(tmp_path / "md", datasets)
    cfg = dataclasses.replace(TINY, source="megadepth", data=str(tmp_path / "md"), train_scenes=("0015",),
                              val_scenes=("0015",), depth_hw=(1600, 1600), max_steps=2, batch_size=1,
                              random_topk=False, min_obs=50)
    out = fit(cfg, tmp_path / "run", None, progress=False)
    assert out["step"] == 2 and out["n_queries"] == 2 and np.isfinite(out["loss"])
    assert (tmp_path / "run" / "pin_final" / "config.json").exists()


def test_training_only_the_confidence_head(cache, fixed_batch_run):
    """train_params="conf": two steps move the confidence head and leave every other parameter
    bit-identical; the label radius reaches the loss (another radius, another loss)."""
    _, files = cache
    cfg = dataclasses.replace(TINY, train_params="conf", conf_label_px=2.0)
    b = data.Batches(files, cfg.batch_size, cfg.topk, True, cfg.seed)
    fn = step.make_train_step(cfg, b.steps_per_epoch)
    state = step.init_state(cfg, b.steps_per_epoch)
    before = jax.tree_util.tree_map(lambda x: np.array(x, copy=True), state.params)
    batch = step.put_batch(b.batch(0, 0), None)
    for _ in range(2):
        state, m = fn(state, batch)
    assert float(m["loss"]) != fixed_batch_run[0][1]          # TINY's 2nd loss: 8 px labels, all params
    moved = {k for k, v in before.items() if any(not np.array_equal(x, y) for x, y in zip(
        jax.tree_util.tree_leaves(v), jax.tree_util.tree_leaves(state.params[k])))}
    assert moved == {"out_conf"}                              # TINY's PIN has no conf_prior term
    with pytest.raises(ValueError, match="train_params must be one of"):
        TrainConfig(train_params="depth")


def test_init_from_other_params_keeps_what_they_lack(capsys):
    from deviloc_jax.models.pin import PINConfig, init_params

    from deviloc_jax.train.loop import _init_from

    small = PINConfig(dim_point=16, dim_model=32, nhead=2, n_propa_layers=1, n_infer_layers=1, dim_feat=8,
                      depth_prior=2)
    given = init_params(small, jax.random.PRNGKey(1))
    fresh = init_params(dataclasses.replace(small, conf_prior=1), jax.random.PRNGKey(2))
    got = _init_from(fresh, given, "X")
    assert "['conf_prior'] not in it" in capsys.readouterr().out
    for k in given:
        for a, b in zip(jax.tree_util.tree_leaves(got[k]), jax.tree_util.tree_leaves(given[k])):
            np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(got["conf_prior"]["kernel"], fresh["conf_prior"]["kernel"])
    with pytest.raises(ValueError, match="does not have"):
        _init_from(given, fresh, "X")                             # a module the run lacks
    other = init_params(dataclasses.replace(small, dim_feat=16), jax.random.PRNGKey(1))
    with pytest.raises(ValueError, match="other shapes"):
        _init_from(fresh, other, "X")


def test_observed_dropout_fixed_and_per_view_rates():
    batch = {"obs_valid": np.ones((4, 8, 4096), bool)}
    key = jax.random.PRNGKey(7)
    fixed = np.asarray(step.drop_observed(batch, key, 0.3)["obs_valid"])
    # a fixed rate keeps the key stream of earlier runs: one uniform draw against the rate
    np.testing.assert_array_equal(fixed, np.asarray(jax.random.uniform(key, (4, 8, 4096)) >= 0.3))
    kept = np.asarray(step.drop_observed(batch, key, 0.1, 0.9)["obs_valid"]).mean(-1)      # [B, V]
    assert kept.min() < 0.35 and kept.max() > 0.65 and np.all((kept > 0.07) & (kept < 0.93))
    assert step.drop_observed(batch, key, 0.0) is batch
    with pytest.raises(ValueError, match="obs_dropout_max"):
        TrainConfig(obs_dropout_max=1.0)
    assert load_config("real-prior").pin == "xfeat-prior" and step.pin_config(load_config("real-prior")).depth_prior
