"""The one assembly of the pipeline: a protocol, a lifting method, a matcher, PIN's weights and a
map -> everything a run needs (`Pipeline`: the matcher, PIN, the map it localizes against, the
`LocalizeConfig` with its `PnPOptions`, the second pass). `localize`, `evaluate`, `map-density`,
the demo and the crosscheck's eval path build their runs here; what each lifting method needs is
read from `lifting.METHODS`.

    name = check_matcher("deviloc", None, None)        # "xfeat"; refusals before any heavy work
    pipe = assemble(protocol, "deviloc", name, smap, cache_dir)
    result = pipe.localizer().localize(query)
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .datasets.evalset import Protocol
from .errors import UsageError
from .lifting import METHODS
from .localize import LocalizeConfig, Localizer, SecondPass
from .maps import SceneMap
from .matchers import DEFAULT_MATCHER, KEYPOINTS_ONLY, make_matcher
from .matching import Matcher

# the lifting method of "deviloc"'s second pass (on its own matcher and map, `second_pass`)
SECOND_PASS_METHOD = "sparse"
# its map per weak query (`sparse.neighbourhood`): the references and the images nearest them, 20 in all,
# each matched with its 3 pose-nearest among them (at most 60 pairs); docs/results.md "The second pass's map"
SECOND_MAP_IMAGES = 20
SECOND_MAP_NEIGHBOURS = 3


def _either(names: list[str]) -> str:
    return ", ".join(names[:-1]) + " or " + names[-1] if len(names) > 1 else names[0]


def check_matcher(method: str, matcher: str | None, matcher_weights: str | None = None) -> str:
    """The matcher of a run: `matcher`, else the method's own (MethodSpec.matcher), else
    DEFAULT_MATCHER. Refuses (UsageError) what cannot work: a method with its own matcher and
    another one, a matcher without features (KEYPOINTS_ONLY) for a method that runs PIN, TopicFM
    without its checkpoint."""
    spec = METHODS[method]
    name = matcher or spec.matcher or DEFAULT_MATCHER
    if spec.matcher is not None and name != spec.matcher:
        raise UsageError(f"--method {method} matches the map's own XFeat keypoints with LighterGlue: "
                         f"--matcher {spec.matcher} (the default for it)")
    if name in KEYPOINTS_ONLY and spec.pin:
        without = [m for m in reversed(METHODS) if not METHODS[m].pin]
        raise UsageError(f"--method {method} runs PIN, and --matcher {name} has no features for it: use "
                         f"--method {_either(without)}")
    if name == "topicfm" and not matcher_weights:
        raise UsageError("--matcher topicfm needs --matcher-weights (topicfm_fast.ckpt or the DeViLoc .ckpt)")
    return name


def localize_config(protocol: Protocol, method: str, covis_clustering: bool = False) -> LocalizeConfig:
    """The `LocalizeConfig` of a protocol for a lifting method: the protocol's settings where it
    fixes them, the pipeline's defaults elsewhere; no sub-pixel refinement where the protocol turns
    it off or the method has none (MethodSpec.subpixel)."""
    from .pnp import PnPOptions
    from .trust import TrustConfig

    given = {k: getattr(protocol, k) for k in ("topk", "qt_size", "conf_thr", "max_obs", "min_obs", "pin_below",
                                               "second_pass", "gate_inferred")
             if getattr(protocol, k) is not None}
    if protocol.subpixel is False or not METHODS[method].subpixel:
        given["subpixel"] = None
    if protocol.min_inliers is not None:
        given["trust"] = TrustConfig(min_inliers=protocol.min_inliers)
    return LocalizeConfig(method=method, covis_clustering=covis_clustering,
                          pnp=PnPOptions() if protocol.ransac is None else PnPOptions(ransac=protocol.ransac), **given)


class Parts:
    """The matchers and PIN weights made so far: runs assembled with the same Parts share them (one
    compile per matcher, one load per weights file)."""

    def __init__(self):
        self._made: dict = {}

    def matcher(self, protocol: Protocol, name: str, weights: str | None = None) -> Matcher:
        """The matcher `name` at the protocol's image size, matches, features and TopicFM threshold
        (`matchers.make_matcher`; weights: TopicFM's checkpoint, or LighterGlue's file)."""
        key = ("matcher", protocol.image_size, protocol.n_matches, protocol.n_features, protocol.match_thr, name,
               weights)
        if key not in self._made:
            self._made[key] = make_matcher(name, protocol.image_size, protocol.n_matches, protocol.n_features,
                                           weights, protocol.match_thr)
        return self._made[key]

    def pin(self, weights: str | None, matcher: str) -> tuple[dict, Any]:
        """(params, PINConfig) from `weights` (None: the PIN shipped for `matcher`; `weights.load_pin`)."""
        from .weights import load_pin

        key = ("pin", weights, matcher)
        if key not in self._made:
            self._made[key] = load_pin(weights, matcher)
        return self._made[key]


@dataclass(frozen=True)
class Pipeline:
    """Everything a run needs (`assemble`).

    protocol; matcher: the Matcher (its `name` goes into reports); pin: (params, PINConfig) for
    the methods that run PIN, else None; smap: the map the queries are localized against (the
    sparse map for MethodSpec.sparse_map, thinned for a map fraction); config: the LocalizeConfig
    (`pnp`: its PnPOptions); second: the second pass (None: none); cache_dir: maps/matches cache;
    parts: the Parts it was made of.
    """

    protocol: Protocol
    matcher: Matcher
    pin: tuple[dict, Any] | None
    smap: SceneMap
    config: LocalizeConfig
    second: SecondPass | None
    cache_dir: Path | None
    parts: Parts

    @property
    def method(self) -> str:
        return self.config.method

    @property
    def pnp(self):
        return self.config.pnp

    def localizer(self, **kw) -> Localizer:
        """The Localizer of this run (kw: `Localizer`'s own, e.g. read_image)."""
        params, pin_cfg = self.pin if self.pin is not None else (None, None)
        return Localizer(self.smap, self.matcher, self.config, params, pin_cfg, cache_dir=self.cache_dir,
                         second=self.second, **kw)

    def retrieval_matcher(self) -> Matcher:
        """The matcher whose dense descriptors rank references (`retrieval.pairs_from_matcher`): the run's
        own, else (keypoints only) DEFAULT_MATCHER at the protocol."""
        if self.matcher.name not in KEYPOINTS_ONLY:
            return self.matcher
        return self.parts.matcher(self.protocol, DEFAULT_MATCHER)


def _sparse_map(smap: SceneMap, matcher: Matcher, cache_dir, options=None, progress: bool = True) -> SceneMap:
    """The map of smap's images and poses, its points triangulated from the matcher's keypoints
    (`sparse.sparse_map_like`, cached in cache_dir)."""
    from .sparse import SparseMapOptions, sparse_map_like

    return sparse_map_like(smap, matcher, cache_dir, progress=progress, options=options or SparseMapOptions())


def second_pass(smap: SceneMap, protocol: Protocol, cache_dir, parts: Parts, progress: bool = True) -> SecondPass:
    """The second pass of the methods with MethodSpec.second_pass: SECOND_PASS_METHOD's matcher at the
    protocol's image size and features, made on first use, on each weak query's own map: its references and
    the images of smap nearest them, SECOND_MAP_IMAGES in all, each matched with its SECOND_MAP_NEIGHBOURS
    pose-nearest among them, triangulated from the matcher's keypoints (`sparse.neighbourhood`,
    `sparse.build_sparse_map`; cached per images and pairs, features and pair matches shared between
    queries). So a weak query costs its neighbourhood, never the whole map."""
    from .caches import LRU
    from .sparse import SparseMemo, build_sparse_map, neighbourhood

    name = METHODS[SECOND_PASS_METHOD].matcher

    def make():
        lg = parts.matcher(protocol, name)
        cfg = localize_config(protocol, SECOND_PASS_METHOD)
        memo, localizers = SparseMemo(), LRU(8)
        print(f"second pass: XFeat + LighterGlue maps of each weak query's references and the images nearest "
              f"them ({SECOND_MAP_IMAGES} in all, cached)")

        def for_refs(refs: list[str]) -> Localizer:
            names, pairs = neighbourhood(smap.names, smap.poses, refs, SECOND_MAP_IMAGES, SECOND_MAP_NEIGHBOURS)
            return localizers.get_or((tuple(names), tuple(pairs)), lambda: Localizer(
                build_sparse_map(smap.image_dir, names, smap.cameras, smap.poses, lg, cache_dir=cache_dir,
                                 progress=progress, pairs=pairs, memo=memo), lg, cfg, cache_dir=cache_dir,
                features=memo.features))      # the references' features, extracted for the map

        return for_refs

    return SecondPass(f"{name} {protocol.image_size} {protocol.n_features} {protocol.n_matches} "
                      f"map {SECOND_MAP_IMAGES} images x {SECOND_MAP_NEIGHBOURS} pairs", make)


def assemble(protocol: Protocol, method: str, matcher: str | Matcher | None, smap: SceneMap, cache_dir=None, *,
             matcher_weights: str | None = None, pin_weights: str | None = None, map_fraction: float = 1.0,
             map_seed: int = 0, sparse_options=None, covis_clustering: bool = False, parts: Parts | None = None,
             progress: bool = True) -> Pipeline:
    """A run of lifting method `method` on `smap` under `protocol`.

    matcher: a matcher name (None: the method's, `check_matcher`), made at the protocol's settings
      (matcher_weights: its file), or a Matcher used as it is.
    pin_weights: PIN's (`weights.load_pin`; None: the PIN shipped for the matcher), loaded for the
      methods that run PIN. map_fraction, map_seed: keep this seeded random fraction of the map's
      points (`SceneMap.thinned`). sparse_options: the sparse map's (`sparse.SparseMapOptions`).
    parts: the matchers and PIN weights to share with other runs (default: none shared).
    """
    spec = METHODS[method]
    parts = parts or Parts()
    if matcher is None or isinstance(matcher, str):
        matcher = parts.matcher(protocol, check_matcher(method, matcher, matcher_weights), matcher_weights)
    pin = parts.pin(pin_weights, matcher.name) if spec.pin else None
    if spec.sparse_map:
        smap = _sparse_map(smap, matcher, cache_dir, sparse_options, progress)
    if map_fraction != 1.0:
        smap = smap.thinned(map_fraction, map_seed)
    config = localize_config(protocol, method, covis_clustering)
    second = (second_pass(smap, protocol, cache_dir, parts, progress) if spec.second_pass and config.second_pass
              else None)
    return Pipeline(protocol, matcher, pin, smap, config, second, None if cache_dir is None else Path(cache_dir), parts)
