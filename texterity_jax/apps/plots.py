"""Matplotlib figures: object silhouettes over time (gripper, estimate, truth, goal) and error series."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from texterity_jax.outputs import atomic_write  # noqa: E402

__all__ = ["plot_silhouettes", "plot_error_series", "animate_silhouettes"]

_STYLES = {
    "truth": dict(color="0.45", lw=1.6),
    "estimate": dict(color="tab:blue", lw=1.2),
    "continuous": dict(color="tab:blue", lw=1.2),
    "discrete": dict(color="tab:orange", lw=1.0, ls="--"),
    "single_shot": dict(color="tab:purple", lw=0.8, ls=":"),
    "goal": dict(color="tab:red", lw=1.4),
}


def _outline(pose: np.ndarray, silhouette: np.ndarray) -> np.ndarray:
    c, s = np.cos(pose[2]), np.sin(pose[2])
    pts = silhouette @ np.array([[c, s], [-s, c]]) + pose[:2]
    return np.vstack([pts, pts[:1]])


def _draw_frame(ax, obj, sensor, gripper, poses: Mapping[str, np.ndarray], t: int, floor_y: float, goal=None):
    sil = np.asarray(obj.silhouette)
    hw, hh = float(sensor.pad_width) / 2, float(sensor.pad_height) / 2
    pad = np.array([[-hw, -hh], [hw, -hh], [hw, hh], [-hw, hh]])
    g = gripper[t]
    ax.fill(*(1e3 * _outline(g, pad)).T, color="tab:green", alpha=0.15, lw=0)
    for name, traj in poses.items():
        ax.plot(*(1e3 * _outline(traj[t], sil)).T, label=name, **_STYLES.get(name, {}))
    if goal is not None:
        ax.plot(*(1e3 * _outline(goal(t), sil)).T, label="goal", **_STYLES["goal"])
    ax.axhline(1e3 * floor_y, color="k", lw=1)


def plot_silhouettes(path, obj, sensor, gripper, poses: Mapping[str, np.ndarray], floor_y=0.0, frames=6, goal=None):
    """A strip of ``frames`` panels: pad (green), object silhouettes in W of each named ``(T, 3)`` pose series.

    ``goal``: optional function ``t -> (3,)`` goal object pose in W (e.g. the goal relative pose moved
    by the gripper).
    """
    gripper = np.asarray(gripper)
    T = len(gripper)
    steps = np.unique(np.linspace(0, T - 1, frames).round().astype(int))
    fig, axes = plt.subplots(1, len(steps), figsize=(2.6 * len(steps), 3.0), sharey=True)
    axes = np.atleast_1d(axes)
    for ax, t in zip(axes, steps, strict=True):
        _draw_frame(ax, obj, sensor, gripper, poses, t, floor_y, goal)
        ax.set_title(f"step {t}")
        ax.set_aspect("equal")
        ax.set_xlabel("x [mm]")
    axes[0].set_ylabel("y [mm]")
    axes[-1].legend(fontsize=7, loc="upper right")
    fig.tight_layout()
    _save(fig, path)


def plot_error_series(path, series: Mapping[str, np.ndarray], ylabel="normalized error", title=None):
    """Per-step error curves, one line per named ``(T,)`` series."""
    fig, ax = plt.subplots(figsize=(6, 3))
    for name, values in series.items():
        ax.plot(np.asarray(values), label=name, **{k: v for k, v in _STYLES.get(name, {}).items() if k != "lw"})
    ax.set_xlabel("step")
    ax.set_ylabel(ylabel)
    ax.set_yscale("log")
    if title:
        ax.set_title(title)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    _save(fig, path)


def animate_silhouettes(
    path, obj, sensor, gripper, poses: Mapping[str, np.ndarray], floor_y=0.0, goal=None, every=1, fps=10
):
    """Animated GIF of the silhouettes over time (Pillow writer)."""
    from matplotlib.animation import FuncAnimation, PillowWriter

    gripper = np.asarray(gripper)
    all_pts = np.concatenate([np.asarray(p)[:, :2] for p in poses.values()] + [gripper[:, :2]])
    reach = 1e3 * (float(obj.l_obj) + float(sensor.pad_width))
    lo, hi = 1e3 * all_pts.min(axis=0) - reach / 2, 1e3 * all_pts.max(axis=0) + reach / 2
    fig, ax = plt.subplots(figsize=(4, 4))

    def draw(t):
        ax.clear()
        _draw_frame(ax, obj, sensor, gripper, poses, t, floor_y, goal)
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(min(lo[1], 1e3 * floor_y - 5), hi[1])
        ax.set_aspect("equal")
        ax.set_title(f"step {t}")
        ax.legend(fontsize=7, loc="upper right")

    anim = FuncAnimation(fig, draw, frames=range(0, len(gripper), every))
    atomic_write(path, lambda p: anim.save(str(p), writer=PillowWriter(fps=fps)))
    plt.close(fig)


def _save(fig, path) -> None:
    atomic_write(Path(path), lambda p: fig.savefig(p, dpi=120, format="png"))
    plt.close(fig)
