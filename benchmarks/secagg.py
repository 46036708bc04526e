"""Benchmark one secure aggregation instance; prints one JSON object.

    python benchmarks/secagg.py --clients 100 --dim 100000 --dropout 0.1 --graph complete
    python benchmarks/secagg.py --clients 1000 --dim 100000 --dropout 0.1 --graph sparse

All parties run one after another in this process (``privacy.secagg.simulate``), so the
end-to-end time is the sum of every client's and the server's work. A fraction
``--dropout`` of the clients vanishes at ``--drop-stage`` (default: right after ShareKeys,
so the server must reconstruct their mask keys and remove their pairwise masks).

The PRG floor is measured afterwards in the same process: the time AES-256-CTR alone
needs to produce exactly as many keystreams of the same length as the clients (and,
separately, the server) expanded. ``masking.ratio`` is the clients' total masking time
over that floor.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import time
from typing import Mapping

import numpy as np

from privacy.secagg import DEFAULT_CLIP, SecAggParams, simulate
from privacy.secagg.constants import STAGE_LABELS
from privacy.secagg.crypto import keystream_floor_seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--clients", type=int, required=True)
    parser.add_argument("--dim", type=int, required=True)
    parser.add_argument("--dropout", type=float, default=0.0, help="fraction of clients that vanish")
    parser.add_argument(
        "--drop-stage",
        default="masked_input",
        choices=STAGE_LABELS,
        help="stage at which they vanish (masked_input = right after ShareKeys)",
    )
    parser.add_argument("--graph", default="complete", choices=("complete", "sparse"))
    parser.add_argument("--degree", type=int, default=None, help="sparse graph degree (default ~3 log2 n)")
    parser.add_argument("--threshold", type=float, default=2 / 3, help="fraction of each neighbourhood")
    parser.add_argument("--bits", type=int, default=64, choices=(32, 64))
    parser.add_argument("--clip", type=float, default=DEFAULT_CLIP)
    parser.add_argument("--seed", type=int, default=0, help="inputs, dropouts and public choices only")
    args = parser.parse_args()
    print(json.dumps(run(args), indent=2))


def run(args: argparse.Namespace) -> dict:
    rng = np.random.default_rng(args.seed)
    inputs = [rng.uniform(-1.0, 1.0, size=args.dim) for _ in range(args.clients)]
    how_many = round(args.dropout * args.clients)
    dropped = sorted(rng.choice(args.clients, size=how_many, replace=False).tolist())
    load_before = os.getloadavg()[0]
    cpu_start = time.process_time()
    params = SecAggParams(
        threshold=args.threshold, graph=args.graph, degree=args.degree, clip=args.clip, bits=args.bits
    )
    result = simulate(inputs, params, drop={args.drop_stage: dropped}, seed=args.seed)
    cpu_seconds = time.process_time() - cpu_start

    dtype = result.encoding.dtype
    reports = [m for m in result.masking if m is not None]
    client_keystreams = sum(m.keystreams for m in reports)
    client_mask_seconds = sum(m.mask_seconds for m in reports)
    client_mask_cpu = sum(m.mask_cpu_seconds for m in reports)
    client_floor, client_floor_cpu = keystream_floor_seconds(client_keystreams, args.dim, dtype)
    server_keystreams = result.server_keystream_bytes // (args.dim * dtype.itemsize)
    server_floor, _ = keystream_floor_seconds(server_keystreams, args.dim, dtype)
    masked_stage_seconds = sum(result.timings.client["masked_input"])
    masked_stage_cpu = sum(result.timings.client_cpu["masked_input"])

    participants = [i for i in range(args.clients) if result.traffic.client_sent[i] > 0]
    timings = result.timings
    reference = np.sum([inputs[i] for i in result.included], axis=0)
    return {
        "config": {
            "clients": args.clients,
            "dim": args.dim,
            "dropout": args.dropout,
            "drop_stage": args.drop_stage,
            "dropped": len(dropped),
            "graph": args.graph,
            "neighbourhood_size": result.graph.neighbourhood_size,
            "threshold": result.threshold,
            "bits": args.bits,
            "clip": args.clip,
            "frac_bits": result.encoding.frac_bits,
        },
        "end_to_end_seconds": round(result.timings.total, 3),
        "setup_seconds": round(result.timings.setup, 3),
        "cpu_seconds": round(cpu_seconds, 3),
        "load_average_before": load_before,
        "client_seconds_total": _per_stage_totals(timings.client),
        "client_cpu_seconds_total": _per_stage_totals(timings.client_cpu),
        "client_cpu_seconds_mean": {
            stage: round(sum(s) / max(1, sum(1 for x in s if x > 0)), 5) for stage, s in timings.client_cpu.items()
        },
        "client_seconds_per_client": round(sum(timings.client_total()) / len(participants), 5),
        "client_cpu_seconds_per_client": round(sum(timings.client_total(cpu=True)) / len(participants), 5),
        "server_seconds": _per_stage_totals(timings.server),
        "server_cpu_seconds": _per_stage_totals(timings.server_cpu),
        "bytes": {
            "client_sent_mean": round(np.mean([result.traffic.client_sent[i] for i in participants])),
            "client_received_mean": round(np.mean([result.traffic.client_received[i] for i in participants])),
            "client_sent_max": max(result.traffic.client_sent),
            "client_received_max": max(result.traffic.client_received),
            "server_sent": result.traffic.server_sent,
            "server_received": result.traffic.server_received,
        },
        "masking": {
            "client_keystreams": client_keystreams,
            "client_keystream_bytes": sum(m.keystream_bytes for m in reports),
            "client_mask_seconds": round(client_mask_seconds, 3),
            "client_prg_floor_seconds": round(client_floor, 3),
            "ratio": round(client_mask_seconds / client_floor, 3),
            "client_mask_cpu_seconds": round(client_mask_cpu, 3),
            "client_prg_floor_cpu_seconds": round(client_floor_cpu, 3),
            "cpu_ratio": round(client_mask_cpu / client_floor_cpu, 3),
            "client_masked_input_stage_seconds": round(masked_stage_seconds, 3),
            "stage_ratio": round(masked_stage_seconds / client_floor, 3),
            "stage_cpu_ratio": round(masked_stage_cpu / client_floor_cpu, 3),
            "server_keystream_bytes": result.server_keystream_bytes,
            "server_prg_floor_seconds": round(server_floor, 3),
        },
        "included": len(result.included),
        "max_abs_error": float(np.max(np.abs(result.sum - reference))),
        "quantization_bound": result.quantization_bound,
        "log_n": round(math.log(args.clients), 3),
    }


def _per_stage_totals(seconds: Mapping[str, float | tuple[float, ...]]) -> dict[str, float]:
    return {stage: round(float(np.sum(s)), 3) for stage, s in seconds.items()}


if __name__ == "__main__":
    main()
