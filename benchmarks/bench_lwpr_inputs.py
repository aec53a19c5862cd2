"""Which inputs let LWPR learn the brachiator's mass error? An offline study on real loop data.

For each phase asked for:

1. one iLQG-LD run of the *previous* recipe (LWPR on (q, q̇, qm), its metric (60, 6000, 200,
   200, 600, 20), 10 passes per episode, 4 episodes) on the true plant (Δm −0.15, seed 0),
   keeping every transition it learned from: pre-training and iLQG-LD episodes;
2. on that same data, a fresh LWPR per input set, trained with ``--passes`` shuffled passes
   (the recipe's other LWPR settings), scored by the nMSE on the true-model optimum
   (:func:`agents.brachiation.learning.true_optimum`, evaluation only):

   * (q, q̇, qm), the previous recipe's inputs and metric;
   * (q, ã), ã = f̃(x, u)[2:4] the nominal model's joint accelerations;
   * (q, q̇, ã), the current recipe (:class:`agents.brachiation.learning.LearningSettings`).

The stored inputs of the previous recipe are (q, q̇, qm); ã is computed from them (the joint
accelerations do not depend on the servo velocities or the commands). This is where the
recipe's inputs come from: on the swing-up's data the (q, q̇, ã) model is ~35x more accurate
on the true optimum than (q, q̇, qm), with half the fields.

Usage::

    python benchmarks/bench_lwpr_inputs.py               # swing-up and second brachiation
    python benchmarks/bench_lwpr_inputs.py --phases 2    # one phase (about a minute)
"""

from __future__ import annotations

import argparse
import dataclasses
import time

import numpy as np

#: The joint-acceleration model alone (the recipe's rows 2, 3 without the servo model and the
#: command history): the study is about that model's inputs.
JOINT_ONLY = dict(rows=(2, 3), coupled_rows=(0, 1), command_history=0, servo_rows=())

PREVIOUS = dict(
    **JOINT_ONLY,
    features=(),
    inputs=(0, 1, 2, 3, 4, 5),
    init_D=(60.0, 6000.0, 200.0, 200.0, 600.0, 20.0),
    episode_passes=10,
    min_episodes_by_kind=(),
)


def loop_data(phase: int, mass_change: float, seed: int):
    """The transitions one previous-recipe run learned from: (q, q̇, qm) inputs and targets."""
    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.learning import LearningSettings, learn_phase
    from brachiation_env.constants import ENV_ID

    env = gym.make(ENV_ID, mass_change=mass_change)
    # the seed of `brachiation learn --seed S` for this phase (the agent adds the phase index)
    settings = LearningSettings(**PREVIOUS)  # type: ignore[arg-type]
    pl = learn_phase(env, phase, settings=settings, seed=seed + phase)
    assert pl.learner is not None
    Z, Y = pl.learner.data()
    return Z, Y, pl.result.env_steps


def feature_sets(settings):
    """(name, inputs of z = (x; u; ã), init_D) per input set; the last is the recipe's."""
    previous = ("(q, q̇, qm) previous", PREVIOUS["inputs"], PREVIOUS["init_D"])
    q_a = ("(q, ã)", (0, 1, 10, 11), (3000.0, 20000.0, 3.0, 1.5))
    current = ("(q, q̇, ã) current", settings.inputs, settings.init_D)
    return previous, q_a, current


def study(phase: int, passes: int, mass_change: float, seed: int) -> None:
    """Print the table of one phase: nMSE on the true optimum and fields per input set."""
    from agents.brachiation.learning import LearningSettings, make_composite, true_optimum
    from agents.learning.composite import nmse

    s = LearningSettings(**JOINT_ONLY)  # type: ignore[arg-type]
    t0 = time.perf_counter()
    Z6, Y, steps = loop_data(phase, mass_change, seed)
    print(
        f"phase {phase}: {Z6.shape[0]} transitions of the previous recipe's run "
        f"({steps} env steps, {time.perf_counter() - t0:.0f} s)"
    )
    opt = true_optimum(phase, mass_change, settings=s)
    # z = (x; u; ã) of the data: servo velocities and commands do not enter ã
    comp = make_composite(phase, settings=s)
    x = np.zeros((Z6.shape[0], 8))
    x[:, :6] = Z6
    zfull = np.column_stack(
        [x, np.zeros((x.shape[0], 2)), comp.nominal.f(x, np.zeros((len(x), 2)))[:, 2:4]]
    )
    xo = np.ascontiguousarray(opt.x)
    zo = np.column_stack([xo, opt.u, comp.nominal.f(xo, np.ascontiguousarray(opt.u))[:, 2:4]])
    print(f"{'inputs':<22} {'nMSE on the true optimum':>25} {'fields':>7} {'train [s]':>10}")
    for name, inputs, init_D in feature_sets(s):
        cfg = dataclasses.replace(s, inputs=tuple(inputs), init_D=tuple(init_D))
        lw = make_composite(phase, settings=cfg).residual
        lw.norm_out = np.maximum(Y.std(axis=0), 1e-6)
        Z = np.ascontiguousarray(zfull[:, list(inputs)])
        rng = np.random.default_rng(seed)
        t = time.perf_counter()
        for _ in range(passes):
            order = rng.permutation(Z.shape[0])
            lw.update(Z[order], Y[order])
        err = nmse(opt.y, lw.predict(np.ascontiguousarray(zo[:, list(inputs)]), s.cutoff))
        print(f"{name:<22} {err:>25.2e} {int(lw.num_rfs[0]):>7} {time.perf_counter() - t:>10.1f}")


def main() -> None:
    """Parse the options and study each phase."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--phases", type=int, nargs="+", default=[0, 2], help="phases to study")
    ap.add_argument("--passes", type=int, default=20, help="training passes over the data")
    ap.add_argument("--mass-change", type=float, default=-0.15, help="Δm of the plant [kg]")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    for p in args.phases:
        if p not in (0, 1, 2):
            ap.error(f"--phases must be among 0, 1, 2, got {p}")
    if args.passes < 1:
        ap.error(f"--passes must be >= 1, got {args.passes}")
    for p in args.phases:
        study(p, args.passes, args.mass_change, args.seed)


if __name__ == "__main__":
    main()
