"""Figures of a plan run: phase plot (cf. the paper's Figs. 5-6) and a stick figure."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from brachiation_env.dynamics import gripper_position
from brachiation_env.hybrid import bar_positions, task_phases

__all__ = ["phase_plot", "stick_figure"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _phase_params(outcome: Any, j: int):
    cfg = outcome.config
    spec = task_phases(cfg.bars)[j]
    return cfg.model_params(cfg.plant).subsystem(spec.subsystem, cfg.settings.damping)


def _world_gripper(outcome: Any, x: np.ndarray, phase: np.ndarray) -> np.ndarray:
    bars = bar_positions(outcome.config.bars)
    out = np.empty((len(x), 2))
    for j in np.unique(phase):
        m = phase == j
        out[m] = gripper_position(x[m, :2], _phase_params(outcome, int(j)).robot)
        out[m, 0] += bars[j]
    return out


def phase_plot(outcome: Any, path: Path) -> None:
    """Joint phase portraits (q, dq) per phase and the gripper path, planned vs executed."""
    plt = _plt()
    res, ex, cfg = outcome.result, outcome.execution, outcome.config
    first = cfg.phase_indices[0]
    fig, axes = plt.subplots(1, 3, figsize=(13, 4))
    colors = plt.cm.viridis(np.linspace(0, 0.85, len(res.x)))
    for local, xs in enumerate(res.x):
        j = first + local
        m = ex.phase == local
        for ax, (qi, dqi) in zip(axes[:2], [(0, 2), (1, 3)], strict=True):
            ax.plot(
                xs[:, qi],
                xs[:, dqi],
                color="0.6",
                lw=4,
                alpha=0.6,
                label="planned" if local == 0 else None,
            )
            ax.plot(
                ex.x[m, qi], ex.x[m, dqi], color=colors[local], lw=1.5, label=f"executed, phase {j}"
            )
        g_plan = _world_gripper(outcome, xs[:, :8], np.full(len(xs), j))
        axes[2].plot(*g_plan.T, color="0.6", lw=4, alpha=0.6)
        if m.any():
            g_ex = _world_gripper(outcome, ex.x[m, :8], np.full(int(m.sum()), j))
            axes[2].plot(*g_ex.T, color=colors[local], lw=1.5)
    bars = bar_positions(cfg.bars)
    axes[2].plot(bars, np.zeros_like(bars), "ks", ms=7)
    axes[2].set_aspect("equal")
    for ax, title in zip(
        axes, ["q1 vs dq1", "q2 vs dq2", "free gripper path (world)"], strict=True
    ):
        ax.set_title(title)
    axes[0].set_xlabel("q1 [rad]")
    axes[0].set_ylabel("dq1 [rad/s]")
    axes[1].set_xlabel("q2 [rad]")
    axes[1].set_ylabel("dq2 [rad/s]")
    axes[2].set_xlabel("x [m]")
    axes[2].set_ylabel("y [m]")
    axes[0].legend(fontsize=7)
    fig.suptitle(f"plan on {cfg.plan_model} model, executed on {cfg.plant} plant ({cfg.task})")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def stick_figure(outcome: Any, path: Path, every: float | None = None) -> None:
    """Snapshots of the executed movement every ``every`` seconds, in the world frame.

    ``every`` defaults to ~24 snapshots per phase's worth of time, at least 0.05 s apart.
    """
    from brachiation_env.render import draw_robot

    plt = _plt()
    ex, cfg = outcome.execution, outcome.config
    first = cfg.phase_indices[0]
    bars = bar_positions(cfg.bars)
    fig, ax = plt.subplots(figsize=(10, 4))
    if every is None:
        every = max(0.05, round(float(ex.t[-1]) / 36, 2))
    idx = np.unique(
        np.r_[
            np.arange(0, len(ex.t), max(1, int(round(every / np.diff(ex.t[:2])[0])))), len(ex.t) - 1
        ]
    )
    for n, i in enumerate(idx):
        j = first + int(ex.phase[i])
        params = _phase_params(outcome, j)
        spec = task_phases(cfg.bars)[j]
        draw_robot(
            ax,
            ex.x[i, :8],
            params,
            bars[j],
            spec.subsystem,
            alpha=0.15 + 0.85 * n / max(1, len(idx) - 1),
        )
    ax.plot(bars, np.zeros_like(bars), "ks", ms=8)
    ax.set_aspect("equal")
    ax.set_title(f"executed movement, snapshots every {every:.2f} s")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
