"""Pose results files: one line per query, `name qw qx qy qz tx ty tz`, world-to-camera (the
format of visuallocalization.net and hloc). Failed queries are absent (written files) or
`name failed` (accepted when reading) and count as infinitely wrong.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .cameras import qvec_to_rotmat, rotmat_to_qvec
from .errors import MapError
from .atomic import atomic_write_text


def write_results(path, poses: dict[str, np.ndarray]) -> None:
    """poses: name -> [4,4] world-to-camera. Written atomically, in the given order."""
    lines = []
    for name, T in poses.items():
        q, t = rotmat_to_qvec(np.asarray(T)[:3, :3]), np.asarray(T)[:3, 3]
        lines.append(" ".join([name] + [f"{v:.10g}" for v in q] + [f"{v:.10g}" for v in t]))
    atomic_write_text(Path(path), "\n".join(lines) + ("\n" if lines else ""))


# one line of a results file (visuallocalization.net): world-to-camera, unit quaternion first
RESULTS_LINE = "name qw qx qy qz tx ty tz"


def read_results(path, unit_tol: float | None = None) -> dict[str, np.ndarray]:
    """Results file -> name -> [4,4] world-to-camera (lines that do not parse raise MapError; `name
    failed` lines are failures, left out). The quaternion is normalised; a zero one, and with
    unit_tol one whose norm is off 1 by more (in given poses, the sign of another column order),
    raise MapError naming the line."""
    poses = {}
    for k, line in enumerate(Path(path).read_text().splitlines(), 1):
        elems = line.split()
        if not elems or elems[0].startswith("#") or (len(elems) == 2 and elems[1] == "failed"):
            continue
        try:
            if len(elems) != 8:
                raise ValueError
            vals = np.array(elems[1:], np.float64)
        except ValueError:
            raise MapError(f"{path}:{k}: expected {RESULTS_LINE!r}, got {line!r}") from None
        norm = float(np.linalg.norm(vals[:4]))
        if not norm > 0 or (unit_tol is not None and not abs(norm - 1.0) <= unit_tol):
            within = f" (within {unit_tol:g})" if unit_tol is not None else ""
            raise MapError(f"{path}:{k}: the quaternion qw qx qy qz of {elems[0]} has norm {norm:.6g}, not 1{within}: "
                           f"expected {RESULTS_LINE!r}, a unit quaternion first")
        T = np.eye(4)
        T[:3, :3], T[:3, 3] = qvec_to_rotmat(vals[:4]), vals[4:]
        poses[elems[0]] = T
    return poses
