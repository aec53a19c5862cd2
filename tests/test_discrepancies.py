"""``python -m experiments.discrepancies``: its grid, its checks, its files (rows stubbed)."""

from __future__ import annotations

import json
import math

import pytest

from experiments import discrepancies


def _fake_row(spec, phase, seed, max_episodes=None, recipe="paper"):
    return {
        "max_episodes": 8 if max_episodes is None else max_episodes, "recipe": recipe,
        "phase": phase, "seed": seed, "plant_spec": spec, "nominal_miss_m": 0.05,
        "oracle_miss_m": 0.0003, "ilqgld_miss_m": 0.0002, "fell_back": False,
        "episodes_to_eps_T": 1, "episodes_to_goal": 2, "env_steps": 12980,
        "nmse_oracle_trajectory": 1e-5, "nmse_servo_rows": 1e-3, "cold_restarts": 0,
        "cold_won": 0,
    }  # fmt: skip


def test_grid_rows_in_job_order_and_files(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(discrepancies, "discrepancy_row", _fake_row)
    out = tmp_path / "d"
    argv = ["--kinds", "mass,command delay", "--magnitudes", "small,large", "--seeds", "0,3"]
    assert discrepancies.main([*argv, "--out", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [(r["kind"], r["magnitude"], r["seed"]) for r in rows] == [
        (k, m, s) for k in ("mass", "command delay") for m in ("small", "large") for s in (0, 3)
    ]
    assert rows[-1]["spec"] == {"delay_steps": 4} and rows[0]["phase"] == 1
    table = (out / "table.md").read_text().splitlines()
    assert len(table) == 2 + 8 and "| mass | small | 0 | 50.00 | 0.30 | 0.20 |" in table[2]
    assert not math.isnan(rows[0]["nominal_miss_m"])
    assert {r["max_episodes"] for r in rows} == {8}  # the recipe's cap unless given


def test_max_episodes_reaches_every_row(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(discrepancies, "discrepancy_row", _fake_row)
    out = tmp_path / "d"
    argv = ["--kinds", "servo load", "--magnitudes", "paper,large", "--max-episodes", "16"]
    assert discrepancies.main([*argv, "--recipe", "servo-loads", "--out", str(out)]) == 0
    rows = json.loads((out / "results.json").read_text())["rows"]
    assert [(r["max_episodes"], r["recipe"]) for r in rows] == [(16, "servo-loads")] * 2


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--kinds", "wind"], "unknown kind(s)/magnitude(s) ['wind']"),
        (["--magnitudes", "huge"], "unknown kind(s)/magnitude(s) ['huge']"),
        (["--workers", "0"], "workers must be"),
        (["--seeds", "a"], "invalid literal"),
        (["--max-episodes", "0"], "--max-episodes must be in [1, 1000], got 0"),
        (["--recipe", "fast"], "invalid choice: 'fast'"),
    ],
)
def test_mistakes_exit_2_before_work(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setattr(discrepancies, "discrepancy_row", None)  # would fail if reached
    with pytest.raises(SystemExit) as e:
        discrepancies.main([*argv, "--out", str(tmp_path / "d")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()


def test_episodes_to_a_threshold_count_from_one_and_include_the_edge():
    """``episodes_to_eps_T`` / ``episodes_to_goal``: the 1-based index of the first iLQG-LD
    episode whose miss is *within* the bound, ``<=`` as the env's grasp test
    (``dist <= grasp_tolerance``, brachiation_env/env.py). Misses 50, 40, 3, 2 mm by hand:
    within ε_T = 0.04 m first at episode 2 (40 mm, the edge), within 2 mm at episode 4 (the
    edge again); never within 1 mm. The table shows them as "ε_T / 2 mm", in that order."""
    errs = [0.05, 0.04, 0.003, 0.002]
    assert discrepancies._first(errs, 0.04) == 2
    assert discrepancies._first(errs, 0.002) == 4
    assert discrepancies._first(errs, 0.001) is None and discrepancies._first([], 0.04) is None
    row = {"kind": "mass", "magnitude": "paper", "spec": {}, **_fake_row({}, 1, 0)}
    row["episodes_to_eps_T"], row["episodes_to_goal"] = 2, None
    line = discrepancies.table([row]).splitlines()[-1]
    assert "| 2 / — | 12980 |" in line
