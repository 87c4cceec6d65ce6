"""`deviloc-jax hard-set`: writes the project's hard-query set, the cases where one input of the
pipeline is weak, from the posed scenes at hand (`datasets/hard.py` reads a case; docs/results.md,
"Hard queries", has the table and the commands):

  light         the queries relit as night photos (`relight`: darkened in linear light under an
                uneven lamp-like illumination with a colour cast, photon and read noise, brightened
                back by the camera's gain, JPEG; "dark": a third of the night's light); the
                references stay day
  extrapolated  queries at the ends of the sequence, every reference on one side
  wide          the two pose-nearest references withheld
  poor-map      most references keep none or 3 % of their map observations ("poormap"), or every
                reference keeps 0.2 % ("nomap": under 10 each, as for a textureless object)

No real night photos with survey poses are in a public repository this project can fetch, hence
the synthetic relighting. Cases are folders under OUT (default $DEVILOC_CACHE/hard_set), each
evaluated with `deviloc-jax evaluate hard --scene OUT/CASE`. The sources are Strecha's
fountain-P11 and Herz-Jesus-P8 (../shared/datasets/strecha, read in place); the benchmark's
reserved scenes are never used.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np


# light reaching the sensor at night, and on a darker night, as a fraction of day's
NIGHT_EXPOSURE = 0.06
DARK_EXPOSURE = 0.02


def relight(rgb: np.ndarray, seed: int, exposure: float = NIGHT_EXPOSURE) -> np.ndarray:
    """A day photo [H, W, 3] uint8 as the same camera would take it at night (deterministic in seed).

    In linear light: x exposure under a smooth lamp-like illumination field (0.1 to 1, one
    seeded light centre), a sodium-lamp colour cast, photon noise at ~300 electrons of full well and
    read noise, then the camera's gain brings the mean back to about a third of day, gamma 2.2 (so a
    smaller exposure is a noisier image of the same brightness).
    Returns [H, W, 3] uint8.
    """
    rng = np.random.default_rng(seed)
    h, w = rgb.shape[:2]
    lin = (rgb.astype(np.float32) / 255.0) ** 2.2
    cy, cx = rng.uniform(0.2, 0.8) * h, rng.uniform(0.2, 0.8) * w
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    field = 0.1 + 0.9 * np.exp(-((yy - cy) ** 2 + (xx - cx) ** 2) / (2 * (0.35 * max(h, w)) ** 2))
    cast = np.array([1.0, 0.75, 0.45], np.float32)
    lin = lin * (exposure * field)[..., None] * cast
    full_well = 300.0
    lin = rng.poisson(lin * full_well).astype(np.float32) / full_well
    lin = lin + rng.normal(0.0, 0.002, lin.shape).astype(np.float32)
    lin = np.clip(lin * 0.35 / exposure / 0.6, 0.0, 1.0)
    return np.round(255.0 * lin ** (1 / 2.2)).astype(np.uint8)


def cases(strecha: Path) -> dict[str, dict]:
    """name -> case.json contents (without "relit"'s images) for the Strecha scenes under `strecha` (those
    present; an "ends" case needs every image it names)."""
    from deviloc_jax.datasets.strecha import image_number, load_scene, split_even_odd

    out = {}
    for scene, tag, ends in (("fountain-P11", "fountain", ([2, 4, 6, 8], [0, 1, 9, 10])),
                             ("Herz-Jesus-P8", "herzjesus", ([2, 3, 4, 5], [0, 1, 6, 7]))):
        src = strecha / scene
        if not src.is_dir():
            continue
        posed = load_scene(src)
        even, odd = split_even_odd(posed)
        num = {image_number(n): n for n in posed.names}
        have_ends = all(i in num for i in ends[0] + ends[1])
        base = {"source": str(src.resolve()), "layout": "strecha", "map": even, "queries": odd, "seed": 0}
        out[f"{tag}-night"] = {**base, "kind": "light", "relit": True,
                               "about": f"{scene}'s odd images relit as night photos, day references"}
        out[f"{tag}-dark"] = {**base, "kind": "light", "relit": True, "exposure": DARK_EXPOSURE,
                              "about": f"{scene}'s odd images relit as photos of a darker night (a third of the "
                                       "night's light, the same brightness: stronger noise), day references"}
        if have_ends:
            out[f"{tag}-ends"] = {**base, "kind": "extrapolated", "map": [num[i] for i in ends[0]],
                                  "queries": [num[i] for i in ends[1]],
                                  "about": f"{scene}: queries at both ends of the path, every reference on one side"}
        out[f"{tag}-wide"] = {**base, "kind": "wide", "skip_nearest": 2,
                              "about": f"{scene}: the two pose-nearest references withheld"}
        out[f"{tag}-poormap"] = {**base, "kind": "poor-map",
                                 "map_keep": {n: (0.03 if i % 2 else 0.0) for i, n in enumerate(even)},
                                 "about": f"{scene}: half the references keep no map observations, the rest 3 %"}
        out[f"{tag}-nomap"] = {**base, "kind": "poor-map", "map_keep": {n: 0.002 for n in even},
                               "about": f"{scene}: every reference keeps 0.2 % of its map observations (under 10, "
                                        "as in a textureless scene's SIFT map)"}
    return out


def write_case(out: Path, name: str, case: dict) -> Path:
    """Writes one case folder (relit images first, case.json last: a folder with case.json is complete)."""
    from deviloc_jax.atomic import atomic_write_text
    from deviloc_jax.images import read_rgb

    folder = out / name
    if case.get("relit"):
        import cv2

        from deviloc_jax.datasets.posed import read_posed

        scene = read_posed(case["source"], case["layout"])
        (folder / "images").mkdir(parents=True, exist_ok=True)
        for k, n in enumerate(case["queries"]):
            night = relight(read_rgb(scene.image_dir / n), case["seed"] + k, case.get("exposure", NIGHT_EXPOSURE))
            tmp = folder / "images" / f".{n}.tmp.jpg"
            if not cv2.imwrite(str(tmp), cv2.cvtColor(night, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 90]):
                raise OSError(f"cannot write {tmp}")
            tmp.replace(folder / "images" / n)
    folder.mkdir(parents=True, exist_ok=True)
    atomic_write_text(folder / "case.json", json.dumps(case, indent=1))
    return folder


def register(sub) -> None:
    p = sub.add_parser("hard-set",
                       help="write the hard-query set (night and darker night, extrapolated, wide baseline, poor maps)",
                       description=__doc__.split("\n\n")[0] + " Then: deviloc-jax evaluate hard --scene OUT/CASE.")
    p.add_argument("--strecha", help="folder with fountain-P11 and Herz-Jesus-P8 (default ../shared/datasets/strecha)")
    p.add_argument("--out", help="where the cases go (default $DEVILOC_CACHE/hard_set)")
    p.add_argument("--only", help="comma-separated case names (default: all)")
    p.set_defaults(func=run)


def run(args) -> int:
    from deviloc_jax.errors import UsageError
    from deviloc_jax.paths import default_cache_dir, default_datasets_dir

    strecha = Path(args.strecha) if args.strecha else default_datasets_dir() / "strecha"
    if not strecha.is_dir():
        raise UsageError(f"--strecha {strecha}: not a folder")
    out = Path(args.out) if args.out else default_cache_dir() / "hard_set"
    todo = cases(strecha)
    if not todo:
        raise UsageError(f"--strecha {strecha}: holds neither fountain-P11 nor Herz-Jesus-P8")
    if args.only:
        names = args.only.split(",")
        unknown = [n for n in names if n not in todo]
        if unknown:
            raise UsageError(f"unknown cases {unknown}; known: {sorted(todo)}")
        todo = {n: todo[n] for n in names}
    for name, case in todo.items():
        print(f"{name} ({case['kind']}): {write_case(out, name, case)}")
    return 0
