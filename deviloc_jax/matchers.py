"""The matchers by name: `make_matcher("xfeat" | "topicfm" | "xfeat-lg", ...)` builds one behind the
`matching.Matcher` interface (kept apart from matching.py, which the models import)."""
from __future__ import annotations

from .matching import Matcher

# name -> what it is, for --help
MATCHERS = {"xfeat": "XFeat*", "topicfm": "TopicFM", "xfeat-lg": "XFeat + LighterGlue"}
# the matcher of a run that names none (and whose lifting method has none of its own)
DEFAULT_MATCHER = "xfeat"
# matchers of sparse keypoints without features (dim_feat 0): nothing for PIN, no dense descriptors for retrieval
KEYPOINTS_ONLY = ("xfeat-lg",)


def make_matcher(name: str, image_size: int | None = None, n_matches: int | None = None,
                 n_features: int | None = None, weights: str | None = None, match_thr: float | None = None) -> Matcher:
    """The matcher `name` (one of MATCHERS) at a long side of image_size px, keeping n_matches
    matches per pair; n_features: XFeat* features (xfeat-lg: XFeat sparse keypoints) per image
    (None: each its config's default).

    weights: the TopicFM checkpoint (topicfm_fast.ckpt or the DeViLoc .ckpt; required for
    topicfm: `assembly.check_matcher` refuses a run without it), or xfeat-lighterglue.pt for xfeat-lg (default: fetched with XFeat's); XFeat*
    fetches its own (`models.xfeat.load_xfeat_params`). match_thr: TopicFM's
    coarse-matching threshold (None: its default); XFeat* has none.
    """
    import dataclasses

    if name == "xfeat":
        from deviloc_jax.models.xfeat import CONFIGS, XFeatStarMatcher

        cfg = CONFIGS["xfeat_star"]
        return XFeatStarMatcher(config=dataclasses.replace(cfg, n_matches=n_matches or cfg.n_matches,
                                                           image_size=image_size or cfg.image_size,
                                                           top_k=n_features or cfg.top_k))
    if name == "xfeat-lg":
        from deviloc_jax.models.lighterglue import CONFIGS as LG_CONFIGS
        from deviloc_jax.models.lighterglue import XFeatLGMatcher

        cfg = LG_CONFIGS["xfeat-lg"]
        return XFeatLGMatcher(dataclasses.replace(cfg, n_matches=n_matches or cfg.n_matches,
                                                  image_size=image_size or cfg.image_size,
                                                  top_k=n_features or cfg.top_k), weights=weights)
    if name == "topicfm":
        from deviloc_jax.models.topicfm import CONFIGS as TOPICFM_CONFIGS
        from deviloc_jax.models.topicfm import TopicFMMatcher, load_topicfm_params

        cfg = TOPICFM_CONFIGS["topicfm_fast"]
        cfg = dataclasses.replace(cfg, n_matches=n_matches or cfg.n_matches, image_size=image_size or cfg.image_size,
                                  match_thr=cfg.match_thr if match_thr is None else match_thr)
        return TopicFMMatcher(load_topicfm_params(weights, cfg), cfg)
    raise ValueError(f"unknown matcher {name!r}; known: {tuple(MATCHERS)}")
