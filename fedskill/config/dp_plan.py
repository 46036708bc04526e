"""A DP run's plan, from its configuration alone: each site's public size, the delta every
client is held to, and the DP-SGD steps each client will take.

None of these figures reads a site's data, so none of them reveals anything about it.
``fedskill.config`` checks a DP run's figures with them before anything runs, and
``fedskill.dp_client.PrivateTrainer`` trains to them. One check reads a site's own count,
at the site only: ``site_delta_problem``, whether the delta suits the units it truly holds.
"""

from __future__ import annotations

import math

from fedskill.config.schema import Config
from fedskill.data.splits import SPLIT_FRACTIONS
from privacy.dp.calibration import TrainingPlan, default_delta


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


# delta x N above this lets a mechanism publish one of a site's N units outright with
# probability delta x N (docs/dp.md, "Accepted epsilon and delta"); the default delta keeps
# it at 0.1 for a site of the public size.
MAX_DELTA_TIMES_UNITS = 0.1


def site_delta_problem(config: Config, client: int, n_units: int) -> str | None:
    """Why a site holding ``n_units`` privacy units must not train under the run's delta,
    or None: delta x n_units above MAX_DELTA_TIMES_UNITS. A site whose true size is above
    the public one (``federation.partition: dirichlet``, or a declared size too small) can
    hold that many. The site checks this itself, before it trains; the message names no
    size (a deployed site's error reply reaches the server), only the fix."""
    delta = run_delta(config)
    if delta * n_units <= MAX_DELTA_TIMES_UNITS:
        return None
    return (
        f"client {client} holds more privacy units than delta {delta:g} allows (delta x units must be at most "
        f"{MAX_DELTA_TIMES_UNITS:g}); declare a dp.public_units of at least its size, or set dp.delta to at most "
        f"{MAX_DELTA_TIMES_UNITS:g} over its size"
    )
