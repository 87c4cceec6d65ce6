"""Pictures a person can check: a query's 2D-3D matches coloured by confidence, and
camera positions (ground truth vs estimated) with their errors. matplotlib, Agg."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .cameras import camera_center


def pyplot():
    """matplotlib.pyplot on the Agg backend (no screen needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def save_figure(fig, path) -> Path:
    """Saves `fig` to `path` atomically (parent folders created); returns the path."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    fig.savefig(tmp, dpi=100, bbox_inches="tight")
    tmp.replace(path)
    return path


def plot_query_matches(image: np.ndarray, pts2d, conf, inliers=None, path="matches.png", title: str = "") -> Path:
    """The query image with its 2D-3D matches: colour = confidence (viridis, 0..1); PnP
    inliers as filled dots, outliers as crosses.

    image: [H, W, 3] uint8; pts2d: [M, 2] (integer = pixel centre); conf: [M];
    inliers: [M] bool or None. Returns the written path.
    """
    plt = pyplot()
    pts2d, conf = np.asarray(pts2d).reshape(-1, 2), np.asarray(conf).reshape(-1)
    inl = np.ones(len(pts2d), bool) if inliers is None else np.asarray(inliers, bool)
    h, w = image.shape[:2]
    fig, ax = plt.subplots(figsize=(10, 10 * h / w))
    ax.imshow(image)
    sc = ax.scatter(pts2d[inl, 0], pts2d[inl, 1], c=conf[inl], s=4, cmap="viridis", vmin=0, vmax=1)
    if (~inl).any():
        ax.scatter(pts2d[~inl, 0], pts2d[~inl, 1], c=conf[~inl], s=8, marker="x", cmap="viridis",
                   vmin=0, vmax=1, linewidths=0.6)
    fig.colorbar(sc, ax=ax, fraction=0.03, label="confidence")
    ax.set_title(f"{title}  {len(pts2d)} 2D-3D matches, {int(inl.sum())} inliers")
    ax.set_axis_off()
    path = save_figure(fig, path)
    plt.close(fig)
    return path


def _finish_top_view(plt, fig, ax, axes, title: str, path) -> Path:
    """Axis labels, equal aspect, legend and title of a top view; saves and closes it."""
    ax.set_xlabel("xyz"[axes[0]])
    ax.set_ylabel("xyz"[axes[1]])
    ax.set_aspect("equal", adjustable="datalim")
    ax.legend(loc="best", fontsize=8)
    ax.set_title(title)
    path = save_figure(fig, path)
    plt.close(fig)
    return path


def plot_camera_positions(gt: dict[str, np.ndarray], est: dict[str, np.ndarray], path="cameras.png",
                          title: str = "") -> Path:
    """Top view (the two axes of largest spread) of ground-truth and estimated camera
    centres, joined by a line and labelled with the centre error; failed queries in red.
    Errors much smaller than the scene are drawn magnified by a power of ten (in the legend).

    gt, est: name -> [4,4] world-to-camera. Returns the written path.
    """
    from .pose_errors import pose_error

    plt = pyplot()

    names = list(gt)
    C = np.stack([camera_center(gt[n]) for n in names])
    axes = np.argsort(-C.std(0))[:2]
    # errors are often tiny next to the scene: draw them magnified so they can be seen
    extent = float(np.ptp(C[:, axes], axis=0).max()) or 1.0
    errs = [np.linalg.norm(camera_center(est[n]) - camera_center(gt[n])) for n in names if n in est]
    mag = 1.0 if not errs or np.median(errs) == 0 else max(1.0, 0.1 * extent / float(np.median(errs)))
    mag = float(10 ** np.round(np.log10(mag)))
    fig, ax = plt.subplots(figsize=(7, 7))
    ax.scatter(C[:, axes[0]], C[:, axes[1]], c="k", marker="o", label="ground truth")
    for n, c in zip(names, C):
        if n in est:
            e = c + mag * (camera_center(est[n]) - c)
            t_err, r_err = pose_error(est[n], gt[n])
            ax.plot([c[axes[0]], e[axes[0]]], [c[axes[1]], e[axes[1]]], "b-", lw=1)
            ax.scatter([e[axes[0]]], [e[axes[1]]], c="b", marker="+")
            ax.annotate(f"{Path(n).stem}: {100 * t_err:.1f} cm, {r_err:.2f} deg", (c[axes[0]], c[axes[1]]),
                        fontsize=7, xytext=(4, 4), textcoords="offset points")
        else:
            ax.scatter([c[axes[0]]], [c[axes[1]]], c="r", marker="x", s=60)
            ax.annotate(f"{Path(n).stem}: failed", (c[axes[0]], c[axes[1]]), fontsize=7, color="r",
                        xytext=(4, 4), textcoords="offset points")
    ax.scatter([], [], c="b", marker="+", label="estimated" + (f" (error x{mag:g})" if mag > 1 else ""))
    return _finish_top_view(plt, fig, ax, axes, title, path)


def plot_map_and_queries(map_poses: dict[str, np.ndarray], queries: dict[str, np.ndarray],
                         points3d: np.ndarray | None = None, path="localized.png", title: str = "") -> Path:
    """Top view (the two axes of largest camera spread) of the map's cameras, the localized
    queries (labelled) and optionally a subsample of the map's points, for runs without
    ground truth. map_poses, queries: name -> [4,4] world-to-camera. Returns the written path."""
    plt = pyplot()
    C = np.stack([camera_center(T) for T in map_poses.values()])
    Q = np.stack([camera_center(T) for T in queries.values()]) if queries else np.zeros((0, 3))
    axes = np.argsort(-np.concatenate([C, Q]).std(0))[:2]
    fig, ax = plt.subplots(figsize=(7, 7))
    if points3d is not None and len(points3d):
        pts = np.asarray(points3d)[np.random.default_rng(0).permutation(len(points3d))[:5000]]
        ax.scatter(pts[:, axes[0]], pts[:, axes[1]], s=1, c="0.75", label="map points")
    ax.scatter(C[:, axes[0]], C[:, axes[1]], c="k", marker="^", label="map cameras")
    for n, q in zip(queries, Q):
        ax.scatter([q[axes[0]]], [q[axes[1]]], c="b", marker="o")
        ax.annotate(Path(n).stem, (q[axes[0]], q[axes[1]]), fontsize=7, xytext=(4, 4), textcoords="offset points")
    ax.scatter([], [], c="b", marker="o", label="localized queries")
    return _finish_top_view(plt, fig, ax, axes, title, path)
