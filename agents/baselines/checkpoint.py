"""Checkpoints of a training run, so that a long budget spans several sittings.

A checkpoint folder (written whole: into a temporary sibling, then renamed) holds

* ``model.zip``: SB3's save; resuming reads only its tensors (``set_parameters``, weights-only:
  the policy and every optimiser's state), never its pickled entries;
* ``state.npz``: the counters (``num_timesteps``, updates, episodes), SAC's entropy
  coefficient, and the replay buffer of an off-policy learner (its arrays, ``pos``, ``full``);
* ``vecnormalize.npz``: the running normalisation statistics (when the run normalises);
* ``state.json``: the run's identity (its config and resolved hyperparameters: a checkpoint of
  another run is refused) and the learning curve's callback state;
* ``resume.json``: the episodes in progress, the random number generators and the rest that
  makes the resumed run the uninterrupted one bit for bit (:mod:`agents.baselines.resume`);
* ``files/``: the run folder's files so far (curve, Monitor CSVs, SB3's log).

A checkpoint without ``resume.json`` (written by an earlier release, or of a run with a part
:mod:`agents.baselines.resume` does not know) resumes as a run continued from that point: each
env starts a new episode and the generators are those of a fresh start (docs/baselines.md).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np

from agents.artifacts import ArtifactError, NpzReader

__all__ = [
    "save_checkpoint", "load_checkpoint", "restore_files", "read_state", "read_resume",
    "CHECKPOINT_FORMAT",
]  # fmt: skip

CHECKPOINT_FORMAT = "agents.baselines.checkpoint"
#: Bound on a checkpoint's ``state.npz`` (a replay buffer of 1e6 transitions is ~0.2 GB).
MAX_STATE_BYTES = 8 * 2**30
_BUFFER_KEYS = ("observations", "next_observations", "actions", "rewards", "dones", "timeouts")


def _buffer(model: Any) -> Any:
    return getattr(model, "replay_buffer", None)


def save_checkpoint(
    folder: Path,
    model: Any,
    venv: Any,
    identity: dict[str, Any],
    callback: dict[str, Any],
    run_dir: Path,
    resume: dict[str, Any] | None = None,
) -> None:
    """Write the checkpoint of ``model`` (trained on ``venv``) into ``folder`` (replacing it).

    ``resume``: :func:`agents.baselines.resume.capture`'s state (``None``: none, the run then
    resumes as a continued one).
    """
    from stable_baselines3.common.vec_env import VecNormalize

    from .evaluate import save_normalization

    folder = Path(folder)
    tmp = folder.with_name(folder.name + ".writing")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    model.save(str(tmp / "model.zip"))
    arrays: dict[str, Any] = {
        "format": np.array(CHECKPOINT_FORMAT),
        "num_timesteps": np.array(int(model.num_timesteps)),
        "n_updates": np.array(int(getattr(model, "_n_updates", 0))),
        "episode_num": np.array(int(getattr(model, "_episode_num", 0))),
    }
    if getattr(model, "log_ent_coef", None) is not None:
        arrays["log_ent_coef"] = model.log_ent_coef.detach().cpu().numpy()
    rb = _buffer(model)
    if rb is not None:
        for key in _BUFFER_KEYS:
            value = getattr(rb, key, None)
            if value is not None:
                arrays[f"buffer_{key}"] = value
        arrays["buffer_pos"], arrays["buffer_full"] = np.array(int(rb.pos)), np.array(bool(rb.full))
    np.savez(tmp / "state.npz", **arrays)
    if isinstance(venv, VecNormalize):
        save_normalization(venv, tmp / "vecnormalize.npz")
    (tmp / "state.json").write_text(
        json.dumps({"format": CHECKPOINT_FORMAT, "identity": identity, "callback": callback})
    )
    if resume is not None:
        (tmp / "resume.json").write_text(json.dumps(resume, allow_nan=False))
    shutil.copytree(run_dir, tmp / "files")
    old = folder.with_name(folder.name + ".old")
    shutil.rmtree(old, ignore_errors=True)
    if folder.exists():
        folder.rename(old)
    tmp.rename(folder)
    shutil.rmtree(old, ignore_errors=True)


def read_state(folder: Path) -> dict[str, Any] | None:
    """The ``state.json`` of the checkpoint in ``folder``, ``None`` if there is none.

    Raises:
        ArtifactError: A file that is not a checkpoint's state.
    """
    from agents.artifacts import read_json_file

    path = Path(folder) / "state.json"
    if not path.is_file():
        return None
    state = read_json_file(path, "checkpoint state")
    if state.get("format") != CHECKPOINT_FORMAT or not isinstance(state.get("identity"), dict):
        raise ArtifactError(f"{str(path)!r} is not a training checkpoint's state")
    return state


def read_resume(folder: Path) -> dict[str, Any] | None:
    """The checkpoint's ``resume.json`` (:mod:`agents.baselines.resume`), ``None`` if none.

    Raises:
        ArtifactError: a file that is not valid JSON (its content is checked when applied).
    """
    from agents.artifacts import read_json_file

    path = Path(folder) / "resume.json"
    if not path.is_file():
        return None
    return read_json_file(path, "checkpoint resume state")


def restore_files(folder: Path, run_dir: Path, steps: int) -> None:
    """Copy the checkpoint's run files into ``run_dir``.

    The Monitor CSVs and SB3's ``progress.csv`` of the earlier sittings go to
    ``monitor/until-<steps>/`` and ``logs/progress-until-<steps>.csv`` (the resumed run writes
    new ones); ``curve.csv`` is continued.
    """
    src = Path(folder) / "files"
    run_dir = Path(run_dir)
    for path in sorted(src.rglob("*")):
        if not path.is_file():
            continue
        rel = path.relative_to(src)
        if rel.parts[0] == "monitor":
            rel = Path("monitor", f"until-{steps}", *rel.parts[1:])
        elif rel == Path("logs", "progress.csv"):
            rel = Path("logs", f"progress-until-{steps}.csv")
        target = run_dir / rel
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(path, target)


def load_checkpoint(folder: Path, model: Any) -> None:
    """Restore ``model``'s tensors, counters and replay buffer from the checkpoint ``folder``.

    The normalisation is restored with :func:`agents.baselines.evaluate.load_normalization`,
    the run's files with :func:`restore_files`.

    Raises:
        ArtifactError: A checkpoint that does not fit ``model`` (shapes, members, values).
    """
    folder = Path(folder)
    try:
        model.set_parameters(str(folder / "model.zip"), exact_match=True, device="cpu")
    except (RuntimeError, ValueError, KeyError, OSError) as e:
        msg = " ".join(str(e).split())[:300]
        raise ArtifactError(f"checkpoint {str(folder)!r} does not fit the model: {msg}") from None
    with NpzReader(folder / "state.npz", "checkpoint state", MAX_STATE_BYTES) as f:
        if f.scalar("format", "U") != CHECKPOINT_FORMAT:
            raise ArtifactError(f"{str(folder)!r} is not a training checkpoint")
        model.num_timesteps = f.scalar("num_timesteps", "i", 0)
        if hasattr(model, "_n_updates"):
            model._n_updates = f.scalar("n_updates", "i", 0)
        model._episode_num = f.scalar("episode_num", "i", 0)
        if getattr(model, "log_ent_coef", None) is not None:
            shape = tuple(model.log_ent_coef.shape)
            model.log_ent_coef.data[...] = _tensor(f.array("log_ent_coef", "f", shape))
        rb = _buffer(model)
        if rb is not None:
            for key in _BUFFER_KEYS:
                target = getattr(rb, key, None)
                if target is None:
                    continue
                kind = "b" if target.dtype == np.bool_ else "f"
                a = f.array(f"buffer_{key}", kind, target.shape)
                target[...] = a.astype(target.dtype)
            rb.pos = f.scalar("buffer_pos", "i", 0, rb.buffer_size - 1)
            rb.full = bool(f.scalar("buffer_full", "b", 0, 1))


def _tensor(a: np.ndarray) -> Any:
    import torch

    return torch.as_tensor(a, dtype=torch.float32)
