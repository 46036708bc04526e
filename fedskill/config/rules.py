"""The constraints a setting's value must meet, declared on the fields they constrain.

A field made with ``checked(default, *rules)`` carries its rules in its metadata; the
loader (``fedskill.config.loading``) tests a value set in a config against them in order,
and the first one it breaks is the error: "... must be <rule.text>, got <value>".
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

from privacy.dp.calibration import MAX_EPSILON


@dataclass(frozen=True)
class Rule:
    holds: Callable[[Any], bool]
    text: str  # what the value must be, as the error says it: "at least 1"
    why: str = ""  # appended to the error; "{name}" stands for the key or flag


def checked(default: Any, *rules: Rule) -> Any:
    """A field whose value, when set in a config, must satisfy ``rules`` (None always may,
    for the optional fields); the first one it breaks is the error."""
    return field(default=default, metadata={"rules": rules})


def at_least(bound: int) -> Rule:
    return Rule(lambda v: v >= bound, f"at least {bound}")


POSITIVE = Rule(lambda v: v > 0, "positive")
NON_NEGATIVE = Rule(lambda v: v >= 0, "non-negative")
PROBABILITY_BELOW_ONE = Rule(lambda v: 0.0 <= v < 1.0, "in [0, 1)")
OPEN_UNIT_INTERVAL = Rule(lambda v: 0.0 < v < 1.0, "in (0, 1)")
STRICT_MAJORITY = Rule(lambda v: 0.5 < v <= 1.0, "in (0.5, 1] (a strict majority)")
SEED = Rule(lambda v: 0 <= v < 2**64, "in [0, 2^64)")  # what numpy and torch.manual_seed both take

# Why: privacy.dp.calibration.MAX_EPSILON.
MEANINGFUL_EPSILON = Rule(
    lambda v: v <= MAX_EPSILON,
    f"at most {MAX_EPSILON:g}",
    f"above {MAX_EPSILON:g} there is no meaningful privacy (e^{MAX_EPSILON:g} = {math.exp(MAX_EPSILON):.1e}); "
    "train without {name} instead",
)


def _distinct_strings(values: list) -> bool:
    return bool(values) and all(isinstance(v, str) and v for v in values) and len(set(values)) == len(values)


def distinct_strings(what: str) -> Rule:
    """A non-empty list of distinct, non-empty strings; ``what`` names them in the error."""
    return Rule(_distinct_strings, f"a non-empty list of distinct {what}")


def _scaling_constants(scaling: dict) -> bool:
    """{name: [mean, std]}: finite numbers, std positive (a bool is no number here either)."""

    def number(x: Any) -> bool:
        return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)

    return all(
        isinstance(name, str) and isinstance(pair, list) and len(pair) == 2 and all(map(number, pair)) and pair[1] > 0
        for name, pair in scaling.items()
    )


SCALING_CONSTANTS = Rule(_scaling_constants, "a mapping of feature names to [mean, std] with std positive")
