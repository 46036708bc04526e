"""Review issue 12: attacks on secure aggregation, each reproduced, each refused.

Every test here failed on the code before the fix (the failing output is kept in the
review notes); each now shows the attack refused with a typed error.
"""
from __future__ import annotations

import pytest

from privacy.secagg import ConfigurationError
from privacy.secagg.encoding import FixedPoint


# -- item 11: unusable encodings are configuration errors ------------------------------


@pytest.mark.parametrize(
    "options", [{"clip": 1e-320}, {"clip": 1.0, "frac_bits": 2000}, {"clip": 1e300, "frac_bits": 100}]
)
def test_unusable_encodings_are_configuration_errors(options):
    """These raised a bare OverflowError from float arithmetic."""
    with pytest.raises(ConfigurationError):
        FixedPoint.for_clients(3, **options)
