"""Checked reading of the package's files: every member named, typed, shaped and bounded.

Every file the package reads back (LWPR models, agents, feedback laws, JSON records) may come
from someone else. The loaders read them through :class:`NpzReader` and :func:`read_json_file`,
which check, before any array reaches a compiled kernel:

* the file exists, is a regular file and is not larger than ``max_bytes``;
* an ``.npz`` is a zip of ``.npy`` members whose *declared* uncompressed sizes sum to at most
  ``max_bytes`` (a zip bomb is refused before anything is inflated; the zip reader never
  inflates a member past its declared size);
* a member exists, is not an object array (``allow_pickle=False``), has the dtype kind asked
  for (real floats, integers, text), exactly the shape asked for (no broadcasting), and is
  finite where asked;
* a JSON file parses to the type asked for.

Every failure is one :class:`ArtifactError` (a ``ValueError``) naming the file, the member
and what was expected. Knows no robot.
"""

from __future__ import annotations

import json
import os
import stat
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "ArtifactError", "NpzReader", "read_json_file", "decode_dataclass", "probe", "shown",
    "MAX_BYTES",
]  # fmt: skip

#: Default bound on a file's (uncompressed) size [bytes].
MAX_BYTES = 256 * 2**20


class ArtifactError(ValueError):
    """A file the package reads is not what it must be (names file, member, expectation)."""


#: Characters of a user's path an error message shows.
_SHOWN = 120


def shown(path: Any) -> str:
    """``repr`` of a path for an error message, cut to its first :data:`_SHOWN` characters."""
    s = str(path)
    return repr(s) if len(s) <= _SHOWN else f"{s[:_SHOWN]!r}... ({len(s)} characters)"


def probe(path: Any) -> str:
    """What is at ``path``: ``"file"``, ``"dir"``, ``"missing"`` or ``"other"`` (links followed).

    ``ArtifactError`` if it cannot be looked at: a name longer than the file system allows, a
    folder without search permission, a link loop, a NUL character (``Path.exists`` raises
    those on Python 3.11 instead of answering).
    """
    try:
        st = os.stat(path)
    except (FileNotFoundError, NotADirectoryError):
        return "missing"
    except (OSError, ValueError) as e:  # ValueError: an embedded NUL
        why = e.strerror if isinstance(e, OSError) and e.strerror else str(e)
        raise ArtifactError(f"cannot look at {shown(path)}: {why}") from None
    if stat.S_ISDIR(st.st_mode):
        return "dir"
    return "file" if stat.S_ISREG(st.st_mode) else "other"


def _check_file(path: Path, what: str, max_bytes: int) -> None:
    kind = probe(path)
    if kind == "missing":
        raise ArtifactError(f"{what} {shown(path)} does not exist")
    if kind != "file":
        raise ArtifactError(f"{what} {shown(path)} is not a regular file")
    size = path.stat().st_size
    if size > max_bytes:
        raise ArtifactError(f"{what} {shown(path)} has {size} bytes; at most {max_bytes} allowed")


def read_json_file(
    path: str | os.PathLike[str], what: str = "JSON file", kind: type = dict,
    max_bytes: int = MAX_BYTES,
) -> Any:  # fmt: skip
    """Parse a JSON file, refusing a missing, oversized, malformed or wrong-kind one."""
    p = Path(path)
    _check_file(p, what, max_bytes)
    try:
        data = json.loads(p.read_text(encoding="utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ArtifactError(f"{what} {str(p)!r} is not valid JSON: {e}") from None
    except RecursionError:
        raise ArtifactError(f"{what} {str(p)!r} is nested too deeply to be read") from None
    if not isinstance(data, kind):
        raise ArtifactError(
            f"{what} {str(p)!r} must hold a JSON {kind.__name__}, got {type(data).__name__}"
        )
    return data


_KINDS = {"f": "real floats", "i": "integers", "b": "booleans", "U": "text"}


class NpzReader:
    """A checked view of an ``.npz`` file (use as a context manager).

    Args:
        path: The file.
        what: What the file is, for the messages (e.g. ``"LWPR model"``).
        max_bytes: Bound on the file's size and on its members' declared sizes together.
    """

    def __init__(
        self, path: str | os.PathLike[str], what: str = "file", max_bytes: int = MAX_BYTES
    ) -> None:
        self.path = Path(path)
        self.what = what
        _check_file(self.path, what, max_bytes)
        if not zipfile.is_zipfile(self.path):
            raise ArtifactError(f"{what} {str(self.path)!r} is not an .npz (zip) file")
        try:
            self._zip = zipfile.ZipFile(self.path)
            infos = self._zip.infolist()
        except (zipfile.BadZipFile, OSError, EOFError) as e:
            raise ArtifactError(f"{what} {str(self.path)!r} is a corrupt zip: {e}") from None
        total = sum(i.file_size for i in infos)
        if total > max_bytes:
            self._zip.close()
            raise ArtifactError(
                f"{what} {str(self.path)!r} declares {total} uncompressed bytes; "
                f"at most {max_bytes} allowed"
            )
        self.members = {i.filename[:-4] for i in infos if i.filename.endswith(".npy")}
        if len(self.members) != len(infos):
            self._zip.close()
            raise ArtifactError(f"{what} {str(self.path)!r} holds members that are not .npy arrays")

    def __enter__(self) -> NpzReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the file."""
        self._zip.close()

    def __contains__(self, name: str) -> bool:
        return name in self.members

    def _where(self, name: str) -> str:
        return f"{self.what} {str(self.path)!r}, member {name!r}"

    def array(
        self,
        name: str,
        kind: str = "f",
        shape: Sequence[int] | None = None,
        finite: bool = True,
    ) -> np.ndarray:
        """The member ``name`` as an array of dtype kind ``kind`` (``f``, ``i``, ``b``, ``U``).

        ``shape``: the exact shape (``None``: any). Integers are accepted where floats are
        asked for (converted), booleans where integers are.

        Raises:
            ArtifactError: Missing member, object/complex/other dtype, wrong shape, NaN/inf.
        """
        if name not in self.members:
            raise ArtifactError(f"{self._where(name)} is missing")
        try:
            with self._zip.open(name + ".npy") as fh:
                a = np.lib.format.read_array(fh, allow_pickle=False)
        except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
            raise ArtifactError(f"{self._where(name)} cannot be read: {e}") from None
        ok = {
            "f": a.dtype.kind in "fiu" and a.dtype.kind != "c",
            "i": a.dtype.kind in "iub",
            "b": a.dtype.kind in "biu",
            "U": a.dtype.kind == "U",
        }[kind]
        if not ok:
            raise ArtifactError(
                f"{self._where(name)} must hold {_KINDS[kind]}, got dtype {a.dtype}"
            )
        if shape is not None and a.shape != tuple(shape):
            raise ArtifactError(
                f"{self._where(name)} must have shape {tuple(shape)}, got {a.shape}"
            )
        if kind == "f":
            a = a.astype(np.float64, copy=False)
            if finite and not np.all(np.isfinite(a)):
                raise ArtifactError(f"{self._where(name)} must be finite, got NaN or inf")
        elif kind in "ib":
            a = a.astype(np.int64, copy=False)
        return a

    def scalar(self, name: str, kind: str = "f", lo: float | None = None,
               hi: float | None = None) -> Any:  # fmt: skip
        """A 0-d member as a Python number (or text) within ``[lo, hi]``."""
        v = self.array(name, kind, shape=())
        value: Any = str(v) if kind == "U" else (float(v) if kind == "f" else int(v))
        if kind != "U" and ((lo is not None and value < lo) or (hi is not None and value > hi)):
            raise ArtifactError(f"{self._where(name)} must be in [{lo}, {hi}], got {value}")
        return value


#: Longest sequence :func:`decode_dataclass` accepts for a ``tuple[X, ...]`` field.
MAX_SEQUENCE = 10_000


_KIND_NAMES = {bool: "true or false", int: "an int"}  # what a scalar field must be


def decode_dataclass(cls: type, data: Any, where: str, skip: Sequence[str] = ()) -> Any:
    """An instance of the dataclass ``cls`` from parsed JSON, every field checked by its type.

    Reads what ``dataclasses.asdict`` wrote through ``json``: each field's value must fit its
    annotation (``bool``; ``int``, not a bool; ``float``, a finite number unless the field's
    default is not finite; ``str``; ``None`` where the annotation allows it; ``tuple[X, ...]``
    (at most :data:`MAX_SEQUENCE` entries) and ``tuple[X, Y]`` from lists; nested dataclasses
    from objects). Unknown keys are refused, missing ones keep their defaults, ``skip`` names
    top-level fields left at their defaults. The class's own ``__post_init__`` then checks
    the values.

    Raises:
        ArtifactError: Naming ``where``, the field's dotted path and what it must be.
    """
    return _Decoder(where, tuple(skip)).dataclass(cls, data, "")


class _Decoder:
    """The steps of :func:`decode_dataclass`, one per kind of annotation."""

    def __init__(self, where: str, skip: tuple[str, ...]) -> None:
        self.where, self.skip = where, skip

    def fail(self, path: str, expected: str, value: Any) -> ArtifactError:
        return ArtifactError(f"{self.where}: {path!r} must be {expected}, got {value!r}"[:600])

    def dataclass(self, klass: type, d: Any, prefix: str) -> Any:
        import dataclasses
        import typing

        if not isinstance(d, dict):
            raise self.fail(prefix or klass.__name__, f"an object ({klass.__name__})", d)
        hints = typing.get_type_hints(klass)
        fields = {f.name: f for f in dataclasses.fields(klass)}
        unknown = sorted(set(d) - set(fields))
        if unknown:
            raise self.fail(
                prefix or klass.__name__, f"an object with keys of {sorted(fields)}", unknown
            )
        kwargs = {}
        for name, f in fields.items():
            if name not in d or (not prefix and name in self.skip):
                continue
            default = (
                f.default_factory() if f.default_factory is not dataclasses.MISSING else f.default
            )
            kwargs[name] = self.value(hints[name], d[name], f"{prefix}.{name}".lstrip("."), default)
        try:
            return klass(**kwargs)
        except (TypeError, ValueError) as e:
            raise ArtifactError(f"{self.where}: {prefix or klass.__name__}: {e}"[:600]) from None

    def value(self, tp: Any, v: Any, path: str, default: Any) -> Any:
        import dataclasses
        import types
        import typing

        origin = typing.get_origin(tp)
        if origin in (typing.Union, types.UnionType):
            return self.union(typing.get_args(tp), v, path, default)
        if dataclasses.is_dataclass(tp):
            return self.dataclass(tp, v, path)  # type: ignore[arg-type]
        if origin is tuple:
            return self.tuple(typing.get_args(tp), v, path, tp)
        if tp in (bool, int, float, str):
            return self.scalar(tp, v, path, default)
        raise self.fail(path, f"a value of a known type (not {tp!r})", v)

    def union(self, args: tuple[Any, ...], v: Any, path: str, default: Any) -> Any:
        if v is None and type(None) in args:
            return None
        options = [a for a in args if a is not type(None)]
        errors = []
        for a in options:
            try:
                return self.value(a, v, path, default)
            except ArtifactError as e:
                errors.append(e)
        if len(options) == 1:  # X | None: X's own message (e.g. a nested field's)
            raise errors[0]
        raise self.fail(path, " or ".join(map(_type_name, args)), v)

    def tuple(self, args: tuple[Any, ...], v: Any, path: str, tp: Any) -> tuple[Any, ...]:
        if not isinstance(v, (list, tuple)):
            raise self.fail(path, f"a list ({_type_name(tp)})", v)
        if len(args) == 2 and args[1] is Ellipsis:
            if len(v) > MAX_SEQUENCE:
                raise self.fail(path, f"at most {MAX_SEQUENCE} entries", f"{len(v)} entries")
            args = (args[0],) * len(v)
        elif len(v) != len(args):
            raise self.fail(path, f"{len(args)} entries ({_type_name(tp)})", v)
        return tuple(
            self.value(a, x, f"{path}[{i}]", None)
            for i, (a, x) in enumerate(zip(args, v, strict=True))
        )

    def scalar(self, tp: type, v: Any, path: str, default: Any) -> Any:
        import math

        if tp is bool or isinstance(v, bool):
            if tp is not bool or not isinstance(v, bool):
                raise self.fail(path, _KIND_NAMES.get(tp, f"a {tp.__name__}"), v)
            return v
        if tp is str:
            if not isinstance(v, str):
                raise self.fail(path, "a string", v)
            return v
        if tp is int:
            if not isinstance(v, int):
                raise self.fail(path, "an integer", v)
            return v
        if not isinstance(v, (int, float)):
            raise self.fail(path, "a number", v)
        if not math.isfinite(v) and (not isinstance(default, float) or math.isfinite(default)):
            raise self.fail(path, "a finite number", v)
        return float(v)


def _type_name(tp: Any) -> str:
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")
