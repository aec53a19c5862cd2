"""``brachiation``: the experiment runner. It only parses arguments and dispatches.

Commands
    Each subcommand is a module of this package, registered with one line in
    :data:`COMMANDS` (``"learn": learn``). A command module exposes:

    * ``HELP: str``: its one-line description for ``brachiation --help``;
    * ``add_arguments(parser: argparse.ArgumentParser) -> None``: adds the command's own
      options to its subparser (use ``choices=literal_choices(SomeLiteral)`` for string
      choices and the argument types of :mod:`experiments.options`);
    * ``from_args(args: argparse.Namespace) -> Config``: builds the command's frozen config
      dataclass from the parsed arguments. The dataclass validates *everything* in
      ``__post_init__`` and raises ``ValueError``/``TypeError`` naming the bad value and what
      is allowed; nothing may be computed or written before it returns;
    * ``run(config: Config, out: pathlib.Path) -> object``: does the work and writes its files
      into ``out``, an existing empty folder (it may create subfolders). It must not print
      where it wrote; the CLI does.

Options every command gets from the CLI (do not add them in ``add_arguments``)
    ``--seed N`` (an int in ``[0, 2**32)``; drawn from OS entropy when omitted; always an int
    in ``args.seed`` by the time ``from_args`` runs, printed as ``seed: N`` and to be recorded
    by the command in its config), ``--out DIR`` (default ``runs/<command>``) and
    ``--overwrite``.

A run
    parse → check ``--out``'s name → ``from_args`` (all validation) → lock and probe ``--out`` →
    print the seed →
    ``with records.run_folder(out, overwrite) as tmp: run(config, tmp)`` → print the files
    written. ``--out`` therefore appears complete or not at all: a failed or interrupted run
    leaves an existing ``--out`` untouched and no temporary folder behind
    (:func:`experiments.records.run_folder`).

Errors
    Every user mistake (bad option value, invalid config, unusable ``--out``) prints one line
    ``brachiation <command>: error: <message>`` on stderr and returns exit code 2 before any
    work, creating nothing. Ctrl-C returns 130 and SIGTERM 143, after the run's worker
    processes are stopped and ``--out`` is left as it was. A full disk or a read-only file
    system met during the run is one line ``cannot write ...`` and exit code 1. Other
    exceptions are bugs and propagate with their traceback.

Faults
    ``--out`` is locked (``<out>.lock`` with the pid) for the run: a second run into the same
    folder is refused up front; a lock left by a killed run is taken over and the temporary
    folders it left are removed. ``--out`` may not be the working folder, above it, or a mount
    point, and an existing ``--out`` must be renameable (probed before the work).
"""

from __future__ import annotations

import argparse
import contextlib
import errno
import signal
import sys
from collections.abc import Sequence
from contextlib import ExitStack
from pathlib import Path
from types import ModuleType
from typing import Any, NoReturn

from agents.jobs import ClusterError

from . import baseline, compare, demo, learn, plan, reproduce, robustness
from .options import draw_seed, seed_arg
from .records import OutputFolderError, check_out_name, run_folder

__all__ = ["main", "build_parser", "COMMANDS", "UsageError"]

#: Subcommand name → command module (see the module docstring for the contract).
COMMANDS: dict[str, ModuleType] = {
    "demo": demo,
    "plan": plan,
    "learn": learn,
    "reproduce": reproduce,
    "baseline": baseline,
    "compare": compare,
    "robustness": robustness,
}

#: Exit code of a user mistake (argparse's convention).
EXIT_USAGE = 2
#: Exit code after Ctrl-C (128 + SIGINT).
EXIT_INTERRUPTED = 130
#: Exit code after SIGTERM (128 + SIGTERM).
EXIT_TERMINATED = 143
#: Exit code of a fault of the machine (a full disk, a read-only file system).
EXIT_FAULT = 1
_WRITE_ERRNOS = {errno.ENOSPC, errno.EDQUOT, errno.EROFS, errno.EACCES, errno.EPERM}


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the run is so that it unwinds as after Ctrl-C."""


def _terminate_as_interrupt() -> Any:
    """Make SIGTERM unwind the run like Ctrl-C (workers stopped, ``--out`` untouched)."""

    def handler(signum: int, frame: object) -> None:
        raise Terminated

    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave SIGTERM as it is
        return signal.getsignal(signal.SIGTERM)


class UsageError(Exception):
    """A user mistake, reported as one line ``<prog>: error: <message>``."""

    def __init__(self, prog: str, message: str) -> None:
        self.prog = prog
        self.message = " ".join(str(message).split())  # one line
        super().__init__(f"{prog}: error: {self.message}")


class _Parser(argparse.ArgumentParser):
    """An ``ArgumentParser`` whose errors raise :class:`UsageError` instead of exiting."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(self.prog, message)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with one subparser per entry of :data:`COMMANDS`."""
    parser = _Parser(
        prog="brachiation",
        description="Multi-phase optimal control with learned dynamics on a VSA brachiating robot.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, module in COMMANDS.items():
        p = sub.add_parser(name, help=module.HELP, description=module.HELP)
        module.add_arguments(p)
        common = p.add_argument_group("options of every command")
        common.add_argument(
            "--seed",
            type=seed_arg,
            default=None,
            help="random seed in [0, 2**32) (drawn, printed and recorded if omitted)",
        )
        common.add_argument(
            "--out", default=f"runs/{name}", help=f"output folder (default runs/{name})"
        )
        common.add_argument(
            "--overwrite",
            action="store_true",
            help="replace a non-empty --out (only once the new run is complete)",
        )
    return parser


def _error(err: UsageError) -> int:
    print(err, file=sys.stderr)
    return EXIT_USAGE


def _interrupt_in(err: BaseException) -> KeyboardInterrupt | None:
    """The Ctrl-C or SIGTERM behind ``err``, if any.

    A signal handler that raises while numba's dispatcher is inside a call comes back as
    ``SystemError: ... returned a result with an exception set``, the interrupt as its context.
    """
    seen: set[int] = set()
    e: BaseException | None = err
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return e
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return None


def _interrupted(prog: str, out: Path, e: KeyboardInterrupt) -> int:
    how = "terminated" if isinstance(e, Terminated) else "interrupted"
    print(f"{prog}: {how}; {str(out)!r} left as it was", file=sys.stderr)
    return EXIT_TERMINATED if isinstance(e, Terminated) else EXIT_INTERRUPTED


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``brachiation`` console script; returns the exit code."""
    parser = build_parser()
    try:
        args, unknown = parser.parse_known_args(argv)
    except UsageError as e:
        return _error(e)
    except SystemExit as e:  # --help
        return e.code if isinstance(e.code, int) else 0
    prog = f"{parser.prog} {args.command}"
    if unknown:  # reported by the subcommand, not the top-level parser
        return _error(UsageError(prog, f"unrecognized arguments: {' '.join(unknown)}"))
    command = COMMANDS[args.command]
    if args.seed is None:
        args.seed = draw_seed()
    try:
        check_out_name(args.out)  # first: from_args derives paths from --out
        config = command.from_args(args)
    except ValueError as e:  # the config's validation (a TypeError would be a bug here)
        return _error(UsageError(prog, str(e)))
    out = Path(args.out)
    previous = _terminate_as_interrupt()
    try:
        with ExitStack() as stack:
            try:
                tmp = stack.enter_context(run_folder(args.out, args.overwrite))
            except OutputFolderError as e:  # e.g. a read-only location
                return _error(UsageError(prog, str(e)))
            seeds = getattr(args, "seeds", None)  # a sweep's own seeds replace --seed
            print(f"seeds: {' '.join(map(str, seeds))}" if seeds else f"seed: {args.seed}")
            command.run(config, tmp)
    except KeyboardInterrupt as e:
        return _interrupted(prog, out, e)
    except SystemError as e:  # the interrupt raised while a compiled kernel held the call
        interrupt = _interrupt_in(e)
        if interrupt is None:
            raise
        return _interrupted(prog, out, interrupt)
    except OutputFolderError as e:  # --out was filled by someone else while the run worked
        return _error(UsageError(prog, str(e)))
    except ClusterError as e:  # --ray-address names no reachable cluster
        print(f"{prog}: error: {e}; {str(out)!r} left as it was", file=sys.stderr)
        return EXIT_FAULT
    except OSError as e:
        if e.errno not in _WRITE_ERRNOS:
            raise
        where = f" ({e.filename})" if e.filename else ""
        print(f"{prog}: error: cannot write{where}: {e.strerror}; {str(out)!r} left as it "
              "was", file=sys.stderr)  # fmt: skip
        return EXIT_FAULT
    finally:
        with contextlib.suppress(ValueError, TypeError):  # not the main thread / a C handler
            signal.signal(signal.SIGTERM, previous)
    files = sorted(p.name for p in out.iterdir())
    print(f"wrote {out}: {', '.join(files)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
