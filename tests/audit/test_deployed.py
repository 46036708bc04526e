"""`fedskill-secure audit SERVER_DIR --site SITE_DIR`: a deployed federation audited per party.

The layouts come from simulation runs split by ``conftest.deploy`` into the server's
directory and one per site, each with its own re-chained ledger: the audit fixtures'
private run (fast), and a DP run really trained (slow, once per module)."""

from __future__ import annotations

import base64
import json
import shutil

import numpy as np
import pytest

from audit.checks import check_chain, check_epsilon, check_masking, check_projection, format_line, run_checks
from audit.epsilon import recompute, spends_by_client, tolerance
from audit.run_dir import open_run
from audit.schema import LEDGER_FILE, PROJECTION_FILE, SECAGG_PARTICIPATION_FILE, LedgerKind, server_view_name
from privacy.secagg.participation import ParticipationLog

from .conftest import CLIENTS, SAMPLE_RATES, cumulative_pld_epsilons, deploy


def _findings(verdict) -> list[str]:
    return [str(finding) for finding in verdict.findings]


def _prototype(site, index: int) -> np.ndarray:
    with np.load(site / PROJECTION_FILE) as archive:
        return np.asarray(archive["prototypes"][index], dtype=np.float64)


@pytest.mark.parametrize("client", range(CLIENTS))
def test_each_site_audited_against_the_server_passes_every_check(deployed, client):
    site = deployed.site(client)
    results = run_checks(open_run(deployed.server, site))
    assert [r.name for r in results if not r.passed] == [], [format_line(r) for r in results]
    reasons = {r.name: r.verdict.reason for r in results}
    assert reasons["chain"].startswith("server's ledger: ") and "; site's ledger: " in reasons["chain"]
    # The site's own epsilon, recomputed from its own ledger: the value the fixture's exact
    # accountant reported, and no other client's.
    reported = cumulative_pld_epsilons(SAMPLE_RATES[client])[-1]
    assert reasons["epsilon"].startswith(f"client {client}: {reported:.3f} reported (opacus.prv) vs {reported:.3f} PLD")
    assert reasons["epsilon"].count("client ") == 1
    assert reasons["projection"].startswith("1 clients projected once each after the last round (3)")
    assert "and every file of the server's directory (" in reasons["projection"]
    own = 5 if client == 2 else 6  # one per instance, but client 2 dropped out of one
    assert f" masked inputs ({own} of them the site's, client {client}) parsed" in reasons["masking"]


@pytest.mark.parametrize("party", ["server", "site"])
def test_a_tampered_ledger_line_fails_check_1_naming_that_ledger(deployed, party):
    directory = deployed.server if party == "server" else deployed.site(1)
    lines = (directory / LEDGER_FILE).read_bytes().splitlines(keepends=True)
    lines[2] = lines[2].replace(b'"time":', b'"time":1', 1)  # another number: the entry's only change
    (directory / LEDGER_FILE).write_bytes(b"".join(lines))
    verdict = check_chain(open_run(deployed.server, deployed.site(1)))
    assert _findings(verdict) == [
        f"{directory}/{LEDGER_FILE}:3: content does not match its hash (the entry was edited)"
    ]


@pytest.mark.parametrize(
    "name", [LEDGER_FILE, "config.yaml", f"server_view/{server_view_name(1)}", "checkpoints/round_0009.pt", "notes.bin"]
)
def test_a_sites_prototype_planted_in_any_server_file_fails_check_3_naming_the_file(deployed, name):
    site = deployed.site(2)
    planted = deployed.server / name
    planted.parent.mkdir(parents=True, exist_ok=True)
    with open(planted, "ab") as handle:  # an existing file keeps its content before it
        handle.write(b"\x00" * 3 + _prototype(site, 1).tobytes())
    findings = _findings(check_projection(open_run(deployed.server, site)))
    leaks = [finding for finding in findings if "projected prototype" in finding]
    assert len(leaks) == 1, findings
    assert leaks[0].startswith(f"{planted}: bytes from offset ")
    assert leaks[0].endswith(f"are client 2's projected prototype 1 ({site}/{PROJECTION_FILE}) as float64")


def test_another_sites_prototype_is_not_this_sites_finding(deployed):
    """Each site searches for its own outputs: site 0's prototype at the server fails site 0's
    audit, not site 1's (which cannot know it)."""
    (deployed.server / "notes.bin").write_bytes(_prototype(deployed.site(0), 0).tobytes())
    assert not check_projection(open_run(deployed.server, deployed.site(0))).passed
    assert check_projection(open_run(deployed.server, deployed.site(1))).passed


def test_the_server_directory_alone_says_which_checks_need_a_site(deployed, run_cli):
    result = run_cli("audit", deployed.server)
    assert (result.returncode, result.stderr) == (0, "")
    lines = result.stdout.splitlines()
    assert lines[0].startswith(f"audit of the server's directory {deployed.server} (without --site")
    assert [line.split()[:3] for line in lines[1:]] == [
        ["PASS", "1", "chain"],
        ["PASS", "2", "epsilon"],
        ["PASS", "3", "projection"],
        ["PASS", "4", "masking"],
        ["PASS", "5", "selftest"],
    ]
    not_applicable = [line.split()[2] for line in lines[1:] if "not applicable without --site: " in line]
    assert not_applicable == ["epsilon", "projection", "selftest"]
    assert "instances: " in lines[4] and "masked inputs parsed from their bytes" in lines[4]


def test_the_cli_audits_a_site_and_exits_1_when_a_check_fails(deployed, run_cli):
    site = deployed.site(0)
    result = run_cli("audit", deployed.server, "--site", site)
    assert result.returncode == 0, result.stdout
    header = f"audit of the site's directory {site} against the server's {deployed.server}"
    assert result.stdout.splitlines()[0] == header
    (site / PROJECTION_FILE).unlink()
    result = run_cli("audit", deployed.server, "--site", site)
    assert result.returncode == 1
    assert f"FAIL  3 projection  {site}/{PROJECTION_FILE}: cannot read projection outputs" in result.stdout


@pytest.mark.parametrize(
    ("arguments", "message"),
    [
        (lambda d: [d.out / "missing"], "{out}/missing is not a directory"),
        (lambda d: [d.server, "--site", d.out / "missing"], "--site {out}/missing is not a directory"),
        (lambda d: [d.server, "--site", d.server / LEDGER_FILE], "--site {out}/server/ledger.jsonl is not a directory"),
        (
            lambda d: [d.server, "--site", d.out / "sites"],
            "--site {out}/sites is not a site's run directory (no ledger.jsonl)",
        ),
    ],
)
def test_bad_paths_are_one_line_errors_with_exit_code_2(deployed, run_cli, arguments, message):
    result = run_cli("audit", *arguments(deployed))
    assert (result.returncode, result.stdout, result.stderr) == (2, "", f"error: {message.format(out=deployed.out)}\n")


def test_a_simulation_run_directory_with_site_is_refused(private_run, deployed, run_cli):
    result = run_cli("audit", private_run, "--site", deployed.site(0))
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr == (
        f"error: {private_run} is a simulation's run directory (it has clients/, every party's files in one): "
        "audit it without --site\n"
    )


def test_report_on_a_server_directory_is_a_one_line_error(deployed, run_cli):
    result = run_cli("report", deployed.server)
    assert (result.returncode, result.stdout) == (2, "")
    assert result.stderr.startswith(f"error: {deployed.server} is a deployed server's directory: `report` reads")
    assert result.stderr.count("\n") == 1


def test_a_site_declaring_another_target_than_the_server_fails_check_2(deployed, files):
    def announce_4(entries):
        entries[0]["privacy"]["target_epsilon"] = 4.0
        return entries

    files.rechain(deployed.server, announce_4)
    site = deployed.site(0)
    assert _findings(check_epsilon(open_run(deployed.server, site))) == [
        f"{site}/{LEDGER_FILE}:1: privacy.target_epsilon is 8.0, but the server's run_start "
        f"({deployed.server}/{LEDGER_FILE}:1) declares 4.0"
    ]


def test_a_site_entry_in_the_servers_ledger_fails_check_1(deployed, files):
    def with_a_dp_round(entries):
        dp_round = next(e for e in map(json.loads, files.ledger_lines(deployed.site(0))) if e["kind"] == "dp_round")
        return entries[:1] + [dp_round] + entries[1:]

    files.rechain(deployed.server, with_a_dp_round)
    (finding,) = _findings(check_chain(open_run(deployed.server, deployed.site(0))))
    assert finding.startswith(
        f"{deployed.server}/{LEDGER_FILE}:2: a dp_round entry in the server's ledger, which holds"
    )


def test_a_site_ledger_holding_another_clients_entries_fails_check_1(deployed, files):
    def with_client_2s(entries):
        theirs = [e for e in map(json.loads, files.ledger_lines(deployed.site(2))) if e["kind"] == "dp_round"]
        return entries[:-1] + theirs[-1:] + entries[-1:]  # client 2's last round, before run_end

    site = deployed.site(1)
    files.rechain(site, with_client_2s)
    assert _findings(check_chain(open_run(deployed.server, site))) == [
        f"{site}/{LEDGER_FILE}: entries of clients [1, 2]: a site's ledger holds its own client's only"
    ]


def test_a_sum_over_the_site_without_its_masked_input_fails_check_4(deployed):
    """The site's input is in a decoded sum, but nothing masked from it is in the view."""
    path = deployed.server / "server_view" / server_view_name(0)
    view = json.loads(path.read_text())
    view["messages"] = [m for m in view["messages"] if not (m["type"] == "MaskedInput" and m["sender"] == 1)]
    path.write_text(json.dumps(view))
    findings = _findings(check_masking(open_run(deployed.server, deployed.site(1))))
    assert findings == [
        f"{path}: included: the sum was decoded over client 1, but the view holds no masked input from it: "
        "how its input reached the server cannot be checked"
    ]
    assert check_masking(open_run(deployed.server, deployed.site(0))).passed  # site 0's inputs are all there


def _first_instance(deployed) -> dict:
    return json.loads((deployed.server / "server_view" / server_view_name(0)).read_text())


def test_a_sum_the_site_helped_unmask_that_the_server_did_not_publish_fails_check_4(deployed):
    """The site's participation log against the server's view: a sum the server keeps to itself."""
    first = _first_instance(deployed)
    log = deployed.site(1) / SECAGG_PARTICIPATION_FILE
    ParticipationLog(log).admit(first["purpose"], first["included"])
    assert check_masking(open_run(deployed.server, deployed.site(1))).passed  # the view holds that sum
    ParticipationLog(log).admit(first["purpose"] + " ", first["included"])
    findings = _findings(check_masking(open_run(deployed.server, deployed.site(1))))
    unpublished = f"{first['purpose']} "  # the same purpose with a trailing space: another instance
    assert findings == [
        f"{log}: the site helped unmask {unpublished} for clients {first['included']}; no sum in the server's view"
    ]


def test_one_purpose_decoded_for_two_survivor_sets_fails_check_4(deployed):
    first = _first_instance(deployed)
    again = {**first, "instance": 99, "included": first["included"][:-1]}
    copy = deployed.server / "server_view" / server_view_name(99)
    copy.write_text(json.dumps(again))
    findings = _findings(check_masking(open_run(deployed.server, deployed.site(0))))
    assert any(
        f"{first['purpose']} was decoded for 2 survivor sets; their difference reveals uploads" in f for f in findings
    )


# -- a trained run ------------------------------------------------------------------------

TINY_DP = {
    "data": {"n_trajectories": 120},
    "model": {"prototypes": 4},
    "federation": {"clients": 3, "rounds": 2, "local_epochs": 1, "batch_size": 64, "clusters": 4},
    "dp": {"epsilon": 4.0, "expected_batch_units": 16.0},
}


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """(the simulation's run directory, its deployment) of TINY_DP, trained once. Read it only."""
    import torch

    from fedskill.config import config_from_dict
    from fedskill.run_dir import prepare_run_dir
    from fedskill.train import train

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        config = config_from_dict(TINY_DP)
        run = prepare_run_dir(config, tmp_path_factory.mktemp("trained") / "run")
        train(config, run, progress=False)
    finally:
        torch.set_num_threads(threads)
    return run, deploy(run, run.parent / "out")


@pytest.mark.slow
@pytest.mark.parametrize("client", range(3))
def test_a_trained_dp_run_deployed_passes_every_check_at_every_site(trained, client):
    simulation, deployment = trained
    site = open_run(deployment.server, deployment.site(client)).site
    results = run_checks(open_run(deployment.server, deployment.site(client)))
    assert all(r.passed for r in results), [format_line(r) for r in results if not r.passed]
    assert not any("not applicable" in r.verdict.reason for r in results)
    # Recomputed from the site's ledger: within tolerance of what the site reported, and the
    # very number the simulation's own ledger recomputes for this client.
    by_client, problems = spends_by_client(site.entries(LedgerKind.DP_ROUND))
    assert problems == [] and list(by_client) == [client]
    final = recompute(by_client[client])[-1]
    assert abs(final.spend.reported - final.reference) <= tolerance(final.reference)
    whole, _ = spends_by_client(open_run(simulation).site.entries(LedgerKind.DP_ROUND))
    assert recompute(whole[client])[-1].pld == final.pld


@pytest.mark.slow
def test_a_prototype_in_a_trained_servers_checkpoint_fails_check_3(trained, tmp_path):
    import torch

    _, deployment = trained
    out = shutil.copytree(deployment.out, tmp_path / "out")
    server, site = out / "server", out / "sites" / "site-1"
    checkpoint = server / "checkpoints" / "round_0002.pt"
    state = torch.load(checkpoint, weights_only=True)
    state["kept"] = torch.from_numpy(_prototype(site, 0))  # a server that kept what it should never see
    torch.save(state, checkpoint)
    findings = _findings(check_projection(open_run(server, site)))
    # A projected prototype is its segment's representation, so both are found, in that file.
    assert findings and all(finding.startswith(f"{checkpoint}: bytes from offset ") for finding in findings)
    assert any(f"are client 1's projected prototype 0 ({site}/{PROJECTION_FILE})" in finding for finding in findings)


def test_a_planted_message_is_also_found_where_the_view_is_parsed(deployed):
    """A prototype inside a message the server received is named by message, as today, with
    the server's directory in front."""
    site = deployed.site(0)
    path = deployed.server / "server_view" / server_view_name(0)
    view = json.loads(path.read_text())
    raw = bytearray(base64.b64decode(view["messages"][0]["bytes"]))
    prototype = _prototype(site, 2)
    raw[40 : 40 + prototype.nbytes] = prototype.tobytes()
    view["messages"][0]["bytes"] = base64.b64encode(bytes(raw)).decode()
    path.write_text(json.dumps(view))
    findings = _findings(check_projection(open_run(deployed.server, site)))
    label = f"client 0's projected prototype 2 ({site}/{PROJECTION_FILE})"
    assert f"{path}: messages[0]: bytes from offset 40 are {label} as float64" in findings


def test_a_site_ledger_without_its_projection_fails_check_3(deployed, files):
    """Without a projection (and, non-private, without dp_round entries) a site's ledger names
    no client id: the missing projection must still be found."""
    site = deployed.site(0)
    files.rechain(site, lambda entries: [e for e in entries if e["kind"] not in ("projection", "dp_round")])
    assert _findings(check_projection(open_run(deployed.server, site))) == [
        f"{site}/{LEDGER_FILE}: no projection entry, but the run's model has prototypes"
    ]


def test_a_site_clipping_at_another_norm_than_the_server_declares_fails_check_2(deployed, files):
    def clip_at_2(entries):
        entries[0]["config"]["dp"]["max_grad_norm"] = 2.0
        return entries

    files.rechain(deployed.server, clip_at_2)
    site = deployed.site(1)
    assert _findings(check_epsilon(open_run(deployed.server, site))) == [
        f"{site}/{LEDGER_FILE}:1: config.dp.max_grad_norm is 1.0, but the server's run_start "
        f"({deployed.server}/{LEDGER_FILE}:1) declares 2.0"
    ]


def test_a_site_that_trained_without_dp_in_a_private_federation_fails_check_2(deployed, files):
    """A null unit is a statement: the site declares a non-private run, the server a private one."""

    def not_private(entries):
        entries[0]["privacy"] = {name: None for name in entries[0]["privacy"]}
        return [e for e in entries if e["kind"] not in ("dp_round", "decomposability_selftest")]

    site = deployed.site(0)
    files.rechain(site, not_private)
    findings = _findings(check_epsilon(open_run(deployed.server, site)))
    assert findings == [
        f"{site}/{LEDGER_FILE}:1: privacy.unit is None, but the server's run_start "
        f"({deployed.server}/{LEDGER_FILE}:1) declares 'trajectory'"
    ]
