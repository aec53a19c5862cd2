"""Matplotlib drawing of the brachiator: links, grippers, bars, MACCEPA spring, target bar.

Imported lazily by the environment's ``render()``; nothing here computes dynamics. The
MACCEPA (lever B and pin C, millimetres in reality) is drawn enlarged so it is visible.
"""

from __future__ import annotations

import math
import weakref
from typing import Any

import numpy as np

from .dynamics import elbow_position, gripper_position, spring_tension
from .hybrid import bar_positions
from .params import BrachiatorParams

__all__ = ["Renderer", "robot_points", "draw_robot"]

#: Enlargement of the MACCEPA geometry in drawings.
MACCEPA_SCALE = 2.0


def robot_points(
    x: np.ndarray, params: BrachiatorParams, held_bar_x: float
) -> dict[str, np.ndarray]:
    """World positions of pivot, elbow, free gripper and the MACCEPA lever tip and pin."""
    robot, mac = params.robot, params.maccepa
    pivot = np.array([held_bar_x, 0.0])
    elbow = pivot + elbow_position(x[:2], robot)
    tip = pivot + gripper_position(x[:2], robot)
    # the lever points along the equilibrium direction q1 + qm1, the pin sits on link 2
    lever_dir = x[0] + x[4]
    link2_dir = x[0] + x[1]
    lever = elbow + MACCEPA_SCALE * mac.lever_length * np.array(
        [math.sin(lever_dir), -math.cos(lever_dir)]
    )
    pin = elbow + MACCEPA_SCALE * mac.pin_displacement * np.array(
        [math.sin(link2_dir), -math.cos(link2_dir)]
    )
    return {"pivot": pivot, "elbow": elbow, "gripper": tip, "lever": lever, "pin": pin}


def draw_robot(ax, x, params, held_bar_x, subsystem=1, alpha=1.0, color_links=None):
    """Draw the robot on a matplotlib axis; returns the artists."""
    pts = robot_points(np.asarray(x, dtype=np.float64), params, held_bar_x)
    # physical link 1 (heavy, carries the servos) is drawn dark in both subsystems
    heavy, light = ("#1f3b73", "#6a9fd8") if color_links is None else color_links
    c_hold, c_swing = (heavy, light) if subsystem == 1 else (light, heavy)
    artists = []
    artists += ax.plot(
        *zip(pts["pivot"], pts["elbow"], strict=True),
        "-",
        lw=6,
        color=c_hold,
        alpha=alpha,
        solid_capstyle="round",
    )
    artists += ax.plot(
        *zip(pts["elbow"], pts["gripper"], strict=True),
        "-",
        lw=6,
        color=c_swing,
        alpha=alpha,
        solid_capstyle="round",
    )
    tension = float(spring_tension(x, params.maccepa))
    shade = min(1.0, tension / 38.0)  # 38 N is the tension at full pretension (SPEC §3)
    artists += ax.plot(
        *zip(pts["elbow"], pts["lever"], strict=True), "-", lw=2, color="0.2", alpha=alpha
    )
    artists += ax.plot(
        *zip(pts["lever"], pts["pin"], strict=True),
        "-",
        lw=2,
        color=(0.9, 0.5 * (1 - shade), 0.1),
        alpha=alpha,
    )
    artists += ax.plot(*pts["pivot"], "o", ms=9, mfc="none", mec="k", mew=2, alpha=alpha)
    artists += ax.plot(*pts["gripper"], "o", ms=9, mfc="none", mec="0.3", mew=2, alpha=alpha)
    artists += ax.plot(*pts["elbow"], "o", ms=6, color="k", alpha=alpha)
    return artists


class Renderer:
    """Keeps one figure and redraws the scene for each frame.

    ``human=False`` (the env's ``"rgb_array"``): a :class:`matplotlib.figure.Figure` on its own
    :class:`~matplotlib.backends.backend_agg.FigureCanvasAgg`, without pyplot, so rendering
    neither switches the global backend nor registers a figure with pyplot (a dropped env
    leaks nothing). ``human=True``: a pyplot window (interactive backend), closed by
    :meth:`close` or, at the latest, when the renderer is garbage-collected.
    """

    def __init__(
        self, bars: tuple[float, ...], human: bool = False, size: tuple[float, float] = (6.4, 4.0)
    ):
        self.human = human
        self.bars_world = bar_positions(bars)
        self._plt: Any = None
        self._finalizer: weakref.finalize[Any, Any] | None = None
        if human:
            import matplotlib.pyplot as plt

            self._plt = plt
            self.fig, self.ax = plt.subplots(figsize=size, dpi=80)
            # close the window when the renderer is dropped without close()
            self._finalizer = weakref.finalize(self, plt.close, self.fig)
            plt.ion()
            plt.show(block=False)
        else:
            from matplotlib.backends.backend_agg import FigureCanvasAgg
            from matplotlib.figure import Figure

            self.fig = Figure(figsize=size, dpi=80)
            FigureCanvasAgg(self.fig)  # attaches itself as fig.canvas
            self.ax = self.fig.add_subplot()

    def draw(self, x, params, held_bar_x, phase, subsystem, time) -> np.ndarray:
        """Redraw and return the frame as an (H, W, 3) uint8 array."""
        ax = self.ax
        ax.clear()
        span = (self.bars_world[0] - 0.6, self.bars_world[-1] + 0.6)
        ax.plot(span, [0, 0], color="0.85", lw=1, zorder=0)
        for i, bx in enumerate(self.bars_world):
            target = i == phase + 1
            ax.plot(
                bx,
                0.0,
                "s",
                ms=10 if target else 7,
                color="tab:red" if target else "0.4",
                zorder=1,
            )
        draw_robot(ax, x, params, held_bar_x, subsystem)
        ax.set_xlim(*span)
        ax.set_ylim(-1.0, 0.45)
        ax.set_aspect("equal")
        ax.set_title(f"phase {phase}  t = {time:5.2f} s", fontsize=10)
        ax.set_xticks([])
        ax.set_yticks([])
        self.fig.canvas.draw()
        canvas: Any = self.fig.canvas  # Agg-based in both modes
        frame = np.asarray(canvas.buffer_rgba())[..., :3].copy()
        if self._plt is not None:
            self._plt.pause(0.001)
        return frame

    def close(self) -> None:
        """Close the window (human) or drop the figure's artists (rgb_array)."""
        if self._finalizer is not None:
            self._finalizer()  # plt.close(fig), once
        else:
            self.fig.clear()
