"""Secure aggregation: the server learns the sum of the clients' vectors and nothing else.

Bonawitz et al. (CCS 2017) with double masking, hardened against a server that lies
about dropouts, with an optional SecAgg+ sparse graph (Bell et al., CCS 2020). See
``docs/secagg.md`` for the protocol, the wire format, the threat model and the
quantization bound.

Entry points:
- :class:`SecAggParams`: the threshold, graph and encoding a caller chooses.
- :func:`simulate`: run one instance in-process over a list of float vectors.
- :class:`SecureAggregator`: the ``privacy.aggregation.SumAggregator`` the system uses.
- :class:`ParticipationLog`: a client's record of the survivor sets it unmasked, so that a
  re-run round is never unmasked for a second one.
"""

from .aggregator import SecureAggregator
from .encoding import FixedPoint
from .errors import (
    BadSignature,
    BothSharesRequested,
    ConfigurationError,
    DecryptionError,
    InconsistentRequest,
    InputError,
    MalformedMessage,
    Misaddressed,
    ParticipationConflict,
    ParticipationLogError,
    ProtocolError,
    ReconstructionError,
    ReplayedMessage,
    SecAggError,
    ThresholdError,
    UnsupportedVersion,
    WrapAroundError,
    WrongSession,
    WrongStage,
)
from .params import DEFAULT_CLIP, SecAggParams
from .participation import ParticipationLog
from .server import ServerView
from .simulation import SimulationResult, rounding_generator, simulate

__all__ = [
    "DEFAULT_CLIP",
    "BadSignature",
    "BothSharesRequested",
    "ConfigurationError",
    "DecryptionError",
    "FixedPoint",
    "InconsistentRequest",
    "InputError",
    "MalformedMessage",
    "Misaddressed",
    "ParticipationConflict",
    "ParticipationLog",
    "ParticipationLogError",
    "ProtocolError",
    "ReconstructionError",
    "ReplayedMessage",
    "SecAggError",
    "SecAggParams",
    "SecureAggregator",
    "ServerView",
    "SimulationResult",
    "ThresholdError",
    "UnsupportedVersion",
    "WrapAroundError",
    "WrongSession",
    "WrongStage",
    "rounding_generator",
    "simulate",
]
