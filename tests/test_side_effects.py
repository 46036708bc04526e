"""Only the round core writes a run's records: no other module of ``fedskill/`` or ``privacy/``
constructs or appends a ledger record, saves a checkpoint, or writes a projection file or
``metrics.json``. The round core is ``fedskill/rounds/`` (``ROUND_CORE``), with ``audit/``,
which defines the ledger and its records.

The scan reads each module's syntax tree (nothing is imported or run) and reports a call

- to a name imported from ``audit.schema`` that ends in ``Record`` (constructing a ledger
  record), or to a method ``append`` or ``append_record`` whose receiver is named like a
  ledger (``ledger``, ``self.recorder.ledger``, ``PrivacyLedger(path)``): *ledger record*;
- to ``torch.save`` or to one of the project's checkpoint-saving functions
  (``CHECKPOINT_SAVERS``): *checkpoint*;
- to ``write_projection`` (``PROJECTION_WRITERS``), or a write (``write_text``, ``write_bytes``, ``np.save``/``savez``,
  ``open`` with a mode that writes, ...) of a path built from ``PROJECTION_FILE``:
  *projection file*;
- a write of a path built from ``METRICS_FILE``: *metrics.json*.

A path is built from a constant where the write's expression names it, or names a variable
the same function assigned from an expression that names it (``path = run_dir /
METRICS_FILE``, then ``path.write_text(...)``).
"""

from __future__ import annotations

import ast
from collections.abc import Iterator, Sequence
from pathlib import Path

from .test_import_cycles import tree_modules

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("fedskill", "privacy", "audit")
ROUND_CORE = ("fedskill.rounds", "audit")  # these modules and the modules under them may write a run's records

LEDGER_METHODS = frozenset({"append", "append_record"})
CHECKPOINT_SAVERS = frozenset({"save_checkpoint", "save_server_checkpoint", "save_site_checkpoint"})
PROJECTION_WRITERS = frozenset({"write_projection", "write_projection_files"})
FILE_KINDS = {"PROJECTION_FILE": "projection file", "METRICS_FILE": "metrics.json"}
WRITE_CALLS = frozenset({"write_text", "write_bytes", "save", "savez", "savez_compressed", "dump", "write_table"})
MODE_LETTERS = frozenset("rwxabt+")


def _bindings(tree: ast.Module, module: str, is_package: bool) -> dict[str, str]:
    """The absolute name each imported local name stands for: ``{"RunStartRecord":
    "audit.schema.RunStartRecord", "torch": "torch", "np": "numpy"}``."""
    names = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                local = alias.asname or alias.name.split(".")[0]
                names[local] = alias.name if alias.asname else local
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the module's package, up level - 1 packages
                package = module.split(".") if is_package else module.split(".")[:-1]
                base = ".".join([*package[: len(package) - (node.level - 1)], *([base] if base else [])])
            for alias in node.names:
                names[alias.asname or alias.name] = f"{base}.{alias.name}"
    return names


def _dotted(node: ast.expr) -> str:
    """``a.b.c`` for a chain of attributes on a name; '' for anything else."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute) and (base := _dotted(node.value)):
        return f"{base}.{node.attr}"
    return ""


def _qualified(func: ast.expr, bindings: dict[str, str]) -> str:
    """The absolute name a called expression stands for, as far as the imports tell."""
    first, _, rest = _dotted(func).partition(".")
    absolute = bindings.get(first, first)
    return f"{absolute}.{rest}" if rest else absolute


def _called_name(func: ast.expr) -> str:
    """The last name of a called expression: ``append_record`` for ``a.ledger.append_record``."""
    if isinstance(func, ast.Attribute):
        return func.attr
    return func.id if isinstance(func, ast.Name) else ""


def _receiver_name(node: ast.expr) -> str:
    """The name of what a method is called on: ``ledger`` for ``self.recorder.ledger``, and
    ``PrivacyLedger`` for ``PrivacyLedger(path)``."""
    if isinstance(node, ast.Call):
        return _receiver_name(node.func)
    return _called_name(node)


def _names(node: ast.AST) -> set[str]:
    """Every name and attribute named under ``node``."""
    found = set()
    for child in ast.walk(node):
        if isinstance(child, ast.Name):
            found.add(child.id)
        elif isinstance(child, ast.Attribute):
            found.add(child.attr)
    return found


def _local_names(bindings: dict[str, str], constant: str) -> set[str]:
    """The names a module gives a constant: its own, and those it is imported as."""
    return {constant} | {local for local, absolute in bindings.items() if absolute.endswith("." + constant)}


def _paths_from(scope: ast.AST, names: set[str]) -> set[str]:
    """``names`` and the variables ``scope`` assigns from an expression that names one of them."""
    built = set(names)
    assignments = [
        (node.targets if isinstance(node, ast.Assign) else [node.target], node.value)
        for node in ast.walk(scope)
        if isinstance(node, ast.Assign | ast.AnnAssign | ast.NamedExpr) and node.value is not None
    ]
    assignments += [
        ([item.optional_vars], item.context_expr)
        for node in ast.walk(scope)
        if isinstance(node, ast.With | ast.AsyncWith)
        for item in node.items
        if item.optional_vars is not None
    ]
    while True:
        more = {
            target.id
            for targets, value in assignments
            if _names(value) & built
            for target in targets
            if isinstance(target, ast.Name)
        }
        if more <= built:
            return built
        built |= more


def _is_write(call: ast.Call) -> bool:
    """A call that writes a file: ``write_text``, ``np.savez``, ``open(path, "w")``, ..."""
    name = _called_name(call.func)
    if name in WRITE_CALLS:
        return True
    if name != "open":
        return False
    modes = [*call.args, *(k.value for k in call.keywords if k.arg == "mode")]
    return any(
        isinstance(mode, ast.Constant)
        and isinstance(mode.value, str)
        and set(mode.value) <= MODE_LETTERS
        and bool(set(mode.value) & set("wxa+"))
        for mode in modes
    )


def _scopes(tree: ast.Module) -> Iterator[tuple[ast.AST, list[ast.Call]]]:
    """Each function (and the module's own code) with the calls in it, nested functions' too."""
    functions = [node for node in ast.walk(tree) if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef)]
    inside = {id(call) for function in functions for call in ast.walk(function) if isinstance(call, ast.Call)}
    yield tree, [node for node in ast.walk(tree) if isinstance(node, ast.Call) and id(node) not in inside]
    for function in functions:
        yield function, [node for node in ast.walk(function) if isinstance(node, ast.Call)]


def _effects(call: ast.Call, bindings: dict[str, str], paths: dict[str, set[str]]) -> Iterator[str]:
    """What a call writes of a run's records, if anything (module docstring)."""
    qualified, name = _qualified(call.func, bindings), _called_name(call.func)
    if qualified.startswith("audit.schema.") and name.endswith("Record"):
        yield "ledger record"
    if (
        isinstance(call.func, ast.Attribute)
        and name in LEDGER_METHODS
        and "ledger" in _receiver_name(call.func.value).lower()
    ):
        yield "ledger record"
    if qualified == "torch.save" or name in CHECKPOINT_SAVERS:
        yield "checkpoint"
    if name in PROJECTION_WRITERS:
        yield "projection file"
    if _is_write(call):
        for constant, kind in FILE_KINDS.items():
            if _names(call) & paths[constant]:
                yield kind


def side_effects(root: Path, packages: Sequence[str], allowed: Sequence[str] = ROUND_CORE) -> list[str]:
    """``path:line: kind: call`` for each call outside the ``allowed`` modules (and the modules
    under them) that writes a run's records, in order."""
    found = set()
    for module, path in tree_modules(root, packages).items():
        if any(module == prefix or module.startswith(prefix + ".") for prefix in allowed):
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        bindings = _bindings(tree, module, path.name == "__init__.py")
        relative = path.relative_to(root).as_posix()
        for scope, calls in _scopes(tree):
            paths = {constant: _paths_from(scope, _local_names(bindings, constant)) for constant in FILE_KINDS}
            for call in calls:
                for kind in _effects(call, bindings, paths):
                    found.add((relative, call.lineno, call.col_offset, kind, ast.unparse(call.func)))
    return [f"{path}:{line}: {kind}: {func}(...)" for path, line, _, kind, func in sorted(found)]


def test_only_the_round_core_writes_a_runs_records():
    assert len(tree_modules(ROOT, PACKAGES)) > 50, "the scan found almost no modules: it would be vacuous"
    assert side_effects(ROOT, PACKAGES) == []


PLANTED = {
    "pkg/__init__.py": "",
    "pkg/start.py": (
        "from audit.schema import RunStartRecord\n"
        "\n"
        "\n"
        "def start(ledger):\n"
        "    ledger.append_record(RunStartRecord(seed=0))\n"
    ),
    "pkg/checkpoint.py": "import torch\n\n\ndef save(state, path):\n    torch.save(state, path)\n",
    "pkg/metrics.py": (
        "import json\n"
        "from audit.schema import METRICS_FILE\n"
        "\n"
        "\n"
        "def finish(run_dir, metrics):\n"
        "    path = run_dir / METRICS_FILE\n"
        "    path.write_text(json.dumps(metrics))\n"
    ),
    "pkg/projection.py": (
        "import numpy as np\n"
        "from audit import schema\n"
        "\n"
        "\n"
        "def project(directory, prototypes):\n"
        "    np.savez(directory / schema.PROJECTION_FILE, prototypes=prototypes)\n"
        "    with open(directory / 'copy.npz', 'wb') as f:\n"
        "        np.save(f, schema.ProjectionRecord)\n"
    ),
    "pkg/reads.py": (
        "import json\n"
        "from flwr.common import ConfigRecord\n"
        "from audit.schema import METRICS_FILE, LedgerKind\n"
        "\n"
        "\n"
        "def read(run_dir, items):\n"
        "    path = run_dir / METRICS_FILE\n"
        "    items.append(LedgerKind.RUN_END)\n"
        "    with open(path) as f, open(run_dir / METRICS_FILE, 'r') as g:\n"
        "        return ConfigRecord(json.load(f)), path.read_text(), g.read()\n"
        "\n"
        "\n"
        "def elsewhere(path):\n"
        "    path.write_text('')  # another function's path: not the metrics\n"
    ),
}


def _plant(root: Path, files: dict[str, str]) -> None:
    for relative, text in files.items():
        (root / relative).parent.mkdir(parents=True, exist_ok=True)
        (root / relative).write_text(text)


def test_planted_writes_of_a_runs_records_are_found(tmp_path):
    _plant(tmp_path, PLANTED)
    assert side_effects(tmp_path, ["pkg"]) == [
        "pkg/checkpoint.py:5: checkpoint: torch.save(...)",
        "pkg/metrics.py:7: metrics.json: path.write_text(...)",
        "pkg/projection.py:6: projection file: np.savez(...)",
        "pkg/start.py:5: ledger record: ledger.append_record(...)",
        "pkg/start.py:5: ledger record: RunStartRecord(...)",
    ]


def test_the_round_core_may_write_them(tmp_path):
    _plant(tmp_path, {name.replace("pkg/", "pkg/rounds/"): text for name, text in PLANTED.items()})
    _plant(tmp_path, {"pkg/__init__.py": "", "pkg/other.py": "def f(run):\n    run.ledger.append(1)\n"})
    assert side_effects(tmp_path, ["pkg"], allowed=["pkg.rounds"]) == [
        "pkg/other.py:2: ledger record: run.ledger.append(...)"
    ]


def test_more_ways_to_write_them_are_found(tmp_path):
    _plant(
        tmp_path,
        {
            "pkg/__init__.py": "",
            "pkg/sub/__init__.py": "",
            "pkg/sub/more.py": (
                "import audit.schema\n"
                "from torch import save as keep\n"
                "from pkg.train import save_checkpoint\n"
                "from audit.ledger import PrivacyLedger\n"
                "from audit.schema import METRICS_FILE as METRICS, PROJECTION_FILE\n"
                "\n"
                "\n"
                "def f(run_dir, federation, state):\n"
                "    PrivacyLedger(run_dir).append_record(audit.schema.RunEndRecord(rounds_done=1))\n"
                "    keep(state, run_dir / 'x.pt')\n"
                "    save_checkpoint(run_dir, federation)\n"
                "    with (target := run_dir / PROJECTION_FILE).open(mode='wb') as f:\n"
                "        f.write(b'')\n"
                "    out = run_dir.joinpath(METRICS).with_suffix('.json')\n"
                "    open(out, 'w').close()\n"
                "    return target\n"
            ),
        },
    )
    assert side_effects(tmp_path, ["pkg"]) == [
        "pkg/sub/more.py:9: ledger record: PrivacyLedger(run_dir).append_record(...)",
        "pkg/sub/more.py:9: ledger record: audit.schema.RunEndRecord(...)",
        "pkg/sub/more.py:10: checkpoint: keep(...)",
        "pkg/sub/more.py:11: checkpoint: save_checkpoint(...)",
        "pkg/sub/more.py:12: projection file: (target := (run_dir / PROJECTION_FILE)).open(...)",
        "pkg/sub/more.py:15: metrics.json: open(...)",
    ]
