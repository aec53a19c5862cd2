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
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ArtifactError", "NpzReader", "read_json_file", "MAX_BYTES"]

#: Default bound on a file's (uncompressed) size [bytes].
MAX_BYTES = 256 * 2**20


class ArtifactError(ValueError):
    """A file the package reads is not what it must be (names file, member, expectation)."""


def _check_file(path: Path, what: str, max_bytes: int) -> None:
    if not path.exists():
        raise ArtifactError(f"{what} {str(path)!r} does not exist")
    if not path.is_file():
        raise ArtifactError(f"{what} {str(path)!r} is not a regular file")
    size = path.stat().st_size
    if size > max_bytes:
        raise ArtifactError(f"{what} {str(path)!r} has {size} bytes; at most {max_bytes} allowed")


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
