"""``brachiation demo``: a short rollout of the environment, saved as a PNG strip and a GIF.

The policy is an open-loop pumping pattern (a square wave on the equilibrium command at the
hanging pendulum's frequency, constant pretension): it shows the robot, the MACCEPA spring
and the bars; it is not a controller (``brachiation plan`` is).

Writes ``demo_strip.png``, ``demo.gif`` (unless ``--no-gif``) and ``results.json`` (the
config, seed included, and the rollout's return, steps and final state).
"""

from __future__ import annotations

import argparse
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from brachiation_env.constants import ENV_ID, MAX_EPISODE_STEPS
from brachiation_env.env import ENV_DEFAULTS
from brachiation_env.plant import Plant

from .options import (
    add_plant_argument,
    check_env_id,
    check_positive_finite,
    check_positive_int,
    check_seed,
    env_id_arg,
)
from .records import write_json

__all__ = ["HELP", "DemoConfig", "add_arguments", "from_args", "run"]

HELP = "short rollout of the env saved as a PNG strip and a GIF"

#: Longest rollout [s]: the registered episode length (``MAX_EPISODE_STEPS`` env steps).
MAX_SECONDS = MAX_EPISODE_STEPS * ENV_DEFAULTS["dt"]
#: Shortest rollout [s]: one control period of the env.
MIN_SECONDS: float = ENV_DEFAULTS["dt"]


@dataclass(frozen=True)
class DemoConfig:
    """Configuration of one ``brachiation demo`` run.

    Attributes:
        env: Registered env id.
        plant: The plant (a :class:`brachiation_env.plant.Plant`; ``None``: the env id's own).
        seconds: Rollout length [s], in ``[MIN_SECONDS, MAX_SECONDS]``.
        frames: Snapshots in the PNG strip (≥ 1).
        seed: Seed of ``env.reset``, in ``[0, 2**32)``.
        gif: Also write ``demo.gif`` (25 frames/s).
        progress: Show a progress bar.
    """

    env: str = ENV_ID
    plant: Plant | None = None
    seconds: float = 3.0
    frames: int = 8
    seed: int = 0
    gif: bool = True
    progress: bool = True

    def __post_init__(self) -> None:
        check_env_id(self.env)
        check_positive_finite("seconds", self.seconds)
        if not MIN_SECONDS <= self.seconds <= MAX_SECONDS:
            raise ValueError(
                f"seconds must be in [{MIN_SECONDS:g}, {MAX_SECONDS:g}] (one control period to "
                f"the registered episode length), got {self.seconds!r}"
            )
        check_positive_int("frames", self.frames)
        check_seed(self.seed)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The options of ``brachiation demo`` (``--seed``/``--out``/``--overwrite`` come from the CLI)."""
    parser.add_argument("--env", type=env_id_arg, default=ENV_ID, help="registered env id")
    add_plant_argument(parser, "the plant to roll out (default: the env id's own)")
    parser.add_argument(
        "--seconds",
        type=float,
        default=DemoConfig.seconds,
        help=f"rollout length [s] in [{MIN_SECONDS:g}, {MAX_SECONDS:g}] (default {DemoConfig.seconds:g})",
    )
    parser.add_argument("--no-gif", action="store_true", help="only write the PNG strip")


def from_args(args: argparse.Namespace) -> DemoConfig:
    """The config of the parsed arguments (``ValueError`` if invalid)."""
    return DemoConfig(
        env=args.env, plant=args.plant, seconds=args.seconds, seed=args.seed, gif=not args.no_gif
    )


def run(config: DemoConfig, out: Path) -> dict[str, Any]:
    """Roll out the pumping pattern and write the demo's files into the folder ``out``."""
    import gymnasium as gym
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from tqdm import tqdm

    import brachiation_env  # noqa: F401  (registers the ids)

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    kwargs: dict[str, Any] = {} if config.plant is None else {"plant": config.plant}
    env = gym.make(config.env, render_mode="rgb_array", **kwargs)
    obs, info = env.reset(seed=config.seed)
    dt = float(env.unwrapped.dt)  # type: ignore[attr-defined]
    n = max(1, int(round(config.seconds / dt)))
    every = max(1, n // max(1, config.frames - 1))
    gif_every = max(1, int(round(0.04 / dt)))
    strip: list[Any] = []
    movie: list[Any] = []
    total = 0.0
    end = "time"
    for k in tqdm(range(n + 1), desc="demo rollout", disable=not config.progress, unit="step"):
        if k % every == 0 and len(strip) < config.frames:
            strip.append(env.render())
        if config.gif and k % gif_every == 0:
            movie.append(env.render())
        if k == n:
            break
        a1 = 1.0 if math.sin(2 * math.pi * 0.67 * k * dt) >= 0 else -1.0
        obs, reward, terminated, truncated, info = env.step(
            np.array([a1, 0.0, -1.0], dtype=np.float32)
        )
        total += float(reward)
        if terminated or truncated:
            end = info.get("termination", info.get("truncation", "episode end"))
            break
    env.close()
    fig, axes = plt.subplots(1, len(strip), figsize=(2.6 * len(strip), 2.0))
    for ax, frame in zip(np.atleast_1d(axes), strip, strict=False):
        ax.imshow(frame)
        ax.axis("off")
    fig.tight_layout()
    fig.savefig(out / "demo_strip.png", dpi=100)
    plt.close(fig)
    if config.gif:
        from PIL import Image

        images = [Image.fromarray(f) for f in movie]
        images[0].save(
            out / "demo.gif", save_all=True, append_images=images[1:], duration=40, loop=0
        )
    result = {
        "config": {
            **{k: v for k, v in asdict(config).items() if k != "plant"},
            "plant_spec": env.unwrapped.plant.spec(),  # type: ignore[attr-defined]
        },
        "return": total,
        "steps": k,
        "end": end,
        "final_state": obs[:8],
    }
    write_json(out / "results.json", result)
    return result
