"""Matplotlib drawings shared by the demo, `swarmdiff plan` and the benchmark figures."""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # files only; the ground station has no display requirement
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.axes import Axes  # noqa: E402
from matplotlib.collections import EllipseCollection, PolyCollection  # noqa: E402


def draw_obstacles(ax: Axes, vertices: Sequence[np.ndarray], workspace) -> None:
    """Obstacle polygons (each (V, 2) metres) in black inside the workspace outline."""
    ax.add_collection(PolyCollection(list(vertices), facecolors="0.15", edgecolors="none"))
    ax.plot(
        [workspace.x_min, workspace.x_max, workspace.x_max, workspace.x_min, workspace.x_min],
        [workspace.y_min, workspace.y_min, workspace.y_max, workspace.y_max, workspace.y_min],
        color="0.3", lw=0.8,
    )
    ax.set_xlim(workspace.x_min, workspace.x_max)
    ax.set_ylim(workspace.y_min, workspace.y_max)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")


def draw_gaussians(ax: Axes, means: np.ndarray, covs: np.ndarray, color: str,
                   n_std: float = 2.0, alpha: float = 0.35) -> None:
    """n_std-sigma ellipses of Gaussians: means (K, 2), covs (K, 2, 2)."""
    evals, evecs = np.linalg.eigh(covs)
    angles = np.degrees(np.arctan2(evecs[:, 1, 1], evecs[:, 0, 1]))
    widths = 2 * n_std * np.sqrt(np.maximum(evals[:, 1], 0))
    heights = 2 * n_std * np.sqrt(np.maximum(evals[:, 0], 0))
    ax.add_collection(EllipseCollection(
        widths, heights, angles, units="xy", offsets=means, offset_transform=ax.transData,
        facecolors="none", edgecolors=color, alpha=alpha, linewidths=1.0,
    ))


def draw_robots(ax: Axes, points: np.ndarray, color: str, radius: float, label: str) -> None:
    """Robot discs at points (N, 2), drawn to scale where they are large enough to see."""
    ax.add_collection(EllipseCollection(
        np.full(len(points), 2 * radius), np.full(len(points), 2 * radius), np.zeros(len(points)),
        units="xy", offsets=points, offset_transform=ax.transData, facecolors=color,
        edgecolors="none", alpha=0.8,
    ))
    ax.scatter(points[:, 0], points[:, 1], s=2, color=color, label=label)


def new_figure(workspace, width_in: float = 8.0) -> tuple[plt.Figure, Axes]:
    """A figure whose aspect ratio follows the workspace."""
    aspect = (workspace.y_max - workspace.y_min) / (workspace.x_max - workspace.x_min)
    return plt.subplots(figsize=(width_in, width_in * aspect + 0.6), constrained_layout=True)
