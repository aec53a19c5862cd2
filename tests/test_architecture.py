"""Import layering of the packages, checked on the source with ``ast``.

Rules (README "Layout"):

* ``agents.control`` (generic optimal control) imports neither ``agents.learning`` nor
  ``agents.brachiation``; ``agents.learning`` may import ``agents.control`` but not
  ``agents.brachiation``; neither imports ``brachiation_env`` or ``experiments``;
* ``brachiation_env`` imports neither ``agents`` nor ``experiments``;
* nothing in ``agents`` or ``brachiation_env`` imports ``experiments``.

Every import counts: module level, function-local, under ``if TYPE_CHECKING``, relative
(``from ..brachiation import x`` resolved against the module's package), and
``importlib.import_module("…")`` / ``__import__("…")`` with a literal name.
"""

from __future__ import annotations

import ast
import pathlib

import pytest

ROOT = pathlib.Path(__file__).resolve().parents[1]
PACKAGES = ("agents", "brachiation_env", "experiments")

#: (importer prefix, forbidden import prefixes).
RULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("agents.control", ("agents.learning", "agents.brachiation", "brachiation_env", "experiments")),
    ("agents.learning", ("agents.brachiation", "brachiation_env", "experiments")),
    ("agents", ("experiments",)),
    ("brachiation_env", ("agents", "experiments")),
)


def _within(name: str, prefix: str) -> bool:
    return name == prefix or name.startswith(prefix + ".")


def _resolve(module: str, is_package: bool, level: int, target: str | None) -> str:
    """Absolute name of ``from <level dots><target> import …`` inside ``module``."""
    if level == 0:
        return target or ""
    parts = module.split(".")
    base = parts if is_package else parts[:-1]
    if level - 1 > len(base):
        raise ValueError(f"relative import beyond the top-level package in {module}")
    base = base[: len(base) - (level - 1)]
    return ".".join(base + ([target] if target else []))


def imported_modules(source: str, module: str, is_package: bool = False) -> set[str]:
    """Every module name ``source`` (the text of ``module``) may import, anywhere in the file.

    ``from pkg import a`` yields ``pkg`` and ``pkg.a`` (``a`` may be a submodule).
    """
    out: set[str] = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(module, is_package, node.level, node.module)
            out.add(base)
            out.update(f"{base}.{alias.name}" for alias in node.names if alias.name != "*")
        elif isinstance(node, ast.Call) and node.args:
            fn = node.func
            name = fn.attr if isinstance(fn, ast.Attribute) else getattr(fn, "id", "")
            arg = node.args[0]
            if name in ("import_module", "__import__") and isinstance(arg, ast.Constant):
                if isinstance(arg.value, str):
                    out.add(arg.value)
    return out


def violations(module: str, imports: set[str]) -> list[str]:
    """``"importer -> imported"`` for every import of ``module`` that a rule forbids."""
    bad = []
    for prefix, forbidden in RULES:
        if _within(module, prefix):
            bad += [
                f"{module} -> {i}" for i in sorted(imports) if any(_within(i, f) for f in forbidden)
            ]
    return bad


def _modules() -> list[tuple[str, pathlib.Path]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out.append((".".join(parts), path))
    return out


MODULES = _modules()


def test_the_tree_was_found():
    names = {m for m, _ in MODULES}
    assert {"agents.control.ilqr", "agents.learning.lwpr", "brachiation_env.env"} <= names
    assert len(names) > 30


@pytest.mark.parametrize(("module", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_module_respects_the_layering(module, path):
    imports = imported_modules(path.read_text(encoding="utf-8"), module, path.name == "__init__.py")
    assert violations(module, imports) == []


# --- the checker itself can fail ---------------------------------------------------------------

OFFENDING = [
    ("agents.control.fake", "def f():\n    import brachiation_env.dynamics\n", "brachiation_env"),
    ("agents.control.fake", "from ..learning import lwpr\n", "agents.learning"),
    ("agents.control.fake", "from agents import brachiation\n", "agents.brachiation"),
    (
        "agents.control.fake",
        "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    from agents.learning.lwpr import LWPR\n",
        "agents.learning",
    ),
    (
        "agents.learning.fake",
        "from ..brachiation.problem import phase_problem\n",
        "agents.brachiation",
    ),
    (
        "agents.learning.fake",
        "class A:\n    def m(self):\n        import experiments.cli\n",
        "experiments",
    ),
    (
        "brachiation_env.fake",
        "import importlib\nimportlib.import_module('agents.control')\n",
        "agents",
    ),
    ("brachiation_env.fake", "from agents.control.discretisation import rk4\n", "agents"),
    ("agents.brachiation.fake", "import experiments\n", "experiments"),
]


@pytest.mark.parametrize(
    ("module", "source", "culprit"),
    OFFENDING,
    ids=[f"{m}:{c}-{i}" for i, (m, _, c) in enumerate(OFFENDING)],
)
def test_checker_flags_a_synthetic_offender(module, source, culprit):
    bad = violations(module, imported_modules(source, module))
    assert bad and all(culprit in b for b in bad), bad


@pytest.mark.parametrize(
    ("module", "source"),
    [
        ("agents.learning.fake", "from agents.control.ilqr import solve\nfrom . import lwpr\n"),
        (
            "agents.brachiation.fake",
            "from agents.learning import composite\nimport brachiation_env\n",
        ),
        ("agents.control.fake", "from . import _kernels\nfrom .types import Array\n"),
        ("experiments.fake", "import agents.brachiation\nimport brachiation_env\n"),
    ],
)
def test_checker_allows_permitted_imports(module, source):
    assert violations(module, imported_modules(source, module)) == []


def test_relative_imports_resolve_against_the_package():
    assert imported_modules("from . import x\n", "agents.control", is_package=True) == {
        "agents.control",
        "agents.control.x",
    }
    assert "agents.brachiation.problem" in imported_modules(
        "from ..brachiation import problem\n", "agents.learning.composite"
    )
