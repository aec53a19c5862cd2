"""``python -m experiments.departures``: the departure knot, the window errors (hand-computed
cases), the rows from episode records, the files, and mistakes caught before any work."""

from __future__ import annotations

import json
from types import SimpleNamespace

import numpy as np
import pytest

from experiments import departures


def test_departure_is_the_first_knot_an_angle_leaves_the_plan():
    plan = np.zeros((6, 4))
    x = np.zeros((6, 4))
    x[2, 2] = 5.0  # a velocity: not compared
    x[3, 1], x[4, 0] = 0.15, 0.2
    assert departures.departure(x, plan, 0.1) == 3
    assert departures.departure(x, plan, 0.2) is None  # strictly more than the threshold
    assert departures.departure(x[:3], plan, 0.1) is None  # the common length only


def test_window_errors_by_hand():
    y = np.array([[0.0, 1.0], [2.0, 1.0], [0.0, 3.0], [2.0, 3.0]])  # std 1 per row
    y_hat = y + np.array([[1.0, 0.0], [1.0, 2.0], [0.0, 0.0], [3.0, 1.0]])
    assert departures.window_errors(y, y_hat, 3, 2) == ([0.5, 1.0], [1.0, 0.0])
    assert departures.window_errors(y, y_hat, None, 10) == ([1.25, 0.75], None)
    assert departures.window_errors(y, y_hat, 0, 2) == (None, None)


def _episode(index, kind, gap_at, one_step=True):
    plan = np.zeros((5, 2))
    x = np.zeros((5, 2))
    if gap_at is not None:
        x[gap_at:, 0] = 0.5
    y = np.array([[0.0], [2.0], [0.0], [2.0]])
    return SimpleNamespace(
        index=index, kind=kind, planned_distance_m=0.001, final_distance_m=0.05, J=20.0,
        trajectory=x, plan_trajectory=plan, one_step=(y, y + 1.0) if one_step else None,
    )  # fmt: skip


def test_episode_rows_skip_pretraining_and_read_the_records():
    pre = SimpleNamespace(index=0, kind="pre-training", trajectory=None, plan_trajectory=None)
    rows = departures.episode_rows(
        [pre, _episode(1, "ilqg-ld", 2), _episode(2, "fallback", None, one_step=False)], 0.1, 1
    )
    assert [r["episode"] for r in rows] == [1, 2]
    assert rows[0]["departs_at"] == 2 and rows[0]["knots"] == 4
    assert rows[0]["one_step_error_window"] == [1.0]  # |ŷ − y| = 1 = one std
    assert rows[0]["gap"] == [0.0, 0.0, 0.5, 0.5, 0.5]
    assert rows[1]["departs_at"] is None and rows[1]["one_step_error_window"] is None


def test_files_and_table(tmp_path, monkeypatch, capsys):
    fake = {
        "task": "swing-up", "recipe": "paper", "seed": 1, "threshold_rad": 0.1,
        "window_knots": 50,
        "episodes": [
            {"episode": 60, "kind": "ilqg-ld", "planned_distance_m": 2.4e-4,
             "final_distance_m": 0.37888, "J_planned": 20.36, "departs_at": 120, "knots": 400,
             "one_step_error_window": [0.447, 0.506, 1.382, 0.087],
             "one_step_error_earlier": [0.163, 0.168, 0.176, 0.03], "gap": [0.0, 0.2]},
            {"episode": 63, "kind": "fallback", "planned_distance_m": 3.8e-4,
             "final_distance_m": 0.38289, "J_planned": 15.85, "departs_at": None, "knots": 400,
             "one_step_error_window": None, "one_step_error_earlier": None, "gap": [0.0, 0.0]},
        ],
    }  # fmt: skip
    monkeypatch.setattr(departures, "study", lambda *a: fake)
    out = tmp_path / "d"
    assert departures.main(["--seed", "1", "--out", str(out)]) == 0
    table = (out / "table.md").read_text().splitlines()
    assert table[2] == (
        "| 60 | 0.24 | 378.88 | 20.36 | 120 / 400 | 0.45 / 0.51 / 1.38 / 0.09 | "
        "0.16 / 0.17 / 0.18 / 0.03 |"
    )
    assert table[3] == "| 63 (fallback) | 0.38 | 382.89 | 15.85 | never | — | — |"
    assert json.loads((out / "results.json").read_text())["seed"] == 1
    assert (out / "departures.png").stat().st_size > 0
    assert "seed: 1" in capsys.readouterr().out


@pytest.mark.parametrize(
    "argv, message",
    [
        (["--threshold", "0"], "--threshold must be a finite angle > 0"),
        (["--threshold", "nan"], "--threshold must be a finite angle > 0"),
        (["--window", "0"], "--window must be >= 1"),
        (["--seed", "-1"], "seed must be an int"),
        (["--recipe", "best"], "invalid choice"),
        (["--plant", '{"link1.mass": -1}'], "link1.mass"),
    ],
)
def test_mistakes_exit_2_before_work(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setattr(departures, "study", None)  # would fail if reached
    with pytest.raises(SystemExit) as e:
        departures.main([*argv, "--out", str(tmp_path / "d")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "d").exists()
