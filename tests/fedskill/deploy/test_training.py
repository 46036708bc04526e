"""A site trains only under the configuration it agreed to (fedskill.deploy.training.agreed_config)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import pytest

from audit.schema import CONFIG_FILE
from fedskill.config import Config, save_config
from fedskill.deploy.site_identity import SiteError
from fedskill.deploy.training import agreed_config


def _agreed(site_dir: Path, config: Config) -> Config:
    save_config(config, site_dir / CONFIG_FILE)
    return config


def test_the_server_configuration_the_site_agreed_to_is_taken(tmp_path: Path) -> None:
    own = _agreed(tmp_path, Config())
    assert agreed_config(Config(), tmp_path) == own


def test_a_server_that_changes_the_privacy_settings_is_refused_naming_the_keys(tmp_path: Path) -> None:
    own = _agreed(tmp_path, dataclasses.replace(Config(), dp=dataclasses.replace(Config().dp, epsilon=8.0)))
    sent = dataclasses.replace(own, dp=dataclasses.replace(own.dp, epsilon=80.0))
    with pytest.raises(SiteError, match=r"differs from this site's .*config.yaml at dp\.epsilon; refusing"):
        agreed_config(sent, tmp_path)


def test_a_site_without_its_own_configuration_refuses_to_train(tmp_path: Path) -> None:
    with pytest.raises(SiteError, match="config.yaml is missing: a site trains only under the configuration"):
        agreed_config(Config(), tmp_path)
