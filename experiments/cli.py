"""``brachiation``: the experiment runner. It only parses arguments and dispatches.

Subcommands map to library functions through :data:`COMMANDS`; every run prints and
records its seed (a seed is drawn when none is given).
"""

from __future__ import annotations

import argparse
import difflib
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

__all__ = ["main", "build_parser", "COMMANDS"]

ENV_IDS = ("brachiation_env/VSABrachiator-v0", "brachiation_env/VSABrachiatorNominal-v0")


def _resolve_seed(seed: int | None) -> int:
    if seed is None:
        seed = int(np.random.SeedSequence().entropy % (2**31))
    print(f"seed: {seed}")
    return seed


def _env_id(name: str) -> str:
    if name in ENV_IDS:
        return name
    guess = difflib.get_close_matches(name, ENV_IDS, n=1)
    hint = f"; did you mean {guess[0]!r}?" if guess else ""
    raise argparse.ArgumentTypeError(f"unknown env id {name!r}{hint} (known: {', '.join(ENV_IDS)})")


def _cmd_demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    seed = _resolve_seed(args.seed)
    res = run_demo(
        Path(args.out), env_id=args.env, seconds=args.seconds, seed=seed, gif=not args.no_gif
    )
    print(f"wrote {res['strip']}" + (f" and {res['gif']}" if "gif" in res else ""))
    return 0


def _cmd_plan(args: argparse.Namespace) -> int:
    from .plan import PlanConfig, run_plan

    seed = _resolve_seed(args.seed)
    from agents.brachiation.problem import TaskSettings

    cfg = PlanConfig(
        settings=TaskSettings(reseat=not args.no_reseat),
        env_kwargs={"reseat": not args.no_reseat},
        task=args.task,
        plan_model=args.plan_model,
        plant=args.plant,
        mass_change=args.mass_change,
        temporal=not args.no_temporal,
        seed=seed,
        phase=args.phase,
    )
    run_plan(cfg, Path(args.out))
    return 0


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "demo": _cmd_demo,
    "plan": _cmd_plan,
}


def build_parser() -> argparse.ArgumentParser:
    """The argument parser with one subparser per entry of :data:`COMMANDS`."""
    parser = argparse.ArgumentParser(
        prog="brachiation",
        description="Multi-phase optimal control with learned dynamics on a VSA brachiating robot.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("demo", help="short rollout of the env saved as a PNG strip and a GIF")
    p.add_argument("--env", type=_env_id, default=ENV_IDS[0], help="registered env id")
    p.add_argument("--seconds", type=float, default=3.0, help="rollout length [s] (default 3)")
    p.add_argument("--no-gif", action="store_true", help="only write the PNG strip")
    p.add_argument(
        "--seed", type=int, default=None, help="random seed (drawn and printed if omitted)"
    )
    p.add_argument("--out", default="runs/demo", help="output directory (default runs/demo)")

    p = sub.add_parser("plan", help="hybrid iLQR (+ temporal optimisation), executed on an env")
    p.add_argument(
        "--plan-model", choices=("true", "nominal"), default="true", help="model to plan with"
    )
    p.add_argument("--plant", choices=("true", "nominal"), default="true", help="env to execute on")
    p.add_argument("--task", choices=("swing-up", "brachiation", "multi"), default="multi")
    p.add_argument(
        "--phase", type=int, default=1, help="brachiation phase index for --task brachiation"
    )
    p.add_argument("--mass-change", type=float, default=-0.15, help="Δm of the true plant [kg]")
    p.add_argument("--no-temporal", action="store_true", help="keep the initial durations")
    p.add_argument(
        "--no-reseat",
        action="store_true",
        help="grasps only re-label the state (no re-seating onto the bar) in the env and the plan",
    )
    p.add_argument(
        "--seed", type=int, default=None, help="random seed (drawn and printed if omitted)"
    )
    p.add_argument("--out", default="runs/plan", help="output directory (default runs/plan)")
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``brachiation`` console script."""
    args = build_parser().parse_args(argv)
    return COMMANDS[args.command](args)


if __name__ == "__main__":
    sys.exit(main())
