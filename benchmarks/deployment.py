"""Benchmark one secure aggregation instance on Flower's deployment runtime; prints one JSON object.

    python benchmarks/deployment.py --sites 3 --dim 100000

Starts a SuperLink and ``--sites`` SuperNodes on 127.0.0.1 (fedskill.deploy.local), runs
the secure aggregation app once over random vectors, and reports the federation's start-up
seconds, the run's seconds (submission to the end of its log), the ServerApp's seconds per
stage (broadcast to the last reply, plus closing the stage), each site's ClientApp seconds
per stage, and the bytes of the protocol's messages to and from each site per stage
(Flower's own framing not counted). Each stage pays the SuperNode's 3 s polling interval
and a fresh ClientApp process (about 1.5 s to import flwr), so ``polling_floor_seconds``
(3 s per stage) is reported next to the stage times.

Then, on the same federation and the same site vectors, Flower's own SecAgg+ workflow
(fedskill.deploy.secaggplus_reference) sums them: its run and ServerApp seconds and its
largest error against the exact sum (SecAgg+ clips and quantizes each coordinate) are
reported under ``flower_secaggplus``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from fedskill.deploy.inputs import create_sites
from fedskill.deploy.local import LocalFederation
from fedskill.deploy.secagg_site import SITE_LOG
from fedskill.deploy.secaggplus_reference import SECAGGPLUS_APP_DIR

POLL_SECONDS = 3.0  # the SuperNode's polling interval (flwr 1.42)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sites", type=int, default=3)
    parser.add_argument("--dim", type=int, default=100_000)
    parser.add_argument("--stage-timeout", type=float, default=120.0, help="seconds a stage waits for replies")
    args = parser.parse_args()

    rng = np.random.default_rng(0)
    inputs = [rng.normal(size=args.dim) for _ in range(args.sites)]
    with tempfile.TemporaryDirectory(prefix="fedskill-deploy-") as tmp:
        root = Path(tmp)
        sites, roster = create_sites(root, inputs)
        started = time.perf_counter()
        with LocalFederation(sites, roster, root / "work") as federation:
            startup = time.perf_counter() - started
            outcome = federation.run(
                {
                    "out-dir": str(root / "out"),
                    "roster": str(roster),
                    "length": args.dim,
                    "stage-timeout": args.stage_timeout,
                },
                timeout=10 * args.stage_timeout,
            )
            reference = federation.run(
                {"out-dir": str(root / "reference"), "sites": args.sites, "length": args.dim},
                app_dir=SECAGGPLUS_APP_DIR,
                timeout=10 * args.stage_timeout,
            )
        reference_result = json.loads((root / "reference" / "result.json").read_text())
        reference_error = float(np.max(np.abs(np.load(root / "reference" / "sum.npy") - np.sum(inputs, axis=0))))
        result = json.loads((root / "out" / "result.json").read_text())
        # Each site's own seconds per stage, from its own log: its replies carry none.
        site_seconds = [
            [json.loads(line)["seconds"] for line in (site / SITE_LOG).read_text().splitlines()] for site in sites
        ]
        error = float(np.max(np.abs(np.load(root / "out" / "sum.npy") - np.sum(inputs, axis=0))))
    stages = result["stages"]
    print(
        json.dumps(
            {
                "sites": args.sites,
                "dim": args.dim,
                "status": result["status"],
                "max_abs_error": error,
                "startup_seconds": startup,
                "run_seconds": outcome.seconds,
                "serverapp_seconds": result["seconds"],
                "polling_floor_seconds": POLL_SECONDS * len(stages),
                "stage_seconds": {label: stage["seconds"] for label, stage in stages.items()},
                "site_seconds_per_stage": dict(zip(stages, map(list, zip(*site_seconds)))),
                "bytes_to_site": {label: stage["sent_bytes"] for label, stage in stages.items()},
                "bytes_from_site": {label: stage["received_bytes"] for label, stage in stages.items()},
                "nodes": result["nodes"],
                "flower_secaggplus": {
                    "status": reference.status,
                    "max_abs_error": reference_error,
                    "run_seconds": reference.seconds,
                    "serverapp_seconds": reference_result["seconds"],
                },
            },
            indent=2,
        )
    )


if __name__ == "__main__":
    main()
