"""Checks and argument types shared by the commands: seeds, env ids, string choices.

The command configs call the ``check_*`` functions in ``__post_init__`` (``ValueError``
naming the value and what is allowed); :mod:`experiments.cli` uses :func:`seed_arg` and
:func:`draw_seed` for the ``--seed`` every command has.
"""

from __future__ import annotations

import argparse
import difflib
import math
import os
import secrets
from typing import Any, get_args

import numpy as np

from agents.control.checks import positive_int
from brachiation_env.constants import ENV_IDS
from brachiation_env.plant import Plant, resolve_plant

__all__ = [
    "SEED_BOUND",
    "check_seed",
    "seed_arg",
    "draw_seed",
    "check_env_id",
    "env_id_arg",
    "check_choice",
    "check_positive_finite",
    "check_positive_int",
    "literal_choices",
    "plant_arg",
    "add_plant_argument",
    "BRACHIATION_TASKS",
    "split_task",
    "warn_deprecated_task",
    "add_backend_arguments",
    "check_inputs_apart",
]

#: The lone brachiations by name, the one spelling of a task across the commands.
BRACHIATION_TASKS = ("brachiation-1", "brachiation-2")

#: Seeds are integers in ``[0, SEED_BOUND)`` (what ``np.random.SeedSequence`` and
#: ``gymnasium``'s ``reset(seed=...)`` both accept, and what fits a uint32 record).
SEED_BOUND = 2**32


def check_seed(seed: Any) -> int:
    """``seed`` if it is an int in ``[0, 2**32)``, else ``ValueError``/``TypeError``."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)):
        raise TypeError(f"seed must be an int in [0, 2**32), got {seed!r}")
    if not 0 <= int(seed) < SEED_BOUND:
        raise ValueError(f"seed must be an int in [0, 2**32), got {seed!r}")
    return int(seed)


def seed_arg(text: str) -> int:
    """``argparse`` type of ``--seed``."""
    try:
        return check_seed(int(text))
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(
            f"must be an integer in [0, 2**32), got {text!r}"
        ) from None


def draw_seed() -> int:
    """A fresh seed from the OS entropy pool, in ``[0, 2**32)``."""
    return secrets.randbits(32)


def check_env_id(env_id: str) -> str:
    """``env_id`` if registered, else ``ValueError`` with a "did you mean" suggestion."""
    if env_id in ENV_IDS:
        return env_id
    guess = difflib.get_close_matches(str(env_id), ENV_IDS, n=1)
    hint = f"; did you mean {guess[0]!r}?" if guess else ""
    raise ValueError(f"unknown env id {env_id!r}{hint} (known: {', '.join(ENV_IDS)})")


def env_id_arg(text: str) -> str:
    """``argparse`` type of ``--env``."""
    try:
        return check_env_id(text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def literal_choices(literal: Any) -> tuple[str, ...]:
    """The strings of a ``Literal[...]`` type (for ``argparse`` ``choices``)."""
    return tuple(get_args(literal))


def check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    """``ValueError`` unless ``value`` is one of ``allowed``."""
    if value not in allowed:
        raise ValueError(f"{name} must be one of {list(allowed)}, got {value!r}")


def check_positive_finite(name: str, value: Any) -> None:
    """``ValueError`` unless ``value`` is a finite number > 0."""
    if isinstance(value, bool) or not isinstance(value, (int, float, np.integer, np.floating)):
        raise TypeError(f"{name} must be a finite number > 0, got {value!r}")
    if not (math.isfinite(float(value)) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


def check_positive_int(name: str, value: Any, optional: bool = False) -> None:
    """``ValueError`` unless ``value`` is an int >= 1 (or ``None`` when ``optional``)."""
    positive_int(name, value, optional)


def max_local_workers() -> int:
    """The most local worker processes a command starts: the machine's CPUs, at least 8.

    More processes than cores only contend for them, and each holds its own compiled
    kernels and libraries (~0.2-0.5 GB); a Ray cluster (``--backend ray``) has no such bound.
    """
    return max(os.cpu_count() or 1, 8)


def check_workers(
    workers: Any, backend: str = "local", name: str = "workers", ray_hint: bool = True
) -> None:
    """``ValueError`` unless ``workers`` is ``None`` or an int in [1, max_local_workers()].

    The upper bound holds on the local backend only (a Ray cluster has its own CPUs).
    """
    positive_int(name, workers, optional=True)
    top = max_local_workers()
    if backend == "local" and workers is not None and workers > top:
        hint = "; use --backend ray for a cluster" if ray_hint else ""
        raise ValueError(
            f"{name} must be at most {top} on the local backend (this machine's CPUs, at "
            f"least 8), got {workers}{hint}"
        )


def check_cluster(backend: str, ray_address: str | None) -> None:
    """``ValueError`` if ``--ray-address`` names no reachable Ray cluster (probed before work)."""
    from agents.jobs import ClusterError, probe_cluster

    if backend == "ray" and ray_address is not None:
        try:
            probe_cluster(ray_address)
        except ClusterError as err:
            raise ValueError(str(err)) from None


def plant_arg(text: str) -> Plant:
    """``argparse`` type of ``--plant``: ``true``, ``nominal``, a JSON file or inline JSON.

    Also builds the env on it once (its integration-stability and finiteness checks), so a
    plant the env would refuse is refused before any work.
    """
    from brachiation_env.env import BrachiationEnv

    try:
        plant = resolve_plant(text)
        BrachiationEnv(plant=plant).close()
    except (TypeError, ValueError) as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    return plant


def add_plant_argument(parser: argparse.ArgumentParser, what: str = "the plant to run on") -> None:
    """The ``--plant`` option every command that runs a plant has."""
    parser.add_argument(
        "--plant",
        type=plant_arg,
        default=None,
        metavar="SPEC",
        help=f"{what}: 'true' (Table 1's right column, the default), 'nominal', a JSON spec "
        'file (dotted keys, e.g. {"link1.coulomb": 0.03}; a run\'s results.json re-makes its '
        "plant) or inline JSON",
    )


def split_task(task: str, phase: int | None) -> tuple[str, int | None]:
    """``(task, phase)`` of a ``--task`` value: ``brachiation-N`` is the brachiation of phase N.

    One spelling everywhere (``learn``, ``plan`` and ``baseline`` take ``brachiation-N``); the
    older ``--task brachiation --phase N`` still works (:func:`warn_deprecated_task`).
    """
    if task in BRACHIATION_TASKS:
        n = int(task.rsplit("-", 1)[1])
        if phase is not None and phase != n:
            raise ValueError(f"--task {task} is phase {n}; --phase {phase} contradicts it")
        return "brachiation", n
    return task, phase


def warn_deprecated_task(tasks: list[str] | str, command: str) -> None:
    """Say on stderr that ``--task brachiation [--phase N]`` is deprecated (after the checks)."""
    import sys

    if "brachiation" in ([tasks] if isinstance(tasks, str) else tasks):
        print(
            f"brachiation {command}: --task brachiation [--phase N] is deprecated; use "
            "--task brachiation-N (e.g. brachiation-1)",
            file=sys.stderr,
        )


def add_backend_arguments(parser: argparse.ArgumentParser) -> None:
    """``--backend {local,ray}`` and ``--ray-address ADDR`` of the one job runner (:mod:`agents.jobs`)."""
    from agents.jobs import BACKENDS

    parser.add_argument(
        "--backend", choices=BACKENDS, default="local",
        help="job runner: local processes (default) or a Ray cluster (the `ray` extra)",
    )  # fmt: skip
    parser.add_argument(
        "--ray-address", default=None,
        help="Ray cluster to join, e.g. auto or HOST:6379 (default: start a local one); "
        "needs --backend ray",
    )  # fmt: skip


def check_inputs_apart(out: str | None, inputs: dict[str, list[str]]) -> None:
    """Inputs are never outputs: no input folder twice, nested in another, or overlapping ``out``.

    Args:
        out: The run's ``--out`` (``None``: only the inputs among themselves).
        inputs: Option name (e.g. ``"--runs"``) → the folders given to it.

    Raises:
        ValueError: ``--out`` is, contains or lies inside an input (``--overwrite`` would
            destroy it), or one folder is given twice or inside another (it would count twice).
    """
    from pathlib import Path

    flat = [(opt, Path(d).resolve()) for opt, ds in inputs.items() for d in ds]
    for i, (oa, a) in enumerate(flat):
        for ob, b in flat[i + 1 :]:
            if a == b:
                raise ValueError(f"{oa} and {ob} both name {str(a)!r}; give each folder once")
            if a in b.parents or b in a.parents:
                inner, outer = (b, a) if a in b.parents else (a, b)
                raise ValueError(
                    f"{str(inner)!r} lies inside {str(outer)!r} (both inputs): it would count twice"
                )
    if out is None:
        return
    o = Path(out).resolve()
    for opt, a in flat:
        if o == a or a in o.parents or o in a.parents:
            rel = "is" if o == a else ("lies inside" if a in o.parents else "contains")
            raise ValueError(
                f"--out {str(out)!r} {rel} the {opt} input {str(a)!r}; write the output elsewhere"
            )
