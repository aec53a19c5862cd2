"""Figures of an iLQG-LD run (cf. the paper's Figs. 4-7) and the stick-figure GIF.

* :func:`learning_curves` (Fig. 4): grasp error and nMSE per true-plant episode, the
  pre-training, iLQG-LD and multi-phase parts marked;
* :func:`phase_portraits` (Figs. 5 and 7): per phase, the nominal-model plan executed on the true
  plant, the intermediate iLQG-LD episodes (grey) and the final one;
* :func:`movement_figure` (Fig. 6): the movement planned on the learned models vs executed on
  the true plant, joint angles over time and the gripper path in the world;
* :func:`movement_gif`: the executed movement as a stick-figure animation.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from brachiation_env.dynamics import gripper_position
from brachiation_env.hybrid import bar_positions, task_phases
from brachiation_env.params import BrachiatorParams

__all__ = ["learning_curves", "phase_portraits", "movement_figure", "movement_gif"]

_KIND_STYLE = {
    "pre-training": ("0.6", "."), "ilqg-ld": ("C0", "o"), "fallback": ("C1", "x"),
    "multi-phase": ("C3", "s"),
}  # fmt: skip


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def learning_curves(records: Sequence[Mapping[str, Any]], path: Path) -> None:
    """Fig. 4: per episode, each phase's grasp error and nMSE (one-step and on the true optimum)."""
    plt = _plt()
    fig, ax = plt.subplots(1, 2, figsize=(11, 3.8))
    phases = sorted({int(p) for r in records for p in r["final_distance_m"]})
    idx = np.arange(len(records))
    for j in phases:
        key = str(j)
        d = np.array([r["final_distance_m"].get(key, np.nan) for r in records], float) * 1e3
        ev = np.array(
            [(r["nmse"].get(key) or {}).get("true_optimum", np.nan) for r in records], float
        )
        noisy = np.array([bool(r.get("noisy")) and r["kind"] == "ilqg-ld" for r in records])
        if (noisy & np.isfinite(d)).any():
            m = noisy & np.isfinite(d)
            ax[0].semilogy(idx[m], d[m], ".", color="C9", ms=3, alpha=0.6)
        for kind, (color, marker) in _KIND_STYLE.items():
            m = np.array([r["kind"] == kind for r in records]) & np.isfinite(d) & ~noisy
            if m.any():
                ax[0].semilogy(idx[m], d[m], marker, color=color, ms=3 if kind == "pre-training" else 5,
                               alpha=0.5 + 0.5 * (kind != "pre-training"))  # fmt: skip
        ok = np.isfinite(ev)
        if ok.any():
            ax[1].semilogy(idx[ok], ev[ok], "o-", ms=4, label=f"phase {j}")
    if not ax[1].lines:
        ax[1].text(
            0.5, 0.5, "not evaluated (--no-evaluate)", ha="center", transform=ax[1].transAxes
        )
    for kind, (color, marker) in _KIND_STYLE.items():
        ax[0].plot([], [], marker, color=color, label=kind)
    ax[0].plot([], [], ".", color="C9", label="ilqg-ld exploration (noisy)")
    ax[0].axhline(40, color="grey", lw=0.8, ls="--", label="ε_T = 40 mm")
    ax[0].axhline(2, color="green", lw=0.8, ls=":", label="goal 2 mm")
    ax[0].set(xlabel="true-plant episode", ylabel="grasp error [mm]", title="task error")
    if ax[1].lines:
        ax[1].axhline(1e-4, color="green", lw=0.8, ls=":", label="goal 1e-4")
    ax[1].set(xlabel="true-plant episode", ylabel="nMSE", title="nMSE on the true optimum")
    ax[0].legend(fontsize=7)
    if ax[1].lines:
        ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def phase_portraits(
    phase: int,
    nominal: np.ndarray | None,
    episodes: Sequence[np.ndarray],
    final: np.ndarray | None,
    planned: np.ndarray | None,
    path: Path,
    title: str = "",
) -> None:
    """Figs. 5/7: (q1, dq1) and (q2, dq2) of one phase.

    Args:
        phase: Task phase.
        nominal: The nominal-model plan executed on the true plant ``(N + 1, 8)`` (red, dashed).
        episodes: The executed iLQG-LD episodes (grey).
        final: The executed episode of the agent's law (the best episode; blue).
        planned: That law's composite-model plan ``(N + 1, 8)`` (black, thin).
        path: Output PNG.
        title: Figure title.
    """
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for ax, (qi, dqi) in zip(axes, [(0, 2), (1, 3)], strict=True):
        for x in episodes:
            ax.plot(x[:, qi], x[:, dqi], color="0.75", lw=0.8)
        if nominal is not None:
            ax.plot(nominal[:, qi], nominal[:, dqi], "--", color="C3", lw=1.5,
                    label="nominal plan on the true plant")  # fmt: skip
        if final is not None:
            ax.plot(final[:, qi], final[:, dqi], color="C0", lw=2,
                    label="best iLQG-LD episode (true plant)")  # fmt: skip
        if planned is not None:
            ax.plot(planned[:, qi], planned[:, dqi], color="k", lw=0.8,
                    label="its plan (composite model)")  # fmt: skip
        ax.set(xlabel=f"q{qi + 1} [rad]", ylabel=f"dq{qi + 1} [rad/s]")
    axes[0].plot([], [], color="0.75", label="intermediate episodes")
    axes[0].legend(fontsize=7)
    fig.suptitle(title or f"phase {phase}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def _world(x: np.ndarray, phase: np.ndarray, bars: Sequence[float], params) -> np.ndarray:
    """Gripper positions of samples in their phases' frames, in the world frame."""
    pos = bar_positions(tuple(bars))
    specs = task_phases(tuple(bars))
    out = np.empty((len(x), 2))
    for j in np.unique(phase):
        m = phase == j
        robot = params.subsystem(specs[int(j)].subsystem).robot
        out[m] = gripper_position(x[m, :2], robot)
        out[m, 0] += pos[int(j)]
    return out


def movement_figure(
    planned_x: Sequence[np.ndarray],
    planned_dt: Sequence[float],
    executed: Any,
    bars: Sequence[float],
    params: BrachiatorParams,
    path: Path,
    title: str = "",
) -> None:
    """Fig. 6: joint angles over time and the gripper path, planned (learned models) vs executed."""
    plt = _plt()
    fig, axes = plt.subplots(1, 2, figsize=(13, 4))
    t0 = 0.0
    for j, (xs, dt) in enumerate(zip(planned_x, planned_dt, strict=True)):
        t = t0 + np.arange(len(xs)) * float(dt)
        for qi, c in ((0, "C0"), (1, "C1")):
            axes[0].plot(t, xs[:, qi], color=c, lw=4, alpha=0.3,
                         label=f"q{qi + 1} planned" if j == 0 else None)  # fmt: skip
        g = _world(xs[:, :8], np.full(len(xs), j), bars, params)
        axes[1].plot(*g.T, color="0.6", lw=4, alpha=0.5, label="planned" if j == 0 else None)
        t0 = float(t[-1])
    ex = executed
    for qi, c in ((0, "C0"), (1, "C1")):
        axes[0].plot(ex.t, ex.x[:, qi], color=c, lw=1.2, label=f"q{qi + 1} executed")
    for g in ex.grasps:
        axes[0].axvline(g.time, color="g" if g.success else "r", lw=0.8, ls=":")
    ge = _world(ex.x[:, :8], ex.phase, bars, params)
    for j in np.unique(ex.phase):  # one line per phase: the free gripper changes at a grasp
        m = ex.phase == j
        axes[1].plot(
            *ge[m].T, color="C3", lw=1.2, label="executed (true plant)" if j == 0 else None
        )
    pos = bar_positions(tuple(bars))
    axes[1].plot(pos, np.zeros_like(pos), "ks", ms=7)
    axes[1].set_aspect("equal")
    axes[0].set(xlabel="t [s]", ylabel="angle [rad] (each phase in its own frame)")
    axes[1].set(xlabel="x [m]", ylabel="y [m]", title="free gripper path (world)")
    axes[0].legend(fontsize=7, ncol=2)
    axes[1].legend(fontsize=7)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)


def movement_gif(
    executed: Any, bars: Sequence[float], params: BrachiatorParams, path: Path, fps: int = 25
) -> int:
    """Stick-figure animation of an executed movement at ``fps`` frames/s; returns the frames."""
    from PIL import Image

    from brachiation_env.render import draw_robot

    plt = _plt()
    ex = executed
    pos = bar_positions(tuple(bars))
    specs = task_phases(tuple(bars))
    step = max(1, int(round(1.0 / (fps * float(np.diff(ex.t[:2])[0] or 0.01)))))
    idx = np.unique(np.r_[np.arange(0, len(ex.t), step), len(ex.t) - 1])
    fig, ax = plt.subplots(figsize=(7.2, 3.6))
    frames = []
    for i in idx:
        ax.clear()
        j = int(ex.phase[i])
        sub = params.subsystem(specs[j].subsystem)
        draw_robot(ax, ex.x[i, :8], sub, pos[j], specs[j].subsystem)
        ax.plot(pos, np.zeros_like(pos), "ks", ms=8)
        ax.set_xlim(pos[0] - 0.6, pos[-1] + 0.6)
        ax.set_ylim(-1.0, 0.3)
        ax.set_aspect("equal")
        ax.set_title(f"t = {ex.t[i]:.2f} s, phase {j}")
        fig.canvas.draw()
        frames.append(Image.fromarray(np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()))
    plt.close(fig)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=int(1000 / fps), loop=0)
    return len(frames)
