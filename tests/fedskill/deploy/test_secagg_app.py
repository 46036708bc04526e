"""A site's ClientApp takes part only in an instance whose roster is the one it checked
(fedskill.deploy.secagg_app.client_index), without running Flower."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from fedskill.deploy.inputs import create_sites
from fedskill.deploy.roster import RosterError, read_roster
from fedskill.deploy.secagg_site import client_index
from fedskill.deploy.site_identity import load_site
from privacy.secagg import SecAggParams, crypto
from privacy.secagg.simulation import new_session

SITES = 4


@pytest.fixture
def federation(tmp_path):
    """Four site directories, their roster, and an instance the server built from that roster."""
    dirs, roster_path = create_sites(tmp_path, [np.zeros(3)] * SITES)
    roster = read_roster(roster_path)
    config = new_session(SecAggParams(), list(roster.public_keys().values()), 3)
    return [load_site(d) for d in dirs], roster, config


def test_each_site_finds_its_own_index_in_its_own_roster(federation):
    sites, roster, config = federation
    assert [client_index(config, roster, site) for site in sites] == list(range(SITES))


def test_a_roster_with_one_key_swapped_by_the_server_is_refused(federation):
    sites, roster, config = federation
    forged = config.roster[:2] + (crypto.public_bytes(crypto.new_identity_key()),) + config.roster[3:]
    for site in sites:  # every site refuses, also the ones whose own key is still in place
        with pytest.raises(RosterError, match="is not this roster of 4 sites"):
            client_index(replace(config, roster=forged), roster, site, "roster.json")


def test_a_reordered_or_shortened_roster_is_refused(federation):
    sites, roster, config = federation
    reordered = config.roster[1:] + config.roster[:1]
    with pytest.raises(RosterError, match="refusing to take part"):
        client_index(replace(config, roster=reordered), roster, sites[0])
    shortened = new_session(SecAggParams(), config.roster[:3], config.length)
    with pytest.raises(RosterError, match="3 keys is not this roster of 4"):
        client_index(shortened, roster, sites[0])


def test_a_federation_size_other_than_the_rosters_is_refused(federation):
    sites, roster, config = federation
    # With a threshold given as a count, a larger federation is a valid configuration; the
    # site still refuses it: thresholds resolved against a federation it does not know.
    larger = new_session(SecAggParams(threshold=3), config.roster, config.length, federation_size=40)
    with pytest.raises(RosterError, match="federation size is 40, this roster lists 4"):
        client_index(larger, roster, sites[0], "roster.json")


def test_a_site_its_own_roster_does_not_list_is_refused(federation, tmp_path):
    _, roster, config = federation
    (outsider_dir,), _ = create_sites(tmp_path / "elsewhere", [np.zeros(3)])
    with pytest.raises(RosterError, match="does not list this site's key"):
        client_index(config, roster, load_site(outsider_dir))


def test_the_apps_import_no_torch():
    """Flower starts a fresh ClientApp process for every stage: importing torch (several
    seconds) in each would dominate a stage's time."""
    probe = "import sys, fedskill.deploy.secagg_app; print(sorted(m for m in ('torch', 'opacus') if m in sys.modules))"
    found = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True)
    assert found.stdout.strip() == "[]"
