"""The README's first job: a short rollout of the environment, saved as a PNG strip and a GIF.

The policy is an open-loop pumping pattern (a square wave on the equilibrium command at the
hanging pendulum's frequency, constant pretension) — it shows the robot, the MACCEPA spring
and the bars; it is not a controller (``brachiation plan`` is).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run_demo"]


def run_demo(
    out: Path,
    env_id: str = "brachiation_env/VSABrachiator-v0",
    seconds: float = 3.0,
    frames: int = 8,
    seed: int = 0,
    gif: bool = True,
    progress: bool = True,
) -> dict[str, Any]:
    """Roll out the pumping pattern and save ``demo_strip.png`` (+ ``demo.gif``) in ``out``."""
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from PIL import Image
    from tqdm import tqdm

    import brachiation_env  # noqa: F401  (registers the ids)

    out.mkdir(parents=True, exist_ok=True)
    env = gym.make(env_id, render_mode="rgb_array")
    obs, info = env.reset(seed=seed)
    dt = env.unwrapped.dt
    n = int(round(seconds / dt))
    every = max(1, n // max(1, frames - 1))
    gif_every = max(1, int(round(0.04 / dt)))
    strip, movie, total = [], [], 0.0
    for k in tqdm(range(n + 1), desc="demo rollout", disable=not progress, unit="step"):
        if k % every == 0 and len(strip) < frames:
            strip.append(env.render())
        if gif and k % gif_every == 0:
            movie.append(env.render())
        if k == n:
            break
        a1 = 1.0 if math.sin(2 * math.pi * 0.67 * k * dt) >= 0 else -1.0
        obs, reward, terminated, truncated, info = env.step(
            np.array([a1, 0.0, -1.0], dtype=np.float32)
        )
        total += reward
        if terminated or truncated:
            break
    env.close()
    fig, axes = plt.subplots(1, len(strip), figsize=(2.6 * len(strip), 2.0))
    for ax, frame in zip(np.atleast_1d(axes), strip, strict=False):
        ax.imshow(frame)
        ax.axis("off")
    fig.tight_layout()
    strip_path = out / "demo_strip.png"
    fig.savefig(strip_path, dpi=100)
    plt.close(fig)
    result = {
        "strip": str(strip_path),
        "return": total,
        "steps": k,
        "final_state": obs[:8].tolist(),
    }
    if gif:
        gif_path = out / "demo.gif"
        images = [Image.fromarray(f) for f in movie]
        images[0].save(gif_path, save_all=True, append_images=images[1:], duration=40, loop=0)
        result["gif"] = str(gif_path)
    return result
