"""The files source: each site's own trajectories in the long format (docs/data_files.md).

A round trip through the format gives back a source's trajectories bit for bit; every
malformed input is refused with one line naming the file, the row or trajectory, and the
column; `data export` and `train --data` refuse bad input with exit code 2, writing nothing.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from fedskill.config import ConfigError, config_from_dict
from fedskill.data.files import DataFileError, FilesSource, random_sites, trajectory_table, write_table
from fedskill.data.sepsis import SepsisSource
from fedskill.data.source import SOURCES, GridworldSource
from fedskill.data.types import DIED, SURVIVED

HEADER = "trajectory_id,step,action,hr,lactate"


def csv(tmp_path: Path, *lines: str, name: str = "site.csv") -> Path:
    path = tmp_path / name
    path.write_text("\n".join(lines) + "\n")
    return path


def load(*paths: Path, **settings) -> FilesSource:
    return FilesSource(paths=[str(p) for p in paths], **settings)


def assert_same_trajectories(got, want) -> None:
    assert len(got) == len(want)
    for g, w in zip(got, want):
        assert g.id == w.id and g.outcome == w.outcome
        assert g.states.dtype == np.float32 and g.actions.dtype == np.int64
        assert np.array_equal(g.states, w.states) and np.array_equal(g.actions, w.actions)


# --- round trips ------------------------------------------------------------------------------


def test_a_three_site_parquet_export_reads_back_as_the_sources_trajectories(tmp_path, run_cli):
    out = tmp_path / "gridworld.parquet"
    result = run_cli("data", "export", "--source", "gridworld", "--out", out, "--sites", 3, "--trajectories", 150)
    assert result.returncode == 0, result.stderr
    assert "wrote 150 trajectories of gridworld (seed 0)" in result.stdout

    source = GridworldSource(n_trajectories=150).load(0)
    read = load(out).read()
    assert_same_trajectories(read.data.trajectories, source.trajectories)
    assert read.data.metadata.feature_names == source.metadata.feature_names
    assert read.data.metadata.action_names == ("0", "1", "2", "3")  # the exported action ids
    assert read.data.metadata.evaluation_subset == "all"  # no outcome column
    # The site column is the export's random partition: 50 trajectories each.
    assert np.array_equal(read.sites, random_sites(source.trajectories, 3, seed=0))
    assert np.bincount(read.sites).tolist() == [50, 50, 50]
    assert read.site_names == ("0", "1", "2")
    assert pq.read_schema(out).names[:3] == ["trajectory_id", "step", "action"]


def test_one_file_per_site_numbers_the_trajectories_in_file_order(tmp_path):
    source = GridworldSource(n_trajectories=30).load(4)
    paths = []
    for site, part in enumerate((source.trajectories[:10], source.trajectories[10:25], source.trajectories[25:])):
        paths.append(tmp_path / f"site{site}.parquet")
        write_table(trajectory_table(part, source.metadata, None), paths[-1])
    read = load(*paths).read()
    assert_same_trajectories(read.data.trajectories, source.trajectories)
    assert np.bincount(read.sites).tolist() == [10, 15, 5]
    assert read.site_names == tuple(str(p) for p in paths)


def test_an_export_without_sites_is_one_pool_and_csv_holds_it_too(tmp_path, run_cli):
    out = tmp_path / "pool.csv"
    assert run_cli("data", "export", "--source", "gridworld", "--out", out, "--trajectories", 20).returncode == 0
    read = load(out).read()
    assert read.sites is None and read.site_names == ()
    want = GridworldSource(n_trajectories=20).load(0).trajectories
    for got, w in zip(read.data.trajectories, want):  # CSV holds decimal text: equal as float32 here
        assert np.array_equal(got.actions, w.actions) and np.allclose(got.states, w.states, rtol=0, atol=1e-7)


def test_a_sepsis_export_keeps_the_outcomes_and_evaluates_the_survivors(tmp_path, run_cli):
    out = tmp_path / "sepsis.parquet"
    assert run_cli("data", "export", "--source", "sepsis", "--out", out, "--trajectories", 200).returncode == 0
    source = SepsisSource(n_trajectories=200).load(0)
    data = load(out).load(0)
    assert_same_trajectories(data.trajectories, source.trajectories)  # outcomes included
    assert {t.outcome for t in data.trajectories} == {SURVIVED, DIED}
    assert data.metadata.evaluation_subset == "survivors"
    assert data.metadata.feature_names == source.metadata.feature_names


def test_a_csv_with_string_actions_outcomes_and_ids(tmp_path):
    path = csv(
        tmp_path,
        "trajectory_id,step,action,hr,outcome,ward",
        "stay-b,1,vasopressor,90.5,0,icu",  # rows in any order
        "stay-b,0,none,88,0,icu",
        "stay-a,0,fluids,70,1,er",
        "stay-c,0,none,60,1,er",
        "stay-c,1,fluids,61,1,er",
        "stay-c,2,none,62,1,er",
    )
    data = load(path).load(seed=0)
    meta = data.metadata
    # Labels sorted: fluids = 0, none = 1, vasopressor = 2; the text column 'ward' is no feature.
    assert meta.action_names == ("fluids", "none", "vasopressor")
    assert meta.feature_names == ("hr",)
    assert meta.evaluation_subset == "survivors"  # outcomes given: evaluate on the survivors
    assert data.notes == (f"{path}: non-numeric columns left out of the features: ['ward']",)
    # Trajectories in trajectory_id order, ids 0..n-1, steps in step order.
    a, b, c = data.trajectories
    assert [t.id for t in data.trajectories] == [0, 1, 2]
    assert (a.actions.tolist(), a.states[:, 0].tolist(), a.outcome) == ([0], [70.0], SURVIVED)
    assert (b.actions.tolist(), b.states[:, 0].tolist(), b.outcome) == ([1, 2], [88.0, 90.5], DIED)
    assert c.actions.tolist() == [1, 0, 1] and c.states[:, 0].tolist() == [60.0, 61.0, 62.0]


def test_given_actions_set_the_ids_and_listed_features_their_order(tmp_path):
    path = csv(tmp_path, "trajectory_id,step,action,a,b,c", "7,0,low,1,2,3", "7,1,high,4,5,6")
    data = load(path, actions=["low", "medium", "high"], features=["c", "a"]).load(0)
    assert data.metadata.action_names == ("low", "medium", "high")
    assert data.trajectories[0].actions.tolist() == [0, 2]
    assert data.metadata.feature_names == ("c", "a")
    assert data.trajectories[0].states.tolist() == [[3.0, 1.0], [6.0, 4.0]]


def test_scaling_applies_the_given_constants_and_nothing_else(tmp_path):
    path = csv(tmp_path, HEADER, "1,0,0,80,2.0", "1,1,1,100,4.0")
    states = load(path, scaling={"hr": [90.0, 10.0]}).load(0).trajectories[0].states
    assert states.tolist() == [[-1.0, 2.0], [1.0, 4.0]]  # lactate is not listed: unscaled
    assert load(path).load(0).trajectories[0].states.tolist() == [[80.0, 2.0], [100.0, 4.0]]  # default: none


def test_a_site_column_with_text_labels_is_one_site_per_label(tmp_path):
    path = csv(tmp_path, HEADER + ",site", "1,0,0,1,1,boston", "2,0,0,1,1,austin", "3,0,1,1,1,boston")
    read = load(path).read()
    assert read.site_names == ("austin", "boston") and read.sites.tolist() == [1, 0, 1]
    assert read.data.notes == ("sites: 0 = austin, 1 = boston",)  # the run prints which site is which client


def test_unknown_outcomes_are_none_and_leave_every_trajectory_evaluated(tmp_path):
    path = csv(tmp_path, HEADER + ",outcome", "1,0,0,5,1,", "2,0,0,5,1,")
    data = load(path).load(0)
    assert [t.outcome for t in data.trajectories] == [None, None]
    assert data.metadata.evaluation_subset == "all"


def test_a_late_word_in_a_large_csvs_numeric_column_is_named_by_its_line(tmp_path):
    """Arrow types a CSV column by its first block; a word after it is still found."""
    rows = [f"{i},0,0,{i % 97},1.5" for i in range(200_000)]
    rows[150_000] = "150000,0,0,n/a?,1.5"
    path = csv(tmp_path, HEADER, *rows)
    with pytest.raises(DataFileError) as refused:
        load(path).load(0)
    assert str(refused.value) == f"{path}: line 150002, column 'hr': 'n/a?' is not a number"


# --- malformed input: one line naming the file, the row or trajectory, and the column ---------

MALFORMED = {
    "missing column": (
        ["trajectory_id,step,hr", "1,0,5"],
        {},
        "{path}: column 'action': missing",
    ),
    "missing listed feature": (
        [HEADER, "1,0,0,5,1"],
        {"features": ["hr", "spo2"]},
        "{path}: column 'spo2': missing",
    ),
    "non-numeric feature": (
        [HEADER, "1,0,0,5,1", "1,1,0,high,1"],
        {},
        "{path}: line 3, column 'hr': 'high' is not a number",
    ),
    "text listed as a feature": (
        [HEADER + ",ward", "1,0,0,5,1,icu"],
        {"features": ["hr", "ward"]},
        "{path}: line 2, column 'ward': 'icu' is not a number",
    ),
    "NaN feature": (
        [HEADER, "1,0,0,5,1", "1,1,0,NaN,1"],
        {},
        "{path}: line 3, column 'hr': missing (empty or NaN)",
    ),
    "empty feature": (
        [HEADER, "1,0,0,5,", "1,1,0,6,1"],
        {},
        "{path}: line 2, column 'lactate': missing (empty or NaN)",
    ),
    "infinite feature": (
        [HEADER, "1,0,0,5,inf"],
        {},
        "{path}: line 2, column 'lactate': inf is not a finite number",
    ),
    "feature beyond float32": (
        [HEADER, "1,0,0,5,1", "1,1,0,5,1e39"],
        {},
        "{path}: line 3, column 'lactate': 1e+39 is not a finite float32 (the type the model trains in, "
        "at most 3.4e+38 in size); fix the value or scale the column (data.scaling)",
    ),
    "feature beyond float32 once scaled": (
        [HEADER, "1,0,0,5,1", "1,1,0,-5e30,1"],
        {"scaling": {"hr": [0.0, 1e-9]}},
        "{path}: line 3, column 'hr': -5e+30 is -5e+39 once scaled by data.scaling, not a finite float32 "
        "(the type the model trains in, at most 3.4e+38 in size); fix the value or scale the column (data.scaling)",
    ),
    "gap in step": (
        [HEADER, "1,0,0,5,1", "1,1,0,5,1", "1,3,0,5,1"],
        {},
        "{path}: trajectory 1 (line 4), column 'step': step 2 is missing (step 1 is followed by step 3)",
    ),
    "duplicate step": (
        [HEADER, "1,0,0,5,1", "2,0,0,5,1", "2,1,0,5,1", "2,1,1,6,1"],
        {},
        "{path}: trajectory 2 (line 5), column 'step': step 1 appears twice (also line 4)",
    ),
    "step not from 0": (
        [HEADER, "x,1,0,5,1", "x,2,0,5,1"],
        {},
        "{path}: trajectory 'x' (line 2), column 'step': starts at step 1, not 0",
    ),
    "step not an integer": (
        [HEADER, "1,0.5,0,5,1"],
        {},
        "{path}: column 'step': must hold integers 0, 1, 2, ..., not double",
    ),
    "trajectory with no rows": (
        [HEADER],
        {},
        "{path}: no rows, so the data would have no trajectory",
    ),
    "empty trajectory id": (
        [HEADER, "1,0,0,5,1", ",1,0,5,1"],
        {},
        "{path}: line 3, column 'trajectory_id': empty",
    ),
    "empty action": (
        ["trajectory_id,step,action,hr", "1,0,up,5", "1,1,,5"],
        {},
        "{path}: line 3, column 'action': empty",
    ),
    "action unseen in training": (
        ["trajectory_id,step,action,hr", "1,0,up,5", "1,1,jump,5"],
        {"actions": ["up", "down"]},
        "{path}: line 3, column 'action': 'jump' is not an action of the run (data.actions)",
    ),
    "outcome not 0 or 1": (
        [HEADER + ",outcome", "1,0,0,5,1,2"],
        {},
        "{path}: line 2, column 'outcome': 2 is neither 1 (survived) nor 0 (died)",
    ),
    "outcome changing within a trajectory": (
        [HEADER + ",outcome", "1,0,0,5,1,1", "1,1,0,5,1,0"],
        {},
        "{path}: trajectory 1 (line 3), column 'outcome': differs between rows of the trajectory; it must be the same",
    ),
    "site changing within a trajectory": (
        [HEADER + ",site", "1,0,0,5,1,a", "1,1,0,5,1,b"],
        {},
        "{path}: trajectory 1 (line 3), column 'site': differs between rows of the trajectory; it must be the same",
    ),
    "empty site label": (
        [HEADER + ",site", "1,0,0,5,1,a", "2,0,0,5,1,"],
        {},
        "{path}: line 3, column 'site': empty",
    ),
    "integer sites with one empty": (
        [HEADER + ",site", "1,0,0,5,1,0", "2,0,0,5,1,2"],
        {},
        "{path}: column 'site': site 1 is empty: integer sites are the clients 0, 1, 2, ..., each with trajectories "
        "(text labels name sites freely)",
    ),
    "negative integer site": (
        [HEADER + ",site", "1,0,0,5,1,-1", "2,0,0,5,1,0"],
        {},
        "{path}: column 'site': site -1 is no client number: integer sites are the clients 0, 1, 2, ..., each with "
        "trajectories (text labels name sites freely)",
    ),
    "a column twice": (
        [HEADER + ",hr", "1,0,0,5,1,6"],
        {},
        "{path}: column 'hr': appears twice; column names must be unique",
    ),
    "no feature columns": (
        ["trajectory_id,step,action,ward", "1,0,0,icu"],
        {},
        "{path}: no feature columns (numeric columns besides ('trajectory_id', 'step', 'action'))",
    ),
    "unreadable CSV": (
        [HEADER, "1,0,0,5"],
        {},
        "{path}: cannot be read as csv: CSV parse error: Expected 5 columns, got 4: 1,0,0,5",
    ),
}


@pytest.mark.parametrize("case", MALFORMED, ids=str)
def test_malformed_csv_is_refused_in_one_line(case, tmp_path):
    lines, settings, error = MALFORMED[case]
    path = csv(tmp_path, *lines)
    with pytest.raises(DataFileError) as refused:
        load(path, **settings).load(0)
    # Arrow names the row of a parse error only when it reads on one thread.
    assert re.sub(r"Row #\d+: ", "", str(refused.value)) == error.format(path=path)


def _parquet(path: Path, **columns) -> Path:
    pq.write_table(pa.table(columns), path)
    return path


def test_a_parquet_nan_is_named_by_its_row(tmp_path):
    path = _parquet(tmp_path / "s.parquet", trajectory_id=[1, 1], step=[0, 1], action=[0, 1], hr=[1.0, float("nan")])
    with pytest.raises(DataFileError, match=r"^.*s\.parquet: row 1, column 'hr': missing \(empty or NaN\)$"):
        load(path).load(0)


def test_a_parquet_value_beyond_float32_is_named_by_its_row(tmp_path):
    """A float64 column may hold what float32, the training's type, cannot: refused, not inf."""
    path = _parquet(tmp_path / "s.parquet", trajectory_id=[1, 1], step=[0, 1], action=[0, 1], hr=[1.0, 1e39])
    with pytest.raises(DataFileError) as refused:
        load(path).load(0)
    assert str(refused.value) == (
        f"{path}: row 1, column 'hr': 1e+39 is not a finite float32 (the type the model trains in, at most "
        "3.4e+38 in size); fix the value or scale the column (data.scaling)"
    )
    largest = float(np.finfo(np.float32).max)
    path = _parquet(tmp_path / "t.parquet", trajectory_id=[1, 1], step=[0, 1], action=[0, 1], hr=[1.0, largest])
    (trajectory,) = load(path).load(0).trajectories
    assert np.isfinite(trajectory.states).all() and trajectory.states[1, 0] == largest


def test_an_empty_site_file_is_refused(tmp_path):
    full = csv(tmp_path, HEADER, "1,0,0,5,1", name="a.csv")
    empty = csv(tmp_path, HEADER, name="b.csv")
    with pytest.raises(DataFileError) as refused:
        load(full, empty).load(0)
    assert str(refused.value) == f"{empty}: no rows, so its site would have no trajectory"


def test_mismatched_feature_columns_across_sites_are_refused(tmp_path):
    a = csv(tmp_path, HEADER, "1,0,0,5,1", name="a.csv")
    b = csv(tmp_path, "trajectory_id,step,action,hr,spo2,age", "1,0,0,5,1,3", name="b.csv")
    with pytest.raises(DataFileError) as refused:
        load(a, b).load(0)
    assert (
        str(refused.value) == f"{b}: its feature columns differ from {a}'s: missing ['lactate'], extra ['age', 'spo2']"
    )


def test_the_same_features_in_another_column_order_are_read_by_name(tmp_path):
    a = csv(tmp_path, HEADER, "1,0,0,5,1", name="a.csv")
    b = csv(tmp_path, "lactate,trajectory_id,hr,step,action", "2,1,6,0,0", name="b.csv")
    second = load(a, b).load(0).trajectories[1]
    assert second.states.tolist() == [[6.0, 2.0]]


def test_a_site_column_in_one_of_several_files_is_refused(tmp_path):
    a = csv(tmp_path, HEADER, "1,0,0,5,1", name="a.csv")
    b = csv(tmp_path, HEADER + ",site", "1,0,0,5,1,x", name="b.csv")
    with pytest.raises(DataFileError, match="'site' column in one of several files"):
        load(a, b).load(0)


def test_action_labels_of_different_kinds_across_sites_are_refused(tmp_path):
    a = csv(tmp_path, HEADER, "1,0,0,5,1", name="a.csv")
    b = csv(tmp_path, HEADER, "1,0,up,5,1", name="b.csv")
    with pytest.raises(DataFileError) as refused:
        load(a, b).load(0)
    assert str(refused.value) == f"{b}: column 'action' holds text, but integers in {a}"


@pytest.mark.parametrize(
    ("name", "content", "error"),
    [
        ("site.xlsx", b"", "{path}: unsupported file type '.xlsx'; use .parquet or .csv"),
        ("site.parquet", None, "{path}: no such file"),
        ("site.parquet", b"not parquet at all", "{path}: cannot be read as parquet: "),
    ],
    ids=["unsupported", "missing", "unreadable"],
)
def test_an_unsupported_missing_or_unreadable_file_is_refused(name, content, error, tmp_path):
    path = tmp_path / name
    if content is not None:
        path.write_bytes(content)
    with pytest.raises(DataFileError) as refused:
        load(path).load(0)
    message = str(refused.value)
    assert message.startswith(error.format(path=path)) and "\n" not in message


def test_the_availability_check_reads_headers_only(tmp_path):
    """What a file's name and header show is refused before a run starts; rows are read later."""
    good = csv(tmp_path, HEADER, "1,0,0,5,1", "1,2,0,5,1", name="good.csv")  # a gap, seen only by load
    no_action = csv(tmp_path, "trajectory_id,step,hr", "1,0,5", name="no_action.csv")
    load(good).check_available()
    for source, error in [
        (load(good, no_action), f"{no_action}: column 'action': missing"),
        (load(good, features=["hr", "spo2"]), f"{good}: column 'spo2': missing"),
        (load(tmp_path / "absent.parquet"), f"{tmp_path / 'absent.parquet'}: no such file"),
        (
            load(tmp_path / "site.json"),
            f"{tmp_path / 'site.json'}: unsupported file type '.json'; use .parquet or .csv",
        ),
    ]:
        with pytest.raises(DataFileError) as refused:
            source.check_available()
        assert str(refused.value) == error
    with pytest.raises(DataFileError, match="step 1 is missing"):
        load(good).load(0)


@pytest.mark.parametrize(
    ("settings", "error"),
    [
        ({"paths": []}, "data.paths: no data files given; name one per site, or one for all"),
        ({"paths": ["a.csv"], "features": ["hr", "step"]}, "data.features: 'step' is a reserved column, not a feature"),
        (
            {"paths": ["a.csv"], "features": ["hr"], "scaling": {"spo2": [0, 1]}},
            "data.scaling: 'spo2' is not one of data.features",
        ),
    ],
)
def test_settings_the_configuration_cannot_check_alone_are_refused(settings, error):
    with pytest.raises(DataFileError) as refused:
        FilesSource(**settings)
    assert str(refused.value) == error


def test_a_scaling_of_an_absent_feature_is_refused(tmp_path):
    path = csv(tmp_path, HEADER, "1,0,0,5,1")
    with pytest.raises(DataFileError, match="^data.scaling: 'spo2' is not a feature column of "):
        load(path, scaling={"spo2": [0.0, 1.0]}).load(0)


# --- configuration ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("data", "error"),
    [
        ({"paths": "a.csv"}, "<config>: 'data.paths' must be list, got 'a.csv'"),
        ({"paths": []}, "<config>: 'data.paths' must be a non-empty list of distinct file paths, got []"),
        ({"features": ["hr", "hr"]}, "<config>: 'data.features' must be a non-empty list of distinct column names"),
        ({"scaling": {"hr": [80, 0]}}, "<config>: 'data.scaling' must be a mapping of feature names to [mean, std]"),
        ({"scaling": {"hr": [80]}}, "<config>: 'data.scaling' must be a mapping of feature names to [mean, std]"),
        ({"scaling": {"hr": [True, 1]}}, "<config>: 'data.scaling' must be a mapping of feature names to [mean, std]"),
        ({"actions": [0, 1]}, "<config>: 'data.actions' must be a non-empty list of distinct action labels"),
    ],
)
def test_the_files_keys_are_checked_in_the_configuration(data, error):
    with pytest.raises(ConfigError) as refused:
        config_from_dict({"data": data})
    assert str(refused.value).startswith(error)


def test_the_files_keys_reach_the_source(tmp_path):
    path = str(csv(tmp_path, HEADER, "1,0,0,5,1"))
    selected = {"source": "files"}
    raw = {"data": {**selected, "paths": [path], "features": ["hr"], "scaling": {"hr": [80, 10]}}}
    data = config_from_dict(raw).data
    source = SOURCES["files"](paths=data.paths, features=data.features, scaling=data.scaling, actions=data.actions)
    assert source == FilesSource(paths=[path], features=["hr"], scaling={"hr": [80, 10]})


# --- the command line -------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "error"),
    [
        (("--out", "{tmp}/x.xlsx"), "error: {tmp}/x.xlsx: unsupported file type '.xlsx'; use .parquet or .csv"),
        (
            ("--out", "{tmp}/x.csv", "--sites", "0"),
            "error: --sites must be in 1..20 (one trajectory each), got 0",
        ),
        (
            ("--out", "{tmp}/x.csv", "--sites", "21"),
            "error: --sites must be in 1..20 (one trajectory each), got 21",
        ),
        (("--out", "{tmp}/x.csv", "--trajectories", "0"), "error: --trajectories must be at least 1, got 0"),
        (("--out", "{tmp}/x.csv", "--seed", "-1"), "error: --seed must be in [0, 2^64), got -1"),
    ],
)
def test_data_export_refuses_bad_flags_in_one_line_and_writes_nothing(args, error, tmp_path, run_cli):
    args = tuple(arg.format(tmp=tmp_path) for arg in args)
    result = run_cli("data", "export", "--source", "gridworld", "--trajectories", "20", *args)
    assert (result.returncode, result.stdout, result.stderr) == (2, "", error.format(tmp=tmp_path) + "\n")
    assert list(tmp_path.iterdir()) == []


def test_data_export_never_overwrites_a_file(tmp_path, run_cli):
    out = csv(tmp_path, "precious")
    result = run_cli("data", "export", "--source", "gridworld", "--trajectories", "5", "--out", out)
    assert (result.returncode, result.stderr) == (
        2,
        f"error: {out} already exists; choose another --out or remove it\n",
    )
    assert out.read_text() == "precious\n" and sorted(tmp_path.iterdir()) == [out]


def test_train_data_sets_the_files_source_with_absolute_paths(tmp_path, run_cli, monkeypatch):
    import fedskill.cli

    seen = {}

    def build(config):
        seen["data"] = config.data
        raise fedskill.cli.RunDirError("stop here")

    monkeypatch.setattr(fedskill.cli, "build_federation", build)
    for name in ("a.csv", "b.csv"):
        csv(tmp_path, HEADER, "1,0,0,5,1", name=name)
    run_cli("train", "--data", "a.csv", "--data", "b.csv", cwd=tmp_path)
    assert seen["data"].source == "files"
    assert seen["data"].paths == [str(tmp_path / "a.csv"), str(tmp_path / "b.csv")]


def test_train_on_a_malformed_file_exits_2_in_one_line_and_writes_nothing(tmp_path, run_cli):
    bad = csv(tmp_path, HEADER, "1,0,0,5,1", "1,2,0,5,1")
    result = run_cli("train", "--data", bad, "--out", tmp_path / "run", "--no-progress")
    assert (result.returncode, result.stderr) == (
        2,
        f"error: {bad}: trajectory 1 (line 3), column 'step': step 1 is missing (step 0 is followed by step 2)\n",
    )
    assert sorted(tmp_path.iterdir()) == [bad]


# --- DP runs: the action vocabulary is declared, never read from the files ------------------

DP = {"epsilon": 8.0, "public_units": 100}


def test_a_dp_run_on_files_needs_the_action_labels_declared(tmp_path, run_cli):
    """Labels read from the files would make the model's output layer, hence the upload's
    length, and data.json depend on a site's data: one trajectory with a new label changes them."""
    data = csv(tmp_path, HEADER, "1,0,0,5,1")
    config = tmp_path / "run.yaml"
    config.write_text(json.dumps({"data": {"source": "files", "paths": [str(data)]}, "dp": DP}))
    result = run_cli("train", "--config", config, "--out", tmp_path / "run", "--no-progress")
    assert (result.returncode, result.stderr) == (
        2,
        f"error: {config}: data.source files with dp.epsilon needs 'data.actions' (the action labels in id "
        "order, agreed by the sites): labels read from the files would make the model's size, the uploads' "
        "length and data.json depend on a site's data\n",
    )
    assert sorted(tmp_path.iterdir()) == sorted([data, config])
    declared = {"source": "files", "paths": [str(data)], "actions": ["0", "1"]}
    assert config_from_dict({"data": declared, "dp": DP}).data.actions == ["0", "1"]
    config_from_dict({"data": {"source": "files", "paths": [str(data)]}})  # without DP: the files' labels


def test_a_dp_run_refuses_a_file_with_an_action_outside_the_declared_ones(tmp_path, run_cli):
    data = csv(tmp_path, "trajectory_id,step,action,hr", "1,0,up,5", "2,0,down,6", "3,0,left,7")
    config = tmp_path / "run.yaml"
    declared = {"source": "files", "paths": [str(data)], "actions": ["up", "down"]}
    config.write_text(json.dumps({"data": declared, "dp": DP}))
    result = run_cli("train", "--config", config, "--out", tmp_path / "run", "--no-progress")
    assert (result.returncode, result.stderr) == (
        2,
        f"error: {data}: line 4, column 'action': 'left' is not an action of the run (data.actions)\n",
    )
    assert sorted(tmp_path.iterdir()) == sorted([data, config])


# --- the round trip through training ----------------------------------------------------------

TINY = {
    "model": {"prototypes": 4},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": 4},
}


@pytest.mark.slow
def test_training_on_an_export_gives_the_metrics_of_training_on_the_source(tmp_path, run_cli, one_thread):
    out = tmp_path / "gridworld.parquet"
    assert run_cli("data", "export", "--source", "gridworld", "--out", out, "--trajectories", 120).returncode == 0
    runs = {}
    for name, data in {"source": {"n_trajectories": 120}, "files": {"source": "files", "paths": [str(out)]}}.items():
        (tmp_path / f"{name}.yaml").write_text(json.dumps({**TINY, "data": data}))
        run = tmp_path / name
        result = run_cli("train", "--config", tmp_path / f"{name}.yaml", "--out", run, "--no-progress")
        assert result.returncode == 0, result.stderr
        runs[name] = json.loads((run / "metrics.json").read_text())
    # The files have no exact references (oracle, window-Bayes): the models' rows must agree.
    assert runs["files"]["average"] == runs["source"]["average"]
    assert runs["files"]["clients"] == runs["source"]["clients"]


@pytest.mark.slow
def test_a_run_on_text_action_labels_names_each_action_id_in_its_directory(tmp_path, run_cli, one_thread):
    out = tmp_path / "gridworld.csv"
    assert run_cli("data", "export", "--source", "gridworld", "--out", out, "--trajectories", 120).returncode == 0
    header, *rows = out.read_text().splitlines()
    columns = [name.strip('"') for name in header.split(",")]
    column = columns.index("action")
    moves = ["north", "east", "south", "west"]
    relabelled = [",".join(moves[int(v)] if i == column else v for i, v in enumerate(row.split(","))) for row in rows]
    out.write_text("\n".join([header, *relabelled]) + "\n")
    (tmp_path / "run.yaml").write_text(json.dumps({**TINY, "federation": {**TINY["federation"], "rounds": 1}}))
    result = run_cli(
        "train", "--config", tmp_path / "run.yaml", "--data", out, "--out", tmp_path / "run", "--no-progress"
    )
    assert result.returncode == 0, result.stderr
    names = json.loads((tmp_path / "run" / "data.json").read_text())
    assert names["actions"] == {"0": "east", "1": "north", "2": "south", "3": "west"}  # sorted labels
    assert names["features"] == columns[column + 1 :]
