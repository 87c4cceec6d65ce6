"""How far to trust a pose: inliers, inlier ratio and the pose's covariance from its final refinement.

The covariance is Gauss-Newton's, sigma^2 (J^T J)^-1 over the PnP inliers, J the Jacobian of the
reprojection residuals (pixels) with respect to a rotation (3, radians, applied in the camera frame)
and the camera centre (3, world units), sigma^2 the inliers' mean squared residual (2n - 6 degrees of
freedom). It says how well the inliers pin the pose down, not whether they are right: a consensus of
wrong points (e.g. biased PIN depths) can be tight. Hence the reliability rule (`TrustConfig`) also
asks for enough inliers, and the localizer's second pass (`localize.Localizer`) for agreeing evidence.

    trust = assess(T, pts2d, pts3d, camera, inliers)
    trust.uncertain, trust.reason, trust.centre_sigma, trust.rotation_sigma_deg
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from .cameras import Camera, camera_center


@dataclass(frozen=True)
class TrustConfig:
    """The reliability rule: a pose is uncertain when any of these fails (docs/results.md, "Hard
    queries", measured them).

    min_inliers: fewest PnP inliers.
    min_inlier_ratio: fewest PnP inliers per 2D-3D match given to it: below, most of the evidence
      disagrees with the pose (PIN's points rejected by the gate count too). Every pose of the hard
      set below 0.2 is on its darkest case (0.11-0.16), one of them 128 cm off with a centre sigma
      of 0.09 % of the depth; the lowest elsewhere, over 1180 poses, is 0.44 (docs/results.md).
    max_centre_sigma: largest centre sigma as a fraction of the inliers' median distance from the
      camera (scale-free: metres for metres).
    max_rotation_sigma_deg: largest rotation sigma (degrees).
    weak_centre_sigma: above this fraction of the depth a pose is weak, though not uncertain: where the
      localizer's second pass still pays (docs/results.md, "Hard queries").
    weak_baseline: a pose is also weak when its nearest reference lies farther than this fraction of
      the depth (about 23 deg of parallax): there the semi-dense matches' triangulated points are
      biased by up to half a pixel towards the references' side while the pose's sigma stays small
      (docs/results.md, "Hard queries"); the second pass then pools only the first pass's observed
      points (`localize.Localizer._second_pass`).
    min_geometric: where PIN's points are in the pose (`assess`'s inferred), fewest inliers of the
      others (observed, triangulated): with fewer the pose rests on PIN's regression alone, which can
      be tight and wrong (a 55 cm pose with a centre sigma of 0.07 % of the depth, docs/results.md).
      The localizer's gate (`localize.gated_pose`) needs as many to gate PIN's points at all. With
      fewer triangulated matches (`assess`'s triangulated: one usable reference) the pose is weak:
      it then rests on the map's points and PIN alone (herzjesus-ends with one reference: 2.78 /
      5.87 cm, 0.96 / 1.54 with the second pass; docs/results.md).
    min_geometric_ratio: where PIN's points are in the pose, fewest inliers per geometric match
      (observed, triangulated) given to PnP: below, the geometry disagrees with what PIN's points carried.
      Ungated (`--no-pin-gate`), PIN's points took three hard-set poses 128-130 cm off (0.00-0.25 of
      their geometric matches agreeing), one of them flagged by nothing else; the other 94 poses with
      PIN's inliers, at every top-k, have 0.30 or more (the gated default's 0.56), so the threshold is
      about the midpoint (docs/results.md, "How far to trust a pose").
    """

    min_inliers: int = 60
    min_inlier_ratio: float = 0.2
    max_centre_sigma: float = 0.002
    max_rotation_sigma_deg: float = 0.15
    weak_centre_sigma: float = 1e-3
    weak_baseline: float = 0.4
    min_geometric: int = 12
    min_geometric_ratio: float = 0.27

    def far(self, baseline: float | None) -> bool:
        """Whether a pose's nearest reference (`Trust.baseline`; None or nan: unknown) lies beyond
        weak_baseline of the depth: the one place that decides it, for `assess` and the second pass."""
        return baseline is not None and baseline > self.weak_baseline


class Trust(NamedTuple):
    """The reliability of one pose.

    n_inliers, inlier_ratio (inliers / 2D-3D matches); centre_sigma (world units) and
    rotation_sigma_deg: square roots of the largest eigenvalues of the centre and rotation blocks of
    the covariance (inf when the inliers do not fix the pose); depth: the inliers' median distance
    from the camera centre; uncertain: the rule of TrustConfig failed; reason: which part ("" if none);
    weak: uncertain, or the centre sigma above TrustConfig.weak_centre_sigma of the depth, or the
    nearest reference beyond TrustConfig.weak_baseline of it, or (a method that triangulates) fewer
    than TrustConfig.min_geometric triangulated matches; baseline: the nearest reference's
    distance from the camera centre over the depth (nan when no reference was given);
    geometric_inlier_ratio: inliers per geometric match (not PIN's; nan when `assess` got no inferred
    or no geometric match).
    """

    n_inliers: int
    inlier_ratio: float
    centre_sigma: float
    rotation_sigma_deg: float
    depth: float
    uncertain: bool
    reason: str
    weak: bool
    baseline: float = float("nan")
    geometric_inlier_ratio: float = float("nan")

    def record(self) -> dict:
        """JSON-safe fields (non-finite numbers as None)."""
        def num(x):
            return float(x) if np.isfinite(x) else None
        return {"n_inliers": self.n_inliers, "inlier_ratio": num(self.inlier_ratio),
                "centre_sigma": num(self.centre_sigma), "rotation_sigma_deg": num(self.rotation_sigma_deg),
                "depth": num(self.depth), "uncertain": self.uncertain, "reason": self.reason, "weak": self.weak,
                "baseline": num(self.baseline), "geometric_inlier_ratio": num(self.geometric_inlier_ratio)}


def centre_sigma_text(record: dict) -> str:
    """The centre sigma of a trust record (`Trust.record`) as printed (None, an unfixed pose, as inf)."""
    return "inf" if record.get("centre_sigma") is None else f"{record['centre_sigma']:.3g}"


def residual_jacobian(T, pts3d, focal: float):
    """Reprojection of world points and its Jacobian in normalised-plane pixels.

    T: [4, 4] world-to-camera; pts3d: [n, 3]; focal: pixels per normalised unit.
    Returns (proj [n, 2] = focal * (x / z, y / z), J [n, 2, 6]: d proj / d (rotation [3] in the camera
    frame, camera centre [3] in the world), z [n] depths).
    """
    R, t = T[:3, :3], T[:3, 3]
    cam = pts3d @ R.T + t                                                     # [n, 3]
    x, y, z = cam[:, 0], cam[:, 1], cam[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        proj = focal * cam[:, :2] / z[:, None]
        dn = np.zeros((len(cam), 2, 3))
        dn[:, 0, 0] = dn[:, 1, 1] = focal / z
        dn[:, 0, 2] = -focal * x / z ** 2
        dn[:, 1, 2] = -focal * y / z ** 2
    skew = np.zeros((len(cam), 3, 3))                                         # [cam]_x
    skew[:, 0, 1], skew[:, 0, 2], skew[:, 1, 2] = -z, y, -x
    skew[:, 1, 0], skew[:, 2, 0], skew[:, 2, 1] = z, -y, x
    # cam(w, dc) = exp([w]_x) R (X - c - dc): d cam / d w = -[cam]_x, d cam / d c = -R
    J = np.concatenate([dn @ -skew, dn @ -R[None]], axis=2)
    return proj, J, z


def pose_covariance(T, pts2d, pts3d, camera: Camera):
    """Gauss-Newton covariance of a pose from its inlier 2D-3D matches (module docstring).

    T: [4, 4] world-to-camera; pts2d: [n, 2] query keypoints (matcher convention); pts3d: [n, 3];
    camera: the query's Camera (distortion removed first, residuals in pixels of its focal).
    Returns (cov [6, 6] over (rotation, centre), sigma: RMS residual in px); cov is inf-filled when
    fewer than 4 matches or a degenerate configuration leave the pose unfixed.
    """
    T = np.asarray(T, np.float64)
    pts3d = np.asarray(pts3d, np.float64).reshape(-1, 3)
    n = len(pts3d)
    if n < 4:
        return np.full((6, 6), np.inf), float("inf")
    focal = float(np.sqrt(abs(np.linalg.det(camera.K()[:2, :2]))))
    obs = focal * camera.cam_from_img(np.asarray(pts2d, np.float64).reshape(-1, 2))
    proj, J, z = residual_jacobian(T, pts3d, focal)
    ok = (z > 0) & np.isfinite(proj).all(1) & np.isfinite(obs).all(1)
    if ok.sum() < 4:
        return np.full((6, 6), np.inf), float("inf")
    r = (proj - obs)[ok].reshape(-1)
    J = J[ok].reshape(-1, 6)
    sigma2 = float(r @ r) / max(len(r) - 6, 1)
    H = J.T @ J
    if np.linalg.cond(H) > 1e12:
        return np.full((6, 6), np.inf), float(np.sqrt(sigma2))
    return sigma2 * np.linalg.inv(H), float(np.sqrt(sigma2))


def assess(T, pts2d, pts3d, camera: Camera, inliers, cfg: TrustConfig = TrustConfig(), ref_centres=None,
           inferred=None, triangulated: int | None = None) -> Trust:
    """The Trust of a pose estimated from 2D-3D matches.

    T: [4, 4] world-to-camera; pts2d: [M, 2], pts3d: [M, 3] every match given to PnP; inliers: [M]
    bool, PnP's inlier mask; camera: the query's Camera; ref_centres: optional [R, 3] camera centres
    of the references the matches came from (for `Trust.baseline`); inferred: optional [M] bool,
    PIN's points, for a method whose own geometry should carry the pose (TrustConfig.min_geometric,
    min_geometric_ratio);
    triangulated: optional, that method's triangulated matches: with fewer than min_geometric (one
    usable reference) the pose is weak.
    """
    inliers = np.asarray(inliers, bool)
    pts2d = np.asarray(pts2d, np.float64).reshape(-1, 2)[inliers]
    pts3d = np.asarray(pts3d, np.float64).reshape(-1, 3)[inliers]
    n, m = int(inliers.sum()), len(inliers)
    cov, _ = pose_covariance(T, pts2d, pts3d, camera)
    if np.isfinite(cov).all():
        rot = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3]).max(), 0.0))))
        centre = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:]).max(), 0.0)))
    else:
        rot = centre = float("inf")
    c = camera_center(T)
    depth = float(np.median(np.linalg.norm(pts3d - c, axis=1))) if n else float("nan")
    reasons = []
    if n < cfg.min_inliers:
        reasons.append(f"{n} inliers")
    if m and n / m < cfg.min_inlier_ratio:
        reasons.append(f"inlier ratio {n / m:.2f}")
    if not centre <= cfg.max_centre_sigma * depth:
        reasons.append(f"centre sigma {centre:.3g}")
    if not rot <= cfg.max_rotation_sigma_deg:
        reasons.append(f"rotation sigma {rot:.2g} deg")
    pin, geo_ratio = 0, float("nan")
    if inferred is not None:
        geo = ~np.asarray(inferred, bool)
        pin = int((inliers & ~geo).sum())
        if geo.any():
            geo_ratio = float((inliers & geo).sum() / geo.sum())
    if pin and n - pin < cfg.min_geometric:
        reasons.append(f"{n - pin} geometric inliers (PIN's {pin})")
    if pin and geo_ratio < cfg.min_geometric_ratio:
        reasons.append(f"geometric inlier ratio {geo_ratio:.2f} (PIN's {pin} inliers)")
    baseline = (float(np.linalg.norm(np.asarray(ref_centres, np.float64).reshape(-1, 3) - c, axis=1).min()) / depth
                if ref_centres is not None and len(ref_centres) and n else float("nan"))
    weak = (bool(reasons) or not centre <= cfg.weak_centre_sigma * depth or cfg.far(baseline)
            or (triangulated is not None and triangulated < cfg.min_geometric))
    return Trust(n, n / m if m else 0.0, centre, rot, depth, bool(reasons), ", ".join(reasons), weak, baseline,
                 geo_ratio)
