"""The roster: built from the sites' public entries only, checked by every site, and the
key list secure aggregation verifies the sites' signatures against."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fedskill.deploy.roster import RosterEntry, RosterError, check_roster, position_of, read_roster
from fedskill.deploy.site_identity import IDENTITY_FILE, PUBLIC_FILE, Site, init_site, load_site
from privacy.secagg import BadSignature, SecureAggregator, crypto

NAMES = ("hospital-a", "hospital-b", "hospital-c")


@pytest.fixture
def sites(tmp_path: Path) -> list[Site]:
    data = tmp_path / "data.csv"
    data.write_text("trajectory,step\n")
    return [init_site(tmp_path / "sites" / name, data) for name in NAMES]


def _build(run_cli, tmp_path: Path, *entries: object) -> tuple[int, str]:
    result = run_cli("site", "roster", *entries, "--out", tmp_path / "roster.json")
    return result.returncode, result.stderr


def test_roster_of_three_sites_lists_their_public_entries_in_order(run_cli, tmp_path, sites):
    # Two given as directories, one as the public.json a site would have sent.
    code, err = _build(run_cli, tmp_path, sites[0].path, sites[1].path, sites[2].path / PUBLIC_FILE)
    assert code == 0, err
    listed = json.loads((tmp_path / "roster.json").read_text())
    assert listed == [json.loads((site.path / PUBLIC_FILE).read_text()) for site in sites]
    roster = read_roster(tmp_path / "roster.json")
    assert [position_of(roster, load_site(site.path).entry) for site in sites] == [0, 1, 2]
    assert roster.public_keys() == {i: crypto.public_bytes(site.identity) for i, site in enumerate(sites)}
    checked = run_cli("site", "check", sites[1].path, tmp_path / "roster.json")
    assert checked.returncode == 0 and "as client 1 of 3" in checked.stdout
    assert all(site.entry.fingerprint in checked.stdout for site in sites)


def test_the_private_keys_appear_in_no_file_but_their_own_after_a_roster_build(run_cli, tmp_path, sites):
    assert _build(run_cli, tmp_path, *(site.path for site in sites))[0] == 0
    for site in sites:
        secret, pem = site.identity.private_bytes_raw(), (site.path / IDENTITY_FILE).read_bytes()
        forms = (secret, secret.hex().encode(), pem.splitlines()[1])  # raw, hex, the PEM's base64 body
        holders = [
            path for path in tmp_path.rglob("*") if path.is_file() and any(form in path.read_bytes() for form in forms)
        ]
        assert holders == [site.path / IDENTITY_FILE]


def test_the_roster_build_needs_no_key_file(run_cli, tmp_path, sites):
    for site in sites:  # what the coordinator has: the sites' directories without their keys
        (site.path / IDENTITY_FILE).rename(tmp_path / f"{site.record.name}.pem")
    assert _build(run_cli, tmp_path, *(site.path for site in sites))[0] == 0


def test_duplicate_keys_and_names_are_refused_writing_nothing(run_cli, tmp_path, sites):
    copy = tmp_path / "copy.json"
    copy.write_bytes((sites[0].path / PUBLIC_FILE).read_bytes())
    code, err = _build(run_cli, tmp_path, sites[0].path, sites[1].path, copy)
    assert code == 2 and "entries 0 and 2 are both named 'hospital-a'" in err and err.count("\n") == 1

    renamed = RosterEntry("hospital-z", sites[0].entry.public_key)
    copy.write_text(json.dumps(renamed.to_json()))
    code, err = _build(run_cli, tmp_path, sites[0].path, copy)
    assert code == 2 and "have the same public key" in err and sites[0].entry.fingerprint in err

    other = RosterEntry("hospital-a", crypto.public_bytes(crypto.new_identity_key()))
    with pytest.raises(RosterError, match="both named"):
        check_roster([sites[0].entry, other])
    assert not (tmp_path / "roster.json").exists()


def test_an_entry_whose_fingerprint_is_not_its_key_is_refused(run_cli, tmp_path, sites):
    entry = json.loads((sites[0].path / PUBLIC_FILE).read_text())
    entry["fingerprint"] = sites[1].entry.fingerprint
    (tmp_path / "forged.json").write_text(json.dumps(entry))
    code, err = _build(run_cli, tmp_path, tmp_path / "forged.json")
    assert code == 2 and "the fingerprint is not its public key's" in err


def test_a_site_refuses_a_roster_without_its_own_key(run_cli, tmp_path, sites):
    assert _build(run_cli, tmp_path, sites[0].path, sites[1].path)[0] == 0
    result = run_cli("site", "check", sites[2].path, tmp_path / "roster.json")
    assert result.returncode == 2 and result.stdout == ""
    assert result.stderr == (
        f"error: {tmp_path / 'roster.json'}: does not list this site's key"
        f" (fingerprint {sites[2].entry.fingerprint}); do not use it\n"
    )
    renamed = check_roster([RosterEntry("hospital-z", sites[0].entry.public_key)])
    with pytest.raises(RosterError, match="under the name 'hospital-z', not 'hospital-a'"):
        position_of(renamed, sites[0].entry)


def test_aggregation_with_the_sites_own_keys_sums_exactly_and_a_substituted_roster_key_is_rejected(sites):
    roster = check_roster(site.entry for site in sites)
    identities = {client: load_site(site.path).identity for client, site in enumerate(sites)}  # each site's own
    inputs = {client: np.array([1.0 + client, -2.0, 0.25 * client]) for client in identities}  # exact in fixed point
    aggregator = SecureAggregator(roster=sorted(identities), identities=identities, public_keys=roster.public_keys())
    result = aggregator.aggregate(inputs, purpose="weights")
    assert result.included == (0, 1, 2) and np.array_equal(result.sum, np.sum(list(inputs.values()), axis=0))

    # A roster that lists another key for hospital-b (well formed: its fingerprint matches).
    substitute = RosterEntry("hospital-b", crypto.public_bytes(crypto.new_identity_key()))
    tampered = check_roster([roster.entries[0], substitute, roster.entries[2]])
    with pytest.raises(RosterError, match="does not list this site's key"):
        position_of(tampered, sites[1].entry)  # hospital-b itself refuses it
    impostor = SecureAggregator(roster=sorted(identities), identities=identities, public_keys=tampered.public_keys())
    with pytest.raises(BadSignature, match="advertised keys"):  # and the protocol rejects its signatures
        impostor.aggregate(inputs, purpose="weights")
