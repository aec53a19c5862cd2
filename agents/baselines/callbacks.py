"""The SB3 callbacks of a baseline run: the learning curve, checkpoints, exact resume, progress.

:func:`curve_callback` is SB3's ``EvalCallback`` that also records the task's statistics (the
curve of :class:`agents.baselines.records.CurvePoint`); :func:`checkpoint_callback` writes the
run's checkpoint (:mod:`agents.baselines.checkpoint`) with the resume state
(:mod:`agents.baselines.resume`); :func:`exact_resume_callback` applies that state once more at
the first rollout start of a resumed run.
"""

from __future__ import annotations

import csv
import math
import time
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from .evaluate import Evaluation, _episode_record, summarise_episodes
from .records import CurvePoint


def curve_callback(eval_env: Any, eval_freq: int, n_eval: int, curve_file: Path, t0: float):
    """An SB3 ``EvalCallback`` that also records the task statistics and training successes."""
    from stable_baselines3.common.callbacks import EvalCallback

    class CurveCallback(EvalCallback):
        def __init__(self) -> None:
            super().__init__(
                eval_env,
                n_eval_episodes=n_eval,
                eval_freq=eval_freq,
                log_path=str(curve_file.parent),
                deterministic=True,
                verbose=0,
                warn=False,
            )
            self.curve: list[CurvePoint] = []
            self.episodes = 0
            self.successes = 0
            self.first_success: dict[str, Any] | None = None
            self.best_distance = math.inf
            self.eval_steps = 0
            self.resumed_at: list[int] = []
            self.resumed_exactly: list[bool] = []
            self._stats: list[dict[str, Any]] = []
            self._t0 = t0

        def _log_success_callback(self, locals_: dict[str, Any], globals_: dict[str, Any]) -> None:
            super()._log_success_callback(locals_, globals_)
            if locals_["done"] and "episode" in locals_["info"]:
                self._stats.append(_episode_record(locals_["info"]))

        def state(self) -> dict[str, Any]:
            """What a checkpoint keeps of this callback (JSON)."""
            return {
                "curve": [asdict(p) for p in self.curve],
                "episodes": self.episodes,
                "successes": self.successes,
                "first_success": self.first_success,
                "best_distance": None if math.isinf(self.best_distance) else self.best_distance,
                "eval_steps": self.eval_steps,
                "elapsed_s": time.perf_counter() - self._t0,
                "n_calls": self.n_calls,
                "num_timesteps": int(self.model.num_timesteps),
                "resumed_at": list(self.resumed_at),
                "resumed_exactly": list(self.resumed_exactly),
                # SB3's own record of the evaluations (evaluations.npz is rewritten from it)
                "evaluations": {
                    "timesteps": [int(t) for t in self.evaluations_timesteps],
                    "results": [[float(r) for r in rs] for rs in self.evaluations_results],
                    "ep_lengths": [[int(n) for n in ns] for ns in self.evaluations_length],
                    "successes": [[bool(b) for b in bs] for bs in self.evaluations_successes],
                    "best_mean_reward": _finite_or_none(self.best_mean_reward),
                    "last_mean_reward": _finite_or_none(self.last_mean_reward),
                },
            }

        def restore(self, st: dict[str, Any], exact: bool) -> None:
            """Continue from a checkpoint's :meth:`state` (``exact``: with its resume state)."""
            self.curve = [CurvePoint(**p) for p in st["curve"]]
            self.episodes, self.successes = int(st["episodes"]), int(st["successes"])
            self.first_success = st["first_success"]
            bd = st["best_distance"]
            self.best_distance = math.inf if bd is None else float(bd)
            self.eval_steps = int(st["eval_steps"])
            self._t0 = time.perf_counter() - float(st["elapsed_s"])
            self.n_calls = int(st["n_calls"])
            self.resumed_at = [*st.get("resumed_at", []), int(self.model.num_timesteps)]
            earlier = st.get("resumed_exactly", [False] * (len(self.resumed_at) - 1))
            self.resumed_exactly = [*map(bool, earlier), exact]
            if st.get("evaluations") is not None:  # absent in earlier releases' checkpoints
                _restore_evaluations(self, st["evaluations"])

        def add_point(self, ev: Evaluation) -> None:
            self.eval_steps += ev.env_steps
            p = CurvePoint(
                int(self.num_timesteps),
                self.episodes,
                self.successes,
                ev.success_rate,
                ev.final_distance_m,
                ev.min_distance_m,
                ev.J,
                time.perf_counter() - self._t0,
            )
            self.curve.append(p)
            new = not curve_file.exists()
            with curve_file.open("a", newline="") as fh:
                w = csv.writer(fh)
                if new:
                    w.writerow(list(asdict(p)))
                w.writerow(list(asdict(p).values()))

        def _on_step(self) -> bool:
            for info in self.locals["infos"]:
                if "episode" in info:
                    self.episodes += 1
                    self.best_distance = min(self.best_distance, float(info["final_distance_m"]))
                    if info["is_success"]:
                        self.successes += 1
                        if self.first_success is None:
                            self.first_success = {
                                "env_steps": int(self.num_timesteps),
                                "episodes": self.episodes,
                                "final_distance_m": float(info["final_distance_m"]),
                                "J": -float(info["episode"]["r"]),
                            }
            # the last step's evaluation is the final one, taken after the last update
            due = (
                self.eval_freq > 0
                and self.n_calls % self.eval_freq == 0
                and self.num_timesteps < self.model._total_timesteps
            )
            if not due:
                return True
            self._stats = []
            keep = super()._on_step()
            self.add_point(
                summarise_episodes(self._stats, int(np.sum(self.evaluations_length[-1])))
            )
            return keep

    return CurveCallback()


def _restore_evaluations(cb: Any, ev: dict[str, Any]) -> None:
    """Give an ``EvalCallback`` the evaluations a checkpoint kept (``evaluations.npz``'s)."""
    cb.evaluations_timesteps = [int(t) for t in ev["timesteps"]]
    cb.evaluations_results = [[float(r) for r in rs] for rs in ev["results"]]
    cb.evaluations_length = [[int(n) for n in ns] for ns in ev["ep_lengths"]]
    cb.evaluations_successes = [[bool(b) for b in bs] for bs in ev["successes"]]
    for name in ("best_mean_reward", "last_mean_reward"):
        v = ev[name]
        setattr(cb, name, -math.inf if v is None else float(v))


def _finite_or_none(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def checkpoint_callback(
    folder: Path, freq: int, identity: dict[str, Any], curve: Any, run_dir: Path, eval_env: Any
):
    """Write a checkpoint at the start of the first rollout after every ``freq`` env steps.

    With the resume state (:func:`agents.baselines.resume.capture`) where the run's parts
    allow it, so that resuming from it continues the uninterrupted run bit for bit.
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from . import resume
    from .checkpoint import save_checkpoint

    class Checkpoints(BaseCallback):
        def _on_training_start(self) -> None:
            self.next_at = (self.num_timesteps // freq + 1) * freq

        def _on_rollout_start(self) -> None:
            # after the last update, before collecting: nothing of a rollout is lost
            if self.num_timesteps >= self.next_at:
                venv = self.model.get_vec_normalize_env() or self.training_env
                try:
                    exact: dict[str, Any] | None = resume.capture(self.model, eval_env)
                except resume.NotResumableError:
                    exact = None
                save_checkpoint(folder, self.model, venv, identity, curve.state(), run_dir, exact)
                self.next_at = (self.num_timesteps // freq + 1) * freq

        def _on_step(self) -> bool:
            return True

    return Checkpoints()


def exact_resume_callback(state: dict[str, Any], eval_env: Any):
    """Apply a checkpoint's resume state at the resumed run's first rollout start.

    There SB3 has just drawn the rollout's gSDE matrices, as it had before the checkpoint was
    written; :func:`agents.baselines.resume.apply` puts back the checkpoint's (and the rest).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    from .resume import apply

    class ExactResume(BaseCallback):
        def _on_training_start(self) -> None:
            self.pending = True

        def _on_rollout_start(self) -> None:
            if self.pending:
                apply(self.model, eval_env, state)
                self.pending = False

        def _on_step(self) -> bool:
            return True

    return ExactResume()


def progress_callback(total: int, initial: int = 0):
    """A tqdm bar over the run's env steps, from ``initial`` (a resumed run's step)."""
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm import tqdm

    class Progress(BaseCallback):
        def _on_training_start(self) -> None:
            self.bar = tqdm(total=total, initial=initial, unit=" steps", mininterval=1.0)

        def _on_step(self) -> bool:
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self) -> None:
            self.bar.close()

    return Progress()
