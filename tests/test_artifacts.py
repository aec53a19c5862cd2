"""Every kind of corrupt file the loaders meet: one clear error, no crash, no hang, bounded memory.

The corruptions are those a crafted or damaged file carries (truncated, empty, not a zip,
missing member, pickled object member, complex dtype, broadcastable mis-shapes, NaN/inf,
negative and huge counts, projections beyond the inputs, a metric that is not positive
definite, a zip bomb); each must give an :class:`agents.artifacts.ArtifactError` (a
``ValueError``) naming the file and what was wrong, before any compiled kernel sees the data.
"""

from __future__ import annotations

import dataclasses
import io
import json
import math
import zipfile
from pathlib import Path

import numpy as np
import pytest
from helpers import phase1_agent

from agents.artifacts import ArtifactError, NpzReader, read_json_file
from agents.learning.lwpr import LWPR

# ---- a real model and a rewriter ----------------------------------------------------------


@pytest.fixture(scope="module")
def model_file(tmp_path_factory) -> Path:
    """An LWPR model (3 inputs, 2 outputs, 300 updates, seed 0) saved by ``LWPR.save``."""
    rng = np.random.default_rng(0)
    m = LWPR(3, 2, init_D=np.eye(3) * 5)
    X = rng.normal(size=(300, 3))
    Y = np.c_[np.sin(X[:, 0]), X[:, 1] * X[:, 2]]
    for x, y in zip(X, Y, strict=True):
        m.update(x, y)
    path = tmp_path_factory.mktemp("lwpr") / "model.npz"
    m.save(path)
    return path


def _members(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files}


def _rewrite(src: Path, dst: Path, **changes: object) -> Path:
    """``src`` with members replaced (a value), removed (``None``) or added."""
    arrays = _members(src)
    for k, v in changes.items():
        k = k.replace("__", ".")
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v  # type: ignore[assignment]
    with open(dst, "wb") as fh:
        np.savez(fh, **arrays)
    return dst


def test_round_trip_is_exact(model_file):
    m = LWPR.load(model_file)
    x = np.array([0.1, -0.2, 0.3])
    assert m.num_rfs.tolist() == [int(v) for v in m.num_rfs]
    LWPR.load(model_file).predict(x)  # the kernels accept what the checks accept
    assert np.array_equal(m.predict(x), LWPR.load(model_file).predict(x))


def _nreg(path: Path, value: int) -> np.ndarray:
    a = _members(path)["sub0.nReg"].copy()
    a[0] = value
    return a


def _field(path: Path, name: str, index: tuple, value: float) -> np.ndarray:
    a = _members(path)[name].astype(float).copy()
    a[index] = value
    return a


CASES = {
    "projections beyond the inputs (the segfault)": (
        lambda p: {"sub0__nReg": _nreg(p, 10**6)}, "nReg must be in"),
    "zero projections": (lambda p: {"sub0__nReg": _nreg(p, 0)}, "nReg must be in"),
    "NaN centre": (lambda p: {"sub0__c": _field(p, "sub0.c", (0, 0), np.nan)}, "finite"),
    "infinite slope": (lambda p: {"sub1__slope": _field(p, "sub1.slope", (2, 1), np.inf)}, "finite"),
    "metric not positive definite": (
        lambda p: {"sub0__D": _field(p, "sub0.D", (0, 0, 0), -1.0)}, "positive definite"),
    "metric not symmetric": (
        lambda p: {"sub0__D": _field(p, "sub0.D", (0, 0, 1), 3.0)}, "not symmetric"),
    "negative count": (lambda p: {"sub0__num_rfs": np.array(-1)}, "must be in"),
    "count of 10**12": (lambda p: {"sub0__num_rfs": np.array(10**12)}, "must be in"),
    "count above the arrays": (lambda p: {"sub0__num_rfs": np.array(52)}, "shape"),
    "broadcastable mis-shape": (lambda p: {"sub0__c": _members(p)["sub0.c"][:1]}, "shape"),
    "complex dtype": (
        lambda p: {"sub0__U": _members(p)["sub0.U"].astype(complex)}, "real floats"),
    "missing member": (lambda p: {"sub1__P": None}, "missing"),
    "flag not 0/1": (lambda p: {"sub0__full": _members(p)["sub0.full"] * 0 + 7}, "0 or 1"),
    "negative variance": (
        lambda p: {"var_x": _members(p)["var_x"] * 0 - 1.0}, ">= 0"),
    "bad hyperparameter": (lambda p: {"hp__w_gen": np.array(-3.0)}, "hyperparameter"),
    "text where a number is": (lambda p: {"n_in": np.array("abc")}, "integers"),
    "not an LWPR file": (lambda p: {"format": np.array("something")}, "is not an"),
    "other format version": (lambda p: {"format_version": np.array(99)}, "format_version"),
    "huge declared dimension": (lambda p: {"n_in": np.array(10**9)}, "must be in"),
    # from tests/test_fuzz_files.py: a division by zero in update, non-finite predictions
    "zero forgetting factor": (
        lambda p: {"sub0__lambda": _field(p, "sub0.lambda", (0, 0), 0.0)}, "forgetting factors"),
    "huge projection": (
        lambda p: {"sub0__U": _field(p, "sub0.U", (0, 0, 0), 1e300)}, "U has values beyond"),
}  # fmt: skip


@pytest.mark.parametrize("case", sorted(CASES))
def test_corrupt_member_is_refused(model_file, tmp_path, case):
    make, match = CASES[case]
    bad = _rewrite(model_file, tmp_path / "bad.npz", **make(model_file))
    with pytest.raises(ArtifactError, match=match) as err:
        LWPR.load(bad)
    assert str(bad) in str(err.value)


def test_pickled_object_member_is_refused_without_running_it(model_file, tmp_path):
    arrays = _members(model_file)
    arrays["sub0.c"] = np.array([object()], dtype=object)
    bad = tmp_path / "pickle.npz"
    with open(bad, "wb") as fh:
        np.savez(fh, **arrays)  # allow_pickle on save: an object member holds a pickle
    with pytest.raises(ArtifactError, match="cannot be read"):
        LWPR.load(bad)


@pytest.mark.parametrize("how", ["truncated", "empty", "not a zip", "missing", "folder"])
def test_damaged_files_are_refused(model_file, tmp_path, how):
    path = tmp_path / "m.npz"
    data = model_file.read_bytes()
    if how == "truncated":
        path.write_bytes(data[: len(data) // 2])
    elif how == "empty":
        path.write_bytes(b"")
    elif how == "not a zip":
        path.write_text("hello")
    elif how == "folder":
        path.mkdir()
    with pytest.raises(ArtifactError):
        LWPR.load(path)


def test_zip_bomb_is_refused_before_inflating(tmp_path):
    """A member declaring 300 MB (compressed to a few hundred kB) is refused unread."""
    bomb = tmp_path / "bomb.npz"
    header = io.BytesIO()
    n = 300 * 2**20 // 8
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": (n,)}
    )
    chunk = bytes(2**20)
    with zipfile.ZipFile(bomb, "w", zipfile.ZIP_DEFLATED) as z:
        with z.open("format.npy", "w", force_zip64=True) as fh:
            fh.write(header.getvalue())
            for _ in range(300):
                fh.write(chunk)
    assert bomb.stat().st_size < 2 * 2**20
    with pytest.raises(ArtifactError, match="declares"):
        LWPR.load(bomb)


def test_non_npy_member_is_refused(tmp_path):
    path = tmp_path / "x.npz"
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("payload.pkl", b"cos\nsystem\n(S'echo hi'\ntR.")
    with pytest.raises(ArtifactError, match="not .npy"):
        NpzReader(path)


def test_read_json_file_errors(tmp_path):
    p = tmp_path / "a.json"
    p.write_text("{")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        read_json_file(p)
    p.write_text("[1]")
    with pytest.raises(ArtifactError, match="JSON dict"):
        read_json_file(p)
    with pytest.raises(ArtifactError, match="does not exist"):
        read_json_file(tmp_path / "none.json")


# ---- the agent folder ---------------------------------------------------------------------


@pytest.fixture
def agent_dir(tmp_path, model_file) -> Path:
    """An agent folder: a phase-1 LWPR model and a feedback law (16-dim state, zero gains)."""
    agent = phase1_agent(5, LWPR.load(model_file))
    agent.save(tmp_path / "agent")
    return tmp_path / "agent"


def test_agent_round_trip(agent_dir):
    from agents.brachiation.learning import ILQGLDAgent

    a = ILQGLDAgent.load(agent_dir)
    assert a.phases == (1,) and a.laws[1].u[0].shape == (5, 2)


def _edit_meta(folder: Path, **changes: object) -> None:
    meta = json.loads((folder / "agent.json").read_text())
    meta.update(changes)
    (folder / "agent.json").write_text(json.dumps(meta))


@pytest.mark.parametrize(
    "change, match",
    [
        ({"phases": [1.7]}, "'phases' must be"),
        ({"phases": [7]}, "'phases' must be"),
        ({"phases": []}, "'phases' must be"),
        ({"bars": "abc"}, "'bars' must be"),
        ({"bars": [0.4, None]}, "'bars' must be"),
        ({"seed": -1}, "'seed' must be"),
        ({"num_timesteps": "x"}, "'num_timesteps' must be"),
        ({"settings": {"loop": {"n_pretrain": -5}}}, "'settings'"),
        ({"settings": 3}, "'settings'"),
    ],
)
def test_agent_meta_is_checked(agent_dir, change, match):
    from agents.brachiation.learning import ILQGLDAgent

    _edit_meta(agent_dir, **change)
    with pytest.raises(ArtifactError, match=match):
        ILQGLDAgent.load(agent_dir)


@pytest.mark.parametrize(
    "path, value, match",
    [  # from a fuzz of every agent.json leaf: these raised TypeError/OverflowError, or loaded
        # and indexed past the residual's arrays (docs/untrusted_input.md)
        (("rows",), -1, r"'rows' must be a list"),
        (("rows",), [99], r"rows must be distinct ints in \[0, 7\]"),
        (("servo_rows",), None, r"'servo_rows' must be a list"),
        (("features",), True, r"'features' must be a list"),
        (("inputs",), [1e300], r"'inputs\[0\]' must be an integer"),
        (("inputs",), [0, 30], r"inputs must be distinct ints in \[0, 11\]"),
        (("servo_inputs",), "abc", r"'servo_inputs' must be a list"),
        (("cutoff",), [], r"'cutoff' must be a number"),
        (("norm_in",), [1.0, 2.0], r"norm_in must be 12 finite scales"),
        (("init_D",), [-1.0], r"init_D must be one or 6 finite metrics > 0"),
        (("loop", "fallback"), "abc", r"'loop.fallback' must be true or false"),
        (("loop", "seed"), 1.5, r"'loop.seed' must be an integer"),
        (("optimum_planner",), 3, r"'optimum_planner' must be an object \(PlannerSettings\)"),
        (("init_D",), "x", r"'init_D' must be float or tuple"),
        (("optimum_planner", "multistart", "keep"), "x", r"'optimum_planner.multistart.keep'"),
        (("unknown_key",), 1, r"an object with keys of"),
    ],
)
def test_agent_settings_are_decoded_by_type(agent_dir, path, value, match):
    from agents.brachiation.learning import ILQGLDAgent

    meta = json.loads((agent_dir / "agent.json").read_text())
    node = meta["settings"]
    for key in path[:-1]:
        node = node[key]
    node[path[-1]] = value
    (agent_dir / "agent.json").write_text(json.dumps(meta))
    with pytest.raises(ArtifactError, match=match):
        ILQGLDAgent.load(agent_dir)


def test_agent_for_other_bars_is_refused_with_an_env(agent_dir):
    import gymnasium as gym

    from agents.brachiation.learning import ILQGLDAgent
    from brachiation_env.constants import ENV_ID

    _edit_meta(agent_dir, bars=[0.3, 0.35, 0.4])
    ILQGLDAgent.load(agent_dir)  # without an env: its own bars
    with pytest.raises(ArtifactError, match=r"learned for the bars \[0.3, 0.35, 0.4\]"):
        ILQGLDAgent.load(agent_dir, env=gym.make(ENV_ID))
    _edit_meta(agent_dir, movement=0)
    with pytest.raises(ArtifactError, match="'movement' must be true or false"):
        ILQGLDAgent.load(agent_dir)


def test_agent_meta_nan_bars_and_malformed_json(agent_dir):
    from agents.brachiation.learning import ILQGLDAgent

    text = (agent_dir / "agent.json").read_text().replace('"bars": [', '"bars": [NaN, ', 1)
    (agent_dir / "agent.json").write_text(text)
    with pytest.raises(ArtifactError, match="'bars' must be"):
        ILQGLDAgent.load(agent_dir)
    (agent_dir / "agent.json").write_text("{")
    with pytest.raises(ArtifactError, match="not valid JSON"):
        ILQGLDAgent.load(agent_dir)


@pytest.mark.parametrize(
    "member, value, match",
    [
        ("L", np.zeros((5, 2, 8)), "shape"),
        ("x", np.zeros((3, 16)), "'x' must be"),
        ("u", np.full((5, 2), np.nan), "finite"),
        ("dt", np.array([-0.01]), "dt must be > 0"),
        ("u_max", np.array([9.0, 9.0]), "command box"),
        ("u", np.zeros((5, 2), dtype=complex), "real floats"),
    ],
)
def test_agent_law_is_checked(agent_dir, member, value, match):
    from agents.brachiation.learning import ILQGLDAgent

    law = agent_dir / "law_phase1.npz"
    _rewrite(law, law, **{member: value})
    with pytest.raises(ArtifactError, match=match):
        ILQGLDAgent.load(agent_dir)


def test_probe_answers_or_names_the_path(tmp_path):
    """``probe``: what is at a path, or one ``ArtifactError`` where Python 3.11's
    ``Path.exists`` raises (a name longer than NAME_MAX, a NUL); messages cut long paths."""
    from agents.artifacts import ArtifactError, probe, shown

    (tmp_path / "f").write_text("x")
    assert [probe(tmp_path / n) for n in ("f", "missing", "f/below")] == [
        "file", "missing", "missing"
    ]  # fmt: skip
    assert probe(tmp_path) == "dir" and probe("/dev/null") == "other"
    long = tmp_path / ("x" * 5000)
    with pytest.raises(
        ArtifactError, match=r"cannot look at .*\(\d+ characters\): File name too long"
    ):
        probe(long)
    with pytest.raises(ArtifactError, match="cannot look at 'a\\\\x00b'"):
        probe("a\x00b")
    assert shown("abc") == "'abc'" and len(shown(long)) < 160


# --- the reader's documented bounds, kinds, shapes and finiteness (mutation pass)


def _npz(path: Path, **arrays: np.ndarray) -> Path:
    with open(path, "wb") as fh:
        np.savez(fh, **arrays)
    return path


def test_file_of_exactly_max_bytes_is_read_one_byte_more_is_refused(tmp_path):
    p = tmp_path / "a.json"
    p.write_text('{"a": 1}')  # 8 bytes
    assert read_json_file(p, max_bytes=8) == {"a": 1}
    with pytest.raises(ArtifactError, match="has 8 bytes; at most 7 allowed"):
        read_json_file(p, max_bytes=7)


def test_json_file_not_utf8_or_nested_too_deeply_is_one_artifact_error(tmp_path):
    p = tmp_path / "a.json"
    p.write_bytes(b'{"a": "\xff"}')  # 0xff starts no UTF-8 sequence
    with pytest.raises(ArtifactError, match="is not valid JSON"):
        read_json_file(p)
    p.write_text("[" * 5000 + "]" * 5000)  # deeper than the decoder's recursion limit
    with pytest.raises(ArtifactError, match="nested too deeply"):
        read_json_file(p)


def test_a_device_is_not_a_regular_file():
    """``/dev/null`` exists but is a character device (a FIFO would block the read)."""
    with pytest.raises(ArtifactError, match="'/dev/null' is not a regular file"):
        read_json_file("/dev/null")
    with pytest.raises(ArtifactError, match="'/dev/null' is not a regular file"):
        NpzReader("/dev/null")


def test_member_kinds_follow_the_documented_rule(tmp_path):
    """Integers where floats are asked (converted to float64), booleans where integers are
    (converted to int64); booleans are no floats, floats no integers (no silent truncation)."""
    p = _npz(
        tmp_path / "k.npz",
        i=np.array([1, -2], dtype=np.int32),
        b=np.array([True, False]),
        u=np.array([7], dtype=np.uint8),
        f=np.array([2.7, 0.5]),
    )
    with NpzReader(p) as r:
        a = r.array("i", "f")
        assert a.dtype == np.float64 and a.tolist() == [1.0, -2.0]
        b = r.array("b", "i")
        assert b.dtype == np.int64 and b.tolist() == [1, 0]
        u = r.array("u", "i")
        assert u.dtype == np.int64 and u.tolist() == [7]
        with pytest.raises(ArtifactError, match="member 'b' must hold real floats, got dtype bool"):
            r.array("b", "f")
        with pytest.raises(ArtifactError, match="member 'f' must hold integers, got dtype float64"):
            r.array("f", "i")


def test_member_shape_is_exact(tmp_path):
    p = _npz(tmp_path / "s.npz", a=np.zeros((2, 3)), s=np.array(1.0))
    with NpzReader(p) as r:
        assert r.array("a", shape=(2, 3)).shape == (2, 3)
        with pytest.raises(ArtifactError, match=r"must have shape \(3, 2\), got \(2, 3\)"):
            r.array("a", shape=(3, 2))  # same size and ndim, transposed
        with pytest.raises(ArtifactError, match=r"must have shape \(1,\), got \(\)"):
            r.array("s", shape=(1,))


@pytest.mark.parametrize("bad", [np.inf, -np.inf, np.nan])
def test_member_with_any_nonfinite_value_is_refused(tmp_path, bad):
    p = _npz(tmp_path / "n.npz", a=np.array([1.0, bad]))
    with NpzReader(p) as r:
        with pytest.raises(ArtifactError, match="member 'a' must be finite, got NaN or inf"):
            r.array("a")
        kept = r.array("a", finite=False)  # where NaN/inf are allowed they are kept as written
        assert kept[0] == 1.0 and (np.isnan(kept[1]) if np.isnan(bad) else kept[1] == bad)


def test_scalar_bounds_are_inclusive(tmp_path):
    """``scalar(lo, hi)`` accepts the closed interval ``[lo, hi]``."""
    p = _npz(tmp_path / "b.npz", lo=np.array(0), hi=np.array(5), over=np.array(6),
             under=np.array(-1), x=np.array(0.25))  # fmt: skip
    with NpzReader(p) as r:
        assert r.scalar("lo", "i", 0, 5) == 0 and r.scalar("hi", "i", 0, 5) == 5
        assert r.scalar("x", "f", 0.25, 0.25) == 0.25
        with pytest.raises(ArtifactError, match=r"must be in \[0, 5\], got 6"):
            r.scalar("over", "i", 0, 5)
        with pytest.raises(ArtifactError, match=r"must be in \[0, 5\], got -1"):
            r.scalar("under", "i", 0, 5)


# --- decode_dataclass: each annotation's documented rule (mutation pass)


@dataclasses.dataclass(frozen=True)
class _Inner:
    gain: float = 1.0


@dataclasses.dataclass(frozen=True)
class _Record:
    n: int = 0
    flag: bool = False
    scale: float = 1.0
    limit: float = math.inf  # a non-finite default: inf is a legitimate value here
    pair: tuple[float, float] = (0.0, 1.0)
    values: tuple[float, ...] = ()
    inner: _Inner = dataclasses.field(default_factory=_Inner)

    def __post_init__(self) -> None:
        if self.n > 100:
            raise TypeError(f"n must be at most 100, got {self.n}")


def test_decode_dataclass_reads_every_annotation():
    from agents.artifacts import MAX_SEQUENCE, decode_dataclass

    data = {"n": 3, "flag": True, "scale": 2, "limit": math.inf, "pair": [1, 2.5],
            "values": [0.5] * MAX_SEQUENCE, "inner": {"gain": 3.0}}  # fmt: skip
    got = decode_dataclass(_Record, data, "rec.json")
    assert got == _Record(3, True, 2.0, math.inf, (1.0, 2.5), (0.5,) * MAX_SEQUENCE, _Inner(3.0))
    assert type(got.scale) is float


@pytest.mark.parametrize(
    "change, match",
    [
        ({"n": True}, r"'n' must be an int, got True"),  # JSON true is no integer
        ({"n": 1.5}, r"'n' must be an integer, got 1.5"),
        ({"flag": 1}, r"'flag' must be true or false, got 1"),
        ({"scale": math.inf}, r"'scale' must be a finite number, got inf"),
        ({"scale": math.nan}, r"'scale' must be a finite number, got nan"),
        ({"values": [1.0, math.inf]}, r"'values\[1\]' must be a finite number, got inf"),
        ({"inner": {"gain": -math.inf}}, r"'inner.gain' must be a finite number, got -inf"),
        ({"pair": [1.0, 2.0, 3.0]}, r"'pair' must be 2 entries"),
        ({"pair": [1.0]}, r"'pair' must be 2 entries"),
        ({"values": [0.0] * 10_001}, r"'values' must be at most 10000 entries"),
        ({"nn": 1}, r"must be an object with keys of"),
        ({"n": 101}, r"rec.json: _Record: n must be at most 100, got 101"),  # a TypeError
    ],
)
def test_decode_dataclass_refuses_by_the_annotation(change, match):
    from agents.artifacts import decode_dataclass

    with pytest.raises(ArtifactError, match=match):
        decode_dataclass(_Record, change, "rec.json")
