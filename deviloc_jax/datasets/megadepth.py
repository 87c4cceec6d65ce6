"""MegaDepth scene_info npz (LoFTR / DeViLoc style): image_paths, depth_paths,
intrinsics (3x3 each), poses (4x4 world-to-camera each), pair_infos ((i, j), overlap,
central_matches). Entries of images not part of the release are None."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..maps import MapError


@dataclass
class SceneInfo:
    """root: folder the image/depth paths are relative to. Lists are indexed by image id."""

    root: Path
    image_paths: list
    depth_paths: list
    intrinsics: list
    poses: list
    pairs: np.ndarray        # [P, 2] int image ids
    overlaps: np.ndarray     # [P] float

    def available(self) -> list[int]:
        """Ids whose image file exists under root."""
        return [i for i, p in enumerate(self.image_paths) if p is not None and (self.root / p).is_file()]

    def pairs_between(self, ids, min_overlap: float = 0.0) -> np.ndarray:
        """Pairs with both images in `ids` and overlap >= min_overlap -> [P', 2]."""
        s = set(ids)
        keep = [k for k, (i, j) in enumerate(self.pairs) if i in s and j in s and self.overlaps[k] >= min_overlap]
        return self.pairs[keep]


def load_scene_info(npz_path, root=None) -> SceneInfo:
    npz_path = Path(npz_path)
    try:
        d = np.load(npz_path, allow_pickle=True)
    except (OSError, ValueError) as e:
        raise MapError(f"cannot read scene_info {npz_path}: {e}") from e
    need = {"image_paths", "depth_paths", "intrinsics", "poses", "pair_infos"}
    if not need <= set(d.files):
        raise MapError(f"{npz_path}: missing keys {sorted(need - set(d.files))}")
    pi = d["pair_infos"]
    pairs = np.array([np.asarray(p[0], int) for p in pi], int).reshape(-1, 2)
    overlaps = np.array([float(p[1]) for p in pi], float)
    return SceneInfo(Path(root) if root is not None else npz_path.parent, list(d["image_paths"]),
                     list(d["depth_paths"]), list(d["intrinsics"]), list(d["poses"]), pairs, overlaps)


def read_depth(path) -> np.ndarray:
    """MegaDepth depth h5 (dataset `depth`, metres, 0 = invalid) -> [H, W] float32."""
    import h5py

    try:
        with h5py.File(path, "r") as f:
            return np.asarray(f["depth"], np.float32)
    except (OSError, KeyError) as e:
        raise MapError(f"cannot read MegaDepth depth {path}: {e}") from e
