"""Typed errors of the secure aggregation protocol.

Every refusal is a subclass of :class:`SecAggError`, so a caller can catch the whole
family, and a test can assert the exact reason a message or a configuration was refused.
A party that raises one of these has not changed its state: it can still process the
genuine message, or the caller can abort the instance.
"""

from __future__ import annotations


class SecAggError(Exception):
    """Base class of every error raised by ``privacy.secagg``."""


class ConfigurationError(SecAggError, ValueError):
    """The public parameters of an instance are unusable or insecure."""


class WrapAroundError(ConfigurationError):
    """The sum of all clients' largest encoded values could wrap around the modulus."""


class InputError(SecAggError, ValueError):
    """A client's input vector cannot be encoded (wrong shape or length, not finite)."""


class ThresholdError(SecAggError):
    """Fewer than ``threshold`` parties remain where the protocol needs them: abort.

    Raised by the server before it asks for anything that would reveal more, and by a
    client that is asked to continue with too few peers or too few signatures.
    """


class ParticipationConflict(ThresholdError):
    """A client refuses to unmask a purpose for a second, different survivor set.

    The two sums would differ by individual uploads. To the server this is a dropout: the
    instance cannot be unmasked, and the caller skips it like any other threshold failure.
    """


class ParticipationLogError(SecAggError):
    """A client's participation log cannot be read; nothing is unmasked until it is fixed."""


class ReconstructionError(SecAggError):
    """Shares that passed every check reconstruct to a secret that contradicts its key."""


class ProtocolError(SecAggError):
    """A message was refused. The receiver's state is unchanged."""


class MalformedMessage(ProtocolError):
    """The bytes are not a well-formed message of this protocol."""


class UnsupportedVersion(MalformedMessage):
    """The message carries a protocol version this implementation does not speak."""


class WrongSession(ProtocolError):
    """The message belongs to another protocol instance."""


class WrongStage(ProtocolError):
    """The message is of a type the receiver does not expect in its current stage."""


class Misaddressed(ProtocolError):
    """The message's sender or recipient is not what the channel and the stage allow."""


class ReplayedMessage(ProtocolError):
    """The message, or another one from the same sender for the same stage, was already accepted."""


class BadSignature(ProtocolError):
    """An Ed25519 signature does not verify under the signer's roster key."""


class DecryptionError(ProtocolError):
    """An AES-GCM share ciphertext failed authentication (tampered, or wrong sender/recipient/session)."""


class InconsistentRequest(ProtocolError):
    """The server asked for something that contradicts what the client already knows."""


class BothSharesRequested(InconsistentRequest):
    """The server asked for both the self-mask share and the key share of the same peer."""
