"""benchmarks/paper_tables.py and its package benchmarks/tables/: the Markdown rendered from a
table's JSON, how an unfinished run is continued, and the --quick pipeline end to end (every
cell, regenerable Markdown, a second invocation that trains nothing)."""

from __future__ import annotations

import importlib.util
import json
import shutil
from pathlib import Path

import paper_tables
import pytest
from cli_train import RunTimes
from tables.cells import PAPER_TABLE4, TABLE_IDS, TABLES, resolve, table3_rows
from tables.records import cell_config, recorded_run
from tables.render import render
from tables.runs import StaleRun, run_dir, timing_file, train_one

from audit.schema import CONFIG_FILE, METRICS_FILE
from fedskill.config import save_config
from fedskill.model import MODEL_KINDS

# -- the Markdown, from a small hand-made document ------------------------------------------


def _summary(mean: float, std: float | None, n: int) -> dict:
    return {"mean": mean, "std": std, "n": n}


def _cell(kind: str, jaccard: tuple[float, float | None, int], unavailable: str | None = None) -> dict:
    mean, std, n = jaccard
    summary = {"jaccard": _summary(mean, std, n), "mi_auc": _summary(0.8, 0.001, n), "ma_auc": _summary(0.7, None, n)}
    figures = {"jaccard": mean, "mi_auc": 0.8, "ma_auc": 0.7}  # every seed's: their mean is the summary's
    runs = [
        {
            "seed": s,
            "status": "done",
            "metrics": {"global": figures, "local": figures},
            "git_commits": ["abc"],
            "wall_s": 150.0,
            "cpu_s": 140.0,
            "how": "trained",
        }
        for s in range(n)
    ]
    runs += [{"seed": s, "status": "failed", "error": "boom"} for s in range(n, 5)] if unavailable is None else []
    return {
        "dataset": "sepsis",
        "kind": kind,
        "epsilon": None,
        "unavailable": unavailable,
        "runs": runs,
        "seeds_done": n,
        "summary": {} if unavailable else {"global": summary, "local": summary},
        "wall_s": _summary(150.0, 3.0, n),
        "cpu_s": _summary(140.0, 2.0, n),
    }


def _row(label: str, cell: str, average: str = "global", paper: tuple | None = None) -> dict:
    return {
        "label": label,
        "aggregation": "FedAvg",
        "cell": cell,
        "average": average,
        "group": "methods",
        "paper": None if paper is None else dict(zip(("jaccard", "mi_auc", "ma_auc"), paper)),
    }


def _document() -> dict:
    reference = {m: _summary(0.55, 0.0002, 5) for m in ("jaccard", "mi_auc", "ma_auc")}
    return {
        "table": "3",
        "title": "Table 3: test",
        "generated_by": "benchmarks/paper_tables.py",
        "quick": False,
        "seeds": [0, 1, 2, 3, 4],
        "machine": {"cpu_count": 2, "architecture": "x86_64"},
        "rows": [
            _row("BC_Avg", "sepsis-bc", paper=("0.5263±0.0011", "0.7862±0.0004", "0.7640±0.0002")),
            _row("GAIL_Avg", "sepsis-gail", paper=("0.5303±0.0012", "0.7887±0.0008", "0.7660±0.0005")),
            _row("FedSkill", "sepsis-fedskill", "local", paper=("0.5511±0.0013", "0.8083±0.0015", "0.7858±0.0014")),
        ],
        "cells": {
            "sepsis-bc": _cell("bc", (0.5, 0.01, 5)),
            "sepsis-gail": _cell("gail", (0.0, None, 0), unavailable="model kind gail is missing"),
            "sepsis-fedskill": _cell("fedskill", (0.52, 0.002, 2)),
        },
        "references": {"sepsis": {"window_bayes": {"label": "exact reference", "summary": reference}}},
    }


def test_the_markdown_shows_ours_beside_the_papers_with_seed_counts() -> None:
    text = render(_document())
    lines = text.splitlines()
    bc = next(line for line in lines if line.startswith("| BC_Avg |"))
    assert "| 0.5000 ± 0.0100 | 0.5263 ± 0.0011 |" in bc and "| 0.7000 | 0.7640 ± 0.0002 |" in bc  # no std of one
    assert "| 5/5 | 150 s (CPU 140 s) |" in bc
    # A resumed run's times are its last part's: left out of the mean, and said.
    document = _document()
    document["cells"]["sepsis-bc"]["runs"][0].update(how="resumed", wall_s=10.0, cpu_s=5.0)
    document["cells"]["sepsis-bc"].update(wall_s=_summary(150.0, 0.0, 4), cpu_s=_summary(140.0, 0.0, 4))
    resumed = render(document)
    assert "| 5/5 | 150 s (CPU 140 s), 4 of 5 timed whole |" in resumed
    fedskill = next(line for line in lines if line.startswith("| FedSkill |"))
    assert "| 0.5200 ± 0.0020 (2/5) | 0.5511 ± 0.0013 |" in fedskill and "| 2/5 |" in fedskill
    assert "| GAIL_Avg | FedAvg | unavailable | 0.5303 ± 0.0012 |" in text
    assert "| exact reference | — | 0.5500 ± 0.0002 | — |" in text
    assert "data differ from ours" in text


def test_the_markdown_lists_missing_cells_and_places_fedskill_against_the_best_baseline() -> None:
    text = render(_document())
    assert "- `sepsis-gail`: unavailable: model kind gail is missing" in text
    assert "- `sepsis-fedskill`: 2/5 seeds; seed 2 failed (boom); seed 3 failed (boom); seed 4 failed (boom)" in text
    document = _document()
    for run in document["cells"]["sepsis-fedskill"]["runs"][2:]:
        run.update(status="missing")
        del run["error"]
    assert "- `sepsis-fedskill`: 2/5 seeds; seeds 2, 3, 4 not trained yet" in render(document)
    # Jaccard: FedSkill 0.52 against BC's 0.50 (GAIL has no figure) over the seeds both have,
    # FedSkill's 0 and 1; the paper: 0.5511 against GAIL's 0.5303.
    # The difference's spread is that of the per-seed differences: 0 here, every seed alike.
    assert "| Sepsis | Jaccard | 0.5200 | BC_Avg 0.5000 | +0.0200 ± 0.0000 | 1 of 2 | 0, 1 | +0.0208 | 1 of 3 |" in text
    assert "`abc` (7 runs)" in text


def test_a_changed_figure_changes_the_markdown() -> None:
    document = _document()
    before = render(document)
    document["cells"]["sepsis-bc"]["summary"]["global"]["jaccard"]["mean"] = 0.6
    after = render(document)
    assert before != after and "| 0.6000 ± 0.0100 |" in after
    for run, jaccard in zip(document["cells"]["sepsis-bc"]["runs"], (0.58, 0.62, 0.1, 0.1, 0.1)):
        run["metrics"] = {"global": {**run["metrics"]["global"], "jaccard": jaccard}}
    # Over the seeds both have, 0 and 1: BC's 0.60, whatever its seeds 2 to 4 say; the per-seed
    # differences -0.06 and -0.10 have a sample standard deviation of 0.0283.
    standing = "| Sepsis | Jaccard | 0.5200 | BC_Avg 0.6000 | -0.0800 ± 0.0283 | 2 of 2 | 0, 1 |"
    assert standing in render(document)


def test_the_cost_of_epsilon_8_compares_each_method_with_itself_on_the_seeds_both_have() -> None:
    document = _document()
    document["rows"].append({**_row("BC_Avg, epsilon 8", "sepsis-bc-eps8"), "group": "dp"})
    plain = document["cells"]["sepsis-bc"]
    for run, jaccard in zip(plain["runs"], (0.50, 0.52, 0.54, 0.56, 0.58)):
        run["metrics"] = {"global": {"jaccard": jaccard, "mi_auc": 0.8, "ma_auc": 0.7}}
    private = _cell("bc", (0.45, 0.01, 2))
    for run, jaccard in zip(private["runs"], (0.40, 0.46)):  # seeds 0 and 1 only
        run["metrics"] = {"global": {"jaccard": jaccard, "mi_auc": 0.75, "ma_auc": 0.7}}
    document["cells"]["sepsis-bc-eps8"] = private
    text = render(document)
    # Seeds 0 and 1: 0.51 without DP, 0.43 with it; the changes -0.10 and -0.06 spread by 0.0283.
    jaccard, mi_auc = "0.5100 → 0.4300 (-0.0800 ± 0.0283, n = 2)", "0.8000 → 0.7500 (-0.0500 ± 0.0000, n = 2)"
    assert f"| Sepsis | BC_Avg | {jaccard} | {mi_auc} |" in text


def test_the_agreement_with_the_papers_ordering_is_kendalls_tau_over_the_rows_both_have() -> None:
    document = _document()
    # BC 0.50 below FedSkill 0.52, as in the paper (0.5263 below 0.5511); GAIL has no figure.
    assert "| Sepsis | Jaccard | 2 | +1.00 | 1 | FedSkill | FedSkill |" in render(document)
    for run in document["cells"]["sepsis-bc"]["runs"]:
        run["metrics"] = {"global": {**run["metrics"]["global"], "jaccard": 0.6}}
    assert "| Sepsis | Jaccard | 2 | -1.00 | 1 | BC_Avg | FedSkill |" in render(document)
    document["cells"]["sepsis-fedskill"]["runs"][:2] = []  # FedSkill without a finished seed: one row left
    assert "| Sepsis | Jaccard | 1 | — | — | — | — |" in render(document)


def test_table_4_renders_its_rows_and_the_reference() -> None:
    document = {**_document(), "table": "4", "title": "Table 4: test"}
    document["rows"] = [_row("Based Model", "sepsis-fedskill", "local", paper=PAPER_TABLE4["Based Model"])]
    text = render(document)
    assert "| Based Model | FedAvg | 0.5200 ± 0.0020 (2/5) | 0.5520 ± 0.0019 |" in text
    assert "| exact reference |" in text and "Where FedSkill stands" not in text


def test_table_4_sets_each_row_against_the_base_model_paired_by_seed() -> None:
    document = {**_document(), "table": "4", "title": "Table 4: test"}
    paper = PAPER_TABLE4
    document["rows"] = [
        _row("Based Model", "sepsis-fedskill", "local", paper=paper["Based Model"]),
        _row("(d) k = 1", "sepsis-bc", paper=paper["(d) k = 1"]),
    ]
    # The base model has seeds 0 and 1 (0.52 each); the k = 1 row 0.50 and 0.56 on them.
    for run, jaccard in zip(document["cells"]["sepsis-bc"]["runs"], (0.50, 0.56)):
        run["metrics"] = {"global": {**run["metrics"]["global"], "jaccard": jaccard}}
    text = render(document)
    # Changes -0.02 and +0.04: mean +0.01, sample standard deviation 0.0424; the paper's
    # change is 0.5298 - 0.5520.
    assert "| (d) k = 1 | 0.5200 → 0.5300 (+0.0100 ± 0.0424, n = 2) | -0.0222 |" in text


# -- continuing an unfinished run ---------------------------------------------------------


class RecordingRunner:
    """Stands for the command line: records the arguments and trains nothing."""

    def __init__(self) -> None:
        self.calls: list[list[str]] = []

    def __call__(self, arguments: list[str]) -> object:
        self.calls.append(arguments)
        return RunTimes(wall_s=1.0, cpu_s=0.5)


def _quick_cell_config(seed: int = 0):
    cell = next(row.cell for row in table3_rows(True) if row.cell.id == "gridworld-bc-fedavg")
    return cell, resolve(cell, seed, True)


def test_a_run_with_its_configuration_is_resumed(tmp_path: Path) -> None:
    cell, config = _quick_cell_config()
    run = run_dir(tmp_path, cell, 0)
    run.mkdir(parents=True)
    save_config(config, run / CONFIG_FILE)
    runner = RecordingRunner()
    assert train_one(run, 0, config, runner) == "resumed"
    assert runner.calls == [["train", "--resume", str(run), "--no-progress"]]
    assert json.loads(timing_file(run).read_text())["how"] == "resumed"


def test_a_directory_without_a_configuration_is_removed_and_trained_afresh(tmp_path: Path) -> None:
    cell, config = _quick_cell_config()
    run = run_dir(tmp_path, cell, 0)
    run.mkdir(parents=True)
    (run / "leftover").write_text("x")
    runner = RecordingRunner()
    assert train_one(run, 0, config, runner) == "restarted"
    assert not run.exists()  # the runner stands for training, which would create it
    (arguments,) = runner.calls
    assert arguments[:3] == ["train", "--seed", "0"] and arguments[arguments.index("--config") + 1] == str(
        run.with_name("seed0.yaml")
    )


def test_a_run_made_with_another_configuration_is_refused(tmp_path: Path) -> None:
    cell, config = _quick_cell_config()
    _, other = _quick_cell_config(seed=1)
    run = run_dir(tmp_path, cell, 0)
    run.mkdir(parents=True)
    save_config(other, run / CONFIG_FILE)
    runner = RecordingRunner()
    with pytest.raises(StaleRun, match="seed is 1 there, 0 in the cell"):
        train_one(run, 0, config, runner)
    assert runner.calls == []


# -- the --quick pipeline, end to end --------------------------------------------------------


def _main(capsys: pytest.CaptureFixture[str], *args: object) -> dict:
    capsys.readouterr()
    assert paper_tables.main([str(arg) for arg in args]) == 0
    return json.loads(capsys.readouterr().out)


@pytest.fixture(scope="module")
def quick_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("paper-tables")


@pytest.mark.slow
def test_quick_trains_every_cell_and_writes_regenerable_tables(
    quick_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    printed = _main(capsys, "--out-root", quick_root, "--quick")
    results = quick_root / "results"
    assert printed["results"] == str(results)
    for table in TABLE_IDS:
        document = json.loads((results / f"table{table}.json").read_text(encoding="utf-8"))
        assert document == printed["tables"][table]
        expected = {row.cell.id for row in TABLES[table](True)}
        assert set(document["cells"]) == expected
        for cell_id, cell in document["cells"].items():
            if cell["kind"] not in MODEL_KINDS:
                assert cell["unavailable"] and cell["seeds_done"] == 0, cell_id
            elif cell["unavailable"] is None:
                assert cell["seeds_done"] == 1 and cell["runs"][0]["git_commits"], cell_id
                assert cell["runs"][0]["wall_s"] > 0 and cell["config"]["model"]["kind"] == cell["kind"]
            else:  # only a source this machine lacks (the sepsis MDP) may refuse an available kind
                assert cell["dataset"] == "sepsis" and importlib.util.find_spec("icu_sepsis") is None
        kinds = {cell["kind"] for cell in document["cells"].values()}
        assert set(document["unavailable_methods"]) == kinds - set(MODEL_KINDS)
        assert (results / f"table{table}.md").read_text(encoding="utf-8") == render(document)
    assert results.parent == quick_root  # never docs/results


@pytest.mark.slow
def test_a_second_quick_invocation_reads_every_run_and_trains_none(
    quick_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    if not (quick_root / "results" / "table3.json").exists():
        _main(capsys, "--out-root", quick_root, "--quick")
    markdown = {t: (quick_root / "results" / f"table{t}.md").read_text(encoding="utf-8") for t in ("3", "4")}
    finished = sorted(quick_root.glob(f"*/seed0/{METRICS_FILE}"))
    printed = _main(capsys, "--out-root", quick_root, "--quick")
    assert printed["launched"] == {"trained": 0, "resumed": 0, "restarted": 0, "failed": 0}
    assert printed["read"] == len(finished) > 0
    for table, text in markdown.items():
        assert (quick_root / "results" / f"table{table}.md").read_text(encoding="utf-8") == text
    (quick_root / "results" / "table3.md").write_text("edited by hand\n", encoding="utf-8")
    _main(capsys, "--out-root", quick_root, "--quick", "--render-only")
    assert (quick_root / "results" / "table3.md").read_text(encoding="utf-8") == markdown["3"]


@pytest.mark.slow
def test_runs_recorded_in_the_json_are_not_trained_again_unless_their_configuration_changed(
    quick_root: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The JSON files travel with the repository, the run directories do not: a machine with
    the files alone continues the tables where they stand."""
    results = quick_root / "results"
    if not (results / "table3.json").exists():
        _main(capsys, "--out-root", quick_root, "--quick")
    elsewhere = quick_root.parent / f"{quick_root.name}-elsewhere"
    shutil.copytree(results, elsewhere / "results")  # another machine: the files, no run directory
    before = (elsewhere / "results" / "table3.json").read_text(encoding="utf-8")
    printed = _main(capsys, "--out-root", elsewhere, "--quick")
    assert printed["launched"] == {"trained": 0, "resumed": 0, "restarted": 0, "failed": 0} and printed["read"] > 0
    assert (
        json.loads((elsewhere / "results" / "table3.json").read_text(encoding="utf-8"))["cells"]
        == json.loads(before)["cells"]
    )

    # A cell whose configuration has changed since its run was recorded is trained again.
    document = json.loads(before)
    document["cells"]["gridworld-bc-fedavg"]["config"]["federation"]["lr"] = 0.5
    (elsewhere / "results" / "table3.json").write_text(json.dumps(document), encoding="utf-8")
    printed = _main(capsys, "--out-root", elsewhere, "--quick")
    assert printed["launched"]["trained"] == 1
    assert (elsewhere / "gridworld-bc-fedavg" / "seed0" / METRICS_FILE).is_file()
    assert [p.parent.parent.name for p in elsewhere.glob(f"*/seed0/{METRICS_FILE}")] == ["gridworld-bc-fedavg"]

    # --retrain-recorded reproduces the recorded runs: every run the out-root lacks is trained.
    again = quick_root.parent / f"{quick_root.name}-again"
    shutil.copytree(results, again / "results")
    printed = _main(
        capsys, "--out-root", again, "--quick", "--retrain-recorded", "--dataset", "gridworld", "--methods", "bc"
    )
    assert printed["read"] == 0 and printed["launched"]["trained"] == 2  # BC_Avg and BC_Prox
    assert sorted(p.parent.parent.name for p in again.glob(f"*/seed0/{METRICS_FILE}")) == [
        "gridworld-bc-fedavg",
        "gridworld-bc-fedprox",
    ]


def test_a_recorded_run_with_another_configuration_is_stale() -> None:
    cell, _ = _quick_cell_config()
    config = cell_config(cell, True)
    run = {"seed": 0, "status": "done", "metrics": {}}
    assert recorded_run(cell, 0, True, {(cell.id, 0): (config, run)}) is run
    assert recorded_run(cell, 1, True, {(cell.id, 0): (config, run)}) is None
    changed = json.loads(json.dumps(config))
    changed["model"]["hidden"] = 7
    stale = recorded_run(cell, 0, True, {(cell.id, 0): (changed, run)})
    assert stale is not None and stale["status"] == "stale" and "model.hidden was 7" in stale["error"]
