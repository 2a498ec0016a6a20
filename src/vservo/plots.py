"""Figures of one or several runs of a problem (image paths, errors, camera path, twists, joints)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from .trajectory import Trajectory  # noqa: E402


def plot_image_paths(ax, trajs: Sequence[Trajectory]) -> None:
    """Feature paths in the image, with start, goal, the border and the margin band."""
    p = trajs[0].problem
    cam, margin = p.camera, p.limits.image_margin_px
    ax.add_patch(plt.Rectangle((0, 0), cam.width, cam.height, fill=False, color="k", lw=1))
    if margin > 0:
        ax.add_patch(plt.Rectangle((margin, margin), cam.width - 2 * margin, cam.height - 2 * margin, fill=False,
                                   color="0.6", ls="--", lw=0.8))
    for i, tr in enumerate(trajs):
        color = f"C{i}"
        for j in range(p.n_points):
            ax.plot(tr.pixels[:, j, 0], tr.pixels[:, j, 1], color=color, lw=1.2,
                    label=tr.controller if j == 0 else None)
        ax.plot(tr.pixels[0, :, 0], tr.pixels[0, :, 1], "o", mfc="none", color=color)
    ax.plot(p.goal_pixels[:, 0], p.goal_pixels[:, 1], "ko", ms=6)
    ax.set_xlim(-0.05 * cam.width, 1.05 * cam.width)
    ax.set_ylim(1.05 * cam.height, -0.05 * cam.height)
    ax.set_aspect("equal")
    ax.set_title("image plane (o start, ● goal)")
    ax.legend(fontsize=7)


def plot_run(traj: Trajectory | Sequence[Trajectory], out: str | Path) -> Path:
    """A 2x2 overview figure of one or several runs of the same problem."""
    trajs = [traj] if isinstance(traj, Trajectory) else list(traj)
    fig, axes = plt.subplots(2, 2, figsize=(10, 8))
    plot_image_paths(axes[0, 0], trajs)
    for i, tr in enumerate(trajs):
        axes[0, 1].plot(tr.t, np.nanmax(tr.error_px, axis=1), color=f"C{i}", label=tr.controller)
        axes[1, 0].plot(tr.t, tr.retreat_m, color=f"C{i}", label=tr.controller)
        if tr.steps:
            axes[1, 1].plot(tr.t[:-1], np.linalg.norm(tr.twist[:, :3], axis=1), color=f"C{i}",
                            label=f"{tr.controller} |v|")
            axes[1, 1].plot(tr.t[:-1], np.linalg.norm(tr.twist[:, 3:], axis=1), color=f"C{i}", ls="--",
                            label=f"{tr.controller} |w|")
    axes[0, 1].set_yscale("log")
    axes[0, 1].set_title("max feature error (px)")
    axes[1, 0].set_title("camera retreat (m)")
    axes[1, 1].set_title("camera speed (m/s, rad/s)")
    for ax in (axes[0, 1], axes[1, 0], axes[1, 1]):
        ax.set_xlabel("t (s)")
        ax.legend(fontsize=7)
    fig.suptitle(trajs[0].problem.name)
    fig.tight_layout()
    out = Path(out)
    fig.savefig(out, dpi=90)
    plt.close(fig)
    return out
