"""Offline: which inputs let LWPR fit a load-dependent servo's residual (docs/plant.md).

One row of :mod:`experiments.discrepancies` (the load-dependent servo, first brachiation by
default) is learned with the shipped recipe; then fresh servo models are fitted offline on the
data the loop collected (``passes`` shuffled passes, the recipe's LWPR settings) with other
inputs and metrics, and each is scored by its nMSE on the servo rows along the oracle's
trajectory (the plant's own optimum; held-out: the loop never ran it) and on its training data:

* the recipe's inputs (q2, qm, q̇m, the kept commands, u) with metric 20, 50 or 100 along
  (q2, qm);
* the same plus the nominal servo loads (τ, r_d F) (:mod:`agents.brachiation.features`), with
  (q2, qm) at 20 or wide (1), and 20, 50 or 100 along the loads.

    python -m experiments.servo_inputs --out runs/servo-inputs [--magnitude large] [--seed 0]

writes ``results.json`` and ``table.md`` (what docs/plant.md, "The servo loads as inputs",
shows).
"""

from __future__ import annotations

import argparse
import sys
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = ["variants", "study", "main"]


def variants() -> list[tuple[str, bool, float, float | None]]:
    """(label, with the loads, metric along (q2, qm), metric along the loads) of the fits."""
    out: list[tuple[str, bool, float, float | None]] = [
        (f"recipe inputs, D {d:g} along (q2, qm)", False, d, None) for d in (20.0, 50.0, 100.0)
    ]
    for dq in (20.0, 1.0):
        for dl in (20.0, 50.0, 100.0):
            out.append((f"+ loads, D {dq:g} along (q2, qm), {dl:g} along the loads", True, dq, dl))
    return out


def study(magnitude: str, phase: int, seed: int, passes: int = 20) -> dict[str, Any]:
    """Learn the row, then fit and score every variant offline (module doc)."""
    import gymnasium as gym

    import brachiation_env  # noqa: F401 (registers the ids)
    from agents.brachiation.features import servo_loads
    from agents.brachiation.learning import ILQGLDAgent, LearningSettings, true_optimum
    from agents.brachiation.recipe import NORM_LOADS, _lwpr, _sub_params
    from agents.learning.composite import nmse
    from brachiation_env.constants import ENV_ID
    from brachiation_env.params import nominal_params
    from brachiation_env.plant import Plant

    from .discrepancies import KINDS, MAGNITUDES

    spec = KINDS["servo load"][MAGNITUDES.index(magnitude)]
    plant, s = Plant.from_spec(spec), LearningSettings()
    env = gym.make(ENV_ID, plant=plant)
    agent = ILQGLDAgent(env, (phase,), s, seed=seed)
    opt = true_optimum(phase, plant, agent.bars, agent.task, s, n_steps=agent.horizon(phase))
    t0 = time.perf_counter()
    agent.learn(evaluate={phase: opt})
    learned = agent.results[phase]
    assert learned.learner is not None
    comp = learned.composite
    servo_in = comp.residual.inputs[1]
    servo = comp.residual.models[1]
    cols = comp.residual.outputs[1]  # the servo rows' columns of the targets
    Z, Y = learned.learner.data()
    Zo, Yo = comp.z(opt.x, opt.u), opt.y
    Y, Yo = Y[:, cols], Yo[:, cols]
    packed = _sub_params(nominal_params(), phase, agent.bars, agent.task).packed
    L, Lo = servo_loads(Z[:, :8], packed), servo_loads(Zo[:, :8], packed)
    norm = np.asarray(servo.norm_in, dtype=float)
    # the recipe's metric (q2, qm1, qm2, dqm1, dqm2, the kept commands, u1, u2): its model's
    init = np.diag(np.asarray(servo.init_D, dtype=float)).copy()
    rows = [
        {
            "label": "in the loop (the recipe)",
            "nmse_oracle": nmse(Yo, servo.predict(Zo[:, servo_in], comp.cutoff)),
            "nmse_train": nmse(Y, servo.predict(Z[:, servo_in], comp.cutoff)),
            "fields": servo.num_rfs.tolist(),
        }
    ]
    for label, loads, dq, dl in variants():
        D = init.copy()
        D[:3] = dq  # along (q2, qm1, qm2)
        zt, ze, nrm = Z[:, servo_in], Zo[:, servo_in], norm
        if loads:
            assert dl is not None
            zt, ze = np.hstack([zt, L]), np.hstack([ze, Lo])
            D, nrm = np.concatenate([D, [dl, dl]]), np.concatenate([norm, NORM_LOADS])
        model = _lwpr(s, D, nrm, int(servo.n_out))
        model.norm_out = np.maximum(Y.std(axis=0), 1e-6)
        rng = np.random.default_rng(seed)
        for _ in range(passes):
            order = rng.permutation(zt.shape[0])
            model.update(zt[order], Y[order])
        rows.append(
            {
                "label": label,
                "nmse_oracle": nmse(Yo, model.predict(ze, comp.cutoff)),
                "nmse_train": nmse(Y, model.predict(zt, comp.cutoff)),
                "fields": model.num_rfs.tolist(),
            }
        )
    errs = [e.final_distance_m for e in learned.result.episodes if e.kind == "ilqg-ld"]
    return {
        "magnitude": magnitude, "phase": phase, "seed": seed, "passes": passes,
        "plant_spec": plant.spec(), "transitions": int(Z.shape[0]),
        "loop_errors_m": errs, "rows": rows, "wall_time_s": time.perf_counter() - t0,
    }  # fmt: skip


def table(result: dict[str, Any]) -> str:
    """The markdown table of the fits."""
    lines = [
        "| servo model | nMSE on the oracle's trajectory | nMSE on its data | fields per output |",
        "|---|---|---|---|",
    ]
    for r in result["rows"]:
        f = r["fields"]
        lines.append(
            f"| {r['label']} | {r['nmse_oracle']:.2e} | {r['nmse_train']:.2e} | "
            f"{f[0] if len(set(f)) == 1 else ' / '.join(map(str, f))} |"
        )
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Run the study for one row and write the folder ``--out``."""
    from .discrepancies import MAGNITUDES, TASK_PHASE
    from .records import check_out, run_folder, write_json

    parser = argparse.ArgumentParser(prog="python -m experiments.servo_inputs")
    parser.add_argument("--task", choices=tuple(TASK_PHASE), default="brachiation-1")
    parser.add_argument("--magnitude", choices=MAGNITUDES, default="large")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--passes", type=int, default=20, help="offline passes over the data")
    parser.add_argument("--out", required=True)
    parser.add_argument("--overwrite", action="store_true")
    args = parser.parse_args(argv)
    try:
        if args.passes < 1:
            raise ValueError(f"--passes must be >= 1, got {args.passes}")
        check_out(args.out, args.overwrite)
    except ValueError as err:
        parser.error(str(err))
    with run_folder(args.out, args.overwrite) as tmp:
        result = study(args.magnitude, TASK_PHASE[args.task], args.seed, args.passes)
        write_json(tmp / "results.json", {"task": args.task, **result})
        (tmp / "table.md").write_text(table(result))
    print(table(result))
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
