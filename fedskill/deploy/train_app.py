"""The Flower apps of a FedSkill training run: the ServerApp and the sites' ClientApp.

What each stage does is in :mod:`fedskill.deploy.training`. A site's SuperNode starts a
fresh ClientApp process for every message, and this module is what each one imports:
it imports :mod:`~fedskill.deploy.training`, and with it torch, only in the train and
finish stages. The secure aggregation stages of a round take the site's upload and its
participation log from the files the round's train stage named in ``context.state``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from flwr.app import Context, Message
from flwr.clientapp import ClientApp
from flwr.serverapp import Grid, ServerApp

from privacy.secagg import ParticipationLog

from .codec import ROUND_FILES
from .secagg_site import answer_stage

server_app = ServerApp()
client_app = ClientApp()


@server_app.main()
def server_main(grid: Grid, context: Context) -> None:
    from .training import server_main as run

    run(grid, context)


@client_app.query("train")
def site_train(message: Message, context: Context) -> Message:
    """Commit the previous round, then train this one and store the upload (torch)."""
    from .training import site_train as train

    return train(message, context)


@client_app.query("request")
def site_request(message: Message, context: Context) -> Message:
    """Open a later aggregation instance of the round from the site's round in progress; no torch."""
    from .training import site_request as request

    return request(message, context)


@client_app.query("secagg")
def site_secagg(message: Message, context: Context) -> Message:
    """A secure aggregation stage over the round's stored upload; no torch."""
    files = context.state.config_records[ROUND_FILES]
    return answer_stage(
        message,
        context,
        lambda site: np.load(Path(str(files["upload"])), allow_pickle=False),
        lambda site: ParticipationLog(Path(str(files["participation"]))),
    )


@client_app.query("finish")
def site_finish(message: Message, context: Context) -> Message:
    """Commit the last round, project, evaluate; the metrics stay in the site's directory (torch)."""
    from .training import site_finish as finish

    return finish(message, context)
