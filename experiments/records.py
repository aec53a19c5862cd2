"""Run records: all-or-nothing run folders, JSON for configuration and results, NPZ for arrays.

* :func:`run_folder` gives a command a temporary sibling of its ``--out`` folder to write
  into and renames it into place only when the command finished, so ``--out`` holds a
  complete run or is left as it was (an interrupted or failed run leaves no temporary folder
  behind). The CLI wraps every command in it.
* :func:`write_json` writes strict JSON: NaN and ±inf become ``null`` (:func:`to_jsonable`),
  so every standard JSON reader can load ``results.json``.
* :func:`write_npz` writes numeric arrays (NaN allowed) and, given a schema such as
  :data:`TRAJECTORY_SCHEMA`, checks that exactly the documented arrays are written.

Every file and folder is created with the permissions the umask allows (0644 files and 0755
folders under the usual umask 022), like any file a shell command creates.
"""

from __future__ import annotations

import contextlib
import glob
import json
import math
import os
import secrets
import shutil
from collections.abc import Callable, Iterator, Mapping
from pathlib import Path
from typing import IO, Any

import numpy as np

from agents.artifacts import shown

__all__ = [
    "TRAJECTORY_SCHEMA",
    "OutputFolderError",
    "check_out",
    "check_new_out",
    "run_folder",
    "to_jsonable",
    "write_json",
    "read_json",
    "write_npz",
    "read_npz",
]

#: Arrays of ``trajectory.npz`` (``brachiation plan``). ``T`` executed samples, ``G`` commanded
#: grasps, ``P`` plan knots (``N_j + 1`` per phase), ``K`` phases in the plan.
#:
#: Executed samples follow :mod:`agents.brachiation.executor`: sample ``i`` is the state
#: ``x[i]`` at time ``t[i]`` in the frame of the bar held in task phase ``phase[i]``. At every
#: grasp the state at the grasp instant, *before* the transition, is a sample labelled with
#: the grasping phase; after a successful grasp that starts a new phase the post-transition
#: state follows at the same time with the new label. ``u[i]`` and ``reward[i]`` belong to the
#: env step that starts at sample ``i`` (NaN where no step starts: the pre-grasp samples and
#: the last sample). The plan arrays use the same convention: each phase contributes all its
#: knots, its last knot (the planned pre-grasp state, in that phase's frame) included, and the
#: next phase starts at the same time with the post-transition state.
TRAJECTORY_SCHEMA: dict[str, str] = {
    "t": "(T,) float64 [s] env time of each executed sample",
    "x": "(T, 8) float64 state (q1, q2 [rad], dq1, dq2 [rad/s], qm1, qm2 [rad], dqm1, dqm2 [rad/s]) in the frame of phase[i]",
    "u": "(T, 2) float64 command applied from sample i on [rad]; NaN where no step starts",
    "phase": "(T,) int64 task phase (0 = swing-up) whose bar frame x[i] is in",
    "reward": "(T,) float64 env reward of the step that starts at sample i; NaN where no step starts",
    "grasp_sample": "(G,) int64 index of the pre-transition sample of each commanded grasp",
    "grasp_success": "(G,) bool whether the grasp held",
    "grasp_distance": "(G,) float64 [m] gripper-to-bar distance at the grasp",
    "plan_t": "(P,) float64 [s] time of each planned knot",
    "plan_x": "(P, 8) float64 planned state x̄ in the frame of plan_phase[i]",
    "plan_u": "(P, 2) float64 planned command ū from knot i on [rad]; NaN on each phase's last knot",
    "plan_phase": "(P,) int64 task phase of each knot",
    "plan_dt": "(K,) float64 [s] step of each planned phase",
}


class OutputFolderError(ValueError):
    """``--out`` cannot take the run (a file, not empty without overwrite, not writable)."""


def check_out(out: str | os.PathLike[str], overwrite: bool = False) -> Path:
    """Check that a run may be written to ``out``; nothing is created.

    Args:
        out: The run folder.
        overwrite: Whether an existing non-empty folder may be replaced.

    Returns:
        ``out`` as a :class:`~pathlib.Path`.

    Raises:
        OutputFolderError: If ``out`` is empty, names an existing non-folder, is a non-empty
            folder without ``overwrite``, or lies below a file.
    """
    path = check_out_name(out)
    resolved = path.resolve()
    if resolved.exists() and os.path.ismount(resolved):
        raise OutputFolderError(
            f"--out {str(path)!r} is a mount point, which cannot be replaced by a rename; "
            "name a folder inside it"
        )
    if path.exists() or path.is_symlink():
        if not path.is_dir():
            raise OutputFolderError(f"--out {str(path)!r} exists and is not a folder")
        if not overwrite and any(path.iterdir()):
            raise OutputFolderError(
                f"--out {str(path)!r} is not empty; pass --overwrite to replace it"
            )
    for parent in path.absolute().parents:
        if parent.exists():
            if not parent.is_dir():
                raise OutputFolderError(f"--out {str(path)!r} lies below {str(parent)!r}, a file")
            break
    return path


#: Bytes a sibling of ``--out`` adds to its name (``<out>.tmp-XXXXXXXX``, ``.partial``, ``.lock``).
_SIBLING_SUFFIX = 24


def _name_limits(path: Path) -> tuple[int, int]:
    """(NAME_MAX, PATH_MAX) of the file system ``path`` would be made on (255, 4096 if unknown)."""
    parent = path.absolute().parent
    while not os.path.isdir(parent) and parent != parent.parent:
        parent = parent.parent
    try:
        return os.pathconf(parent, "PC_NAME_MAX"), os.pathconf(parent, "PC_PATH_MAX")
    except (OSError, ValueError):
        return 255, 4096


def check_out_name(out: str | os.PathLike[str]) -> Path:
    """The name part of :func:`check_out`: not empty, not the working folder or above it.

    What every path derived from ``--out`` (e.g. ``<out>.partial``) needs, so the CLI checks
    it before the commands' ``from_args``.

    Raises:
        OutputFolderError: Naming the value.
    """
    if not str(out).strip():
        raise OutputFolderError("--out must be a folder path, got an empty string")
    if "\x00" in str(out):
        raise OutputFolderError(f"--out must not hold a NUL character, got {shown(out)}")
    path = Path(out)
    name_max, path_max = _name_limits(path)
    longest = max((len(os.fsencode(p)) for p in path.parts), default=0)
    if longest > name_max - _SIBLING_SUFFIX or len(os.fsencode(path.absolute())) > path_max - 64:
        raise OutputFolderError(
            f"--out {shown(path)} is too long: each name at most {name_max - _SIBLING_SUFFIX} "
            f"bytes (the file system's {name_max}, less room for '.partial' and '.tmp-*' "
            f"siblings) and the whole path under {path_max - 64}"
        )
    resolved = path.resolve()
    cwd = Path.cwd().resolve()
    if path.name in ("", ".", "..") or resolved == cwd or resolved in cwd.parents:
        raise OutputFolderError(
            f"--out {str(path)!r} is the working folder or above it; name a folder to write"
        )
    return path


def check_new_out(out: str | os.PathLike[str]) -> Path:
    """:func:`check_out` for a script that writes only new folders: ``out`` must not exist.

    Raises:
        OutputFolderError: If ``out`` exists (or is a dangling link), or :func:`check_out` does.
    """
    path = Path(out)
    if path.exists() or path.is_symlink():
        raise OutputFolderError(f"--out {str(path)!r} exists; name a new folder")
    return check_out(path)


def _unique_sibling(path: Path, tag: str) -> Path:
    return path.with_name(f"{path.name}.{tag}-{secrets.token_hex(4)}")


def _make_parents(folder: Path) -> list[Path]:
    """``mkdir -p folder``; returns the folders created, deepest last."""
    missing = []
    for p in [folder, *folder.parents]:
        if p.exists():
            break
        missing.append(p)
    for p in reversed(missing):
        p.mkdir()
    return missing[::-1]


def _remove_empty(folders: list[Path]) -> None:
    for p in reversed(folders):
        with contextlib.suppress(OSError):
            p.rmdir()


@contextlib.contextmanager
def run_folder(out: str | os.PathLike[str], overwrite: bool = False) -> Iterator[Path]:
    """Write a run all-or-nothing: ``with run_folder(out, overwrite) as tmp: <write into tmp>``.

    On entry ``out`` is checked (:func:`check_out`) and an empty folder ``<out>.tmp-XXXXXXXX``
    is created beside it (its missing parents too). When the block ends normally the folder
    is renamed to ``out``; an existing ``out`` (``overwrite=True``) is first renamed aside to
    ``<out>.old-XXXXXXXX``, and deleted only once the new folder is in place. If the block
    raises (any exception, ``KeyboardInterrupt`` included) the temporary folder and any
    parents created for it are removed and ``out`` is left as it was. If ``out`` was filled
    by someone else while the block ran (and ``overwrite`` is false), the finished temporary
    folder is kept and :class:`OutputFolderError` names it.

    Args:
        out: The run folder.
        overwrite: Replace an existing non-empty ``out``.

    Yields:
        The temporary folder to write into.

    Raises:
        OutputFolderError: On entry, if ``out`` is unusable (see :func:`check_out`) or the
            temporary folder cannot be created there (e.g. a read-only location); at the end,
            if ``out`` was filled meanwhile.
    """
    path = check_out(out, overwrite)
    try:
        created = _make_parents(path.parent)
    except OSError as e:
        raise OutputFolderError(f"cannot create {str(path.parent)!r}: {e.strerror or e}") from e
    try:
        lock = _acquire_lock(path)
    except BaseException:
        _remove_empty(created)
        raise
    try:
        _probe_rename(path)
        tmp = _unique_sibling(path, "tmp")
        try:
            tmp.mkdir()  # mode 0o777 & ~umask
        except OSError as e:
            raise OutputFolderError(
                f"cannot write to {str(path.parent)!r}: {e.strerror or e}"
            ) from e
        try:
            _check_free_space(tmp)
            yield tmp
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            raise
        try:
            _commit(tmp, path, overwrite)
        except OutputFolderError as e:  # the finished run is not thrown away
            raise OutputFolderError(f"{e}; the finished run is in {str(tmp)!r}") from None
        except OSError as e:
            raise OutputFolderError(
                f"cannot rename the finished run into {str(path)!r}: {e.strerror or e}; "
                f"it is in {str(tmp)!r}"
            ) from None
    except BaseException:
        with contextlib.suppress(OSError):
            lock.unlink()
        _remove_empty(created)
        raise
    with contextlib.suppress(OSError):
        lock.unlink()


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True


def _acquire_lock(path: Path) -> Path:
    """``<out>.lock`` holding this process's pid; a live owner's lock refuses the run.

    A lock whose process is gone (a run killed with SIGKILL) is taken over, and the temporary
    folders that run left beside ``out`` are removed (said once).
    """
    lock = path.with_name(f"{path.name}.lock")
    for _ in range(2):
        try:
            fd = os.open(lock, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        except FileExistsError:
            try:
                pid = int(lock.read_text().strip() or "0")
            except (OSError, ValueError):
                pid = 0
            if pid > 0 and pid != os.getpid() and _pid_alive(pid):
                raise OutputFolderError(
                    f"another run (pid {pid}) is writing --out {str(path)!r}; wait for it or "
                    f"remove {str(lock)!r} if that process is not one of ours"
                ) from None
            with contextlib.suppress(OSError):
                lock.unlink()
            continue
        except OSError as e:
            raise OutputFolderError(
                f"cannot write to {str(path.parent)!r}: {e.strerror or e}"
            ) from e
        with os.fdopen(fd, "w") as fh:
            fh.write(str(os.getpid()))
        stale = sorted(path.parent.glob(f"{glob.escape(path.name)}.tmp-*"))
        if stale:
            print(f"removing {len(stale)} stale temporary folder(s) of an interrupted run: "
                  + ", ".join(repr(str(p)) for p in stale))  # fmt: skip
            for p in stale:
                shutil.rmtree(p, ignore_errors=True)
        return lock
    raise OutputFolderError(f"cannot take the lock {str(lock)!r}")


#: Free space a run needs on its target's file system; a run folder is 0.5-4 MB (a plan, a
#: compare, a 1e7-step PPO run), so less than this is a full disk known before any work.
MIN_FREE_BYTES = 16 * 2**20


def _check_free_space(folder: Path) -> None:
    try:
        free = shutil.disk_usage(folder).free
    except OSError:  # no statvfs here: the write will tell
        return
    if free < MIN_FREE_BYTES:
        raise OutputFolderError(
            f"only {free / 2**20:.1f} MiB free on the file system of {str(folder.parent)!r}; "
            f"a run needs at least {MIN_FREE_BYTES // 2**20} MiB"
        )


def _probe_rename(path: Path) -> None:
    """An existing ``out`` must be renameable (it is renamed aside at the end), else refuse now."""
    if not (path.exists() and path.is_dir()) or path.is_symlink():
        return
    probe = _unique_sibling(path, "probe")
    try:
        os.rename(path, probe)
    except OSError as e:
        raise OutputFolderError(
            f"--out {str(path)!r} cannot be replaced (renaming it fails: {e.strerror or e})"
        ) from None
    os.rename(probe, path)


def _commit(tmp: Path, path: Path, overwrite: bool) -> None:
    """Rename ``tmp`` to ``path``; an existing ``path`` is replaced only after the rename."""
    if not (path.exists() or path.is_symlink()):
        os.rename(tmp, path)
        return
    if path.is_dir() and not path.is_symlink() and not any(path.iterdir()):
        os.rmdir(path)
        os.rename(tmp, path)
        return
    if not overwrite:  # filled while this run was working
        raise OutputFolderError(f"--out {str(path)!r} was filled by someone else during the run")
    old = _unique_sibling(path, "old")
    os.rename(path, old)
    try:
        os.rename(tmp, path)
    except BaseException:
        os.rename(old, path)
        raise
    if old.is_dir() and not old.is_symlink():
        shutil.rmtree(old)
    else:
        old.unlink()


def to_jsonable(obj: Any) -> Any:
    """Convert a record to JSON types.

    numpy scalars and arrays, tuples, paths and dataclasses are converted; NaN and ±inf
    become ``None`` (JSON ``null``), since strict JSON has no such numbers: a ``null`` where a
    number is expected means "not a finite number".
    """
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (float, np.floating)):
        v = float(obj)
        return v if math.isfinite(v) else None
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, os.PathLike):
        return os.fspath(obj)
    if hasattr(obj, "__dataclass_fields__") and not isinstance(obj, type):
        return {k: to_jsonable(getattr(obj, k)) for k in obj.__dataclass_fields__}
    return obj


def _atomic_write(path: Path, write: Callable[[IO[bytes]], Any]) -> None:
    """Write ``path`` through a temporary sibling (mode 0o666 & ~umask) and a rename."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{secrets.token_hex(4)}.tmp")
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
    try:
        with os.fdopen(fd, "wb") as fh:
            write(fh)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: str | Path, data: Mapping[str, Any]) -> Path:
    """Write ``data`` as indented strict JSON (atomically; NaN/inf → ``null``)."""
    path = Path(path)
    text = json.dumps(to_jsonable(data), indent=2, allow_nan=False).encode()
    _atomic_write(path, lambda fh: fh.write(text))
    return path


def read_json(path: str | Path) -> dict[str, Any]:
    """Read a JSON record."""
    return json.loads(Path(path).read_text())


def write_npz(
    path: str | Path, schema: Mapping[str, str] | None = None, /, **arrays: np.ndarray
) -> Path:
    """Write numeric arrays to an uncompressed ``.npz`` (atomically, no pickled objects).

    Args:
        path: The file.
        schema: If given (positionally), the arrays must be exactly its keys (e.g.
            :data:`TRAJECTORY_SCHEMA`).
        **arrays: The arrays, by name.

    Raises:
        ValueError: If an array has dtype object or the names differ from ``schema``.
    """
    path = Path(path)
    clean: dict[str, Any] = {k: np.asarray(v) for k, v in arrays.items()}
    if schema is not None and set(clean) != set(schema):
        raise ValueError(
            f"arrays {sorted(clean)} differ from the schema: missing "
            f"{sorted(set(schema) - set(clean))}, undocumented {sorted(set(clean) - set(schema))}"
        )
    for k, v in clean.items():
        if v.dtype == object:
            raise ValueError(f"array {k!r} has dtype object; records hold numeric arrays only")
    _atomic_write(path, lambda fh: np.savez(fh, **clean))
    return path


def read_npz(path: str | Path) -> dict[str, np.ndarray]:
    """Read a ``.npz`` record into a dict (no pickle)."""
    with np.load(Path(path), allow_pickle=False) as data:
        return {k: data[k] for k in data.files}
