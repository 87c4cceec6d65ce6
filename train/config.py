"""Training configurations: one dataclass, named presets, JSON files.

    cfg = load_config("synthetic")            # a preset
    cfg = load_config("my_run.json")          # a JSON file: {"base": "synthetic", ...overrides}

Presets:
  megadepth  the paper's setup: MegaDepth in the upstream preprocessed layout, TopicFM
             features, 2 random top-k references, image size 864, 8000 observed points,
             AdamW 1e-3 / wd 1e-3, x0.5 at epochs 5..30, clip 1.0, 50 epochs.
  synthetic  what runs on a CPU here (~35 min on 2 busy cores): 16 generated scenes (+ the
             7-Scenes frames; the MegaDepth pair and 3 more scenes validate), XFeat*
             features, 2 of 4 co-visible references, 512 matches and 512 observed points
             per view, 5 epochs (430 steps of 2 queries) with the decay at epochs 3 and 4
             (upstream's rule, shortened).
  real       real posed images (train/public_data.py, `deviloc-jax fetch-data`): HoloLens
             frames with measured depth, DTU scan 65 with labels triangulated from the known
             poses, plus the 7-Scenes frames; validation on instant-ngp's fox and the
             MegaDepth pair (scenes never trained on). XFeat* features, SIFT maps from the
             poses as observed points, images at 640 px.
  real-prior the depth-prior PIN (`xfeat-prior`) on the real data, observed points dropped at
             per-view rates up to 95 %; real-prior-conf then retrains only its confidence
             (`--init` the real-prior weights), with a trust term, on 2 px labels.
  tiny       a smoke run for tests: 2 small synthetic scenes, oracle matches, a few steps.
"""
from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from pathlib import Path


TRAIN_PARAMS = ("all", "conf")


@dataclass(frozen=True)
class TrainConfig:
    """Everything a training run depends on (saved next to its checkpoints).

    Data
      source: "synthetic" | "posed" (posed image sets, train/scenes.py) | "megadepth"
        (upstream preprocessed layout under `data`).
      data: dataset root (megadepth) or None; train_scenes / val_scenes: megadepth scene ids
        (empty: the first 90 % of the index's scenes train, the rest validate), or for "posed"
        public scene names (train/public_data.py) or folders of any `datasets.posed` layout.
      matcher: "xfeat" | "topicfm" | "oracle" (ground-truth matches with patch features;
        for tests and debugging only); matcher_weights: the TopicFM checkpoint (topicfm_fast.ckpt
        or the DeViLoc .ckpt; XFeat* fetches its own weights).
      pin: PIN config name (deviloc_jax.models.pin.CONFIGS); pin_overrides: (field, value)
        pairs of PINConfig replaced on top of it (the tiny preset's small PIN); a JSON
        file may give them as an object.
      n_scenes / n_val_scenes: synthetic training / held-out scenes; scene_views: (mapping,
        queries) views per scene; image_hw: synthetic view size.
      real_sources: extra real sources added to training ("7scenes") and validation
        ("megadepth_pair") from the shared datasets folder.
      topk: references per query (upstream topk_retrieval); random_topk: sample them at
        random among the top 2*topk co-visible views in training.
      n_matches: matches per query-reference pair; max_obs: observed points per view
        (upstream n_pts[1]); min_obs: references with fewer points are skipped (n_pts[0]).
      image_size: long side images are resized to before matching (upstream img_size 864);
        posed images are prepared (undistorted, resized) at it.
      depth_hw: the fixed (H, W) query depth maps are padded to (megadepth).
    Optimisation (upstream values)
      batch_size (global, split over devices), epochs, lr, weight_decay, lr_milestones
      (epochs), lr_gamma, grad_clip, max_steps (stop early; None = all epochs), seed.
      qt_size: observed assignment / CPA cell size (upstream 4 for megadepth, 2 default).
      conf_thr: CPA threshold at validation.
      matmul_precision: jax.default_matmul_precision of the step ("highest" = float32,
        "bfloat16" = bf16 inputs with f32 accumulation: the mixed-precision option;
        params, optimizer and geometry stay float32).
      obs_dropout: augmentation, each observed point is dropped with this probability.
      obs_dropout_max: if above obs_dropout, each reference view draws its drop probability
        uniformly from [obs_dropout, obs_dropout_max] (maps of every density, `--map-fraction`).
      conf_label_px: a lifted point's confidence label is 1 when it projects within this many
        pixels of its query keypoint (upstream 8).
      train_params: "all", or "conf" to train only PIN's confidence head (`--init` weights'
        points stay exactly as they are).
    Bookkeeping
      val_every / ckpt_every / log_every (steps), keep_checkpoints, ransac (PnP inlier px).
    """

    source: str = "synthetic"
    data: str | None = None
    matcher: str = "xfeat"
    matcher_weights: str | None = None
    pin: str = "xfeat"
    train_scenes: tuple[str, ...] = ()
    val_scenes: tuple[str, ...] = ()
    n_scenes: int = 24
    n_val_scenes: int = 2
    scene_views: tuple[int, int] = (10, 6)
    image_hw: tuple[int, int] = (480, 640)
    real_sources: tuple[str, ...] = ("7scenes", "megadepth_pair")
    topk: int = 2
    random_topk: bool = True
    n_matches: int = 512
    max_obs: int = 512
    min_obs: int = 50
    image_size: int = 864
    depth_hw: tuple[int, int] = (480, 640)
    batch_size: int = 2
    epochs: int = 50
    lr: float = 1e-3
    weight_decay: float = 1e-3
    lr_milestones: tuple[int, ...] = (5, 10, 15, 20, 25, 30)
    lr_gamma: float = 0.5
    grad_clip: float = 1.0
    max_steps: int | None = None
    seed: int = 1995
    qt_size: float = 2.0
    conf_thr: float = 0.1
    matmul_precision: str = "highest"
    obs_dropout: float = 0.1
    obs_dropout_max: float = 0.0
    val_every: int = 200
    ckpt_every: int = 100
    log_every: int = 10
    keep_checkpoints: int = 3
    ransac: float = 8.0
    pin_overrides: tuple[tuple[str, int], ...] = ()
    conf_label_px: float = 8.0
    train_params: str = "all"

    def __post_init__(self):
        for f in dataclasses.fields(self):
            value, default = getattr(self, f.name), f.default
            if default is None and value is None:
                continue
            want = type(default) if default is not None else (int if f.name == "max_steps" else str)
            ok = (isinstance(value, (int, float)) and not isinstance(value, bool) if want is float
                  else isinstance(value, int) and not isinstance(value, bool) if want is int
                  else isinstance(value, want))
            if not ok:
                raise ValueError(f"training config {f.name!r} must be {want.__name__}, got {value!r}")
        positive = ("topk", "n_matches", "max_obs", "image_size", "batch_size", "epochs", "val_every",
                    "ckpt_every", "log_every", "keep_checkpoints", "lr", "qt_size", "ransac", "conf_label_px")
        bad = [k for k in positive if not getattr(self, k) > 0]
        if bad or not (0 <= self.obs_dropout < 1 and 0 <= self.obs_dropout_max < 1) or (self.max_steps is not None and self.max_steps < 0):
            raise ValueError(f"training config: {bad or ['obs_dropout or max_steps']} out of range "
                             f"(positive numbers; obs_dropout, obs_dropout_max in [0, 1); max_steps >= 0)")

        if self.train_params not in TRAIN_PARAMS:
            raise ValueError(f"training config train_params must be one of {TRAIN_PARAMS}, got {self.train_params!r}")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "TrainConfig":
        names = {f.name: f for f in dataclasses.fields(cls)}
        unknown = sorted(set(d) - set(names))
        if unknown:
            raise ValueError(f"unknown training config keys {unknown}; known: {sorted(names)}")
        out = {}
        for k, v in d.items():
            if k == "pin_overrides":
                v = tuple(sorted(v.items())) if isinstance(v, dict) else tuple(tuple(kv) for kv in v)
            elif isinstance(v, list) and isinstance(names[k].default, tuple):
                v = tuple(v)
            out[k] = v
        return cls(**out)

    def same_run(self, other: "TrainConfig") -> bool:
        """Whether two configs describe the same run (max_steps, the run length, may differ)."""
        return dataclasses.replace(self, max_steps=None) == dataclasses.replace(other, max_steps=None)


_REAL = TrainConfig(
    source="posed", train_scenes=("hololens-000", "dtu-scan65"), val_scenes=("fox",),
    real_sources=("7scenes", "megadepth_pair"), topk=2, random_topk=True, n_matches=1024, max_obs=1024,
    min_obs=50, image_size=640, depth_hw=(640, 640), batch_size=2, epochs=12, lr=5e-4,
    lr_milestones=(6, 9), qt_size=2.0, val_every=200, ckpt_every=100, log_every=10, ransac=8.0,
    obs_dropout=0.1)

CONFIGS: dict[str, TrainConfig] = {
    "megadepth": TrainConfig(
        source="megadepth", data="data/megadepth", matcher="topicfm", pin="topicfm", topk=2,
        random_topk=True, n_matches=2048, max_obs=8000, min_obs=50, image_size=864, depth_hw=(1600, 1600),
        batch_size=4, epochs=50, qt_size=4.0, real_sources=(), val_every=5000, ckpt_every=1000,
        log_every=50, ransac=5.0, obs_dropout=0.0),
    "synthetic": TrainConfig(n_scenes=16, n_val_scenes=3, scene_views=(7, 3), epochs=5, lr_milestones=(3, 4),
                             val_every=100, ckpt_every=50, log_every=10),
    "real": _REAL,
    # real with the depth-prior PIN and maps of every density; fewer epochs: the prior starts close
    "real-prior": dataclasses.replace(_REAL, epochs=8, lr_milestones=(5, 7), obs_dropout_max=0.95, pin="xfeat-prior"),
    # real-prior's confidence retrained from its weights (`--init`), with the trust term
    # (PINConfig.conf_prior) and labels at 2 px, the median error of real-prior's points on its
    # own training queries (with 8 px, 91 % of the labels are 1)
    "real-prior-conf": dataclasses.replace(_REAL, epochs=4, lr=2e-3, lr_milestones=(3,), obs_dropout_max=0.95,
                                           pin="xfeat-prior-conf", train_params="conf", conf_label_px=2.0),
    "tiny": TrainConfig(
        matcher="oracle", n_scenes=2, n_val_scenes=1, scene_views=(5, 3), image_hw=(96, 128),
        depth_hw=(96, 128), real_sources=(), n_matches=96, max_obs=64, min_obs=8, batch_size=2, epochs=2,
        max_steps=6, val_every=3, ckpt_every=2, log_every=1, keep_checkpoints=2, ransac=8.0,
        pin_overrides=(("dim_point", 32), ("dim_model", 32), ("nhead", 2), ("n_infer_layers", 1))),
}


def load_config(name_or_path: str, **overrides) -> TrainConfig:
    """A preset name or a JSON file ({"base": preset, ...fields}); keyword overrides win."""
    if name_or_path in CONFIGS:
        cfg = CONFIGS[name_or_path]
    else:
        path = Path(name_or_path)
        if not path.is_file():
            raise ValueError(f"--config {name_or_path!r} is neither a preset ({sorted(CONFIGS)}) nor a file")
        d = json.loads(path.read_text())
        base = d.pop("base", "synthetic")
        if base not in CONFIGS:
            raise ValueError(f"{path}: base {base!r} is not a preset ({sorted(CONFIGS)})")
        cfg = TrainConfig.from_dict(CONFIGS[base].to_dict() | d)
    if overrides:
        cfg = TrainConfig.from_dict(cfg.to_dict() | {k: v for k, v in overrides.items() if v is not None})
    return cfg
