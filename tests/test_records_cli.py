"""Run records round-trip bit-identically; the CLI parses, dispatches and writes its outputs."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.cli import build_parser, main
from experiments.records import read_json, read_npz, write_json, write_npz


def test_npz_round_trip_bit_identical(tmp_path, rng):
    arrays = {
        "a": rng.normal(size=(7, 3)),
        "b": np.arange(5),
        "c": np.array([np.nan, np.inf, -0.0]),
    }
    back = read_npz(write_npz(tmp_path / "r.npz", **arrays))
    for k, v in arrays.items():
        assert back[k].dtype == v.dtype and back[k].tobytes() == v.tobytes()
    with pytest.raises(ValueError, match="dtype object"):
        write_npz(tmp_path / "bad.npz", x=np.array([{}, 1], dtype=object))


def test_json_round_trip(tmp_path):
    data = {"x": np.float64(0.1), "v": np.arange(3), "nested": {"t": (1, 2)}, "nan": float("nan")}
    back = read_json(write_json(tmp_path / "r.json", data))
    assert back == {"x": 0.1, "v": [0, 1, 2], "nested": {"t": [1, 2]}, "nan": "nan"}
    assert not list(tmp_path.glob(".*tmp"))  # atomic write leaves no temporary file


@pytest.mark.parametrize("argv", [["--help"], ["demo", "--help"], ["plan", "--help"]])
def test_help(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    assert e.value.code == 0
    assert "usage" in capsys.readouterr().out


def test_unknown_env_id_suggests(capsys):
    with pytest.raises(SystemExit):
        build_parser().parse_args(["demo", "--env", "brachiation_env/VSABrachiatr-v0"])
    assert "did you mean 'brachiation_env/VSABrachiator-v0'" in capsys.readouterr().err


def test_demo_writes_strip(tmp_path, capsys):
    assert (
        main(["demo", "--seconds", "0.2", "--no-gif", "--seed", "3", "--out", str(tmp_path)]) == 0
    )
    assert (tmp_path / "demo_strip.png").stat().st_size > 1000
    assert "seed: 3" in capsys.readouterr().out


def test_plan_writes_records(tmp_path, capsys):
    """A short end-to-end plan (one brachiation from rest, fixed durations; ~5 s)."""
    out = tmp_path / "plan"
    assert (
        main(
            [
                "plan",
                "--task",
                "brachiation",
                "--phase",
                "2",
                "--no-temporal",
                "--seed",
                "1",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    res = json.loads((out / "results.json").read_text())
    assert res["config"]["seed"] == 1 and res["config"]["task"] == "brachiation"
    (phase,) = res["phases"]
    assert phase["phase"] == 2 and phase["bar_interval_m"] == 0.46
    assert phase["planned_final_distance_m"] < 0.04 and phase["grasped"]
    assert res["J_total"] == pytest.approx(phase["cost_J"])
    traj = read_npz(out / "trajectory.npz")
    assert {"t", "x", "u", "phase", "plan_x", "plan_u"} <= set(traj)
    assert traj["x"].shape[1] == 8 and len(traj["t"]) == len(traj["x"]) == len(traj["u"])
    for png in ("phase_plot.png", "stick_figure.png"):
        assert (out / png).stat().st_size > 10_000
