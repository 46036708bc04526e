"""Flower's grid in this process: each message goes straight to a site's ClientApp handler.

It carries exactly the messages and replies of ``--engine flower`` (the same codec, the
same handlers, each site's ``context.state`` kept between its messages, each site's own
copy of the roster), without the runtime's processes, so that a test can train both
engines in seconds. A handler that refuses raises here (over Flower: an error reply)."""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from flwr.app import Context, Message, RecordDict
from flwr.supercore.task_identity import TaskIdentity

from fedskill.deploy import train_app
from fedskill.deploy.launch import FlowerRun
from fedskill.deploy.local import site_roster
from fedskill.deploy.secagg_site import ROSTER_KEY, SITE_DIR_KEY
from fedskill.deploy.training import FlowerSites, TrainingServer, TrainSettings

HANDLERS = {
    "query.train": train_app.site_train,
    "query.request": train_app.site_request,
    "query.secagg": train_app.site_secagg,
    "query.finish": train_app.site_finish,
}
RUN_ID, SERVER_NODE = 1, 0


class InProcessGrid:
    def __init__(self, site_dirs: list[Path], roster: Path) -> None:
        TaskIdentity.run_id, TaskIdentity.node_id, TaskIdentity.task_id = RUN_ID, SERVER_NODE, 1
        self.contexts = {
            100 + i: Context(
                run_id=RUN_ID,
                node_id=100 + i,
                node_config={SITE_DIR_KEY: str(site), ROSTER_KEY: str(site_roster(site, roster))},
                state=RecordDict(),
                run_config={},
            )
            for i, site in enumerate(site_dirs)
        }
        self.replies: list[Message] = []  # every reply a site sent, in order

    def get_node_ids(self) -> list[int]:
        return list(self.contexts)

    def create_message(self, content: RecordDict, message_type: str, dst_node_id: int, group_id: str, ttl=None):
        return Message(content, dst_node_id=dst_node_id, message_type=message_type, group_id=group_id)

    def send_and_receive(self, messages: Iterable[Message], timeout: float | None = None) -> list[Message]:
        replies = []
        for message in messages:
            node = message.metadata.dst_node_id
            TaskIdentity.node_id = node
            replies.append(HANDLERS[message.metadata.message_type](message, self.contexts[node]))
            TaskIdentity.node_id = SERVER_NODE
        self.replies += replies
        return replies


def settings_for(run: FlowerRun) -> TrainSettings:
    """The ServerApp's settings for ``run`` (no message here waits for a timeout)."""
    return TrainSettings(run.server_dir, run.roster, train_timeout=60.0, stage_timeout=60.0, nodes_timeout=1.0)


def train_in_process(run: FlowerRun) -> InProcessGrid:
    """``run`` trained by the Flower engine's ServerApp and ClientApps, in this process."""
    grid = InProcessGrid(run.site_dirs, run.roster)
    TrainingServer(grid, settings_for(run)).run()  # type: ignore[arg-type]
    return grid


def opened_sites(run: FlowerRun, grid: InProcessGrid) -> FlowerSites:
    """What the ServerApp of ``run`` holds before its first round: its party, its ledger
    opened, and its channel to the sites over ``grid``."""
    settings = settings_for(run)
    server = TrainingServer(grid, settings).server  # type: ignore[arg-type]
    server.start()
    return FlowerSites(grid, grid.get_node_ids(), settings, server)  # type: ignore[arg-type]
