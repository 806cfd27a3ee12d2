"""Pictures of one frame: a top-down view and each camera's image plane."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # headless: robots and CI have no display

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.patches import Rectangle

from common.data.frame import CameraBoxes, Frame
from common.data.sensors import CameraModel, CylindricalCamera, Rig, scan_points_3d
from common.figures import save_figure

TOP_VIEW_HALF_SIZE = 12.0  # m shown around the robot


def plot_frame(frame: Frame, rig: Rig, path: Path, *, title: str = "") -> None:
    """Write a PNG: top-down scan and truth, and every camera's boxes and projected points."""
    n_cams = len(rig.cameras)
    fig = plt.figure(figsize=(16, 7 + 3.2 * n_cams))
    grid = fig.add_gridspec(1 + n_cams, 1, height_ratios=[7.0] + [3.2] * n_cams)
    _draw_top_view(fig.add_subplot(grid[0]), frame, rig)
    for i, cam in enumerate(rig.cameras):
        boxes = next((b for b in frame.boxes if b.camera == cam.name), None)
        _draw_image_plane(fig.add_subplot(grid[1 + i]), frame, cam, boxes)
    if title:
        fig.suptitle(title)
    save_figure(fig, path, dpi=90)


def _scan_xyz(frame: Frame) -> tuple[np.ndarray, np.ndarray]:
    valid = frame.scan.valid()
    return scan_points_3d(frame.scan.ranges, frame.scan.angles()), valid


def _draw_top_view(ax: Axes, frame: Frame, rig: Rig) -> None:
    pts, valid = _scan_xyz(frame)
    ax.scatter(pts[valid, 0], pts[valid, 1], s=2, c="k", label="scan points")
    ax.plot([0], [0], marker=(3, 0, -90), ms=14, c="tab:blue", ls="none", label="robot (LiDAR)")
    for cam in rig.cameras:
        _draw_camera_view(ax, cam)
    truth = frame.truth
    if truth is not None and len(truth.ids):
        vis = truth.visible
        ax.scatter(
            truth.xy[vis, 0],
            truth.xy[vis, 1],
            s=160,
            facecolors="none",
            edgecolors="tab:green",
            lw=2,
            label="person (visible: >= 5 points in 0.5 m)",
        )
        ax.scatter(
            truth.xy[~vis, 0],
            truth.xy[~vis, 1],
            s=160,
            facecolors="none",
            edgecolors="tab:red",
            lw=1,
            ls="--",
            label="person (not visible)",
        )
        for pid, (x, y) in zip(truth.ids, truth.xy, strict=True):
            ax.annotate(str(pid), (x, y), xytext=(6, 6), textcoords="offset points", fontsize=7)
    h = TOP_VIEW_HALF_SIZE
    ax.set_xlim(-h, h)
    ax.set_ylim(-h * 0.55, h * 0.55)
    ax.set_aspect("equal")
    ax.set_xlabel("x forward (m)")
    ax.set_ylabel("y left (m)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8)


def _draw_camera_view(ax: Axes, cam: CameraModel) -> None:
    """Shade the part of the scan plane the camera sees (sampled, so any model works)."""
    h = TOP_VIEW_HALF_SIZE
    xs = np.linspace(-h, h, 481)
    ys = np.linspace(-h, h, 481)
    gx, gy = np.meshgrid(xs, ys)
    grid = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], 1)
    _, seen = cam.project(grid)
    ax.contourf(
        xs,
        ys,
        seen.reshape(gx.shape).astype(float),
        levels=[0.5, 1.5],
        colors=["gold"],
        alpha=0.18,
        zorder=0,
    )
    ax.plot([], [], c="gold", lw=6, alpha=0.4, label=f"camera {cam.name!r} sees")


def _draw_image_plane(ax: Axes, frame: Frame, cam: CameraModel, boxes: CameraBoxes | None) -> None:
    pts, valid = _scan_xyz(frame)
    uv, seen = cam.project(pts)
    seen &= valid
    ranges = frame.scan.ranges[seen]
    sc = ax.scatter(uv[seen, 0], uv[seen, 1], c=ranges, s=3, cmap="viridis_r", vmin=0, vmax=15)
    plt.colorbar(sc, ax=ax, label="range (m)", pad=0.01)
    if boxes is not None:
        _draw_boxes(ax, boxes)
    ax.set_xlim(0, cam.width)
    ax.set_ylim(cam.height, 0)
    ax.set_aspect("equal" if not isinstance(cam, CylindricalCamera) else "auto")
    kind = "cylindrical panorama" if isinstance(cam, CylindricalCamera) else "pinhole"
    n = 0 if boxes is None else len(boxes.boxes)
    ax.set_title(f"camera {cam.name!r} ({kind}, {cam.width}x{cam.height}): {n} detector boxes")
    ax.set_facecolor("0.92")


def _draw_boxes(ax: Axes, boxes: CameraBoxes) -> None:
    ids = boxes.truth.box_person_ids if boxes.truth is not None else np.zeros(len(boxes.boxes))
    for (x1, y1, x2, y2), score, pid in zip(boxes.boxes, boxes.scores, ids, strict=True):
        colour = "tab:red" if pid < 0 else ("tab:green" if score > 0.75 else "tab:orange")
        ax.add_patch(Rectangle((x1, y1), x2 - x1, y2 - y1, fill=False, ec=colour, lw=1.5))
        ax.text(x1, y1 - 3, f"{score:.2f}", color=colour, fontsize=7)
