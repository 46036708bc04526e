"""A site's input vector for one instance, and a federation's site directories on one machine."""

from __future__ import annotations

import numpy as np
import pytest

from fedskill.deploy.inputs import INPUT_FILE, create_sites, load_input, write_input
from fedskill.deploy.roster import position_of, read_roster
from fedskill.deploy.site_identity import SiteError, load_site


def test_create_sites_makes_site_directories_listed_in_order_by_their_roster(tmp_path):
    inputs = [np.arange(5.0) * i for i in range(3)]
    dirs, roster_path = create_sites(tmp_path, inputs)
    roster = read_roster(roster_path)
    for i, site_dir in enumerate(dirs):
        site = load_site(site_dir)  # a complete site directory: key, site.json and public.json agree
        assert position_of(roster, site.entry) == i
        np.testing.assert_array_equal(load_input(site_dir), inputs[i])
    assert len(roster.entries) == 3


def test_an_input_is_written_once(tmp_path):
    write_input(tmp_path, np.ones(2))
    with pytest.raises(SiteError, match="already exists"):
        write_input(tmp_path, np.zeros(2))
    np.testing.assert_array_equal(load_input(tmp_path), np.ones(2))


def test_an_input_that_needs_pickle_is_refused(tmp_path):
    np.save(tmp_path / INPUT_FILE, np.array([{"code": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(SiteError, match=f"{INPUT_FILE}: cannot read"):
        load_input(tmp_path)


def test_a_missing_input_names_its_file(tmp_path):
    with pytest.raises(SiteError, match=f"{INPUT_FILE}: cannot read"):
        load_input(tmp_path)
