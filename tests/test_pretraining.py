"""``experiments.pretraining``: argument checks, step counting and the table's medians, one quick run."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from experiments import pretraining as pt

ROOT = Path(__file__).resolve().parents[1]


# --- arguments: exit code 2, one line, before any work -------------------------------------------


@pytest.mark.parametrize(
    "extra",
    [
        ["--settings", "paper", "bogus"],
        ["--phases", "3"],
        ["--phases", "1", "1"],
        ["--seeds", "-1"],
        ["--workers", "0"],
        ["--workers", "two"],
        ["--workers", "1000"],  # above the local bound, max(CPUs, 8), as every command
        ["--time-budget", "0"],
        ["--unknown-flag"],
    ],
)
def test_bad_arguments_exit_2_before_any_work(tmp_path, capsys, monkeypatch, extra):
    def no_work(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr("agents.jobs.run_jobs", no_work)
    monkeypatch.setattr(pt, "run_job", no_work)
    out = tmp_path / "out"
    assert pt.main(["--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"{pt.PROG}: error: ") and err.count("\n") == 1, err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_an_existing_out_is_refused_and_left_alone(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    assert pt.main(["--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert list(tmp_path.iterdir()) == [out] and list(out.iterdir()) == []


def test_unknown_setting_from_the_shell_is_one_line_and_exit_2(tmp_path):
    out = tmp_path / "out"
    p = subprocess.run(
        [sys.executable, "-m", "experiments.pretraining", "--out", str(out), "--settings", "lean"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert p.returncode == 2
    assert p.stderr.strip().count("\n") == 0 and "unknown setting" in p.stderr
    assert not out.exists()


# --- counting and aggregation, on hand-built records ----------------------------------------------


def _ep(kind, steps, miss):
    return {"kind": kind, "env_steps": steps, "final_distance_m": miss}


def test_steps_count_pre_training_and_stop_at_the_first_ilqgld_episode_within_each_threshold():
    eps = [
        _ep(
            "pre-training", 220, 0.01
        ),  # within ε_T, but aimed at an artificial target: not counted
        _ep("pre-training", 220, 0.08),
        _ep("ilqg-ld", 220, 0.05),  # 660
        _ep("ilqg-ld", 200, 0.03),  # 860: first ≤ ε_T (episode 2; an episode that ended early)
        _ep("ilqg-ld", 220, 0.0015),  # 1080: first ≤ 2 mm (episode 3)
        _ep("ilqg-ld", 220, 0.0030),  # 1300
    ]
    s = pt.summarise_episodes(eps, eps_T=0.04, goal=0.002)
    assert s["pretrain_steps"] == 440 and s["pretrain_episodes"] == 2
    assert (s["steps_to_eps_T"], s["episodes_to_eps_T"]) == (860, 2)
    assert (s["steps_to_goal"], s["episodes_to_goal"]) == (1080, 3)
    assert s["env_steps"] == 1300 and s["ilqgld_episodes"] == 4
    assert (s["first_miss_m"], s["best_miss_m"], s["last_miss_m"]) == (0.05, 0.0015, 0.0030)


def test_no_pre_training_and_never_reaching_the_goal():
    s = pt.summarise_episodes([_ep("ilqg-ld", 220, 0.057), _ep("ilqg-ld", 220, 0.011)])
    assert s["pretrain_steps"] == 0 and s["steps_to_eps_T"] == 440 and s["episodes_to_eps_T"] == 2
    assert s["steps_to_goal"] is None and s["episodes_to_goal"] is None


def test_censored_median():
    assert pt.censored_median([3000, None, 1000], 5000) == (3000.0, 5000.0)  # 1000, 3000, >5000
    assert pt.censored_median([None, 1000, None], 5000) == (None, 5000.0)  # 1000, >5000, >5000
    assert pt.censored_median([1000, 2000], 5000) == (1500.0, 5000.0)
    assert pt.censored_median([1000, None], 5000) == (None, 3000.0)  # > (1000 + 5000) / 2
    assert pt.censored_median([None, None], 5000) == (None, 5000.0)


def _rec(setting, phase, seed, to_eps, to_goal, miss, nmse, budget=13000, pre=1000):
    return {
        "status": "ok", "setting": setting, "phase": phase, "seed": seed,
        "budget_steps": budget, "pretrain_steps": pre, "steps_to_eps_T": to_eps,
        "steps_to_goal": to_goal, "best_miss_m": miss, "final_nmse": nmse,
        "ilqgld_episodes": 4, "env_steps": pre + 880, "wall_time_s": 10.0 * (seed + 1),
    }  # fmt: skip


def test_aggregate_medians_counts_and_over_budget():
    records = [
        _rec("paper", 1, 0, 12320, 12320, 0.0002, 4e-6),
        _rec("paper", 1, 1, 12320, 12540, 0.0004, 6e-6),
        _rec("paper", 1, 2, 12540, None, 0.0030, float("nan")),  # nMSE missing
        _rec("none", 1, 0, 440, None, 0.011, 1e-3, budget=1760, pre=0),
        _rec("none", 1, 1, None, None, 0.050, 2e-3, budget=1760, pre=0),
        _rec("none", 1, 2, 660, 1100, 0.0019, 3e-3, budget=1760, pre=0),
        {"status": "skipped", "setting": "none", "phase": 2, "seed": 0},
        {"status": "failed", "setting": "two", "phase": 1, "seed": 0, "error": "boom"},
    ]
    rows = {(r["setting"], r["phase"]): r for r in pt.aggregate(records)}
    assert set(rows) == {("paper", 1), ("none", 1)}
    p, n = rows[("paper", 1)], rows[("none", 1)]
    # paper: ε_T 12320, 12320, 12540 → 12320; 2 mm 12320, 12540, >13000 → 12540
    assert (p["steps_to_eps_T"], p["reached_eps_T"], p["n"]) == (12320, 3, 3)
    assert (p["steps_to_goal"], p["reached_goal"]) == (12540, 2)
    assert p["best_miss_m"] == 0.0004 and p["best_miss_m_n"] == 3
    assert p["final_nmse"] == pytest.approx(5e-6) and p["final_nmse_n"] == 2  # mean of 4e-6, 6e-6
    assert p["wall_time_s"] == 20.0 and p["pretrain_steps"] == 1000
    # none: ε_T 440, 660, >1760 → 660; 2 mm >1760, >1760, 1100 → > 1760 (1 of 3)
    assert (n["steps_to_eps_T"], n["reached_eps_T"]) == (660, 2)
    assert (n["steps_to_goal"], n["steps_to_goal_bound"], n["reached_goal"]) == (None, 1760, 1)
    assert n["best_miss_m"] == 0.011
    cells = pt._steps_cell(n, "goal"), pt._steps_cell(p, "goal")
    assert cells == ("> 1,760 (1/3)", "12,540 (2/3)")


# --- one quick run, end to end ---------------------------------------------------------------------


def test_quick_run_end_to_end(tmp_path):
    out = tmp_path / "pt"
    argv = ["--out", str(out), "--settings", "one-clean", "--phases", "1", "--seeds", "0"]
    assert pt.main([*argv, "--quick", "--no-progress"]) == 0
    assert sorted(p.name for p in out.iterdir()) == [
        "pretraining.png", "report.md", "results.json", "runs"
    ]  # fmt: skip
    assert not list(tmp_path.glob("pt.tmp-*"))
    res = json.loads((out / "results.json").read_text())
    (r,) = res["runs"]
    assert r["status"] == "ok" and (r["setting"], r["phase"], r["seed"]) == ("one-clean", 1, 0)
    assert r["settings"]["n_pretrain"] == 1 and r["settings"]["n_noisy"] == 0
    n = r["n_steps_per_episode"]
    assert r["pretrain_steps"] == n and r["pretrain_episodes"] == 1  # one clean run
    assert r["env_steps"] == sum(e["env_steps"] for e in r["episodes"]) <= r["budget_steps"]
    assert r["budget_steps"] == n * (1 + r["settings"]["max_episodes"])
    again = pt.summarise_episodes(r["episodes"], r["eps_T_m"], r["goal_m"])
    assert again["steps_to_eps_T"] == r["steps_to_eps_T"]
    assert r["final_nmse"] is not None and math.isfinite(r["final_nmse"])
    assert res["versions"]["numpy"] and res["summary"][0]["n"] == 1
    report = (out / "report.md").read_text()
    assert "| one-clean |" in report and "1 first brachiation" in report


def test_the_lean_recipe_reaches_the_goal_without_pretraining(tmp_path):
    """``brachiation learn --recipe lean``: no pre-training, the 2-mm goal on the first
    brachiation. Reference: the ablation (``python -m experiments.pretraining``, setting
    ``none``, seeds 0-2): 4 iLQG-LD episodes, 880 true-plant steps, 0.21 mm."""
    from experiments import learn
    from experiments.cli import main as cli_main
    from experiments.records import read_json

    parser = __import__("argparse").ArgumentParser()
    learn.add_arguments(parser)
    parser.add_argument("--seed", type=int, default=0)
    cfg = learn.from_args(parser.parse_args(["--recipe", "lean"]))
    assert cfg.settings.loop.n_pretrain == 0
    out = tmp_path / "lean"
    assert (
        cli_main(["learn", "--recipe", "lean", "--seed", "0", "--no-evaluate", "--out", str(out)])
        == 0
    )
    res = read_json(out / "results.json")
    assert res["config"]["settings"]["loop"]["n_pretrain"] == 0
    assert not [e for e in res["episodes"] if e["kind"] == "pre-training"]
    assert sum(e["env_steps"] for e in res["episodes"]) <= 1100  # 880 in the ablation
    assert res["final_distance_m"] <= 0.002


# --- mutation pass: bounds and records no test pinned yet ------------------------------------------


def test_quick_budget_caps_pre_training_at_one_target_and_two_noisy_runs():
    """make_settings(quick=True): at most 1 target x (the clean run + 2 noisy runs), the
    setting's zero counts and clean run kept (its docstring); without quick, SETTINGS' counts."""
    quick = pt.make_settings("paper", quick=True).loop
    assert (quick.n_pretrain, quick.n_noisy, quick.include_clean) == (1, 2, True)
    none = pt.make_settings("none", quick=True).loop
    assert (none.n_pretrain, none.n_noisy) == (0, 0)
    full = pt.make_settings("paper").loop
    assert (full.n_pretrain, full.n_noisy, full.include_clean) == (5, 10, True)


def test_a_miss_exactly_at_the_threshold_counts_as_reached():
    """Reached at a miss "≤ the threshold" (summarise_episodes): 0.04 m and 2 mm count."""
    eps = [_ep("ilqg-ld", 220, 0.05), _ep("ilqg-ld", 220, 0.04), _ep("ilqg-ld", 220, 0.002)]
    s = pt.summarise_episodes(eps, eps_T=0.04, goal=0.002)
    assert (s["steps_to_eps_T"], s["episodes_to_eps_T"]) == (440, 2)
    assert (s["steps_to_goal"], s["episodes_to_goal"]) == (660, 3)


def test_seeds_below_2_32_minus_the_phases_and_a_finite_time_budget(tmp_path):
    """--seeds: the loop seeds (seed + phase, up to + 2) stay below 2**32, so seeds lie in
    [0, 2**32 - 3); --time-budget: a finite number of minutes > 0."""
    out = str(tmp_path / "out")
    assert pt.parse(["--out", out, "--seeds", "0", str(2**32 - 4)]).seeds == [0, 2**32 - 4]
    with pytest.raises(pt.UsageError, match=r"--seeds must be ints in \[0, 2\*\*32 - 3\)"):
        pt.parse(["--out", out, "--seeds", str(2**32 - 3)])
    assert pt.parse(["--out", out, "--time-budget", "0.5"]).time_budget == 0.5
    for bad in ("inf", "nan"):
        with pytest.raises(pt.UsageError, match="--time-budget must be a number of minutes > 0"):
            pt.parse(["--out", out, "--time-budget", bad])
    assert list(tmp_path.iterdir()) == []


def test_a_failed_job_is_recorded_and_the_exit_code_is_1(tmp_path, monkeypatch):
    """Jobs that raise: each record says ``failed`` with its error, results.json records the
    config as given (settings, phases, seeds) and main returns 1 (its docstring)."""

    def boom(job):
        raise RuntimeError(f"boom {job.setting} {job.phase} {job.seed}")

    monkeypatch.setattr(pt, "run_job", boom)
    out = tmp_path / "pt"
    argv = ["--out", str(out), "--settings", "none", "--phases", "2", "--seeds", "5", "7"]
    assert pt.main([*argv, "--no-progress"]) == 1
    res = json.loads((out / "results.json").read_text())
    cfg = res["config"]
    assert (cfg["settings"], cfg["phases"], cfg["seeds"]) == (["none"], [2], [5, 7])
    assert (res["jobs"], res["jobs_ok"]) == (2, 0)
    assert [(r["seed"], r["status"]) for r in res["runs"]] == [(5, "failed"), (7, "failed")]
    assert "boom none 2 5" in res["runs"][0]["error"]
    assert "## Not run or failed" in (out / "report.md").read_text()


def test_a_job_after_the_time_budget_is_skipped_without_work(monkeypatch):
    """run_job past its deadline returns the skipped record and starts nothing."""
    import time

    def no_work(*a, **k):
        raise AssertionError("work started")

    monkeypatch.setattr(pt, "make_settings", no_work)
    rec = pt.run_job(pt.Job("none", 1, 0, quick=True, deadline=time.time() - 1.0))
    assert rec == {
        "setting": "none", "phase": 1, "seed": 0, "quick": True,
        "status": "skipped", "reason": "time budget used up before the job",
    }  # fmt: skip


def test_the_figure_of_a_study_without_a_finished_job_draws_without_warnings(tmp_path):
    """Every job failed or was skipped: the panel says so instead of an empty legend
    (matplotlib warned "No artists with labels found to put in legend")."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        pt.plot([{"status": "failed", "phase": 1, "setting": "paper"}], tmp_path / "f.png")
    assert (tmp_path / "f.png").stat().st_size > 0
