"""Fuzz the loaders: every member or leaf of a real file corrupted many ways, each loaded in a
child process (a crash is seen, not suffered).

A case passes if loading raises a ``ValueError`` or if the loaded object works: an LWPR model
predicts finite values and Jacobians and takes an update; an agent runs 30 control steps on
the env with finite actions and its models predict finite values. A crash, a hang, another
exception, or a non-finite number is a defect. The counts measured are in
docs/untrusted_input.md. Slow (about 40 s): ``pytest -m slow -s tests/test_fuzz_files.py``.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import textwrap
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from helpers import phase1_agent

from agents.learning.lwpr import LWPR

pytestmark = pytest.mark.slow

#: Per-member corruptions of an ``.npz`` (each applied where it makes a different array).
NPZ_MUTATIONS = {
    "nan": lambda a, rng: np.full(a.shape, np.nan),
    "negative": lambda a, rng: -np.abs(a.astype(float)) - 1,
    "huge": lambda a, rng: np.full(a.shape, 1e300),
    "zero": lambda a, rng: np.zeros_like(a),
    "transposed": lambda a, rng: a.T.copy() if a.ndim > 1 else a[::-1].copy(),
    "one fewer row": lambda a, rng: a[:-1].copy() if a.ndim and a.shape[0] else a,
    "integers": lambda a, rng: a.astype(np.int64),
    "scalar": lambda a, rng: np.array(3),
    "text": lambda a, rng: np.array(["x"] * max(1, a.size)),
    "noise": lambda a, rng: a + rng.normal(size=a.shape) if a.dtype.kind == "f" else a + 1,
}
#: Values a JSON leaf is replaced by.
JSON_VALUES = [float("nan"), float("inf"), -1, 0, 10**12, "abc", None, [], {}, True,
               [99, 100], [-1], [1e300]]  # fmt: skip

_CHILD = textwrap.dedent(
    """
    import resource, sys
    import numpy as np
    resource.setrlimit(resource.RLIMIT_AS, (3 * 2**30, 3 * 2**30))  # bounded memory
    kind, paths = sys.argv[1], sys.argv[2:]

    def lwpr(path):
        from agents.learning.lwpr import LWPR
        m = LWPR.load(path)
        rng = np.random.default_rng(0)
        for _ in range(5):
            x = rng.normal(size=m.n_in)
            y, J = m.predict_J(x)
            if not (np.all(np.isfinite(m.predict(x))) and np.all(np.isfinite(J))):
                return "non-finite prediction"
        m.update(rng.normal(size=m.n_in), np.zeros(m.n_out))
        return "ok"

    def agent(path):
        import gymnasium as gym
        import brachiation_env
        from agents.brachiation.learning import ILQGLDAgent
        env = gym.make("brachiation_env/VSABrachiator-v0")
        ag = ILQGLDAgent.load(path, env=env)
        obs, _ = env.reset(seed=0, options={"phase": ag.phases[0]})
        state = None
        for _ in range(30):
            a, state = ag.predict(obs, state)
            if not np.all(np.isfinite(a)):
                return "non-finite action"
            obs, r, term, trunc, _ = env.step(a)
            if term or trunc:
                break
        for m in ag.models.values():
            if not np.all(np.isfinite(m.predict(np.zeros(getattr(m, "n_z", m.n_in))))):
                return "non-finite model"
        return "ok"

    for p in paths:
        try:
            out = {"lwpr": lwpr, "agent": agent}[kind](p)
        except ValueError:
            out = "refused"
        except Exception as e:
            out = f"{type(e).__name__}: {e}"[:300]
        print(p, "\\t", out, sep="", flush=True)
    """
)


def _load_all(kind: str, paths: list[str]) -> Counter:
    """Outcome of every path: ``refused``, ``ok`` or the defect (a crash ends its batch)."""
    outcomes: dict[str, str] = {}
    todo = list(paths)
    while todo:
        r = subprocess.run(
            [sys.executable, "-c", _CHILD, kind, *todo],
            capture_output=True, text=True, timeout=1800,
        )  # fmt: skip
        done = dict(line.split("\t", 1) for line in r.stdout.splitlines() if "\t" in line)
        outcomes.update(done)
        todo = todo[len(done) :]
        if todo:  # the next case ended the child
            outcomes[todo.pop(0)] = f"crash (exit {r.returncode}): {r.stderr[-300:]}"
    defects = {p: o for p, o in outcomes.items() if o not in ("refused", "ok")}
    assert not defects, f"{len(defects)} of {len(paths)} cases: {list(defects.items())[:10]}"
    return Counter(outcomes.values())


def _members(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def test_every_member_of_an_lwpr_file_corrupted(tmp_path):
    rng = np.random.default_rng(0)
    m = LWPR(6, 2, init_D=np.eye(6) * 5)
    X = rng.normal(size=(400, 6))
    for x in X:
        m.update(x, np.array([np.sin(x[0]), x[1] * x[2]]))
    src = tmp_path / "model.npz"
    m.save(src)
    members = _members(src)
    paths = []
    for key in sorted(members):
        for name, mutate in NPZ_MUTATIONS.items():
            bad = dict(members)
            try:
                bad[key] = mutate(members[key], rng)
            except (TypeError, ValueError, IndexError):  # e.g. text made negative: skipped
                continue
            p = tmp_path / f"{key}.{name}.npz"
            with open(p, "wb") as fh:
                np.savez(fh, **bad)  # type: ignore[arg-type]
            paths.append(str(p))
    raw = src.read_bytes()
    for i in range(40):  # random bytes flipped (zip structure, headers, data)
        b = bytearray(raw)
        for j in rng.integers(0, len(b), size=rng.integers(1, 20)):
            b[j] = rng.integers(0, 256)
        (tmp_path / f"bytes{i}.npz").write_bytes(bytes(b))
        paths.append(str(tmp_path / f"bytes{i}.npz"))
    for cut in (0, 10, 100, len(raw) // 2, len(raw) - 5):
        (tmp_path / f"cut{cut}.npz").write_bytes(raw[:cut])
        paths.append(str(tmp_path / f"cut{cut}.npz"))
    counts = _load_all("lwpr", paths)
    print(f"LWPR file: {len(paths)} cases, {dict(counts)}")
    assert counts["refused"] > len(paths) / 2  # most corruptions are caught, not tolerated


def test_every_leaf_of_an_agent_file_corrupted(tmp_path):
    agent = phase1_agent(20)
    agent.save(tmp_path / "agent")
    meta = json.loads((tmp_path / "agent" / "agent.json").read_text())

    def leaves(node, path=()):
        if isinstance(node, dict):
            for k, v in node.items():
                yield from leaves(v, (*path, k))
        elif isinstance(node, list) and node and not all(isinstance(x, (int, float)) for x in node):
            for i, v in enumerate(node):
                yield from leaves(v, (*path, i))
        else:
            yield path

    paths = []
    for n_leaf, path in enumerate(leaves(meta)):
        for n_value, value in enumerate(JSON_VALUES):
            bad = json.loads(json.dumps(meta))
            node = bad
            for key in path[:-1]:
                node = node[key]
            node[path[-1]] = value
            folder = tmp_path / f"a{n_leaf}_{n_value}"
            shutil.copytree(tmp_path / "agent", folder)
            (folder / "agent.json").write_text(json.dumps(bad))
            paths.append(str(folder))
    counts = _load_all("agent", paths)
    print(f"agent.json: {len(paths)} cases, {dict(counts)}")
    assert counts["refused"] > len(paths) / 2
