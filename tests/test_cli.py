"""The ``brachiation`` CLI, run in-process through ``main([...])``.

Every user mistake: one stderr line ``brachiation <cmd>: error: ...``, exit code 2, nothing
created, no work started. Runs: all-or-nothing ``--out``, seeds printed and recorded, and
``trajectory.npz`` as :data:`experiments.records.TRAJECTORY_SCHEMA` documents it.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import stat
import types
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from helpers import session_processes

from brachiation_env.constants import DEFAULT_MASS_CHANGE, ENV_ID
from brachiation_env.dynamics import gripper_position
from brachiation_env.hybrid import DEFAULT_BARS, gripper_to_bar, task_phases
from brachiation_env.params import true_params
from brachiation_env.plant import Plant
from experiments import demo, plan
from experiments.cli import COMMANDS, build_parser, main
from experiments.options import SEED_BOUND
from experiments.plan import PlanConfig
from experiments.records import TRAJECTORY_SCHEMA, read_json, read_npz


def run_cli(capsys, *argv: str) -> tuple[int, str, str]:
    """``main(argv)`` → (exit code, stdout, stderr)."""
    code = main(list(argv))
    captured = capsys.readouterr()
    return code, captured.out, captured.err


def _listing(folder: Path) -> list[str]:
    return sorted(str(p.relative_to(folder)) for p in folder.rglob("*"))


# ----------------------------------------------------------------------------- help, parser
@pytest.mark.parametrize("argv", [["--help"], *[[name, "--help"] for name in COMMANDS]])
def test_help(argv, capsys):
    code, out, err = run_cli(capsys, *argv)
    assert code == 0 and err == ""
    assert out.startswith(f"usage: brachiation {argv[0] if len(argv) > 1 else ''}".rstrip())
    if len(argv) > 1:  # the options every command gets from the CLI
        assert "--seed" in out and "--out" in out and "--overwrite" in out


def test_plan_defaults_are_unchanged():
    """Defaults of the first release, now taken from brachiation_env.constants."""
    args = build_parser().parse_args(["plan"])
    assert (args.task, args.plan_model, args.plant) == ("multi", "true", None)
    assert args.mass_change is None  # the plant's own: Table 1's true plant, Δm −0.15
    assert args.phase is None and not args.no_temporal and not args.no_reseat
    assert args.out == "runs/plan" and args.seed is None and not args.overwrite
    cfg = plan.from_args(dict_args(args, seed=0))
    assert (
        cfg == PlanConfig(seed=0, env_kwargs={"reseat": True})
        and cfg.phase is None
        and cfg.phase_indices == [0, 1, 2]
        and cfg.plant == Plant.true()
        and cfg.plant.params == true_params(DEFAULT_MASS_CHANGE)
    )
    brach = PlanConfig(task="brachiation")
    assert brach.phase == 1 and brach.phase_indices == [1]  # the documented default phase
    args = build_parser().parse_args(["demo"])
    assert (args.env, args.seconds, args.no_gif, args.out) == (ENV_ID, 3.0, False, "runs/demo")


def test_learn_options_set_the_recipe():
    """--recipe, --max-episodes, --trust-weight and --cold-restarts change only their knobs."""
    from agents.brachiation.learning import LearningSettings, lean_settings
    from experiments import learn

    argv = ["learn", "--recipe", "lean", "--max-episodes", "3", "--trust-weight", "0"]
    cfg = learn.from_args(dict_args(build_parser().parse_args([*argv, "--cold-restarts"]), seed=0))
    s = cfg.settings
    assert (s.cold_restarts, s.loop.n_pretrain, s.loop.max_episodes) == (True, 0, 3)
    assert s.loop.trust_weight == 0.0
    default = learn.from_args(dict_args(build_parser().parse_args(["learn"]), seed=0)).settings
    assert default == LearningSettings() and not default.cold_restarts
    lean = learn.from_args(dict_args(build_parser().parse_args(argv[:3]), seed=0)).settings
    assert lean == lean_settings()


def dict_args(args, **changes):
    return types.SimpleNamespace(**{**vars(args), **changes})


# ----------------------------------------------------------------------------- user mistakes
SEED_MSG = "argument --seed: must be an integer in [0, 2**32)"
MISTAKES = [
    (["plan", "--out", "x" * 5000], "is too long: each name at most"),
    (["plan", "--out", "d/" * 3000], "is too long: each name at most"),
    (["plan", "--out", "a\x00b"], "--out must not hold a NUL character"),
    (["baseline", "--config", "x" * 5000], "cannot look at 'xxx"),
    (["baseline", "--plant", "x" * 5000], "plant: cannot look at the file"),
    (
        ["learn", "--trust-weight", "1e20"],
        "--trust-weight: trust_weight must be 0 (off) or "
        "within trust_bounds (1.0, 1000.0), got 1e+20",
    ),
    (
        ["learn", "--trust-weight", "0.5"],
        "--trust-weight: trust_weight must be 0 (off) or "
        "within trust_bounds (1.0, 1000.0), got 0.5",
    ),
    (["plan", "--starts", "100000"], "starts must be at most 1000, got 100000"),
    (["plan", "--workers", "100000"], "workers must be at most"),
    (["reproduce", "--workers", "100000"], "workers must be at most"),
    (["baseline", "--workers", "100000"], "workers must be at most"),
    (["plan", "--seed", "-1"], f"{SEED_MSG}, got '-1'"),
    (["plan", "--seed", str(2**32)], f"{SEED_MSG}, got '4294967296'"),
    (["plan", "--seed", "1.5"], f"{SEED_MSG}, got '1.5'"),
    (["plan", "--mass-change", "nan"], "mass_change must be finite, got nan"),
    (["plan", "--mass-change", "inf"], "mass_change must be finite, got inf"),
    (["plan", "--mass-change=-inf"], "mass_change must be finite, got -inf"),  # "=": argparse
    (["plan", "--mass-change", "-2"], "mass_change=-2.0 kg"),
    (["plan", "--task", "brachiation", "--phase", "5"], "phase must be in [1, 2]"),
    (["plan", "--task", "brachiation-2", "--phase", "1"], "is phase 2; --phase 1 contradicts it"),
    (["plan", "--task", "brachiation", "--phase", "0"], "phase must be in [1, 2]"),
    (["plan", "--task", "brachiation", "--phase", "-1"], "phase must be in [1, 2]"),
    (["plan", "--task", "swing-up", "--phase", "1"], "phase is only used by task 'brachiation'"),
    (["plan", "--task", "multi", "--phase", "2"], "phase is only used by task 'brachiation'"),
    (["plan", "--phase", "1"], "phase is only used by task 'brachiation'"),
    (["plan", "--task", "walk"], "argument --task: invalid choice: 'walk'"),
    (
        ["plan", "--plant", "truee"],
        "argument --plant: plant must be 'true', 'nominal', inline JSON or a JSON file; no file 'truee'",
    ),
    (
        ["learn", "--plant", '{"link1.inertia": -1}'],
        "argument --plant: plant spec key 'link1.inertia': must be > 0",
    ),
    (["plan", "--plant", "nominal", "--mass-change", "-0.1"], "either mass_change or a plant spec"),
    (["plan", "--plan-model", "learned"], "argument --plan-model: invalid choice"),
    (["plan", "--sed", "1"], "unrecognized arguments: --sed 1"),
    (["plan", "--out", ""], "--out must be a folder path, got an empty string"),
    (["plan", "--out", "afile"], "--out 'afile' exists and is not a folder"),
    (["plan", "--out", "afile/sub"], "lies below"),
    (["plan", "--out", "full"], "--out 'full' is not empty; pass --overwrite to replace it"),
    (["demo", "--seconds", "nan"], "seconds must be a finite number > 0, got nan"),
    (["demo", "--seconds", "inf"], "seconds must be a finite number > 0, got inf"),
    (["demo", "--seconds", "-1"], "seconds must be a finite number > 0, got -1.0"),
    (["demo", "--seconds", "0"], "seconds must be a finite number > 0, got 0.0"),
    (["demo", "--seconds", "11"], "seconds must be in [0.01, 10] (one control period to"),
    (["demo", "--seconds", "1e-320"], "seconds must be"),
    (["demo", "--seed", "-3"], f"{SEED_MSG}, got '-3'"),
    (
        ["demo", "--env", "brachiation_env/VSABrachiatr-v0"],
        "did you mean 'brachiation_env/VSABrachiator-v0'?",
    ),
    (["demo", "--out", "full"], "is not empty; pass --overwrite"),
    ([], "the following arguments are required: COMMAND"),
    (["learnn"], "argument COMMAND: invalid choice: 'learnn'"),
    (["learn", "--mass-change", "nan"], "mass_change must be a finite number [kg], got nan"),
    (["learn", "--task", "walk"], "argument --task: invalid choice: 'walk'"),
    (["learn", "--max-episodes", "0"], "--max-episodes must be in [1, 1000], got 0"),
    (
        ["learn", "--max-episodes", "100000000"],
        "--max-episodes must be in [1, 1000], got 100000000",
    ),
    (
        ["learn", "--plant", '{"link1.mass": 1e300}'],
        "argument --plant: the plant's dynamics are not finite at the suspended posture",
    ),
    (
        ["plan", "--plant", '{"servo.bandwidth": [1e6, 1e6]}'],
        "argument --plant: dt/substeps = 0.01/2 = 0.005 s per substep is unstable",
    ),
    (["demo", "--plant", "[]"], "an inline plant spec must be a JSON object {...}, got JSON array"),
    (["baseline", "--out", "/"], "--out '/' is the working folder or above it"),
    (["baseline", "--timesteps", str(10**14)], "timesteps must be at most 1e+09 env steps"),
    (["baseline", "--n-eval-episodes", "100000"], "n_eval_episodes must be an int in [1, 1000]"),
    (
        ["baseline", "--hyperparams", "learning_rate=-1"],
        "hyperparameter learning_rate must be a number > 0 (or lin_<number>), got -1",
    ),
    (
        ["baseline", "--hyperparams", "batch_size=0"],
        "hyperparameter batch_size must be an int >= 1",
    ),
    (
        ["baseline", "--algo", "ppo", "--hyperparams", "gamma=1.5"],
        "hyperparameter gamma must be a number in [0, 1], got 1.5",
    ),
    (
        ["baseline", "--hyperparams", "n_timesteps=1e12"],
        "hyperparameter n_timesteps must be a number in [1, 1e+09]",
    ),
]


@pytest.fixture
def workdir(tmp_path, monkeypatch):
    """A working directory with a file ``afile`` and a non-empty folder ``full``; no command
    may start work (their ``run`` fails the test)."""
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("")
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("keep")

    def no_work(config, out):
        raise AssertionError("work started before validation finished")

    for module in COMMANDS.values():
        monkeypatch.setattr(module, "run", no_work)
    return tmp_path


@pytest.mark.parametrize(
    "argv, message", MISTAKES, ids=[" ".join(a)[:80] or "(none)" for a, _ in MISTAKES]
)
def test_user_mistake_is_one_line_exit_2_nothing_created(workdir, capsys, argv, message):
    before = _listing(workdir)
    if "--out" not in argv and argv[:1] in (["plan"], ["demo"]):
        argv = [*argv, "--out", "o1"]
    code, out, err = run_cli(capsys, *argv)
    prog = f"brachiation {argv[0]}" if argv and argv[0] in COMMANDS else "brachiation"
    assert code == 2
    assert out == ""  # no seed line, no progress: nothing started
    assert err.count("\n") == 1 and err.startswith(f"{prog}: error: "), err
    assert message in err, err
    assert _listing(workdir) == before


def test_mass_change_bound_comes_from_true_params():
    """The config accepts Δm exactly when ``true_params`` does, with its message."""
    for dm in np.linspace(-1.5, 1.0, 51):
        try:
            true_params(float(dm))
        except ValueError as ref:
            with pytest.raises(ValueError) as got:
                PlanConfig(mass_change=float(dm))
            assert str(got.value) == str(ref)
        else:
            assert PlanConfig(mass_change=float(dm)).mass_change == dm
    with pytest.raises(ValueError):
        true_params(-1.5)  # both classes occur on the grid
    true_params(1.0)


def test_unwritable_location_is_a_user_mistake(workdir, capsys):
    """sysfs refuses new folders to every user (root included), so this runs everywhere on
    Linux; the check happens when the temporary folder is made, before any work."""
    if not Path("/sys/kernel").is_dir():
        pytest.skip("needs Linux sysfs")
    code, out, err = run_cli(capsys, "plan", "--out", "/sys/brachiation-test-run")
    assert code == 2 and out == ""
    assert err in (  # the lock file is the first thing made there (EACCES or EPERM)
        "brachiation plan: error: cannot write to '/sys': Permission denied\n",
        "brachiation plan: error: cannot write to '/sys': Operation not permitted\n",
    )


# ----------------------------------------------------------------------------- the contract
@dataclass(frozen=True)
class StubConfig:
    n: int
    seed: int

    def __post_init__(self) -> None:
        if self.n < 0:
            raise ValueError(f"n must be >= 0, got {self.n}")


def _stub(calls: list, interrupt: bool = False) -> types.SimpleNamespace:
    def add_arguments(parser):
        parser.add_argument("--n", type=int, default=1)

    def run(config, out):
        calls.append((config, out))
        (out / "n.txt").write_text(str(config.n))
        if interrupt:
            raise KeyboardInterrupt

    return types.SimpleNamespace(
        HELP="a stub command",
        add_arguments=add_arguments,
        from_args=lambda args: StubConfig(args.n, args.seed),
        run=run,
    )


def test_a_sweep_prints_its_own_seeds(tmp_path, capsys, monkeypatch):
    """A command with ``--seeds`` prints those, not a drawn ``--seed`` it never uses."""
    stub = _stub([])
    plain = stub.add_arguments
    stub.add_arguments = lambda p: (plain(p), p.add_argument("--seeds", type=int, nargs="+"))
    monkeypatch.setitem(COMMANDS, "stub", stub)
    out = tmp_path / "r"
    code, stdout, _ = run_cli(capsys, "stub", "--seeds", "0", "2", "--out", str(out))
    assert code == 0 and stdout == f"seeds: 0 2\nwrote {out}: n.txt\n"
    code, stdout, _ = run_cli(capsys, "stub", "--seed", "4", "--out", str(tmp_path / "s"))
    assert code == 0 and stdout.startswith("seed: 4\n")


def test_a_command_plugs_in_with_one_registration(tmp_path, capsys, monkeypatch):
    calls: list = []
    monkeypatch.setitem(COMMANDS, "stub", _stub(calls))
    out = tmp_path / "r"
    assert run_cli(capsys, "--help")[1].count("a stub command") == 1
    code, stdout, _ = run_cli(capsys, "stub", "--n", "3", "--seed", "7", "--out", str(out))
    assert code == 0
    assert stdout == f"seed: 7\nwrote {out}: n.txt\n"
    ((config, tmp),) = calls
    assert config == StubConfig(3, 7)
    assert tmp.parent == tmp_path and tmp.name.startswith("r.tmp-")  # written aside, renamed
    assert (out / "n.txt").read_text() == "3" and _listing(tmp_path) == ["r", "r/n.txt"]

    code, _, err = run_cli(capsys, "stub", "--n", "-1", "--out", str(tmp_path / "s"))
    assert (code, err) == (2, "brachiation stub: error: n must be >= 0, got -1\n")
    code, _, err = run_cli(capsys, "stub", "--out", str(out))
    assert code == 2 and "is not empty; pass --overwrite" in err
    assert len(calls) == 1
    code, _, _ = run_cli(capsys, "stub", "--n", "5", "--out", str(out), "--overwrite")
    assert code == 0 and (out / "n.txt").read_text() == "5"
    assert _listing(tmp_path) == ["r", "r/n.txt"]


def test_seed_is_drawn_printed_and_passed_on(tmp_path, capsys, monkeypatch):
    calls: list = []
    monkeypatch.setitem(COMMANDS, "stub", _stub(calls))
    seeds = []
    for k in range(2):
        code, out, _ = run_cli(capsys, "stub", "--out", str(tmp_path / f"r{k}"))
        assert code == 0
        seed = calls[-1][0].seed
        assert out.startswith(f"seed: {seed}\n") and 0 <= seed < SEED_BOUND
        seeds.append(seed)
    assert seeds[0] != seeds[1]  # drawn from OS entropy (equal with probability 2**-32)


def test_interrupted_run_exits_130_and_keeps_the_old_folder(tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(COMMANDS, "stub", _stub([], interrupt=True))
    out = tmp_path / "r"
    out.mkdir()
    (out / "old.txt").write_text("old")
    code, _, err = run_cli(capsys, "stub", "--out", str(out), "--overwrite")
    assert code == 130
    assert err == f"brachiation stub: interrupted; {str(out)!r} left as it was\n"
    assert _listing(tmp_path) == ["r", "r/old.txt"]


# ----------------------------------------------------------------------------- demo
def test_demo_writes_strip_and_records_its_seed(tmp_path, capsys):
    out = tmp_path / "demo"
    code, stdout, _ = run_cli(
        capsys, "demo", "--seconds", "0.2", "--no-gif", "--seed", "3", "--out", str(out)
    )
    assert code == 0
    assert stdout.splitlines() == ["seed: 3", f"wrote {out}: demo_strip.png, results.json"]
    assert (out / "demo_strip.png").stat().st_size > 1000
    res = read_json(out / "results.json")
    assert res["config"]["seed"] == 3 and res["config"]["env"] == ENV_ID
    assert res["steps"] == 20  # 0.2 s at the registered dt 0.01 s


def test_demo_interrupted_mid_way_leaves_old_run(tmp_path, capsys, monkeypatch):
    """Ctrl-C after the strip was written (while writing results.json)."""
    out = tmp_path / "demo"
    out.mkdir()
    (out / "old.txt").write_text("old")

    def interrupt(path, data):
        assert (path.parent / "demo_strip.png").exists()  # really mid-way
        raise KeyboardInterrupt

    monkeypatch.setattr(demo, "write_json", interrupt)
    argv = ["demo", "--seconds", "0.1", "--no-gif", "--seed", "0", "--out", str(out)]
    code, _, err = run_cli(capsys, *argv, "--overwrite")
    assert code == 130 and err.endswith("left as it was\n")
    assert _listing(tmp_path) == ["demo", "demo/old.txt"]


# ----------------------------------------------------------------------------- plan runs
@contextlib.contextmanager
def _umask(mask: int):
    old = os.umask(mask)
    try:
        yield
    finally:
        os.umask(old)


def _plan_run(tmp_path_factory, name: str, argv: list[str]) -> tuple[Path, str]:
    out = tmp_path_factory.mktemp(name) / "run"
    stdout = io.StringIO()
    with _umask(0o022), contextlib.redirect_stdout(stdout):
        code = main(["plan", *argv, "--out", str(out)])
    assert code == 0
    return out, stdout.getvalue()


@pytest.fixture(scope="module")
def brachiation_run(tmp_path_factory):
    """One brachiation from rest (phase 1, fixed durations); its grasp switches the env's phase."""
    return _plan_run(
        tmp_path_factory,
        "brachiation",
        ["--task", "brachiation", "--phase", "1", "--no-temporal", "--seed", "1"],
    )


@pytest.fixture(scope="module")
def multi_run(tmp_path_factory):
    """The multi-phase movement with fixed durations (three phases, two transitions)."""
    return _plan_run(tmp_path_factory, "multi", ["--task", "multi", "--no-temporal", "--seed", "2"])


def _strict_json(path: Path) -> dict:
    def reject(name):
        raise AssertionError(f"{path.name} holds {name}")

    return json.loads(path.read_text(), parse_constant=reject)


def check_plan_run(out: Path, stdout: str, phases: list[int], seed: int) -> None:
    """What every plan run must hold (see TRAJECTORY_SCHEMA)."""
    files = ["phase_plot.png", "results.json", "stick_figure.png", "trajectory.npz"]
    assert sorted(p.name for p in out.parent.iterdir()) == ["run"]  # no temporary folder left
    assert sorted(p.name for p in out.iterdir()) == files
    assert stdout.startswith(f"seed: {seed}\n") and stdout.endswith(
        f"wrote {out}: {', '.join(files)}\n"
    )
    assert stat.S_IMODE(out.stat().st_mode) == 0o755  # umask 022
    for f in files:
        assert stat.S_IMODE((out / f).stat().st_mode) == 0o644, f
    res = _strict_json(out / "results.json")
    assert res["config"]["seed"] == seed
    assert [p["phase"] for p in res["phases"]] == phases

    tr = read_npz(out / "trajectory.npz")
    assert set(tr) == set(TRAJECTORY_SCHEMA)
    t, x, u, phase, reward = tr["t"], tr["x"], tr["u"], tr["phase"], tr["reward"]
    n = len(t)
    assert x.shape == (n, 8) and u.shape == (n, 2) and phase.shape == reward.shape == (n,)
    specs = task_phases(DEFAULT_BARS)
    params = true_params(DEFAULT_MASS_CHANGE)
    robot = {j: params.subsystem(specs[j].subsystem).robot for j in phases}

    # the grasp instants: one per phase, labelled with the grasping phase, the distance as
    # recorded, no step starting there; after a switch the new phase starts at the same time
    g = tr["grasp_sample"]
    assert list(phase[g]) == phases and tr["grasp_success"].all()
    for k, (i, j) in enumerate(zip(g, phases, strict=True)):
        d = gripper_to_bar(x[i], specs[j].interval, robot[j])
        assert d == pytest.approx(tr["grasp_distance"][k], rel=1e-12)
        assert d == pytest.approx(res["phases"][k]["executed_final_distance_m"], rel=1e-12)
        assert np.isnan(u[i]).all() and np.isnan(reward[i])
        if k + 1 < len(phases):
            assert t[i + 1] == t[i] and phase[i + 1] == j + 1
    assert g[-1] == n - 1
    starts = ~np.isnan(u).any(axis=1)
    assert set(np.flatnonzero(~starts)) == set(g)  # no step starts exactly there
    assert np.array_equal(np.isnan(reward), ~starts)
    assert -reward[starts].sum() == pytest.approx(res["J_executed_on_env"], rel=1e-12)
    assert np.all(np.diff(t) >= 0)

    # within each label the free gripper moves continuously in that bar's frame: steps of
    # 0.01 s at gripper speeds below ~6 m/s move it less than 0.1 m, while a grasp sample
    # labelled with the new phase would jump by about twice the bar interval (0.8 m).
    for j in phases:
        idx = np.flatnonzero(phase == j)
        assert np.array_equal(idx, np.arange(idx[0], idx[-1] + 1))  # one block per phase
        r = gripper_position(x[idx, :2], robot[j])
        assert np.abs(np.diff(r, axis=0)).max() < 0.1, j
        if j != phases[0]:  # the post-transition state: the old gripper holds the old bar
            prev = specs[j - 1].interval
            np.testing.assert_allclose(r[0], [-prev, 0.0], atol=2e-3)
    for i, j in zip(g[:-1], phases[:-1], strict=True):  # why the labels matter
        wrong = gripper_position(x[i, :2], robot[j + 1]) - gripper_position(
            x[i + 1, :2], robot[j + 1]
        )
        assert np.hypot(*wrong) > 0.5

    # the plan, same convention: every knot of every phase, the pre-grasp knot included
    pt, px, pu, pp = tr["plan_t"], tr["plan_x"], tr["plan_u"], tr["plan_phase"]
    assert list(np.unique(pp)) == phases and len(tr["plan_dt"]) == len(phases)
    for k, j in enumerate(phases):
        idx = np.flatnonzero(pp == j)
        last = idx[-1]
        assert np.isnan(pu[last]).all() and not np.isnan(pu[idx[:-1]]).any()
        d = gripper_to_bar(px[last], specs[j].interval, robot[j])
        assert d == pytest.approx(res["phases"][k]["planned_final_distance_m"], rel=1e-9)
        if k + 1 < len(phases):
            assert pt[last + 1] == pytest.approx(pt[last], abs=1e-12) and pp[last + 1] == j + 1
        r = gripper_position(px[idx, :2], robot[j])
        assert np.abs(np.diff(r, axis=0)).max() < 0.1


def test_brachiation_run_records(brachiation_run):
    out, stdout = brachiation_run
    check_plan_run(out, stdout, phases=[1], seed=1)
    res = read_json(out / "results.json")
    assert res["config"]["phase"] == 1 and res["phases"][0]["grasped"]
    assert res["phases"][0]["planned_final_distance_m"] < 0.04  # the bar's grasp tolerance


@pytest.mark.slow
def test_multi_run_records(multi_run):
    out, stdout = multi_run
    check_plan_run(out, stdout, phases=[0, 1, 2], seed=2)
    assert read_json(out / "results.json")["config"]["phase"] is None  # not a brachiation task


def test_rerun_without_overwrite_keeps_the_run(brachiation_run, capsys):
    out, _ = brachiation_run
    before = (out / "results.json").read_bytes()
    code, _, err = run_cli(capsys, "plan", "--task", "brachiation", "--out", str(out))
    assert code == 2 and "is not empty; pass --overwrite" in err
    assert (out / "results.json").read_bytes() == before


def test_one_task_spelling_and_the_deprecated_one(capsys):
    """``--task brachiation-N`` everywhere; ``--task brachiation --phase N`` still works with a
    deprecation message on stderr (after the options were checked)."""
    new = plan.from_args(
        dict_args(build_parser().parse_args(["plan", "--task", "brachiation-2"]), seed=0)
    )
    assert (new.task, new.phase) == ("brachiation", 2)
    assert "deprecated" not in capsys.readouterr().err
    args = build_parser().parse_args(["plan", "--task", "brachiation", "--phase", "2"])
    old = plan.from_args(dict_args(args, seed=0))
    assert old == new
    assert (
        "--task brachiation [--phase N] is deprecated; use --task brachiation-N"
        in capsys.readouterr().err
    )


# --- inputs are never outputs (compare) -------------------------------------------------------


def _fake_run(folder, record):
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "results.json").write_text(json.dumps(record))
    return str(folder)


@pytest.mark.parametrize(
    "case, match",
    [
        ("out is an input", "is the --runs input"),
        ("out inside an input", "lies inside the --runs input"),
        ("out contains an input", "contains the --runs input"),
        ("same folder twice", "give each folder once"),
        ("folder and its child", "would count twice"),
        ("plan folder as --runs", "holds no `brachiation baseline` record"),
        ("baseline folder as --learn", "holds no `brachiation learn` record"),
        ("empty folder", "no results.json"),
        ("malformed results.json", "not valid JSON"),
    ],
)
def test_compare_refuses_bad_inputs_before_work(tmp_path, capsys, case, match):
    runs = _fake_run(tmp_path / "rl", {"kind": "baseline"})
    plan = _fake_run(tmp_path / "plan", {"phases": [], "config": {"plan_model": "nominal"}})
    out = str(tmp_path / "cmp")
    argv = {
        "out is an input": ["--runs", runs, "--out", runs, "--overwrite"],
        "out inside an input": ["--runs", runs, "--out", f"{runs}/sub"],
        "out contains an input": ["--runs", runs, "--out", str(tmp_path)],
        "same folder twice": ["--runs", runs, runs, "--out", out],
        "folder and its child": ["--runs", str(tmp_path), runs, "--out", out],
        "plan folder as --runs": ["--runs", plan, "--out", out],
        "baseline folder as --learn": ["--learn", runs, "--out", out],
        "empty folder": ["--runs", str(Path(runs).parent / "empty"), "--out", out],
        "malformed results.json": ["--runs", runs, "--out", out],
    }[case]
    if case == "empty folder":
        (tmp_path / "empty").mkdir()
    if case == "malformed results.json":
        (tmp_path / "rl" / "results.json").write_text("{")
    before = sorted(p.name for p in tmp_path.rglob("*"))
    assert main(["compare", *argv]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in tmp_path.rglob("*")) == before  # nothing written or lost


# --- reproduce resumes only what matches ------------------------------------------------------


def _partial(tmp_path, identity):
    part = tmp_path / "rep.partial"
    (part / "brachiation-1").mkdir(parents=True)
    (part / "brachiation-1" / "results.json").write_text("{}")
    if identity is not None:
        (part / "reproduce.json").write_text(json.dumps(identity))
    return part


@pytest.mark.parametrize("identity", [None, {"seed": 1, "quick": True}, "quick-vs-full"])
def test_reproduce_refuses_another_runs_partial(tmp_path, capsys, identity):
    from experiments.reproduce import ReproduceConfig

    if identity == "quick-vs-full":
        identity = ReproduceConfig(quick=False, seed=0).identity()
    _partial(tmp_path, identity)
    argv = ["reproduce", "--quick", "--seed", "0", "--out", str(tmp_path / "rep")]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "holds experiments of another run" in err and "--overwrite" in err
    assert (tmp_path / "rep.partial" / "brachiation-1" / "results.json").exists()  # kept


def test_reproduce_partial_checks(tmp_path, capsys):
    from experiments.reproduce import ReproduceConfig, _finished

    part = _partial(tmp_path, ReproduceConfig(quick=True, seed=0).identity())
    ReproduceConfig(quick=True, seed=0, partial=part).check_partial()  # the same run: resumed
    ReproduceConfig(quick=True, seed=5, partial=part, fresh=True).check_partial()  # --overwrite
    (part / "brachiation-1" / "results.json").write_text('{"trunc')
    assert not _finished(part / "brachiation-1")  # a corrupt result is redone
    shutil_file = tmp_path / "file.partial"
    shutil_file.write_text("x")
    with pytest.raises(ValueError, match="is not a folder"):
        ReproduceConfig(quick=True, partial=shutil_file).check_partial()


# --- faults: locks, stale folders, unrenameable targets, SIGTERM ------------------------------


@pytest.mark.parametrize("out", [".", "..", "/", "/proc"])
def test_out_that_cannot_be_renamed_is_refused_before_work(workdir, capsys, out):
    code, stdout, err = run_cli(capsys, "plan", "--out", out, "--overwrite")
    assert code == 2 and stdout == ""
    assert "working folder or above it" in err or "mount point" in err


def test_second_run_into_one_out_is_refused(workdir, capsys):
    lock = Path("runs/x.lock")
    lock.parent.mkdir(parents=True)
    lock.write_text(str(os.getppid()))  # a live process that is not this one
    code, _, err = run_cli(capsys, "plan", "--out", "runs/x")
    assert code == 2 and "another run (pid" in err
    assert lock.exists() and not Path("runs/x").exists()


def test_stale_lock_and_temporary_folders_are_cleaned(workdir, capsys):
    import subprocess

    from experiments.records import run_folder

    dead = subprocess.Popen(["true"])
    dead.wait()
    Path("runs").mkdir()
    Path("runs/x.lock").write_text(str(dead.pid))
    Path("runs/x.tmp-deadbeef").mkdir()
    (Path("runs/x.tmp-deadbeef") / "half.json").write_text("{")
    with run_folder("runs/x") as tmp:
        (tmp / "a.txt").write_text("done")
    assert "stale temporary folder" in capsys.readouterr().out
    assert sorted(p.name for p in Path("runs").iterdir()) == ["x"]


def test_sigterm_stops_the_workers_and_leaves_out(tmp_path):
    """SIGTERM of the main process: exit 143, no worker alive a second later, no --out."""
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "r"
    cmd = [sys.executable, "-m", "experiments", "robustness", "--quick", "--controllers",
           "nominal,oracle", "--workers", "2", "--seed", "0", "--out", str(out)]  # fmt: skip
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)  # fmt: skip
    deadline = time.time() + 120
    while time.time() < deadline and not list(tmp_path.glob("r.partial/jobs/*.json")):
        time.sleep(0.5)  # until the workers have started and finished a job
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err
    assert "terminated" in err
    assert "leaked" not in err  # the resource tracker's warning about the stopped workers
    time.sleep(1.0)
    assert session_processes(proc.pid) == []  # nothing of the run's session runs
    assert not out.exists() and not list(tmp_path.glob("r.tmp-*"))
    assert not (tmp_path / "r.lock").exists()


def test_sigterm_during_a_multistart_plan_ends_it_at_once(tmp_path):
    """SIGTERM while multi-start iLQR solves in worker processes: exit 143 within seconds.

    Before: leaving the pool waited for every queued solve (near the mass bound, minutes), and
    a signal raised inside a numba call surfaced as ``SystemError`` with a traceback.
    """
    import signal
    import subprocess
    import sys
    import time

    out = tmp_path / "p"
    cmd = [sys.executable, "-m", "experiments", "plan", "--mass-change", "-0.95896",
           "--seed", "0", "--out", str(out)]  # fmt: skip
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env=env)  # fmt: skip
    assert proc.stdout is not None and proc.stdout.readline().startswith("seed:")
    time.sleep(3.0)  # the handler is set; the first multi-start solves are queued in workers
    assert proc.poll() is None, "the plan ended before the signal"
    sent = time.time()
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    waited = time.time() - sent
    assert proc.returncode == 143, err[-2000:]
    assert "terminated" in err and "Traceback" not in err
    assert waited < 6.0, f"{waited:.1f} s from SIGTERM to exit"  # 9-28 s before
    time.sleep(1.0)
    assert session_processes(proc.pid) == []
    assert not out.exists() and not list(tmp_path.glob("p.tmp-*"))


def test_an_interrupt_wrapped_by_numba_is_still_an_interrupt():
    """numba's dispatcher turns a signal handler's exception into ``SystemError`` (the
    interrupt as its context); the CLI must find it there and exit 143, not print a traceback."""
    from experiments.cli import Terminated, _interrupt_in

    try:
        try:
            raise Terminated
        except Terminated:
            raise SystemError("CPUDispatcher(<function k>) returned a result with an exception set")  # noqa: B904
    except SystemError as e:
        wrapped = e
    assert isinstance(_interrupt_in(wrapped), Terminated)
    assert _interrupt_in(SystemError("a real bug")) is None


@pytest.fixture
def mount_tmpfs(tmp_path):
    """Mount a tmpfs with the given options at a new folder (skip where mounting is not
    permitted: it needs root with CAP_SYS_ADMIN); unmounted at teardown."""
    import subprocess

    mounted: list[Path] = []

    def mount(name: str, options: str) -> Path:
        point = tmp_path / name
        point.mkdir()
        try:
            res = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(point)],
                                 capture_output=True, text=True)  # fmt: skip
        except FileNotFoundError:
            pytest.skip("no mount command here")
        if res.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {res.stderr.strip()}")
        mounted.append(point)
        return point

    yield mount
    for point in reversed(mounted):
        subprocess.run(["umount", str(point)], capture_output=True)


def test_read_only_full_and_mount_point_targets_are_refused_before_work(
    workdir, capsys, mount_tmpfs
):
    """Real file systems, not mocks: a read-only mount, a mount point, a disk with 60 of 64 kB
    used; each is one line and exit 2 before any work (``workdir`` fails a started run)."""
    ro = mount_tmpfs("ro", "ro,size=1m")
    code, _, err = run_cli(capsys, "plan", "--out", str(ro / "x"))
    assert code == 2 and "Read-only file system" in err and err.count("\n") == 1
    code, _, err = run_cli(capsys, "plan", "--out", str(ro), "--overwrite")
    assert code == 2 and "is a mount point" in err
    full = mount_tmpfs("full_disk", "size=64k")
    (full / "fill").write_bytes(b"\0" * 60 * 1024)
    code, _, err = run_cli(capsys, "plan", "--out", str(full / "x"))
    assert code == 2 and "MiB free on the file system" in err and err.count("\n") == 1
    assert sorted(p.name for p in full.iterdir()) == ["fill"]  # no tmp, no lock left


def test_immutable_targets_are_refused_before_work(workdir, capsys, tmp_path):
    """``chattr +i`` (root, ext4/xfs/overlay): a folder nothing can be created in, and an
    existing run that cannot be renamed aside for --overwrite."""
    import shutil
    import subprocess

    if shutil.which("chattr") is None:
        pytest.skip("no chattr here")
    frozen, run = tmp_path / "frozen", tmp_path / "run"
    frozen.mkdir()
    run.mkdir()
    (run / "results.json").write_text("{}")
    res = subprocess.run(["chattr", "+i", str(frozen), str(run)], capture_output=True, text=True)
    if res.returncode != 0:
        pytest.skip(f"cannot set the immutable flag here: {res.stderr.strip()}")
    try:
        code, _, err = run_cli(capsys, "plan", "--out", str(frozen / "x"))
        assert code == 2 and "Operation not permitted" in err
        code, _, err = run_cli(capsys, "plan", "--out", str(run), "--overwrite")
        assert code == 2 and "cannot be replaced" in err
        assert (run / "results.json").read_text() == "{}"
    finally:
        subprocess.run(["chattr", "-i", str(frozen), str(run)], capture_output=True)


# --- the shared argument checks at their documented bounds (mutation pass)


def test_check_seed_takes_ints_and_numpy_ints_not_bools():
    from experiments.options import check_seed

    assert check_seed(np.int64(5)) == 5 and type(check_seed(np.uint32(2**32 - 1))) is int
    assert check_seed(0) == 0 and check_seed(SEED_BOUND - 1) == 2**32 - 1
    for bad in (True, False, 1.0, "3", None):
        with pytest.raises(TypeError, match=r"seed must be an int in \[0, 2\*\*32\), got"):
            check_seed(bad)
    for bad in (-1, SEED_BOUND, np.int64(-1)):
        with pytest.raises(ValueError, match=r"seed must be an int in \[0, 2\*\*32\)"):
            check_seed(bad)


def test_check_positive_finite_refuses_bools():
    from experiments.options import check_positive_finite

    check_positive_finite("seconds", np.float32(0.5))
    check_positive_finite("seconds", 1)
    with pytest.raises(TypeError, match="seconds must be a finite number > 0, got True"):
        check_positive_finite("seconds", True)


def test_workers_bound_is_the_cpus_but_at_least_8():
    """Documented: up to the machine's CPUs, at least 8, on the local backend; Ray: no bound."""
    from experiments.options import check_workers, max_local_workers

    top = max_local_workers()
    assert top >= 8 and top >= (os.cpu_count() or 1)
    for ok in (1, 8, top):
        check_workers(ok)
    with pytest.raises(ValueError, match=f"workers must be at most {top} on the local backend"):
        check_workers(top + 1)
    check_workers(top + 1, backend="ray")


def test_plant_spec_refused_deep_inside_is_a_user_mistake(workdir, capsys):
    """A --plant file holding a JSON array, a spec nested deeper than a JSON decoder recurses
    (file or inline), a list as a drift key (it had raised "unhashable type"): one line naming
    the cause, exit 2, like every other bad plant."""
    Path("list.json").write_text("[1, 2]")
    Path("deep.json").write_text("[" * 5000 + "]" * 5000)
    deep_inline = '{"a":' * 5000 + "1" + "}" * 5000
    for spec, message in [
        ("list.json", "plant spec file 'list.json' must hold a JSON object"),
        ("deep.json", "is nested too deeply"),
        (deep_inline, "is nested too deeply"),
        ('{"drift": [{"key": []}]}', "plant spec key 'drift[0].key': must be a physical key"),
    ]:
        before = _listing(workdir)
        code, out, err = run_cli(capsys, "demo", "--plant", spec, "--out", "o1")
        assert code == 2 and out == "", err[-300:]
        assert err.count("\n") == 1 and err.startswith(
            "brachiation demo: error: argument --plant: "
        )
        assert message in err and len(err) < 700, err[-300:]
        assert _listing(workdir) == before


def test_inputs_apart_whichever_order_they_come_in(tmp_path):
    from experiments.options import check_inputs_apart

    parent, child = tmp_path / "runs", tmp_path / "runs" / "a"
    for order in ([str(parent), str(child)], [str(child), str(parent)]):
        with pytest.raises(ValueError, match=f"{str(child)!r} lies inside {str(parent)!r}"):
            check_inputs_apart(None, {"--runs": order})
    with pytest.raises(ValueError, match="--runs and --learn both name"):
        check_inputs_apart(None, {"--runs": [str(child)], "--learn": [str(child)]})
    check_inputs_apart(
        str(tmp_path / "out"), {"--runs": [str(child)], "--learn": [str(parent / "b")]}
    )


# --- mutation pass over experiments/{cli,learn,plan}.py: behaviours no test pinned yet


def test_seed_zero_is_kept_not_redrawn(tmp_path, capsys, monkeypatch):
    """``--seed 0`` is a seed like any other: the CLI draws one only when ``--seed`` is
    omitted (experiments.cli's docstring), so 0 is printed and passed on as given."""
    calls: list = []
    monkeypatch.setitem(COMMANDS, "stub", _stub(calls))
    code, stdout, _ = run_cli(capsys, "stub", "--seed", "0", "--out", str(tmp_path / "r"))
    assert code == 0 and stdout.startswith("seed: 0\n")
    assert calls[0][0] == StubConfig(1, 0)


def test_out_filled_during_the_run_is_one_line_exit_2_and_keeps_both(tmp_path, capsys, monkeypatch):
    """Someone fills ``--out`` while the run works: one line and exit 2 naming where the
    finished run was kept, not a traceback; neither folder is lost (run_folder's docstring)."""
    out = tmp_path / "r"
    stub = _stub([])
    plain_run = stub.run

    def run(config, tmp):
        plain_run(config, tmp)
        out.mkdir()
        (out / "theirs.txt").write_text("theirs")

    stub.run = run
    monkeypatch.setitem(COMMANDS, "stub", stub)
    code, _, err = run_cli(capsys, "stub", "--seed", "1", "--out", str(out))
    assert code == 2 and err.count("\n") == 1, err
    assert err.startswith("brachiation stub: error: --out ")
    assert "was filled by someone else during the run" in err
    (tmp,) = tmp_path.glob("r.tmp-*")
    assert f"the finished run is in {str(tmp)!r}" in err
    assert (tmp / "n.txt").read_text() == "1" and (out / "theirs.txt").read_text() == "theirs"
    assert not (tmp_path / "r.lock").exists()


def test_a_config_error_spanning_lines_is_printed_on_one_line(tmp_path, capsys, monkeypatch):
    """Every user mistake is one stderr line (the CLI docstring), even a config message with
    line breaks and runs of spaces (e.g. one quoting a multi-line plant spec)."""
    stub = _stub([])

    def from_args(args):
        raise ValueError("bad spec:\n  {\n    'a': 1\n  }")

    stub.from_args = from_args
    monkeypatch.setitem(COMMANDS, "stub", stub)
    code, out, err = run_cli(capsys, "stub", "--out", str(tmp_path / "r"))
    assert (code, out) == (2, "")
    assert err == "brachiation stub: error: bad spec: { 'a': 1 }\n"
    assert list(tmp_path.iterdir()) == []


def test_learn_option_bounds_and_flags():
    """``--max-episodes`` takes [1, MAX_EPISODES] = [1, 1000] (its message); ``--mass-change``
    the open interval (-0.5, 1.0) kg (LearnConfig); ``--no-evaluate`` turns the nMSE on the
    true optimum off; ``--mass-change`` with ``--plant`` is refused naming both options."""
    from experiments import learn

    def config(*argv):
        return learn.from_args(dict_args(build_parser().parse_args(["learn", *argv]), seed=0))

    assert learn.MAX_EPISODES == 1000
    assert config("--max-episodes", "1000").settings.loop.max_episodes == 1000
    with pytest.raises(ValueError, match=r"--max-episodes must be in \[1, 1000\], got 1001"):
        config("--max-episodes", "1001")
    assert config("--mass-change", "-0.49").plant == Plant.true(-0.49)
    assert config("--mass-change", "0.99").mass_change == 0.99
    for dm in ("-0.5", "1.0"):
        with pytest.raises(ValueError, match=r"mass_change must be in \(-0.5, 1.0\) kg"):
            config("--mass-change", dm)
    assert config().evaluate is True and config("--no-evaluate").evaluate is False
    with pytest.raises(ValueError, match="give either --mass-change or --plant, not both"):
        config("--mass-change", "0.1", "--plant", "true")


def test_learn_run_records_its_seed_steps_episodes_and_phase(tmp_path, capsys):
    """One lean first-brachiation run (1 iLQG-LD episode, no evaluation; ~6 s): the seed is
    printed and recorded, ``env_steps`` is the sum over ``episodes`` (the figures' nominal
    reference counted apart, learn's docstring), the episodes are indexed 0, 1, ... in order,
    and trajectory.npz labels its samples with the task phase learned (1), not 0."""
    out = tmp_path / "l"
    argv = ["learn", "--recipe", "lean", "--max-episodes", "1", "--no-evaluate", "--seed", "3"]
    code, stdout, _ = run_cli(capsys, *argv, "--out", str(out))
    assert code == 0 and stdout.startswith("seed: 3\n")
    res = read_json(out / "results.json")
    assert res["config"]["seed"] == 3 and res["config"]["evaluate"] is False
    assert res["final_nmse"] == {}  # --no-evaluate
    eps = res["episodes"]
    assert [e["index"] for e in eps] == list(range(len(eps))) and eps[0]["kind"] == "ilqg-ld"
    assert res["env_steps"] == sum(e["env_steps"] for e in eps)
    assert res["reference_env_steps"] == res["phases"][0]["n_steps"] == 220  # one 2.2-s episode
    phase = read_npz(out / "trajectory.npz")["phase"]
    assert set(np.unique(phase)) == {1}


def test_plan_options_reach_the_config_and_the_planner(monkeypatch):
    """``--no-temporal``, ``--no-reseat`` (the plan's and the env's), ``--starts``,
    ``--workers`` and the seed reach the planner's settings; ``--starts`` takes [1, 1000]
    (MAX_STARTS) and ``--phase`` [1, len(bars) - 1] = [1, 2] for the three default bars."""
    from dataclasses import replace

    argv = ["plan", "--task", "brachiation-2", "--no-temporal", "--no-reseat", "--starts", "3"]
    args = build_parser().parse_args([*argv, "--workers", "1"])
    cfg = plan.from_args(dict_args(args, seed=9))
    assert (cfg.temporal, cfg.settings.reseat, cfg.env_kwargs) == (False, False, {"reseat": False})
    seen: dict = {}

    def fake_plan_phase(params, phase, bars, settings, planner, callback, on_solve):
        seen.update(phase=phase, planner=planner, reseat=settings.reseat)
        return "the plan"

    monkeypatch.setattr(plan, "plan_phase", fake_plan_phase)
    assert plan.plan_task(replace(cfg, progress=False)) == "the plan"
    p = seen["planner"]
    assert (seen["phase"], seen["reseat"], p.n_starts, p.seed) == (2, False, 3, 9)
    assert (p.optimise_time, p.multistart.workers) == (False, 1)
    assert PlanConfig(starts=1000).starts == plan.MAX_STARTS == 1000
    with pytest.raises(ValueError, match="starts must be at most 1000, got 1001"):
        PlanConfig(starts=1001)
    assert len(DEFAULT_BARS) == 3
    with pytest.raises(ValueError, match=r"phase must be in \[1, 2\] for a brachiation, got 3"):
        PlanConfig(task="brachiation", phase=3)


def test_plan_run_records_its_own_starts_workers_and_plant(tmp_path, capsys):
    """results.json records the run's ``--starts``/``--workers`` (not the defaults) and its
    plant (``config.plant_spec`` re-makes it): 1 start on 1 worker, ~10 s."""
    out = tmp_path / "p"
    argv = ["plan", "--task", "brachiation-1", "--no-temporal", "--starts", "1", "--workers", "1"]
    code, stdout, _ = run_cli(capsys, *argv, "--seed", "4", "--out", str(out))
    assert code == 0 and stdout.startswith("seed: 4\n")
    res = read_json(out / "results.json")
    assert res["config"]["starts"] == res["solver"]["starts_per_phase"] == 1
    assert res["solver"]["starts_tried"] == 1 and res["solver"]["workers"] == 1
    assert res["config"]["seed"] == 4 and res["config"]["temporal"] is False
    assert Plant.from_spec(res["config"]["plant_spec"]) == Plant.true()
