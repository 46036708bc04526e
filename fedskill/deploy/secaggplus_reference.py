"""Flower's own SecAgg+ summing the sites' vectors: the reference ``benchmarks/deployment.py``
measures the project's protocol against, on the same runtime and the same site directories.

Flower's ``SecAggPlusWorkflow`` (server) and ``secaggplus_mod`` (client) run inside its
legacy strategy loop: one FedAvg round whose "training" returns the site's input vector
with weight 1, so the workflow's weighted average times the number of sites is the sum.
SecAgg+ clips each coordinate to ``[-clip, clip]`` and quantizes it, so the sum is exact
only up to the quantization step. It protects against an honest-but-curious server only,
and is here to be timed, not used.

The ServerApp writes ``sum.npy`` and ``result.json`` (status, seconds of the round) to its
``out-dir``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np
from flwr.app import Context
from flwr.client import Client, NumPyClient
from flwr.client.mod import secaggplus_mod
from flwr.clientapp import ClientApp
from flwr.common import ndarrays_to_parameters, parameters_to_ndarrays
from flwr.compat.common.recorddict_compat import arrayrecord_to_parameters
from flwr.server import Grid, LegacyContext, ServerApp, ServerConfig
from flwr.server.strategy import FedAvg
from flwr.server.workflow import DefaultWorkflow, SecAggPlusWorkflow
from flwr.server.workflow.constant import MAIN_PARAMS_RECORD

from .inputs import load_input

SECAGGPLUS_APP_DIR = Path(__file__).with_name("secaggplus_app")  # its Flower app directory


class _SiteVector(NumPyClient):
    """A site whose 'training' returns its input vector, weighted 1."""

    def __init__(self, vector: np.ndarray) -> None:
        self.vector = vector

    def fit(self, parameters: list[np.ndarray], config: dict) -> tuple[list[np.ndarray], int, dict]:
        return [self.vector], 1, {}


def _site_client(context: Context) -> Client:
    return _SiteVector(load_input(Path(str(context.node_config["site-dir"])))).to_client()


client_app = ClientApp(client_fn=_site_client, mods=[secaggplus_mod])
server_app = ServerApp()


@server_app.main()
def _serve(grid: Grid, context: Context) -> None:
    settings = context.run_config
    sites, length = int(settings["sites"]), int(settings["length"])
    out_dir = Path(str(settings["out-dir"]))
    strategy = FedAvg(
        fraction_fit=1.0,
        fraction_evaluate=0.0,
        min_fit_clients=sites,
        min_available_clients=sites,
        initial_parameters=ndarrays_to_parameters([np.zeros(length)]),
    )
    legacy = LegacyContext(context, config=ServerConfig(num_rounds=1), strategy=strategy)
    workflow = DefaultWorkflow(
        fit_workflow=SecAggPlusWorkflow(
            num_shares=sites,
            reconstruction_threshold=float(settings["threshold"]),
            clipping_range=float(settings["clip"]),
            timeout=float(settings["stage-timeout"]),
        )
    )
    started = time.perf_counter()
    workflow(grid, legacy)
    seconds = time.perf_counter() - started
    out_dir.mkdir(parents=True, exist_ok=True)
    # The round's result is FedAvg's weighted mean; with every weight 1 it is the sum over the sites.
    mean = parameters_to_ndarrays(
        arrayrecord_to_parameters(context.state.array_records[MAIN_PARAMS_RECORD], keep_input=True)
    )
    np.save(out_dir / "sum.npy", mean[0] * sites, allow_pickle=False)
    (out_dir / "result.json").write_text(json.dumps({"status": "completed", "seconds": seconds}))
