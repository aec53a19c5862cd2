"""Run records: bit-identical NPZ, strict JSON, umask-respecting files, all-or-nothing folders."""

from __future__ import annotations

import json
import os
import stat
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments.records import (
    TRAJECTORY_SCHEMA,
    OutputFolderError,
    check_out,
    read_json,
    read_npz,
    run_folder,
    to_jsonable,
    write_json,
    write_npz,
)


@pytest.fixture
def umask_022():
    """Run with the usual umask 022 (files 0644, folders 0755), restored afterwards."""
    old = os.umask(0o022)
    try:
        yield
    finally:
        os.umask(old)


def _mode(path: Path) -> int:
    return stat.S_IMODE(path.stat().st_mode)


def _siblings(folder: Path) -> list[str]:
    return sorted(p.name for p in folder.iterdir())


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


def test_npz_schema_is_enforced(tmp_path):
    full = {k: np.zeros(1) for k in TRAJECTORY_SCHEMA}
    write_npz(tmp_path / "ok.npz", TRAJECTORY_SCHEMA, **full)
    with pytest.raises(ValueError, match=r"missing \['t'\], undocumented \['time'\]"):
        write_npz(
            tmp_path / "bad.npz",
            TRAJECTORY_SCHEMA,
            **{("time" if k == "t" else k): v for k, v in full.items()},
        )
    assert not (tmp_path / "bad.npz").exists()


def test_json_is_strict_and_maps_nonfinite_to_null(tmp_path):
    data = {
        "x": np.float64(0.1),
        "v": np.arange(3),
        "nested": {"t": (1, 2), "a": np.array([1.0, np.nan, -np.inf])},
        "nan": float("nan"),
        "inf": np.float32("inf"),
        "flag": np.bool_(True),
        "path": Path("runs/plan"),
    }
    path = write_json(tmp_path / "r.json", data)

    def reject(name):
        raise AssertionError(f"non-standard JSON constant {name}")

    strict = json.loads(path.read_text(), parse_constant=reject)
    assert (
        strict
        == read_json(path)
        == {
            "x": 0.1,
            "v": [0, 1, 2],
            "nested": {"t": [1, 2], "a": [1.0, None, None]},
            "nan": None,
            "inf": None,
            "flag": True,
            "path": "runs/plan",
        }
    )
    assert to_jsonable([np.nan, 2]) == [None, 2]
    assert _siblings(tmp_path) == ["r.json"]  # the atomic write leaves no temporary file


def test_files_and_folders_respect_the_umask(tmp_path, umask_022):
    """Reference: umask 022 gives 0644 files and 0755 folders (what ``touch``/``mkdir`` give)."""
    with run_folder(tmp_path / "run") as tmp:
        write_json(tmp / "results.json", {"a": 1})
        write_npz(tmp / "trajectory.npz", t=np.zeros(2))
    run = tmp_path / "run"
    assert _mode(run) == 0o755
    assert _mode(run / "results.json") == 0o644
    assert _mode(run / "trajectory.npz") == 0o644
    os.umask(0o077)
    write_json(tmp_path / "private.json", {})
    assert _mode(tmp_path / "private.json") == 0o600


def test_run_folder_creates_out_only_at_the_end(tmp_path):
    out = tmp_path / "a" / "b" / "run"
    with run_folder(out) as tmp:
        assert tmp.parent == out.parent and tmp.name.startswith("run.tmp-")
        assert not out.exists()
        (tmp / "f.txt").write_text("new")
    assert (out / "f.txt").read_text() == "new"
    assert _siblings(out.parent) == ["run"]


def test_run_folder_fills_an_existing_empty_folder(tmp_path):
    (tmp_path / "run").mkdir()
    with run_folder(tmp_path / "run") as tmp:
        (tmp / "f.txt").write_text("new")
    assert _siblings(tmp_path / "run") == ["f.txt"]
    assert _siblings(tmp_path) == ["run"]


def _old_run(tmp_path: Path) -> Path:
    out = tmp_path / "run"
    out.mkdir()
    (out / "old.txt").write_text("old")
    return out


def test_run_folder_refuses_a_nonempty_folder_without_overwrite(tmp_path):
    out = _old_run(tmp_path)
    with pytest.raises(OutputFolderError, match="is not empty; pass --overwrite"):
        with run_folder(out):
            raise AssertionError("the block must not run")
    assert _siblings(out) == ["old.txt"] and _siblings(tmp_path) == ["run"]


def test_overwrite_replaces_only_after_the_new_run_is_complete(tmp_path):
    out = _old_run(tmp_path)
    with run_folder(out, overwrite=True) as tmp:
        (tmp / "new.txt").write_text("new")
        assert _siblings(out) == ["old.txt"]  # still the old run while the new one works
    assert _siblings(out) == ["new.txt"]
    assert _siblings(tmp_path) == ["run"]  # neither the temporary nor the old folder is left


@pytest.mark.parametrize("exc", [RuntimeError, KeyboardInterrupt])
def test_interrupted_run_leaves_the_old_folder_and_no_temporary(tmp_path, exc):
    out = _old_run(tmp_path)
    with pytest.raises(exc):
        with run_folder(out, overwrite=True) as tmp:
            (tmp / "half.txt").write_text("half")
            raise exc()
    assert _siblings(out) == ["old.txt"] and (out / "old.txt").read_text() == "old"
    assert _siblings(tmp_path) == ["run"]


def test_out_filled_during_the_run_keeps_both(tmp_path):
    """Someone else writes --out while the run works: neither run is lost."""
    out = tmp_path / "run"
    with pytest.raises(OutputFolderError, match="filled by someone else.*finished run is in"):
        with run_folder(out) as tmp:
            (tmp / "mine.txt").write_text("mine")
            out.mkdir()
            (out / "theirs.txt").write_text("theirs")
    assert _siblings(out) == ["theirs.txt"] and _siblings(tmp) == ["mine.txt"]


def test_interrupted_run_removes_the_parents_it_created(tmp_path):
    with pytest.raises(KeyboardInterrupt):
        with run_folder(tmp_path / "a" / "b" / "run"):
            raise KeyboardInterrupt
    assert _siblings(tmp_path) == []


@pytest.mark.parametrize(
    "name, match",
    [
        ("", "empty string"),
        ("afile", "exists and is not a folder"),
        ("afile/sub", "lies below .*afile', a file"),
    ],
)
def test_check_out_rejects(tmp_path, monkeypatch, name, match):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "afile").write_text("")
    with pytest.raises(OutputFolderError, match=match):
        check_out(name)
    with pytest.raises(OutputFolderError, match=match):
        with run_folder(name):
            raise AssertionError("the block must not run")
    assert _siblings(tmp_path) == ["afile"]


def _root_writes_anyway(folder: Path) -> bool:
    probe = folder / "probe"
    try:
        probe.mkdir()
    except OSError:
        return False
    probe.rmdir()
    return True


def test_read_only_parent(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o555)
    try:
        if _root_writes_anyway(ro):
            pytest.skip("permission bits do not bind this user (root)")
        with pytest.raises(OutputFolderError, match="cannot write to .*Permission denied"):
            with run_folder(ro / "run"):
                raise AssertionError("the block must not run")
        assert _siblings(ro) == []
    finally:
        ro.chmod(0o755)


@pytest.mark.skipif(not Path("/sys/kernel").is_dir(), reason="needs Linux sysfs")
def test_unwritable_location_even_for_root():
    """sysfs refuses new folders to every user, root included."""
    assert sys.platform.startswith("linux")
    with pytest.raises(OutputFolderError, match="cannot write to '/sys'"):
        with run_folder("/sys/brachiation-test-run"):
            raise AssertionError("the block must not run")
    assert not Path("/sys/brachiation-test-run").exists()


# --- --out checks at their documented bounds (mutation pass)


def test_overwrite_never_replaces_a_file(tmp_path):
    """``--overwrite`` replaces a finished *folder*; a file named by ``--out`` is kept."""
    f = tmp_path / "notes.txt"
    f.write_text("mine")
    with pytest.raises(OutputFolderError, match="exists and is not a folder"):
        check_out(f, overwrite=True)
    with pytest.raises(OutputFolderError, match="exists and is not a folder"):
        with run_folder(f, overwrite=True):
            raise AssertionError("the block must not run")
    assert f.read_text() == "mine" and _siblings(tmp_path) == ["notes.txt"]


def test_name_length_leaves_room_for_the_siblings(tmp_path):
    """Each name at most NAME_MAX - 24 bytes (room for ``.tmp-XXXXXXXX``, ``.partial``,
    ``.lock``); that longest name works end to end, one byte more is refused."""
    name_max = os.pathconf(tmp_path, "PC_NAME_MAX")
    ok, long = tmp_path / ("r" * (name_max - 24)), tmp_path / ("r" * (name_max - 23))
    with pytest.raises(OutputFolderError, match=f"each name at most {name_max - 24} bytes"):
        check_out(long)
    with run_folder(ok) as tmp:
        assert len(tmp.name) == name_max - 24 + len(".tmp-") + 8 <= name_max
        (tmp / "f.txt").write_text("x")
    assert _siblings(tmp_path) == [ok.name]


def test_out_above_the_working_folder_is_refused(tmp_path, monkeypatch):
    """An absolute or relative ancestor of the working folder (``--overwrite`` would rename
    the folder the user works in away)."""
    work = tmp_path / "a" / "b"
    work.mkdir(parents=True)
    (work / "keep.txt").write_text("keep")
    monkeypatch.chdir(work)
    for out in (tmp_path / "a", tmp_path, "../../a", work):
        with pytest.raises(OutputFolderError, match="is the working folder or above it"):
            with run_folder(out, overwrite=True):
                raise AssertionError("the block must not run")
    assert (work / "keep.txt").read_text() == "keep" and _siblings(tmp_path) == ["a"]


# --- the lock and stale siblings (mutation pass)


@pytest.mark.parametrize("content", ["own pid", "", "not a pid\n"])
def test_lock_of_no_live_other_process_is_taken_over(tmp_path, content):
    """A lock holding this process's pid (a killed run's pid reused, as in a container where
    every run is the same pid), nothing (killed between creating and writing it) or garbage
    belongs to no live run: it is taken over, and removed at the end."""
    out = tmp_path / "run"
    (tmp_path / "run.lock").write_text(str(os.getpid()) if content == "own pid" else content)
    with run_folder(out) as tmp:
        assert (tmp_path / "run.lock").read_text() == str(os.getpid())
        (tmp / "f.txt").write_text("x")
    assert _siblings(tmp_path) == ["run"] and _siblings(out) == ["f.txt"]


def test_stale_cleanup_removes_only_temporary_folders(tmp_path, capsys):
    """After a killed run only ``<out>.tmp-*`` go; a resumable ``<out>.partial`` and the
    user's ``<out>2`` / ``<out>.tmp`` stay."""
    for name in ("run.tmp-deadbeef", "run.partial", "run2", "run.tmp"):
        (tmp_path / name).mkdir()
        (tmp_path / name / "f.json").write_text("{}")
    (tmp_path / "run.lock").write_text("0")
    with run_folder(tmp_path / "run") as tmp:
        (tmp / "a.txt").write_text("done")
    assert "removing 1 stale temporary folder(s)" in capsys.readouterr().out
    assert _siblings(tmp_path) == ["run", "run.partial", "run.tmp", "run2"]
    assert all((tmp_path / n / "f.json").exists() for n in ("run.partial", "run2", "run.tmp"))


def test_interrupt_while_taking_the_lock_removes_the_parents_it_created(tmp_path, monkeypatch):
    import experiments.records as records

    def interrupted(path):
        raise KeyboardInterrupt

    monkeypatch.setattr(records, "_acquire_lock", interrupted)
    with pytest.raises(KeyboardInterrupt):
        with run_folder(tmp_path / "a" / "b" / "run"):
            raise AssertionError("the block must not run")
    assert _siblings(tmp_path) == []


def test_failed_final_rename_restores_the_old_run(tmp_path, monkeypatch):
    """``--overwrite``: if the new folder cannot be renamed into place, the old run is put
    back and the finished one is kept where the message says."""
    out = _old_run(tmp_path)
    real = os.rename

    def rename(src, dst):
        if Path(src).name.startswith("run.tmp-") and Path(dst) == out:
            raise OSError(28, "No space left on device")
        real(src, dst)

    monkeypatch.setattr(os, "rename", rename)
    with pytest.raises(OutputFolderError, match="cannot rename the finished run.*it is in") as e:
        with run_folder(out, overwrite=True) as tmp:
            (tmp / "new.txt").write_text("new")
    monkeypatch.undo()
    assert _siblings(out) == ["old.txt"] and (out / "old.txt").read_text() == "old"
    assert str(tmp) in str(e.value) and _siblings(tmp) == ["new.txt"]
    assert _siblings(tmp_path) == sorted(["run", tmp.name])  # no .old-*, no .lock


# --- records: numpy scalars, failed writes, extra arrays (mutation pass)


def test_numpy_scalars_become_json_numbers(tmp_path):
    data = {"i": np.int64(3), "u": np.uint8(7), "f": np.float32(0.5), "b": np.bool_(False),
            "inf": np.float64("-inf")}  # fmt: skip
    path = write_json(tmp_path / "r.json", data)
    assert json.loads(path.read_text()) == {"i": 3, "u": 7, "f": 0.5, "b": False, "inf": None}
    assert path.read_text().count("null") == 1


def test_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = write_npz(tmp_path / "r.npz", t=np.arange(3.0))
    before = path.read_bytes()

    def disk_full(fh, **arrays):
        fh.write(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(np, "savez", disk_full)
    with pytest.raises(OSError, match="No space left"):
        write_npz(path, t=np.arange(5.0))
    assert path.read_bytes() == before and _siblings(tmp_path) == ["r.npz"]


def test_npz_schema_refuses_an_undocumented_extra_array(tmp_path):
    full = {k: np.zeros(1) for k in TRAJECTORY_SCHEMA}
    with pytest.raises(ValueError, match=r"missing \[\], undocumented \['extra'\]"):
        write_npz(tmp_path / "bad.npz", TRAJECTORY_SCHEMA, **full, extra=np.zeros(1))
    assert not (tmp_path / "bad.npz").exists()


# --- mutation pass: the free-space floor and the schema's missing arrays ----------------------------------


def test_a_run_needs_16_mib_free_before_it_starts(tmp_path, monkeypatch):
    """MIN_FREE_BYTES (16 MiB, its comment): 15 MiB free is refused before the block runs and
    leaves nothing; exactly 16 MiB is enough."""
    import shutil
    from collections import namedtuple

    usage = namedtuple("usage", "total used free")
    free = {"bytes": 15 * 2**20}
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage(2**40, 0, free["bytes"]))
    out = tmp_path / "run"
    with pytest.raises(OutputFolderError, match="only 15.0 MiB free .* at least 16 MiB"):
        with run_folder(out):
            raise AssertionError("the run started")
    assert _siblings(tmp_path) == []
    free["bytes"] = 16 * 2**20
    with run_folder(out) as tmp:
        (tmp / "a.txt").write_text("a")
    assert _siblings(tmp_path) == ["run"]


def test_npz_schema_refuses_a_missing_array(tmp_path):
    """Exactly the documented arrays: one left out (no extra) is refused as well."""
    full = {k: np.zeros(1) for k in TRAJECTORY_SCHEMA if k != "plan_dt"}
    with pytest.raises(ValueError, match=r"missing \['plan_dt'\], undocumented \[\]"):
        write_npz(tmp_path / "bad.npz", TRAJECTORY_SCHEMA, **full)
    assert not (tmp_path / "bad.npz").exists()


def test_an_existing_run_that_cannot_be_renamed_is_refused_before_the_block_runs(
    tmp_path, monkeypatch
):
    """--overwrite renames the finished run aside at the end; if that rename fails (a
    read-only or immutable folder), the run is refused on entry, without root (the chattr test
    of test_cli needs it), and the old run is left as it was."""
    import errno

    from experiments import records

    out = tmp_path / "run"
    out.mkdir()
    (out / "results.json").write_text("{}")
    real = records.os.rename

    def rename(src, dst):
        if Path(src) == out:
            raise PermissionError(errno.EPERM, "Operation not permitted")
        return real(src, dst)

    monkeypatch.setattr(records.os, "rename", rename)
    ran = False
    with pytest.raises(records.OutputFolderError, match="cannot be replaced"):
        with records.run_folder(out, overwrite=True):
            ran = True
    assert not ran
    assert (out / "results.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["run"]
