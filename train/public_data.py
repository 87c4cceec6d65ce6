"""Public posed-image scenes PIN trains and validates on, the scenes that are not facades it is
evaluated on (docs/results.md), and the command that fetches them into the cache.

    deviloc-jax fetch-data [NAME ...] [--from-git DIR] [--cache DIR]

Each scene is a folder of a public GitHub repository, fetched with git (a shallow, sparse
clone of just that folder, or `git archive` of a local clone given with --from-git) into
$DEVILOC_CACHE/public_data/NAME. Nothing is committed to this repository; the training
preset "real" reads the folders from there, `deviloc-jax evaluate posed --scene` reads any of
them. Licences are the sources' own (listed below).
"""
from __future__ import annotations

import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path

from deviloc_jax.paths import default_cache_dir


@dataclass(frozen=True)
class PublicScene:
    """repo: GitHub owner/name; path: the scene folder in it; layout: `datasets.posed` layout;
    every: keep every n-th image (long video sequences); licence: as the source states it;
    use: what this project does with it (train, val: PIN's training validation, eval)."""

    repo: str
    path: str
    layout: str
    licence: str
    every: int = 1
    use: str = "train"


SCENES: dict[str, PublicScene] = {
    # 373 indoor frames with metric depth (HoloLens), deep-video-mvs sample data
    "hololens-000": PublicScene("ardaduz/deep-video-mvs", "sample-data/hololens-dataset/000", "dvmvs", "MIT",
                                every=3),
    # DTU scan 65 (49 calibrated views, 1600x1200) in the IDR / NeuS layout
    "dtu-scan65": PublicScene("jingz666/NeuF", "data/DTU/dtu_scan65", "idr", "DTU MVS terms (research use)"),
    # instant-ngp's fox: 50 phone frames with COLMAP poses (NeRF transforms.json)
    "fox": PublicScene("NVlabs/instant-ngp", "data/nerf/fox", "nerf", "NVIDIA Source Code License (data: see repo)",
                       use="val, eval"),
    # LLFF's "horns" (NeRF's forward-facing scenes): 62 phone photos in a museum lobby, COLMAP
    # poses, at 1/8 size (504x378), as a NeRF project committed it
    "horns": PublicScene("Bussler/CustomNeRF", "data/horns", "llff",
                         "LLFF / NeRF real forward-facing data (Mildenhall et al.); the repository states none",
                         use="eval"),
}


def scene_dir(name: str, cache: Path | None = None) -> Path:
    """Where scene `name` is (or goes) in the cache."""
    return Path(cache or default_cache_dir()) / "public_data" / name


def fetch(name: str, cache: Path | None = None, from_git: Path | None = None) -> Path:
    """Fetches scene `name` into the cache (atomically: a folder is complete or absent).

    from_git: a local clone (bare or not) of the scene's repository to read instead of GitHub.
    Returns the scene folder. Already-fetched scenes are kept as they are.
    """
    if name not in SCENES:
        raise KeyError(f"unknown public scene {name!r}; known: {sorted(SCENES)}")
    spec = SCENES[name]
    out = scene_dir(name, cache)
    if out.is_dir():
        return out
    out.parent.mkdir(parents=True, exist_ok=True)
    work = Path(tempfile.mkdtemp(prefix=f".{name}.", dir=out.parent))
    try:
        if from_git is not None:
            git_dir = Path(from_git)
            archive = subprocess.run(["git", f"--git-dir={_git_dir(git_dir)}", "archive", "HEAD", spec.path],
                                     check=True, capture_output=True).stdout
            subprocess.run(["tar", "-x", "-C", str(work)], input=archive, check=True)
        else:
            url = f"https://github.com/{spec.repo}.git"
            subprocess.run(["git", "clone", "--depth", "1", "--filter=blob:none", "--sparse", "-q", url,
                            str(work / "repo")], check=True)
            subprocess.run(["git", "-C", str(work / "repo"), "sparse-checkout", "set", spec.path], check=True)
            shutil.move(str(work / "repo" / spec.path), str(work / spec.path))
        (work / spec.path).rename(work / "scene")
        (work / "scene").rename(out)
    except subprocess.CalledProcessError as e:
        raise RuntimeError(f"fetching {name} from {from_git or spec.repo} failed: "
                           f"{(e.stderr or b'').decode(errors='replace').strip() or e}") from None
    finally:
        shutil.rmtree(work, ignore_errors=True)
    return out


def _git_dir(path: Path) -> Path:
    return path / ".git" if (path / ".git").exists() else path


def register(sub) -> None:
    p = sub.add_parser("fetch-data", help="fetch the public posed-image scenes PIN trains on and is evaluated on "
                                          "into the cache",
                       description="Fetches public scenes (images, cameras, poses, depth where measured) from "
                                   "GitHub with a sparse git clone into $DEVILOC_CACHE/public_data; "
                                   "`evaluate posed --scene $DEVILOC_CACHE/public_data/NAME` localizes in any. Scenes: "
                                   + "; ".join(f"{k} ({v.use}): {v.repo}/{v.path} ({v.licence})"
                                               for k, v in SCENES.items()))
    p.add_argument("names", nargs="*", help="scenes to fetch (default: all)")
    p.add_argument("--from-git", help="a local clone of the scene's repository to read instead of GitHub "
                                      "(one repository: give one scene name)")
    p.add_argument("--cache", help="cache folder (default $DEVILOC_CACHE or ~/.cache/deviloc_jax)")
    p.set_defaults(func=run)


def run(args) -> int:
    names = args.names or sorted(SCENES)
    unknown = [n for n in names if n not in SCENES]
    if unknown:
        raise SystemExit(f"deviloc-jax fetch-data: error: unknown scenes {unknown}; known: {sorted(SCENES)}")
    for n in names:
        out = fetch(n, Path(args.cache) if args.cache else None, Path(args.from_git) if args.from_git else None)
        print(f"{n}: {out}")
    return 0
