"""The report of ``brachiation compare``: its markdown tables and its learning-curve figure.

From the rows of :mod:`experiments.compare_rows`: :func:`markdown_table` (one line per method
and task), :func:`efficiency_table` (true-plant steps to each threshold, with the ratio to
iLQG-LD), :func:`budget_table` (the budget check per RL seed), :func:`plot_curves` (final
distance and J against true-plant steps, median and interquartile band over seeds).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np

from .compare_rows import (
    EPS_T,
    GOAL_M,
    STABLE_EVALS,
    THRESHOLDS,
    _seeds,
)
from .curves import FLAT_FACTOR, band, censored_median


def _fmt_ms(ms: tuple[float, float] | None, scale: float = 1.0, digits: int = 1) -> str:
    if ms is None:
        return "—"
    m, s = ms[0] * scale, ms[1] * scale
    return f"{m:.{digits}f} ± {s:.{digits}f}" if s > 0 else f"{m:.{digits}f}"


def _fmt_steps(row: dict[str, Any]) -> tuple[str, str]:
    steps, eps = row["first_success_steps"], row["first_success_episodes"]
    n = len(steps)
    hit = [(s, e) for s, e in zip(steps, eps, strict=True) if s is not None]
    if row["kind"] == "plan":
        return ("0 (no learning)", "1") if hit else ("never (no learning)", "—")
    if not hit:
        return f"none in {max(row['true_plant_steps']):,}", "—"
    if n == 1:
        return f"{hit[0][0]:,}", f"{hit[0][1]:,}"
    med_s, med_e = censored_median(steps), censored_median(eps)
    each = ", ".join("—" if x is None else f"{x:,}" for x in steps)
    budget = max(row["true_plant_steps"])
    s_txt = f"> {budget:,}" if med_s is None else f"{med_s:,.0f}"
    e_txt = "—" if med_e is None else f"{med_e:,.0f}"
    return f"{s_txt} (median of {n} seeds: {each})", e_txt


def _fmt_eval(row: dict[str, Any]) -> str:
    if row["kind"] != "rl":
        return "—"  # the plan and every iLQG-LD episode already run the method's own policy
    steps = row["first_eval_success_steps"]
    if all(x is None for x in steps):
        return "none"
    med = censored_median(steps)
    each = ", ".join("—" if x is None else f"{x:,}" for x in steps)
    head = f"> {max(row['true_plant_steps']):,}" if med is None else f"{med:,.0f}"
    return f"{head} ({each})"


def markdown_table(rows: list[dict[str, Any]], eff: dict[str, Any]) -> str:
    """The README-ready markdown table and the efficiency lines."""
    head = (
        "| method | task | true-plant steps (budget) | success (ε_T = 0.04 m) | final distance [mm] "
        "| J | true-plant steps to first success | episodes to first success "
        "| steps to first successful evaluation | wall time [s] |\n"
        "|---|---|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    order = {"iLQR": 0, "iLQG-LD": 1}
    for r in sorted(
        rows, key=lambda r: (r["task"], order.get(r["method"].split(" ")[0], 2), r["method"])
    ):
        if r["kind"] == "missing":
            lines.append(f"| {r['method']} | {r['task']} |" + " missing |" * 8)
            continue
        n, k = len(r["success"]), sum(r["success"])
        budget = "—" if r["kind"] == "plan" else f"{max(r['true_plant_steps']):,}"
        if r["kind"] == "rl" and any(r.get("nominal_steps") or []):
            budget += f" (+{max(r['nominal_steps']):,} nominal)"
        success = f"{k}/{n} seeds" if r["kind"] == "rl" else ("yes" if k else "no")
        J = _fmt_ms(r["J"], 1.0, 1) if r["J"] is not None else (r.get("J_note") or "—")
        s1, e1 = _fmt_steps(r)
        lines.append(
            f"| {r['method']} | {r['task']} | {budget} | {success} | "
            f"{_fmt_ms(r['final_distance_m'], 1e3, 1)} | {J} | {s1} | {e1} | {_fmt_eval(r)} | "
            f"{_fmt_ms(r['wall_time_s'], 1.0, 0)} |"
        )
    text = head + "\n".join(lines) + "\n"
    notes = [
        f"- {r['method']} ({r['task']}): seed {seed} diverged at {at:,} steps (non-finite "
        "weights; its run ends there, its last evaluation is its final one)"
        for r in rows
        if r["kind"] == "rl"
        for seed, at in zip(r["seeds"], r.get("diverged_at") or [], strict=False)
        if at is not None
    ]
    for task, e in eff.items():
        if e["ilqgld_steps"] is None:
            notes.append(
                f"- {task}: sample-efficiency ratio: missing (no iLQG-LD success recorded)"
            )
        elif e["bound"] == "lower":
            notes.append(
                f"- {task}: sample-efficiency ratio > {math.floor(e['ratio']):,} (no RL method's median seed succeeded within "
                f"{e['rl_best']['no_success_within']:,} true-plant steps; {e['ilqgld_method']}: {e['ilqgld_steps']:,.0f})"
            )
        elif e["ratio"] is not None:
            notes.append(
                f"- {task}: sample-efficiency ratio {e['ratio']:.1f} ({e['rl_best']['method']} "
                f"{e['rl_best']['steps']:,.0f} (median over seeds; {e['rl_best']['seeds']} succeeded) "
                f"÷ {e['ilqgld_method']} {e['ilqgld_steps']:,.0f} true-plant steps to the "
                "first success)"
            )
    return text + ("\n" + "\n".join(notes) + "\n" if notes else "")


def _fmt_eff(e: dict[str, Any], k: str, budget: int) -> str:
    steps = e.get(k)
    head = f"> {budget:,}" if steps is None else f"{steps:,.0f}"
    ratio = e.get(f"ratio_{k}")
    if ratio is None:
        return head
    lower = e.get(f"bound_{k}") == "lower"
    # three significant digits, as integers with separators from 1,000 on (2,270×, not 2.27e+03×);
    # the format follows the rounded value (999.9 is 1,000×)
    rounded = _three_digits(ratio, down=lower)
    text = f"{rounded:,.0f}" if rounded >= 1000 else f"{rounded:.3g}"
    return f"{head} ({'> ' if lower else ''}{text}×)"


def _three_digits(x: float, down: bool = False) -> float:
    """``x`` to three significant digits; with ``down``, never above ``x``.

    A lower bound must stay true when rounded: 303,104 / 440 = 688.87 is "> 688", not "> 689".
    """
    r = float(f"{x:.3g}")
    if down and r > x > 0:
        r = float(f"{r - 10.0 ** (math.floor(math.log10(x)) - 2):.3g}")
    return r


def efficiency_table(eff: dict[str, Any]) -> str:
    """The sample-efficiency table (markdown): steps to first / stable success, both thresholds."""
    head = (
        "| task | method | seeds | budget (true-plant steps) | first within ε_T | stable within ε_T "
        f"| first within {GOAL_M * 1e3:g} mm | stable within {GOAL_M * 1e3:g} mm |\n"
        "|---|---|---|---|---|---|---|---|\n"
    )
    lines = []
    for task, methods in eff.items():
        for method, m in methods.items():
            cells = [
                _fmt_eff(m[name], k, m["budget"])
                for name in THRESHOLDS
                for k in ("first", "stable")
            ]
            lines.append(
                f"| {task} | {method} | {m['seeds']} | {m['budget']:,} | "
                + " | ".join(cells)
                + " |"
            )
    notes = (
        f"\nMedians over seeds of true-plant env steps (pre-training included); a seed that never got "
        f'there counts as +∞ ("> budget" when the median is +∞). In brackets: ÷ the median of the iLQG-LD recipe '
        "with the fewest steps at that threshold. "
        f"Stable: {STABLE_EVALS} evaluations in a row (RL), the learned law staying within to the end "
        "(iLQG-LD).\n"
    )
    return head + "\n".join(lines) + "\n" + notes


def budget_table(rows: list[dict[str, Any]]) -> str:
    """The budget check, one line per RL seed: is its curve flat over the last third?

    The median final gripper distance over the evaluations in each third of the budget
    (:func:`experiments.curves.thirds`) and the verdict of :func:`experiments.curves.trend`:
    flat (the last third within a factor 1.25 of the middle one), still falling (the budget
    was too short to say where it would end), or rising (it got worse). Empty without RL rows.
    """
    rl = [r for r in rows if r["kind"] == "rl"]
    if not rl:
        return ""
    lines = [
        "",
        "Budget check: median final distance [mm] over the evaluations in each third of the "
        f"budget; flat: the last third within ×{FLAT_FACTOR} of the middle one",
        "",
        "| task | method | seed | budget | 1st third | 2nd third | last third | last third is |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in sorted(rl, key=lambda r: (r["task"], r["method"])):
        budget = r["budget"]
        for seed, m, v, at in zip(
            r["seeds"], r["thirds_m"], r["last_third"], r["diverged_at"], strict=True
        ):
            cells = " | ".join("—" if x is None else f"{1e3 * x:.1f}" for x in m)
            verdict = v or "—"
            if at is not None:
                verdict += f" (diverged at {at:,})"
            lines.append(
                f"| {r['task']} | {r['method']} | {seed} | {budget:,} | {cells} | {verdict} |"
            )
    return "\n".join(lines) + "\n"


def _rl_points(curve: list[dict[str, Any]], key: str) -> list[tuple[float, float]]:
    return [
        (max(1.0, float(p["env_steps"])), float(p[key]))
        for p in curve
        if p.get(key) is not None and math.isfinite(float(p[key]))
    ]


def _plot_ilqgld(ax_d: Any, ax_j: Any, learn: list[dict[str, Any]]) -> None:
    """iLQG-LD per recipe: median and IQR over seeds of each episode's miss and J.

    Pre-training rollouts as hollow markers, iLQG-LD episodes filled.
    """
    groups: dict[str, list[dict[str, Any]]] = {}
    for r in learn:
        groups.setdefault(r["method"], []).append(r)
    styles = iter(("k", "tab:purple", "tab:brown", "tab:olive"))
    for method, rs in groups.items():
        color = next(styles, "k")
        curves = [[p for p in r["curves"][0] if p.get("final_distance_m") is not None] for r in rs]
        curves = [c for c in curves if c]
        if curves:
            b = band(
                [
                    [(max(1.0, float(p["env_steps"])), float(p["final_distance_m"])) for p in c]
                    for c in curves
                ]
            )
            ax_d.plot(
                b.steps,
                b.median,
                "-",
                color=color,
                lw=1.2,
                label=f"{method} ({_seeds(len(curves))})",
            )
            ax_d.fill_between(b.steps, b.q25, b.q75, color=color, alpha=0.15)
            pre = {
                max(1.0, float(p["env_steps"]))
                for c in curves
                for p in c
                if p.get("kind") == "pre-training"
            }
            hollow = np.isin(b.steps, sorted(pre))
            ax_d.plot(b.steps[hollow], b.median[hollow], "o", mfc="none", color=color, ms=3)
            ax_d.plot(b.steps[~hollow], b.median[~hollow], "o", color=color, ms=4)
        js = [r["J_curve"] for r in rs if r.get("J_curve")]
        if js:
            b = band([[(max(1.0, float(x)), float(y)) for x, y in c] for c in js])
            ax_j.plot(
                b.steps,
                b.median,
                "o-",
                color=color,
                ms=4,
                lw=1.2,
                label=f"{method} ({_seeds(len(js))})",
            )
            ax_j.fill_between(b.steps, b.q25, b.q75, color=color, alpha=0.15)


def plot_curves(rows: list[dict[str, Any]], path: Path) -> None:
    """Learning curves: final distance and J against true-plant env steps, log-log.

    Median and IQR over seeds per method (RL evaluations, iLQG-LD episodes with its pre-training
    rollouts hollow), the ε_T and 2-mm lines drawn.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in rows if r["kind"] != "missing"}) or ["brachiation1"]
    fig, axes = plt.subplots(2, len(tasks), figsize=(6.5 * len(tasks), 8), squeeze=False)
    for col, task in enumerate(tasks):
        ax_d, ax_j = axes[0][col], axes[1][col]
        for r in rows:
            if r["task"] != task:
                continue
            if r["kind"] == "rl":
                for ax, key in ((ax_d, "final_distance_m"), (ax_j, "J")):
                    curves = [c for c in (_rl_points(c, key) for c in r["curves"]) if c]
                    if not curves:
                        continue
                    b = band(curves)
                    (line,) = ax.plot(
                        b.steps, b.median, label=f"{r['method']} ({_seeds(len(curves))})"
                    )
                    ax.fill_between(b.steps, b.q25, b.q75, color=line.get_color(), alpha=0.2)
            elif r["kind"] == "plan" and r["final_distance_m"] is not None:
                ax_d.axhline(r["final_distance_m"][0], ls=":", color="k", label=r["method"])
        _plot_ilqgld(ax_d, ax_j, [r for r in rows if r["task"] == task and r["kind"] == "learn"])
        ax_d.axhline(EPS_T, ls="--", color="r", label="ε_T = 0.04 m")
        ax_d.axhline(GOAL_M, ls="--", color="g", label=f"goal {GOAL_M * 1e3:g} mm")
        ax_d.set(xscale="log", yscale="log", title=f"{task} (hollow markers: iLQG-LD pre-training)",
                 ylabel="final gripper-to-bar distance [m]")  # fmt: skip
        ax_j.set(
            xscale="log", yscale="log", xlabel="true-plant env steps", ylabel="J (minus the return)"
        )
        for ax in (ax_d, ax_j):
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
