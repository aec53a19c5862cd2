"""Every option of every command against hostile values (docs/untrusted_input.md).

For each command of :data:`experiments.cli.COMMANDS`, each option that takes a value is given
each of :data:`HOSTILE` in turn, on a base command line that is otherwise valid, with the
command's ``run`` replaced by a stub (no work). A value must be refused as a user mistake (one
stderr line, exit code 2, nothing created) or accepted as a config; anything else (a
traceback, another exit code) is a defect. The accepted pairs are compared with
:data:`ACCEPTED`, the reviewed list, so a newly accepted hostile value fails the test until
someone has looked at it.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest

from experiments.cli import COMMANDS, build_parser, main

#: Values no option should take blindly: empty, non-finite, negative, huge, tiny, malformed
#: JSON and YAML, paths that climb, control characters, a long string.
HOSTILE = (
    "", " ", "nan", "inf", "-inf", "-1", "0", "-0", "1e309", "1e-320", "99999999999999999999",
    "abc", "[]", "{}", "{", "null", "1,2", "0x10", "a\x00b", "../..", "/", "x" * 5000,
    "!!python/object/apply:os.system [true]", "key=", "=1",
)  # fmt: skip

#: An otherwise valid command line per command.
BASE: dict[str, list[str]] = {
    "demo": ["demo", "--no-gif"],
    "plan": ["plan"],
    "learn": ["learn"],
    "reproduce": ["reproduce"],
    "baseline": ["baseline"],
    "robustness": ["robustness"],
    "compare": ["compare", "--run-plan"],  # it plans itself: no input folder needed
}

#: Options left out: ``--out`` (its own tests in tests/test_cli.py and tests/test_records.py).
SKIP = {"--out", "-h", "--help"}

#: Hostile values that are legitimate settings of their option (reviewed): (command, option,
#: value) → why it is fine.
ACCEPTED: dict[tuple[str, str, str], str] = {
    **{(c, "--seed", v): "seed 0" for c in BASE for v in ("0", "-0")},
    **{("baseline", "--seeds", v): "seed 0" for v in ("0", "-0")},
    **{
        (c, "--plant", "{}"): "the empty spec: the nominal plant, its default base"
        for c in ("demo", "plan", "learn", "baseline")
    },
    **{
        (c, "--mass-change", v): "Δm 0 kg (1e-320 is a subnormal, physically 0)"
        for c in ("plan", "learn", "baseline")
        for v in ("0", "-0", "1e-320")
    },
    **{
        (c, "--mass-change", "99999999999999999999"): "a physical plant, 1e20 kg on link 1: "
        "the env steps it with finite numbers (learn's range is its recipe's, (-0.5, 1) kg)"
        for c in ("plan", "baseline")
    },
    **{("learn", "--trust-weight", v): "0: the trust region off" for v in ("0", "-0")},
    **{("baseline", "--checkpoint-freq", v): "0: no checkpoints (its help)" for v in ("0", "-0")},
}


class _ReachedRunError(Exception):
    """The stub ``run``: the command line was accepted as a config."""


def _options(command: str) -> list[str]:
    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    p = sub.choices[command]
    return sorted(
        a.option_strings[-1]
        for a in p._actions
        if a.option_strings and a.nargs != 0 and not set(a.option_strings) & SKIP
    )


CASES = [(c, o) for c in BASE for o in _options(c)]


@pytest.mark.parametrize("command, option", CASES, ids=[f"{c} {o}" for c, o in CASES])
def test_hostile_option_values(command, option, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)

    def stub(config, out):
        raise _ReachedRunError

    monkeypatch.setattr(COMMANDS[command], "run", stub)
    accepted, defects = [], []
    for value in HOSTILE:
        argv = [*BASE[command], option, value, "--out", "o", "--seed", "0"]
        try:
            code = main(argv)
        except _ReachedRunError:
            accepted.append(value)
            continue
        except Exception as e:  # a traceback: the defect looked for
            defects.append(f"{value[:40]!r}: {type(e).__name__}: {e}"[:300])
            continue
        err = capsys.readouterr().err
        if code != 2 or err.count("\n") != 1 or ": error: " not in err:
            defects.append(f"{value[:40]!r}: exit {code}, stderr {err[:200]!r}")
        elif sorted(p.name for p in Path(".").iterdir()):
            defects.append(f"{value[:40]!r}: refused but left {sorted(Path('.').iterdir())}")
    capsys.readouterr()
    assert not defects, "\n".join(defects)
    unreviewed = [v for v in accepted if (command, option, v) not in ACCEPTED]
    assert not unreviewed, f"{command} {option} accepts {[v[:40] for v in unreviewed]}"
