"""``python -m experiments.servo_inputs``: its variants, checks and table (the study stubbed)."""

from __future__ import annotations

import json

import pytest

from experiments import servo_inputs


def test_variants_cover_the_recipe_and_the_loads():
    v = servo_inputs.variants()
    assert [x[1] for x in v].count(False) == 3 and [x[1] for x in v].count(True) == 6
    assert v[0] == ("recipe inputs, D 20 along (q2, qm)", False, 20.0, None)
    assert ("+ loads, D 1 along (q2, qm), 100 along the loads", True, 1.0, 100.0) in v


def test_files_and_table(tmp_path, monkeypatch, capsys):
    fake = {
        "magnitude": "large", "phase": 1, "seed": 0, "passes": 20, "rows": [
            {"label": "in the loop (the recipe)", "nmse_oracle": 0.145, "nmse_train": 0.05,
             "fields": [49, 49]},
            {"label": "+ loads", "nmse_oracle": 7.77e-3, "nmse_train": 3.7e-3, "fields": [59, 60]},
        ],
    }  # fmt: skip
    monkeypatch.setattr(servo_inputs, "study", lambda *a: fake)
    out = tmp_path / "s"
    assert servo_inputs.main(["--out", str(out)]) == 0
    table = (out / "table.md").read_text().splitlines()
    assert table[2] == "| in the loop (the recipe) | 1.45e-01 | 5.00e-02 | 49 |"
    assert table[3] == "| + loads | 7.77e-03 | 3.70e-03 | 59 / 60 |"
    assert json.loads((out / "results.json").read_text())["task"] == "brachiation-1"


@pytest.mark.parametrize(
    "argv, message",
    [(["--passes", "0"], "--passes must be >= 1"), (["--magnitude", "huge"], "invalid choice")],
)
def test_mistakes_exit_2_before_work(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.setattr(servo_inputs, "study", None)  # would fail if reached
    with pytest.raises(SystemExit) as e:
        servo_inputs.main([*argv, "--out", str(tmp_path / "s")])
    assert e.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "s").exists()
