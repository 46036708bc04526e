"""A DP run's plan, from its configuration alone: each site's public size, the delta every
client is held to, and the DP-SGD steps each client will take.

None of these figures reads a site's data, so none of them reveals anything about it.
``fedskill.config`` checks a DP run's figures with them before anything runs, and
``fedskill.dp_client.PrivateTrainer`` trains to them.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

from fedskill.data.splits import SPLIT_FRACTIONS
from privacy.dp.calibration import TrainingPlan, default_delta

if TYPE_CHECKING:  # only for the hints: fedskill.config imports this module to check DP runs
    from fedskill.config import Config


def public_units(config: Config) -> int:
    """Each site's size in privacy units, as the run treats it: public.

    ``dp.public_units`` when the consortium declares it; otherwise the configuration's
    planned training trajectories per site (the selected source's trajectory count times
    the training fraction, over the sites), rounded up to two significant figures: 2900
    for the grid-world default's 8517 training trajectories over 3 sites, 2300 for the
    sepsis cohort's 6851. Either way it is fixed before any data is read, so what it
    determines (FedAvg weights, the Poisson rate, the step plan, the default delta)
    reveals nothing about a site's data.
    """
    if config.dp.public_units is not None:
        return config.dp.public_units
    planned = config.data.planned_trajectories * SPLIT_FRACTIONS[0] / config.federation.clients
    step = 10 ** max(math.floor(math.log10(planned)) - 1, 0)
    return int(math.ceil(planned / step) * step)


def training_plan(config: Config) -> TrainingPlan:
    """Each client's DP-SGD step plan for the run, from public figures only."""
    dp, fed = config.dp, config.federation
    return TrainingPlan(public_units(config), dp.expected_batch_units, fed.rounds, fed.local_epochs)


def run_delta(config: Config) -> float:
    """The delta every client of the run is held to: ``dp.delta``, or the default for the
    public size (``default_delta``)."""
    return config.dp.delta if config.dp.delta is not None else default_delta(public_units(config))
