"""The layering: ``privacy/`` and ``audit/`` never import ``fedskill`` (the application is
built on the privacy and audit layers, never the reverse), and the private Opacus API
that ``privacy/dp/optimizer.py`` relies on is pinned to the releases it was checked on."""

from __future__ import annotations

import ast
import importlib.metadata
import tomllib
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

ROOT = Path(__file__).resolve().parents[1]
LOWER_LAYERS = ("privacy", "audit")
FORBIDDEN = "fedskill"


def imported_modules(source: str) -> set[str]:
    """Every absolute module name an ``import`` or ``from ... import`` statement names."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names.add(node.module)
    return names


def layering_violations(package_dir: Path) -> list[str]:
    return [
        f"{path.relative_to(package_dir)} imports {name}"
        for path in sorted(package_dir.rglob("*.py"))
        for name in sorted(imported_modules(path.read_text()))
        if name == FORBIDDEN or name.startswith(FORBIDDEN + ".")
    ]


@pytest.mark.parametrize("layer", LOWER_LAYERS)
def test_lower_layers_never_import_the_application(layer):
    assert list((ROOT / layer).rglob("*.py")), f"{layer}/ has no modules: the scan would be vacuous"
    assert layering_violations(ROOT / layer) == []


def test_the_scan_finds_an_added_fedskill_import(tmp_path):
    (tmp_path / "bad.py").write_text("import numpy\nfrom fedskill.config import Config\n")
    (tmp_path / "inner").mkdir()
    (tmp_path / "inner" / "worse.py").write_text("def f():\n    import fedskill\n")
    (tmp_path / "fine.py").write_text("from . import fedskill_like\nimport fedskillful\n")
    assert layering_violations(tmp_path) == ["bad.py imports fedskill.config", "inner/worse.py imports fedskill"]


def test_opacus_is_pinned_below_the_next_release_of_its_private_api():
    """``privacy/dp/optimizer.py`` imports Opacus' private ``_check_processed_flag`` and
    ``_mark_as_processed``: a new minor release may drop them, so the requirement has an
    upper bound, and the installed release satisfies it and still has them."""
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    requirements = [Requirement(r) for r in project["dependencies"]]
    (opacus,) = [r for r in requirements if r.name == "opacus"]
    uppers = [Version(s.version) for s in opacus.specifier if s.operator in ("<", "<=")]
    assert uppers, f"opacus requirement {opacus} has no upper bound"
    assert Version(importlib.metadata.version("opacus")) in opacus.specifier
    from opacus.optimizers import optimizer

    assert callable(optimizer._check_processed_flag) and callable(optimizer._mark_as_processed)
