"""The robustness benchmark: scoring by hand, the grid, the jobs, resume, backends, the CLI.

References: the scores of :mod:`agents.benchmark` are checked against cases computed by hand
(double_pendulum's rules: fraction of successes; noise criteria by the > 50 % rule per
level); the grid against its documented ranges (docs/robustness.md).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest
from helpers import GraspAtController, session_processes

from agents.benchmark import CriterionScore, criterion_score, failing_levels, score_records
from agents.brachiation import controllers as C
from agents.brachiation.robustness import (
    MODEL_PARAMETERS,
    REPEATED,
    criteria,
    episode_seed,
    run_job,
)
from agents.jobs import ClusterError, ray_available, run_jobs
from brachiation_env.plant import Plant
from experiments import robustness as R
from experiments.cli import main

# ---- scoring (hand-computed) --------------------------------------------------------------


def test_plain_score_is_the_fraction_of_successes():
    s = criterion_score([(0.75, True), (1.0, True), (1.25, False), (1.25, True)], repeated=False)
    assert s == CriterionScore(0.75, 4, 3)


def test_repeated_score_needs_more_than_half_per_level():
    """5 of 10 does not pass a level, 6 of 10 does: levels passed 1 of 2."""
    pairs = [(1e-3, i < 6) for i in range(10)] + [(2e-3, i < 5) for i in range(10)]
    assert criterion_score(pairs, repeated=True) == CriterionScore(0.5, 20, 2)
    with pytest.raises(ValueError, match="at least one"):
        criterion_score([], repeated=True)


def test_overall_is_the_mean_of_the_criteria_and_strict_key():
    recs = [
        {"controller": "a", "criterion": "model", "level": 1.0, "success": True, "s5": False},
        {"controller": "a", "criterion": "model", "level": 1.1, "success": False, "s5": False},
        {"controller": "a", "criterion": "delay", "level": 0, "success": True, "s5": True},
        {"controller": "b", "criterion": "delay", "level": 0, "success": False, "s5": False},
    ]
    s = score_records(recs)
    assert s["a"]["model"].score == 0.5 and s["a"]["delay"].score == 1.0
    assert s["a"]["overall"] == pytest.approx(0.75) and s["b"]["overall"] == 0.0
    strict = score_records(recs, success_key="s5")
    assert strict["a"]["overall"] == pytest.approx(0.5)
    assert failing_levels(recs, "a", "model") == [(None, 1.1)]


def test_failing_levels_of_a_repeated_and_a_many_episode_criterion():
    """Hand-computed: a noise level fails by the > 50 % rule (5 of 10 fails, 6 of 10 passes);
    a plain criterion's level is listed when any of its episodes failed (1 of 20 pulses)."""

    def rec(criterion, parameter, level, ok):
        return {"controller": "a", "criterion": criterion, "parameter": parameter,
                "level": level, "success": ok}  # fmt: skip

    recs = [rec("sensor noise", "sensor_noise", 1e-3, i < 6) for i in range(10)]
    recs += [rec("sensor noise", "sensor_noise", 3e-2, i < 5) for i in range(10)]
    recs += [rec("perturbations", "perturbation", 2, i != 7) for i in range(20)]
    recs += [rec("delay", "delay_steps", 0, True)]
    assert failing_levels(recs, "a", "sensor noise", repeated=True) == [("sensor_noise", 3e-2)]
    assert failing_levels(recs, "a", "perturbations") == [("perturbation", 2)]
    assert failing_levels(recs, "a", "delay") == []


# ---- the grid -----------------------------------------------------------------------------


def test_grid_counts_and_ranges():
    full = criteria(quick=False)
    model = [p for p in full if p.criterion == "model"]
    assert len(MODEL_PARAMETERS) == 14 and len(model) == 16 * 5
    assert sorted({p.level for p in model if p.parameter == "link1.mass"}) == [
        0.75, 0.875, 1.0, 1.125, 1.25,
    ]  # fmt: skip
    assert max(p.level for p in model if p.parameter == "link2.coulomb") == 0.05
    noise = [p for p in full if p.criterion in REPEATED]
    assert len(noise) == 10 and all(len(p.episodes) == 10 for p in noise)
    assert [p.level for p in full if p.criterion == "delay"] == [0, 1, 2, 3, 4]
    assert min(p.level for p in full if p.criterion == "servo response") == 0.5
    assert [len(p.episodes) for p in full if p.criterion == "perturbations"] == [20]
    assert [p.criterion for p in full].count("drift") == 1
    quick = criteria(quick=True)
    assert len([p for p in quick if p.criterion == "model"]) == 16 * 3
    assert "drift" not in {p.criterion for p in quick}
    assert "drift" not in {p.criterion for p in criteria(quick=False, learners=False)}
    for p in full:  # every spec is a valid plant on the nominal model
        Plant.from_spec({"base": "nominal", **p.spec})


def test_servo_parameter_scales_one_entry():
    p = next(q for q in criteria() if q.parameter == "servo2.bandwidth" and q.level == 0.75)
    assert Plant.from_spec(p.spec).params.servo.bandwidth == pytest.approx((20.0, 18.75))


def test_drift_is_scored_on_drift_episodes_21_to_23():
    """docs/robustness.md: the learner's 20 iLQG-LD episodes ran on drift episodes 0-19; the
    drift criterion scores drift episodes 21, 22 and 23 (repetitions 0, 1, 2)."""
    (drift,) = [p for p in criteria() if p.criterion == "drift"]
    assert drift.episodes == ((0, 21), (1, 22), (2, 23))


def test_each_repetition_of_a_job_has_its_own_reset_seed():
    """docs/robustness.md: a scored episode's reset seed depends only on ``--seed`` and its
    repetition index: the 10 noise repetitions get episode_seed(seed, 0..9) (not one seed for
    all), the drift episodes episode_seed(seed, 0..2) with their drift episode indices."""
    cfg = R.RobustnessConfig(controllers=("ilqgld",), seed=3, progress=False)
    jobs, rows = R.plan_jobs(cfg)
    by = {p.criterion: jobs[k] for _, p, k in rows}
    noise = by["sensor noise"]
    assert noise.episodes == tuple((episode_seed(3, r), 0) for r in range(10))
    assert len({s for s, _ in noise.episodes}) == 10 and noise.seed == 3
    assert by["drift"].episodes == tuple((episode_seed(3, r), 21 + r) for r in range(3))


def test_episode_seeds_depend_on_seed_and_repetition_only():
    assert episode_seed(0, 3) == episode_seed(0, 3)
    assert len({episode_seed(0, r) for r in range(10)}) == 10
    assert episode_seed(0, 0) != episode_seed(1, 0)


def test_equal_plants_are_one_job():
    """The nominal point of every parameter (and delay 0, servo ×1) is one job."""
    cfg = R.RobustnessConfig(controllers=("nominal",), quick=True, progress=False)
    jobs, rows = R.plan_jobs(cfg)
    nominal = json.dumps(Plant.from_spec({"base": "nominal"}).spec(), sort_keys=True)
    shared = [k for _, p, k in rows if jobs[k].spec == nominal and p.criterion != "perturbations"]
    assert len(shared) == 16 + 2 and len(set(shared)) == 1
    assert len(jobs) == len({k for *_, k in rows})


# ---- controllers --------------------------------------------------------------------------


@pytest.fixture
def registered():
    C.register_controller("grasp_at", lambda arg: GraspAtController(int(arg or 20)))
    yield
    C.CONTROLLERS.pop("grasp_at", None)


def test_make_controller_errors(tmp_path):
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        C.make_controller("pid")
    with pytest.raises(ValueError, match="sb3:PATH"):
        C.make_controller(f"sb3:{tmp_path}")
    with pytest.raises(ValueError, match="identifier"):
        C.register_controller("a b", lambda a: None)
    with pytest.raises(TypeError, match="callable"):
        C.register_controller("ab", 3)


def test_nominal_controller_on_its_own_plant_meets_the_goal():
    """The nominal law on the nominal plant: the plan's own miss (< 2 mm, docs/robustness.md)."""
    job = R.RobustnessJob(
        C.NominalController(), "brachiation-1",
        json.dumps(Plant.from_spec({"base": "nominal"}).spec(), sort_keys=True),
        ((episode_seed(0, 0), 0),), 0,
    )  # fmt: skip
    out = run_job(job)
    (ep,) = out["episodes"]
    assert ep["grasped"] and len(ep["grasp_distances_m"]) == 1
    assert ep["grasp_distances_m"][0] < 0.002
    assert ep["env_steps"] == 220 and out["train_env_steps"] == 0


# ---- the run: end to end, resume, workers, backends ---------------------------------------


def _tiny(monkeypatch, n: int = 4) -> None:
    """A grid of the first ``n`` model plants and one noise level of 10 repetitions."""
    grid = criteria(quick=True)
    noise = next(p for p in grid if p.criterion == "sensor noise")
    small = grid[:n] + [noise]
    monkeypatch.setattr(R.RobustnessConfig, "grid", lambda self, ctrl: small)


def _run(tmp_path: Path, name: str, **kw) -> dict:
    cfg = R.RobustnessConfig(
        controllers=("grasp_at",), quick=True, progress=False,
        partial=tmp_path / f"{name}.partial", **kw,
    )  # fmt: skip
    out = tmp_path / name
    out.mkdir()
    return R.run(cfg, out)


def test_tiny_grid_end_to_end(tmp_path, monkeypatch, registered):
    _tiny(monkeypatch)
    res = _run(tmp_path, "a", workers=1)
    out = tmp_path / "a"
    assert {"report.md", "results.json", "scores.png", "sweeps.png"} <= {
        p.name for p in out.iterdir()
    }
    assert not (tmp_path / "a.partial").exists()  # removed once the report is written
    assert len(res["runs"]) == 4 + 10
    rec = res["runs"][0]
    assert set(rec) >= {"controller", "criterion", "level", "plant_spec", "seed",
                        "grasp_distances_m", "success", "J", "env_steps"}  # fmt: skip
    assert rec["env_steps"] == 20 and not rec["success"]
    assert rec["controller_info"] == {"steps": 20}  # what the controller's prepare reported
    assert res["scores"]["grasp_at"]["overall"] == 0.0
    assert res["scores"]["grasp_at"]["sensor noise"] == {"score": 0.0, "runs": 10, "levels": 1}
    assert "| grasp_at |" in (out / "report.md").read_text()


def _graded_run_job(job):
    """Every episode grasps within ε_T; a noise job (10 repetitions) at 1 mm in repetitions 0-5
    and 10 mm in 6-9, any other plant exactly at the 5-mm bound."""
    many = len(job.episodes) == 10
    eps = [
        {"seed": s, "episode": e, "grasped": True, "J": 1.0, "env_steps": 1,
         "grasp_distances_m": [(0.001 if r < 6 else 0.010) if many else 0.005]}
        for r, (s, e) in enumerate(job.episodes)
    ]  # fmt: skip
    return {"episodes": eps, "train_env_steps": 0, "info": {}, "plant_spec": {}, "wall_time_s": 0.0}


def test_strict_scores_keep_the_repeated_rule_and_the_5mm_bound(tmp_path, monkeypatch, registered):
    """Hand-computed from :func:`_graded_run_job`: at 5 mm the noise level passes (6 of 10
    repetitions within 5 mm is more than half: score 1, not the plain fraction 0.6) and a grasp
    exactly at 5 mm is within it (docs/robustness.md: "every grasp within 5 mm")."""
    _tiny(monkeypatch)
    monkeypatch.setattr(R, "run_job", _graded_run_job)
    res = _run(tmp_path, "a", workers=1)
    assert [r["success_5mm"] for r in res["runs"][:4]] == [True] * 4
    strict = res["scores_5mm"]["grasp_at"]
    assert strict["sensor noise"] == {"score": 1.0, "runs": 10, "levels": 1}
    assert strict["model"] == {"score": 1.0, "runs": 4, "levels": 3}
    assert strict["overall"] == 1.0 and res["scores"]["grasp_at"]["overall"] == 1.0


def test_resume_redoes_only_unfinished_jobs(tmp_path, monkeypatch, registered):
    _tiny(monkeypatch)
    calls = {"n": 0}
    real = R.run_job

    def interrupted(job):
        calls["n"] += 1
        if calls["n"] == 3:
            raise KeyboardInterrupt
        return real(job)

    monkeypatch.setattr(R, "run_job", interrupted)
    with pytest.raises(KeyboardInterrupt):
        _run(tmp_path, "a", workers=1)
    assert len(list((tmp_path / "a.partial" / "jobs").glob("*.json"))) == 2
    calls["n"] = 10  # no more interruptions; count the jobs redone
    shutil.rmtree(tmp_path / "a")
    res = _run(tmp_path, "a", workers=1)
    assert calls["n"] == 10 + 3  # 5 jobs, 2 kept
    monkeypatch.setattr(R, "run_job", real)
    ref = _run(tmp_path, "b", workers=1)
    assert res["runs"] == ref["runs"]


def test_partial_of_other_arguments_is_not_reused(tmp_path, monkeypatch, registered, capsys):
    _tiny(monkeypatch)
    part = tmp_path / "a.partial"
    (part / "jobs").mkdir(parents=True)
    (part / "config.json").write_text(json.dumps({"seed": 99}))
    (part / "jobs" / "deadbeef.json").write_text("{")
    _run(tmp_path, "a", workers=1)
    assert "starting afresh" in capsys.readouterr().out


def test_results_do_not_depend_on_worker_count(tmp_path, monkeypatch, registered):
    """workers=1 (in process) and workers=2 (spawned) give the same records bit for bit."""
    _tiny(monkeypatch, n=3)
    a = _run(tmp_path, "a", workers=1)
    b = _run(tmp_path, "b", workers=2)
    assert a["runs"] == b["runs"] and a["scores"] == b["scores"]


@pytest.mark.skipif(not ray_available(), reason="ray is not installed (the `ray` extra)")
def test_ray_local_instance_matches_local(tmp_path, monkeypatch, registered, ray_lock):
    _tiny(monkeypatch, n=2)
    a = _run(tmp_path, "a", workers=1)
    b = _run(tmp_path, "b", workers=2, backend="ray")
    assert a["runs"] == b["runs"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(not ray_available(), reason="ray is not installed (the `ray` extra)")
def test_ray_cluster_cli_matches_local_backend(tmp_path, ray_lock):
    """``ray start --head`` in a subprocess, ``robustness --quick`` on it = the local backend."""
    ray_bin = Path(sys.executable).with_name("ray")
    port = _free_port()
    env = {**os.environ, "RAY_USAGE_STATS_ENABLED": "0"}
    start = [str(ray_bin), "start", "--head", f"--port={port}", "--num-cpus=2",
             "--include-dashboard=false", "--disable-usage-stats"]  # fmt: skip
    subprocess.run(start, check=True, env=env, capture_output=True, timeout=180)
    try:
        argv = ["robustness", "--quick", "--controllers", "nominal", "--seed", "3"]
        assert main([*argv, "--out", str(tmp_path / "local"), "--workers", "2"]) == 0
        assert main([*argv, "--out", str(tmp_path / "ray"), "--backend", "ray",
                     "--ray-address", f"127.0.0.1:{port}"]) == 0  # fmt: skip
    finally:
        subprocess.run([str(ray_bin), "stop", "--force"], env=env, capture_output=True, timeout=120)
    a = json.loads((tmp_path / "local" / "results.json").read_text())
    b = json.loads((tmp_path / "ray" / "results.json").read_text())
    assert a["runs"] == b["runs"] and a["scores"] == b["scores"]


def test_run_jobs_on_done_sees_every_job_once():
    seen = []
    out = run_jobs(abs, [-1, -2, -3], workers=1, on_done=lambda i, o: seen.append((i, o.result)))
    assert seen == [(0, 1), (1, 2), (2, 3)] and [o.result for o in out] == [1, 2, 3]


@pytest.mark.parametrize("workers", [1, 2])
def test_a_failed_job_is_an_outcome_at_its_index_with_its_job(workers):
    """math.sqrt(-1) raises: its outcome is at index 1 with its job and the traceback text,
    ``on_done`` sees it too (in process and from spawned workers), the others still return."""
    seen = {}
    out = run_jobs(math.sqrt, [4.0, -1.0, 9.0], workers=workers, on_done=seen.__setitem__)
    assert [o.job for o in out] == [4.0, -1.0, 9.0]
    assert [o.result for o in out] == [2.0, None, 3.0]
    assert [o.ok for o in out] == [True, False, True]
    assert "ValueError: math domain error" in out[1].error
    assert sorted(seen) == [0, 1, 2] and seen[1].job == -1.0 and not seen[1].ok


@pytest.mark.parametrize("workers", [0, -1, True, 1.5])
def test_run_jobs_refuses_workers_that_are_not_an_int_of_at_least_one(workers):
    """Its docstring: ``ValueError`` for ``workers < 1`` (named, before anything starts)."""
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        run_jobs(abs, [-1], workers=workers)


# ---- CLI ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "argv, match",
    [
        (["--task", "walk"], "task must be one of"),
        (["--controllers", "nominal,pid"], "unknown controller 'pid'"),
        (["--controllers", "nominal,nominal"], "lists one twice"),
        (["--controllers", ""], "at least one controller"),
        (["--workers", "0"], "workers"),
        (["--ray-address", "auto"], "needs --backend ray"),
        (["--controllers", "sb3:OUT/agent"], "write the output elsewhere"),
        (["--controllers", "sb3:"], "sb3:PATH needs a folder"),
        (["--controllers", "ilqgld:fast"], "controller 'ilqgld' takes no argument"),
        (["--controllers", "nominal:x"], "controller 'nominal' takes no argument"),
        (["--controllers", "nominal,,oracle"], "empty entry"),
        (["--controllers", "nominal,"], "empty entry"),
        (["--task", "multi", "--controllers", "sb3:OUT/agent"], "is for task 'brachiation-1'"),
        (["--workers", "100000"], "at most"),
        (["--backend", "ray", "--ray-address", ""], "--ray-address must be"),
        (["--backend", "ray", "--ray-address", "headnode"], "--ray-address must be"),
        (["--backend", "ray", "--ray-address", "h:70000"], "--ray-address must be"),
    ],
)
def test_cli_refuses_bad_options_before_work(tmp_path, capsys, argv, match):
    if "--backend" in argv and not ray_available():
        pytest.skip("the ray extra is not installed (its absence is refused first)")
    out = tmp_path / "out"
    (out / "agent").mkdir(parents=True)
    (out / "agent" / "agent.json").write_text(
        json.dumps({"task": {"name": "brachiation", "first_phase": 1}, "algo": "ppo"})
    )
    argv = [a.replace("OUT", str(out)) for a in argv]
    out = tmp_path / "out"
    assert main(["robustness", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert match in err and len(err.strip().splitlines()) == 1
    assert sorted(p.name for p in out.iterdir()) == ["agent"]  # nothing written


def test_an_unreachable_ray_cluster_is_refused_before_work(tmp_path, capsys):
    """``--ray-address`` of a port nothing listens on: refused within seconds before any work
    (Ray itself retries for minutes), one line, exit 2, no ``--out``; a Python caller that
    reaches the runner gets :class:`agents.jobs.ClusterError`."""
    if not ray_available():
        pytest.skip("the ray extra is not installed")
    with socket.socket() as s:  # a free port, closed again: nothing listens there
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    out = tmp_path / "out"
    argv = ["robustness", "--quick", "--controllers", "nominal", "--backend", "ray",
            "--ray-address", f"127.0.0.1:{port}", "--out", str(out)]  # fmt: skip
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "cannot join the Ray cluster" in err[0], err
    assert f"127.0.0.1:{port}" in err[0]
    assert not out.exists() and not out.with_name("out.partial").exists()
    with pytest.raises(ClusterError, match="no answer"):
        run_jobs(abs, [1], backend="ray", ray_address=f"127.0.0.1:{port}")


def test_local_workers_die_with_a_killed_main_process(tmp_path):
    """SIGKILL of the process running ``run_jobs``: its workers are gone a moment later."""
    import signal
    import time

    script = tmp_path / "main.py"
    script.write_text(
        "import time\nfrom agents.jobs import run_jobs\n"
        "if __name__ == '__main__':\n    run_jobs(time.sleep, [60] * 4, workers=2)\n"
    )
    proc = subprocess.Popen([sys.executable, str(script)], start_new_session=True)
    deadline = time.time() + 60
    workers: list[str] = []
    while time.time() < deadline and len(workers) < 2:
        time.sleep(0.5)
        workers = [pid for pid, args in session_processes(proc.pid) if "spawn_main" in args]
    if len(workers) != 2:
        proc.kill()
        pytest.fail(f"the workers did not start: {workers}")
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    time.sleep(2.0)
    assert [pid for pid, _ in session_processes(proc.pid) if pid in workers] == []


def _disk_full(_job):
    import errno

    raise OSError(errno.ENOSPC, "No space left on device", "/data/x.json")


def test_a_workers_full_disk_reaches_the_caller_as_os_error():
    from agents.jobs import raise_os_error

    out = run_jobs(_disk_full, [1], workers=1)
    assert not out[0].ok and out[0].os_error == (28, "No space left on device", "/data/x.json")
    with pytest.raises(OSError, match="No space left") as err:
        raise_os_error(out)
    assert err.value.errno == 28
    raise_os_error(run_jobs(abs, [-1], workers=1))  # no error: nothing raised


def test_robustness_run_reports_a_workers_os_error_as_one_line(tmp_path, monkeypatch, capsys):
    """A worker's full disk ends ``robustness`` with one line and exit 1, ``--out`` absent."""
    monkeypatch.setattr(R, "run_job", _disk_full)
    monkeypatch.setattr(R.RobustnessConfig, "grid", lambda self, c: criteria(quick=True)[:1])
    out = tmp_path / "r"
    code = main(["robustness", "--quick", "--controllers", "nominal", "--workers", "1",
                 "--out", str(out)])  # fmt: skip
    err = capsys.readouterr().err
    assert code == 1 and "cannot write (/data/x.json): No space left on device" in err
    assert [ln for ln in err.splitlines() if "error:" in ln] == [err.strip().splitlines()[-1]]
    assert not out.exists()  # (the other stderr lines are the progress bar)


def test_ilqgld_on_a_drifting_plant_runs_its_episodes_on_each_episodes_plant():
    """The drift criterion's learner (quick budget, 2 episodes): iLQG-LD episode k runs on drift
    episode k − 1's plant (the env's episode index counts them), then the last plan is scored."""
    from agents.brachiation.learning import learn_drifting, quick_settings
    from agents.brachiation.robustness import DRIFT_SPEC

    task = C.TASKS["brachiation-1"]
    plant = Plant.from_spec(DRIFT_SPEC)
    env = task.make_env(plant)
    pl = learn_drifting(env, 1, task.bars, quick_settings(), seed=0, episodes=2)
    assert pl.result.n_ilqgld == 2
    assert env.unwrapped.episode == 1  # the last iLQG-LD episode ran on drift episode 1
    assert env.unwrapped.episode_plant.params.robot.link1.coulomb == pytest.approx(0.021)
    ctrl = C.ILQGLDController(settings=R.quick_settings(), drift_episodes=2)
    prepared = ctrl.prepare(task, plant, 0)
    assert prepared.info == {"ilqgld_episodes": 2} and prepared.train_env_steps > 0


def test_figures_label_a_saved_agent_by_its_run_folder_not_the_machines_path():
    """``sb3:PATH`` appears in figures as its last two path parts (a README figure must not
    carry the machine's folders); other controllers keep their names."""
    assert R._label("sb3:/home/me/runs/rl-nominal/brachiation1-ppo-nominal-s0") == (
        "sb3:rl-nominal/brachiation1-ppo-nominal-s0"
    )
    assert R._label("sb3:runs/x") == "sb3:runs/x"
    assert R._label("ilqgld") == "ilqgld"


# --- controllers: tasks, the rigid plant, the law policy, the oracle's flag, iLQG-LD's prepare


def test_task_starts_in_its_first_phase_and_passes_the_drift_episode():
    assert C.TASKS["brachiation-2"].start_phase == 2
    assert C.TASKS["multi"].start_phase == 0
    assert C.TASKS["multi"].reset_options(23) == {"phase": 0, "episode": 23}
    assert C.TASKS["brachiation-1"].reset_options() == {"phase": 1, "episode": 0}


def test_rigid_plant_is_the_episode_zero_plant_without_its_drift():
    """What a model can hold of a drifting plant: its episode-0 parameters, no drift left
    (reference: ``Plant.at_episode(0)``, and episode 0 against a later one that differs)."""
    from agents.brachiation.robustness import DRIFT_SPEC

    plant = Plant.from_spec(DRIFT_SPEC)
    rigid = C._rigid(plant)
    assert plant.drift and rigid.drift == ()
    assert rigid.params == plant.at_episode(0).params != plant.at_episode(30).params
    assert rigid.at_episode(30).params == rigid.params


def test_law_policy_runs_the_executor_with_the_seed_and_scores_its_execution(monkeypatch):
    """The episode's seed and options reach the executor; the outcome is the execution's
    grasps, success, J = −Σ rewards (an infinite J made the largest float) and step count."""
    import numpy as np

    from agents.brachiation.executor import Execution, GraspEvent

    calls = []

    def fake_execute(env, law, seed, options):
        calls.append((env, law, seed, options))
        rewards = np.array([-0.5] * 6 + [-np.inf if seed == 99 else -0.5])
        g = [GraspEvent(1, 0.07, 0.003, True, 7)]
        n = len(rewards) + 1
        return Execution(
            np.zeros(n), np.zeros((n, 8)), np.zeros((n, 2)), np.ones(n, int), g, rewards,
            completed=True,
        )  # fmt: skip

    monkeypatch.setattr(C, "execute_plan", fake_execute)
    pol = C.LawPolicy("the law")
    out = pol.run_episode("env", 17, {"phase": 1, "episode": 4})
    assert calls == [("env", "the law", 17, {"phase": 1, "episode": 4})]
    assert out == C.EpisodeOutcome([0.003], True, 3.5, 7)
    assert pol.run_episode("env", 99, {}).J == np.finfo(float).max


def test_oracle_warm_flag_chooses_the_one_solve_on_the_rigid_plant(monkeypatch):
    from agents.brachiation.robustness import DRIFT_SPEC

    seen = []
    monkeypatch.setattr(C, "_warm_optimum", lambda task, plant: seen.append(("warm", plant)))
    monkeypatch.setattr(C, "_model_optimum", lambda task, plant: seen.append(("multi", plant)))
    monkeypatch.setattr(C, "_prepared", lambda res: res)
    plant = Plant.from_spec(DRIFT_SPEC)
    C.OracleController(warm=True).prepare(C.TASKS["brachiation-1"], plant, 0)
    C.OracleController().prepare(C.TASKS["brachiation-1"], plant, 0)
    assert [k for k, _ in seen] == ["warm", "multi"]
    assert all(p == C._rigid(plant) for _, p in seen)


def test_warm_optimum_of_a_delayed_plant_goes_through_its_delay_line(monkeypatch):
    """One solve from the nominal optimum, then (a plant with a delay) the delay line's
    re-plan at the plant's ``delay_steps``; no delay: the solve's result itself."""
    import agents.brachiation.planning as planning
    import agents.control.ilqr as ilqr

    monkeypatch.setattr(C, "_nominal_optimum", lambda task: "nominal optimum")
    monkeypatch.setattr(ilqr, "solve", lambda prob, init, s: ("solved", init))
    delays = []

    def fake_with_delay(plan, d, s):
        delays.append((plan.result, d))
        return type("P", (), {"result": "delayed"})()

    monkeypatch.setattr(planning, "with_delay", fake_with_delay)
    task = C.TASKS["brachiation-1"]
    assert C._warm_optimum(task, Plant.from_spec({"delay_steps": 2})) == "delayed"
    assert delays == [(("solved", "nominal optimum"), 2)]
    assert C._warm_optimum(task, Plant.from_spec({"base": "nominal"})) == (
        "solved", "nominal optimum",
    )  # fmt: skip


def test_ilqgld_prepare_seeds_the_env_and_reports_json_safe_numbers(monkeypatch):
    """``prepare``: the env is reset with the job's seed before learning (reference: a fresh env
    reset with that seed draws the same numbers), the agent gets the seed, an infinite best
    error is reported as the largest float; on a drifting plant the last plan is scored."""
    import numpy as np

    import agents.brachiation.learning as learning
    from agents.brachiation.robustness import DRIFT_SPEC

    task, seen = C.TASKS["brachiation-1"], {}

    class FakeAgent:
        def __init__(self, env, phases, settings, seed, movement):
            seen.update(draw=env.unwrapped.np_random.random(), seed=seed, phases=phases)
            self.laws = {1: "law 1"}
            r = type("R", (), {"n_ilqgld": 3, "best_error": np.inf, "fell_back": True})()
            self.results = {1: type("PL", (), {"result": r})()}
            self.num_timesteps = 123

        def learn(self):
            seen["learned"] = True

    monkeypatch.setattr(learning, "ILQGLDAgent", FakeAgent)
    plant = Plant.from_spec({"base": "nominal"})
    prepared = C.ILQGLDController().prepare(task, plant, 5)
    ref = task.make_env(plant)
    ref.reset(seed=5)
    assert seen == {"draw": ref.unwrapped.np_random.random(), "seed": 5, "phases": (1,),
                    "learned": True}  # fmt: skip
    assert prepared.policy == C.LawPolicy("law 1") and prepared.train_env_steps == 123
    assert prepared.info == {
        "ilqgld_episodes": 3,
        "best_error_m": np.finfo(float).max,
        "fell_back": True,
    }

    def fake_drifting(env, phase, bars, s, seed, episodes):
        seen.update(draw=env.unwrapped.np_random.random(), episodes=episodes)
        ep = type("E", (), {"law": "last law"})()
        best = type("E", (), {"law": "best law"})()
        res = type("LR", (), {"last": ep, "best": best, "env_steps": 40, "n_ilqgld": 2})()
        return type("PL", (), {"result": res})()

    monkeypatch.setattr(learning, "learn_drifting", fake_drifting)
    drifting = Plant.from_spec(DRIFT_SPEC)
    prepared = C.ILQGLDController(drift_episodes=7).prepare(task, drifting, 6)
    ref = task.make_env(drifting)
    ref.reset(seed=6)
    assert seen["draw"] == ref.unwrapped.np_random.random() and seen["episodes"] == 7
    assert prepared == C.Prepared(C.LawPolicy("last law"), 40, {"ilqgld_episodes": 2})


# ---- mutation pass (benchmark, jobs, grid, CLI side): behaviours the tests above left open ----


def test_list_levels_of_json_records_are_one_level():
    """A level read back from JSON is a list; equal lists are one level (hand count: 2
    episodes, 1 level; 1 of 2 is not more than half) and a failing level comes back as a tuple."""
    pairs = [([0.1, 0.2], True), ([0.1, 0.2], False)]
    assert criterion_score(pairs, repeated=True) == CriterionScore(0.0, 2, 1)
    assert criterion_score(pairs, repeated=False) == CriterionScore(0.5, 2, 1)
    recs = [{"controller": "a", "criterion": "c", "level": lv, "success": ok} for lv, ok in pairs]
    assert failing_levels(recs, "a", "c", repeated=True) == [(None, (0.1, 0.2))]


def test_local_outcomes_are_in_job_order_when_a_later_job_finishes_first():
    """Two spawned workers: job 0 sleeps 1.5 s, jobs 1 and 2 return at once, so they finish
    first; the outcomes are still in job order and on_done gets each job's own index."""
    import time

    jobs = [1.5, 0.0, 0.0]
    seen = {}
    out = run_jobs(time.sleep, jobs, workers=2, on_done=seen.__setitem__)
    assert [o.job for o in out] == jobs and all(o.ok for o in out)
    assert {i: o.job for i, o in seen.items()} == {0: 1.5, 1: 0.0, 2: 0.0}


def test_default_workers_is_the_smaller_of_jobs_and_cores(monkeypatch):
    """run_jobs' docstring: default ``min(len(jobs), os.cpu_count())``; one worker runs in
    this process (8 cores, 2 jobs: 2 workers; 1 core, 3 jobs: no pool at all)."""
    import agents.jobs as J

    used = []
    monkeypatch.setattr(J, "_run_local", lambda fn, jobs, n, on_done: used.append(n) or [])
    monkeypatch.setattr(J.os, "cpu_count", lambda: 8)
    run_jobs(abs, [-1, -2])
    assert used == [2]
    monkeypatch.setattr(J.os, "cpu_count", lambda: 1)
    assert [o.result for o in run_jobs(abs, [-1, -2, -3])] == [1, 2, 3] and used == [2]


def test_run_jobs_checks_workers_and_backend_even_without_jobs_or_before_any():
    """``workers=0`` is refused with an empty job list too; an unknown backend is refused by
    the runner itself (not only by the CLI's check_backend), nothing run."""
    with pytest.raises(ValueError, match="workers must be an int >= 1"):
        run_jobs(abs, [], workers=0)
    with pytest.raises(ValueError, match="backend must be one of"):
        run_jobs(abs, [-1], backend="slurm", workers=1)


@pytest.mark.skipif(not ray_available(), reason="ray is not installed (the `ray` extra)")
def test_ray_address_ports_1_to_65535_and_a_host_are_required():
    """_check_address: port range [1, 65535] inclusive (TCP's), an empty host refused."""
    from agents.jobs import check_backend

    for ok in ("h:65535", "h:1", "ray://h:65535", "auto"):
        check_backend("ray", ok)
    for bad in ("h:65536", "h:0", ":6379", "ray://:10001"):
        with pytest.raises(ValueError, match="--ray-address must be"):
            check_backend("ray", bad)


def test_probe_of_a_ray_url_connects_to_its_host_and_port():
    """``ray://HOST:PORT`` is probed at HOST:PORT (the scheme stripped whole)."""
    from agents.jobs import probe_cluster

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen(1)
        port = s.getsockname()[1]
        probe_cluster(f"ray://127.0.0.1:{port}", timeout_s=2.0)
        probe_cluster(f"127.0.0.1:{port}", timeout_s=2.0)


def _os_error_without_errno(_job):
    raise OSError("no errno here")


def test_an_os_error_without_errno_is_an_ordinary_failure():
    """Only an OSError with an errno (a full disk, a permission) is re-raised by the caller;
    ``OSError("text")`` is a job failure like any other (its traceback kept)."""
    from agents.jobs import raise_os_error

    (o,) = run_jobs(_os_error_without_errno, [1], workers=1)
    assert not o.ok and o.os_error is None and "no errno here" in o.error
    raise_os_error([o])  # nothing raised


def test_init_worker_gives_blas_and_torch_one_thread(monkeypatch):
    import types

    import agents.jobs as J

    calls = []
    monkeypatch.setattr(J, "_die_with_parent", lambda: None)
    monkeypatch.setitem(sys.modules, "torch", types.SimpleNamespace(set_num_threads=calls.append))
    monkeypatch.setenv("OMP_NUM_THREADS", "7")
    monkeypatch.setenv("MKL_NUM_THREADS", "7")
    J._init_worker()
    assert os.environ["OMP_NUM_THREADS"] == "1" and os.environ["MKL_NUM_THREADS"] == "1"
    assert calls == [1]


def test_grid_levels_and_specs_are_the_documented_ones():
    """docs/robustness.md (and the module docstring): every level and spec, full and quick."""

    def levels(grid, criterion, parameter=None):
        return [p.level for p in grid if p.criterion == criterion
                and (parameter is None or p.parameter == parameter)]  # fmt: skip

    full, quick = criteria(quick=False), criteria(quick=True)
    for key in ("link1.coulomb", "link2.coulomb"):
        assert levels(full, "model", key) == [0.0, 0.0125, 0.025, 0.0375, 0.05]
        assert levels(quick, "model", key) == [0.0, 0.025, 0.05]
    assert levels(full, "sensor noise") == [1e-3, 3e-3, 1e-2, 3e-2, 1e-1]
    assert levels(quick, "sensor noise") == [3e-3, 1e-1]
    assert levels(full, "command noise") == [0.02, 0.04, 0.08, 0.16, 0.32]
    assert levels(quick, "command noise") == [0.04, 0.32]
    for p in full:
        if p.criterion == "sensor noise":
            assert p.spec == {"sensor_noise": [p.level] * 8}  # every state entry
        if p.criterion == "command noise":
            assert p.spec == {"command_noise": [p.level, p.level]}  # both commands
    (pert,) = [p for p in full if p.criterion == "perturbations"]
    assert pert.spec == {"perturbation.count": 2, "perturbation.width": 0.05,
                         "perturbation.amplitude": [0.2, 1.0]}  # fmt: skip
    (pq,) = [p for p in quick if p.criterion == "perturbations"]
    assert len(pq.episodes) == 5


def test_servo1_parameter_scales_the_first_entry():
    """Nominal bandwidths (20, 25) rad/s (test_servo_parameter_scales_one_entry): servo1 at
    0.75 is (15, 25)."""
    p = next(q for q in criteria() if q.parameter == "servo1.bandwidth" and q.level == 0.75)
    assert Plant.from_spec(p.spec).params.servo.bandwidth == pytest.approx((15.0, 25.0))


class _RecordingPolicy:
    def __init__(self, calls):
        self.calls = calls

    def run_episode(self, env, seed, options):
        self.calls.append((seed, options))
        return C.EpisodeOutcome([0.01], True, 1.5, 3)


class _RecordingController:
    name = "rec"
    learns = False

    def __init__(self):
        self.calls = []

    def prepare(self, task, plant, seed):
        self.seed = seed
        return C.Prepared(_RecordingPolicy(self.calls), 7, {"k": 1})


def test_run_job_runs_each_episode_with_its_seed_and_drift_index():
    """Each scored episode is reset with its own reset seed and its drift episode index (the
    task's start phase); the controller is prepared with the job's seed."""
    ctrl = _RecordingController()
    spec = json.dumps(Plant.from_spec({"base": "nominal"}).spec(), sort_keys=True)
    job = R.RobustnessJob(ctrl, "brachiation-1", spec, ((11, 21), (12, 22)), 5)
    out = run_job(job)
    assert ctrl.seed == 5
    assert ctrl.calls == [(11, {"phase": 1, "episode": 21}), (12, {"phase": 1, "episode": 22})]
    assert [(e["seed"], e["episode"]) for e in out["episodes"]] == [(11, 21), (12, 22)]
    assert out["train_env_steps"] == 7 and out["info"] == {"k": 1}


def test_a_multi_phase_run_needs_every_phase_grasped_and_has_no_drift():
    """multi (3 phases): an episode with one grasp distance is no success even if it says
    grasped; drift is for learners on a lone phase (RobustnessConfig.grid), so multi plans none."""
    cfg = R.RobustnessConfig(task="multi", controllers=("nominal",), progress=False)
    sp = criteria(quick=True)[0]
    ep = {"seed": 1, "episode": 0, "grasped": True, "J": 0.0, "env_steps": 1}
    res = {"episodes": [{**ep, "grasp_distances_m": [0.001]},
                        {**ep, "grasp_distances_m": [0.001, 0.002, 0.003]}],
           "train_env_steps": 0, "plant_spec": {}}  # fmt: skip
    runs = R._records(cfg, [("nominal", sp, "k")], {"k": res})
    assert [r["success"] for r in runs] == [False, True]
    learner = R.RobustnessConfig(task="multi", controllers=("ilqgld",), progress=False)
    assert "drift" not in {p.criterion for _, p, _ in R.plan_jobs(learner)[1]}


def _failing_run_job(_job):
    raise ValueError("boom in the job")


def test_a_failed_job_ends_the_run_naming_it(tmp_path, monkeypatch):
    """A job that raises is not dropped: the run ends with RuntimeError naming the controller
    and the job's traceback, before any output is written."""
    monkeypatch.setattr(R, "run_job", _failing_run_job)
    monkeypatch.setattr(R.RobustnessConfig, "grid", lambda self, c: criteria(quick=True)[:1])
    cfg = R.RobustnessConfig(controllers=("nominal",), quick=True, progress=False, workers=1)
    out = tmp_path / "r"
    out.mkdir()
    with pytest.raises(RuntimeError, match="1 robustness jobs failed") as err:
        R.run(cfg, out)
    assert "nominal on" in str(err.value) and "ValueError: boom in the job" in str(err.value)
    assert list(out.iterdir()) == []


def test_report_cells_show_episodes_and_failures_follow_the_scoring_rules():
    """Hand-made runs: sensor noise 6 of 10 at one level (score 1, passes: not a failure),
    model link1.mass fails at 1.25 (score 0.5 of 2 episodes). The cell shows the episodes
    behind a score, "(10)", not its levels."""
    runs = [{"controller": "a", "criterion": "sensor noise", "parameter": "sensor_noise",
             "level": 1e-3, "success": i < 6} for i in range(10)]  # fmt: skip
    runs += [{"controller": "a", "criterion": "model", "parameter": "link1.mass",
              "level": lv, "success": lv < 1.2} for lv in (1.0, 1.25)]  # fmt: skip
    scores = R._scores_json(score_records(runs, REPEATED))
    result = {"config": {"task": "brachiation-1", "controllers": ["a"], "quick": True, "seed": 0},
              "jobs": 2, "runs": runs, "wall_time_s": 0.0, "job_wall_time_s": 0.0,
              "eps_T_m": 0.04, "strict_m": 0.005, "scores": scores, "scores_5mm": scores}  # fmt: skip
    text = R.report(result)
    assert "--controllers a --quick --seed 0` — 2 jobs, 12 scored episodes" in text
    assert "| a | 0.50 (2) | 1.00 (10) | **0.750** |" in text
    assert "- **a**: model: link1.mass 1.25\n" in text


def test_check_backend_refuses_an_address_without_the_ray_backend():
    """check_backend's docstring: an address without Ray is refused (Ray need not be installed:
    the local backend never looks at it)."""
    from agents.jobs import check_backend

    with pytest.raises(ValueError, match="needs --backend ray"):
        check_backend("local", "auto")
    check_backend("local")  # no address: fine


def test_a_partial_job_record_without_episodes_is_redone(tmp_path, monkeypatch, registered, capsys):
    """A readable job file of the right run that is not a job's result (no ``episodes``) is
    said once and redone; the run's records equal a fresh run's."""
    _tiny(monkeypatch, n=1)
    cfg = R.RobustnessConfig(controllers=("grasp_at",), quick=True, progress=False,
                             partial=tmp_path / "a.partial", workers=1)  # fmt: skip
    jobs, _ = R.plan_jobs(cfg)
    key = next(iter(jobs))
    (cfg.partial / "jobs").mkdir(parents=True)
    (cfg.partial / "config.json").write_text(json.dumps(cfg.to_dict()))
    (cfg.partial / "jobs" / f"{key}.json").write_text(json.dumps({"result": 1}))
    (tmp_path / "a").mkdir()
    res = R.run(cfg, tmp_path / "a")
    assert f"{key}.json is unreadable; that job is redone" in capsys.readouterr().out
    assert res["runs"] == _run(tmp_path, "b", workers=1)["runs"]
