"""Protocol constants: wire identifiers, sizes and domain-separation labels.

Changing any value here changes the wire format or the key derivation, so it must come
with a new ``VERSION``.
"""

from __future__ import annotations

from enum import IntEnum

MAGIC = b"FSSA"  # FedSkill Secure Aggregation
VERSION = 2  # 2: keys commit to b_u; directories list every advertiser; survivor lists bind the key set
SERVER = 0xFFFF_FFFF  # the server's address in message headers; clients are 0..n-1

SESSION_ID_BYTES = 16
KEY_BYTES = 32  # X25519 and Ed25519 public keys, private keys, seeds
DIGEST_BYTES = 32  # SHA-256
SIGNATURE_BYTES = 64
NONCE_BYTES = 12
TAG_BYTES = 16


class Stage(IntEnum):
    """The five stages, in order. ``label`` is the name used by ``simulate(drop=...)``."""

    ADVERTISE = 1
    SHARE = 2
    MASKED_INPUT = 3
    CONSISTENCY = 4
    UNMASK = 5

    @property
    def label(self) -> str:
        return self.name.lower()


STAGE_LABELS = tuple(stage.label for stage in Stage)

# Domain separation: every signature and every derived key names its purpose.
_PREFIX = b"fedskill-secagg/v1/"
LABEL_ADVERTISE = _PREFIX + b"advertise"
LABEL_SURVIVORS = _PREFIX + b"survivors"
LABEL_SHARE_KEY = _PREFIX + b"share-key"
LABEL_SHARE_AD = _PREFIX + b"share-ad"
LABEL_MASK_SEED = _PREFIX + b"mask-seed"
LABEL_KEY_SET = _PREFIX + b"key-set"
LABEL_SEED_COMMITMENT = _PREFIX + b"seed-commitment"
LABEL_GRAPH = _PREFIX + b"graph"
