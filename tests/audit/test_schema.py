"""The run directory's contract (``audit.schema``): the writer refuses an entry that is not
its kind's record, the audit reports one, and no module but the schema spells a run-directory
file name or a ledger kind."""

from __future__ import annotations

import ast
import dataclasses
import re
from pathlib import Path

import pytest

from audit import schema
from audit.checks import check_chain
from audit.ledger import LedgerSchemaError, PrivacyLedger, read_entries
from audit.run_dir import open_run
from audit.schema import LEDGER_FILE, RECORDS, LedgerKind, RunEndRecord, RunStartRecord

ROOT = Path(__file__).resolve().parents[2]
SCANNED = ("fedskill", "privacy", "audit", "benchmarks")
SCHEMA = ROOT / "audit" / "schema.py"


def test_every_kind_has_a_frozen_record():
    assert set(RECORDS) == set(LedgerKind)
    for record in RECORDS.values():
        assert dataclasses.is_dataclass(record) and record.__dataclass_params__.frozen
        assert not {field.name for field in dataclasses.fields(record)} & set(schema.ENVELOPE_FIELDS)


def test_every_round_number_field_is_declared():
    """Check 1 holds every field that numbers a round to the count from 1; a new one must be listed."""
    numbered = {
        field.name
        for record in RECORDS.values()
        for field in dataclasses.fields(record)
        if field.name == "round" or field.name.endswith("_round")
    }
    assert numbered == set(schema.ROUND_NUMBER_FIELDS)


def test_a_record_is_written_as_its_kind(tmp_path):
    ledger = PrivacyLedger(tmp_path / LEDGER_FILE)
    ledger.append_record(
        RunStartRecord(config={}, secagg=True, privacy={"unit": None}, software_version=None, git_commit=None)
    )
    ledger.append_record(RunEndRecord(rounds_done=0))
    entries = list(read_entries(tmp_path / LEDGER_FILE))
    assert [e["kind"] for e in entries] == ["run_start", "run_end"] and entries[1]["rounds_done"] == 0


@pytest.mark.parametrize(
    ("kind", "fields", "message"),
    [
        ("run_end", {}, "run_end entry does not have the fields of RunEndRecord: missing ['rounds_done']"),
        (
            "run_end",
            {"rounds_done": 1, "padding": "x"},
            "run_end entry does not have the fields of RunEndRecord: unexpected ['padding']",
        ),
        ("run_end", {"rounds_done": 1, "seq": 4}, "unexpected ['seq']"),
        ("rnu_end", {"rounds_done": 1}, "kind 'rnu_end' is not a ledger kind (one of run_start, "),
    ],
)
def test_the_writer_refuses_an_entry_that_is_not_its_kinds_record(tmp_path, kind, fields, message):
    ledger = PrivacyLedger(tmp_path / LEDGER_FILE)
    with pytest.raises(LedgerSchemaError, match=re.escape(message)):
        ledger.append(kind, **fields)
    assert not (tmp_path / LEDGER_FILE).exists()  # nothing was written


def test_check_1_reports_an_entry_that_is_not_its_kinds_record(private_run, files):
    def damage(entries):
        entries[3]["padding"] = "x"  # a dp_round entry with a field its record lacks
        del entries[-1]["rounds_done"]  # run_end without its field
        entries[-2]["kind"] = "projektion"
        return entries

    files.rechain(private_run, damage)
    last = len(files.ledger_lines(private_run))
    verdict = check_chain(open_run(private_run))
    assert not verdict.passed
    assert [str(f) for f in verdict.findings] == [
        "ledger.jsonl:4: dp_round entry does not have the fields of DPRoundRecord: unexpected ['padding']",
        f"ledger.jsonl:{last - 1}: kind 'projektion' is not a ledger kind (one of {', '.join(LedgerKind)})",
        f"ledger.jsonl:{last}: run_end entry does not have the fields of RunEndRecord: missing ['rounds_done']",
    ]


# -- one place for the names --------------------------------------------------------------

FILE_NAMES = (
    schema.CONFIG_FILE,
    schema.METRICS_FILE,
    schema.METRICS_TABLE_FILE,
    schema.LEDGER_FILE,
    schema.DP_AUDIT_FILE,
    schema.PROJECTION_FILE,
    schema.PROTOTYPES_PLOT_FILE,
    schema.ACCOUNTANT_FILE,
    schema.SECAGG_PARTICIPATION_FILE,
    schema.CHECKPOINT_GLOB,
    f"{schema.SERVER_VIEW_DIR}/",
    f"{schema.CLIENTS_DIR}/",
)
# "round" and "projection" are also field names and plain words; these kinds are not.
DISTINCT_KINDS = tuple(kind for kind in LedgerKind if "_" in kind)
SPELLED = re.compile("|".join([*map(re.escape, FILE_NAMES), *(rf"\b{kind}\b" for kind in DISTINCT_KINDS)]))


def spelled_names(source: str) -> list[str]:
    """Each string literal (not a docstring) that spells a run-directory file or a ledger kind."""
    tree = ast.parse(source)
    docstrings = {
        id(node.body[0].value)
        for node in ast.walk(tree)
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef))
        and node.body
        and isinstance(node.body[0], ast.Expr)
        and isinstance(node.body[0].value, ast.Constant)
    }
    return [
        f"line {node.lineno}: {node.value!r}"
        for node in ast.walk(tree)
        if isinstance(node, ast.Constant)
        and isinstance(node.value, str)
        and id(node) not in docstrings
        and (SPELLED.search(node.value) or node.value == schema.CHECKPOINTS_DIR)
    ]


def test_only_the_schema_spells_run_directory_names():
    found = {
        str(path.relative_to(ROOT)): names
        for layer in SCANNED
        for path in sorted((ROOT / layer).rglob("*.py"))
        if path != SCHEMA and (names := spelled_names(path.read_text()))
    }
    assert found == {}


def test_the_scan_finds_a_spelled_name():
    source = '"""Docstrings may say ledger.jsonl and dp_round."""\nx = f"{a}/config.yaml"\nif k == "run_end": pass\n'
    assert spelled_names(source) == ["line 2: '/config.yaml'", "line 3: 'run_end'"]
