"""Noise calibration's cost at the extremes of the accepted epsilon; prints one JSON object.

    python benchmarks/calibration.py [--config configs/gridworld.yaml]

For the DP plan of the configuration (default: the built-in defaults, 1440 steps at
q = 256/2900 and delta 3e-5), ``calibrate_noise_multiplier`` is timed from cold caches at
the smallest epsilon a configuration accepts (the accountant's least epsilon for the
plan), at epsilon 8 for reference, and at the largest (``MAX_EPSILON``). For each: sigma,
the epsilon it reaches, wall and CPU seconds, how many epsilons the accountants computed
(RDP and PRV together), and the process's peak memory so far (the targets run from the
cheapest up, so the last peak is the largest target's). The machine's load average is
recorded too: on a shared machine the wall time is only as good as it.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import time
from pathlib import Path

from fedskill.config import load_config
from fedskill.config.dp_plan import public_units, run_delta
from privacy.dp import accountant
from privacy.dp.calibration import (
    GUARD,
    MAX_EPSILON,
    MAX_TRIALS,
    TrainingPlan,
    calibrate_noise_multiplier,
    least_epsilon,
)

REFERENCE_EPSILON = 8.0  # `make train`'s


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", type=Path, help="YAML config (default: built-in grid-world defaults)")
    args = parser.parse_args()
    print(json.dumps(run(args.config), indent=2))


def run(config_path: Path | None) -> dict:
    config = load_config(config_path)
    plan = TrainingPlan(
        public_units(config), config.dp.expected_batch_units, config.federation.rounds, config.federation.local_epochs
    )
    delta, mechanism = run_delta(config), config.dp.accountant
    smallest = least_epsilon(delta, plan.sample_rate, plan.total_steps, mechanism)
    targets = {"smallest accepted": smallest, "reference": REFERENCE_EPSILON, "largest accepted": MAX_EPSILON}
    return {
        "plan": {
            "public_units": plan.public_units,
            "sample_rate": plan.sample_rate,
            "steps": plan.total_steps,
            "delta": delta,
            "accountant": mechanism,
        },
        "search": {"max_trials": MAX_TRIALS, "guard": GUARD},
        "load_average_before": os.getloadavg()[0],
        "calibrations": [
            {"target": role, **calibrate(epsilon, delta, plan, mechanism)} for role, epsilon in targets.items()
        ],
    }


def calibrate(target: float, delta: float, plan: TrainingPlan, mechanism: str) -> dict:
    # Cold caches: the calibration's own, and the accountant's epsilons (private, but what
    # the calibration's cost is made of).
    calibrate_noise_multiplier.cache_clear()
    accountant._epsilon.cache_clear()
    wall, cpu = time.perf_counter(), time.process_time()
    sigma = calibrate_noise_multiplier(target, delta, plan.sample_rate, plan.total_steps, mechanism)
    wall, cpu = time.perf_counter() - wall, time.process_time() - cpu
    evaluations = accountant._epsilon.cache_info().misses
    return {
        "target_epsilon": target,
        "sigma": sigma,
        "epsilon": accountant.epsilon_of([(sigma, plan.sample_rate, plan.total_steps)], delta, mechanism),
        "wall_seconds": round(wall, 2),
        "cpu_seconds": round(cpu, 2),
        "accountant_evaluations": evaluations,
        "peak_rss_mb_so_far": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss // 1024,
    }


if __name__ == "__main__":
    main()
