"""Does a run's released output contain any client's true number of privacy units?

    python benchmarks/count_leak_scan.py RUN_DIR

A simulation-only check (it rebuilds the federation from RUN_DIR/config.yaml to learn the
true counts, which a real server never could): every number in every decoded sum of
``server_view/``, in every ledger entry and in the report (md and json) is compared with
each client's count N of privacy units, the total over clients, and the rates a DP plan
computed from N would show (B / N, 1 / N). Figures that coincide for N and the public
size by rounding (ceil(N / B) steps per epoch, a delta rounded to one digit) cannot tell
the two apart and are not scanned. Prints JSON; exit 1 if anything matches.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
from pathlib import Path

import numpy as np

from audit import open_run, write_report
from audit.ledger import read_entries
from audit.schema import CONFIG_FILE, ENVELOPE_FIELDS, LEDGER_FILE, SERVER_VIEW_DIR, SERVER_VIEW_GLOB, server_view_file
from fedskill.config import load_config
from fedskill.dp_client import PRIVACY_UNITS
from fedskill.federation_builder import build_federation


def derived_from_counts(counts: list[int], batch: float) -> dict[str, float]:
    """Each figure a plan computed from a client's true count would release."""
    figures: dict[str, float] = {"sum of counts": float(sum(counts))}
    for client, n in enumerate(counts):
        figures |= {f"client {client} count": float(n), f"client {client} B/N": batch / n}
        figures[f"client {client} 1/N"] = 1 / n
    return figures


def numbers(value: object) -> list[float]:
    if isinstance(value, bool):
        return []
    if isinstance(value, (int, float)):
        return [float(value)]
    if isinstance(value, dict):
        return [x for item in value.values() for x in numbers(item)]
    if isinstance(value, list):
        return [x for item in value for x in numbers(item)]
    if isinstance(value, str):
        return [float(token) for token in re.findall(r"(?<![\w.])\d+(?:\.\d+)?(?:e-?\d+)?", value)]
    return []


def matches(values: list[float], figures: dict[str, float]) -> list[str]:
    return sorted({name for name, figure in figures.items() for v in values if np.isclose(v, figure, rtol=1e-9)})


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("run_dir", type=Path)
    run_dir = parser.parse_args().run_dir
    config = load_config(run_dir / CONFIG_FILE)
    if config.dp.epsilon is None:
        print(f"error: {run_dir} is not a DP run: the counts are not claimed private there", file=sys.stderr)
        return 2
    unit = PRIVACY_UNITS[config.dp.privacy_unit]
    counts = [unit.count(c.train_segments) for c in build_federation(config).clients]
    figures = derived_from_counts(counts, config.dp.expected_batch_units)
    found: dict[str, list[str]] = {}
    for view in sorted((run_dir / SERVER_VIEW_DIR).glob(SERVER_VIEW_GLOB)):
        hit = matches(numbers(json.loads(view.read_text()).get("decoded_sum", [])), figures)
        if hit:
            found[f"{server_view_file(view.name)} decoded_sum"] = hit
    for entry in read_entries(run_dir / LEDGER_FILE):
        # The configuration is public by definition: data.n_trajectories is a setting, not a count.
        fields = {k: v for k, v in entry.items() if k != "config" and k not in ENVELOPE_FIELDS}
        hit = matches(numbers(fields), figures)
        if hit:
            found[f"ledger seq {entry['seq']} ({entry['kind']})"] = hit
    run = open_run(run_dir)
    for fmt in ("md", "json"):
        hit = matches(numbers(write_report(run, fmt, None)), figures)
        if hit:
            found[f"report ({fmt})"] = hit
    print(json.dumps({"true_counts": counts, "figures_checked": len(figures), "found": found}, indent=2))
    return 1 if found else 0


if __name__ == "__main__":
    sys.exit(main())
