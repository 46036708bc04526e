"""Cryptographically secure randomness for DP-SGD: Poisson sampling and Gaussian noise.

Why not torch's generator: DP-SGD's guarantee assumes the adversary cannot predict the
noise or which units a step sampled. torch's and numpy's generators are seeded PRNGs
whose state can be recovered from outputs; Opacus's ``secure_mode`` fixes this with
torchcsprng, which cannot be installed here. So we draw every secret random bit from the
ChaCha20 keystream under a 256-bit key taken from the OS CSPRNG (``os.urandom``), which
is the construction the Linux kernel itself uses for ``getrandom``.

From bits to numbers:
- uniform doubles: the top 53 bits of each 64-bit word, as (k + 1/2) / 2^53, so every
  value is exactly representable and lies strictly inside (0, 1) (``log`` never sees 0);
- standard normals: Box-Muller on pairs of such uniforms, in float64;
- DP noise of standard deviation s: the sum of four independent N(0, s^2) draws, halved,
  which is again N(0, s^2). This is Opacus ``secure_mode``'s defence (Holohan and
  Braghin 2021, section 5.1, n = 2) against Mironov's floating-point attack, which
  reads the secret from the low-order bits of a single floating-point Gaussian.

Remaining limitations (also in docs/dp.md): the noise is a floating-point approximation
of a continuous Gaussian, not an exact discrete Gaussian on a fixed-point grid
(Canonne, Kamath and Steinke 2020); summing four draws raises the cost of the known
floating-point attacks but is not a proof of security; and the result is added to
float32 gradients, so it is rounded once more. Box-Muller's tails are cut at
sqrt(-2 ln 2^-54) ~ 8.6 standard deviations, a probability below 1e-17 per draw.
"""

from __future__ import annotations

import math
import os

import numpy as np
import torch
from cryptography.hazmat.primitives.ciphers import Cipher, algorithms

KEY_BYTES = 32
# One key never produces more than this many bytes: ChaCha20's 32-bit block counter
# allows 2^32 blocks of 64 bytes; we rekey well before, from the stream itself.
REKEY_AFTER_BYTES = 2**34
_NONCE = bytes(16)  # a fresh key per stream, so a fixed nonce (counter 0) is safe


class SecureRandom:
    """A CSPRNG: the ChaCha20 keystream under a key from ``os.urandom``.

    ``key`` is for tests only: a fixed key makes the stream reproducible, and therefore
    not secret. Production code never passes it.
    """

    def __init__(self, key: bytes | None = None) -> None:
        self._rekey(os.urandom(KEY_BYTES) if key is None else key)

    def _rekey(self, key: bytes) -> None:
        if len(key) != KEY_BYTES:
            raise ValueError(f"a ChaCha20 key has {KEY_BYTES} bytes, got {len(key)}")
        self._stream = Cipher(algorithms.ChaCha20(key, _NONCE), mode=None).encryptor()
        self._used = 0

    def random_bytes(self, n: int) -> bytes:
        if self._used + n > REKEY_AFTER_BYTES:
            self._rekey(self._stream.update(bytes(KEY_BYTES)))
        self._used += n
        return self._stream.update(bytes(n))  # ChaCha20 of zeros is the keystream itself

    def uniform(self, n: int) -> np.ndarray:
        """``n`` float64 values, uniform on the 2^53-point grid inside (0, 1)."""
        words = np.frombuffer(self.random_bytes(8 * n), dtype=np.uint64)
        return ((words >> np.uint64(11)).astype(np.float64) + 0.5) * 2.0**-53

    def normal(self, n: int) -> np.ndarray:
        """``n`` float64 standard normals (Box-Muller). The arithmetic runs in torch, whose
        vectorised float64 cos and sin are about five times numpy's: this is on every
        DP-SGD step."""
        pairs = -(-n // 2)
        u = torch.from_numpy(self.uniform(2 * pairs)).view(2, pairs)
        radius = torch.sqrt(-2.0 * torch.log(u[0]))
        angle = 2.0 * math.pi * u[1]
        return torch.cat([radius * torch.cos(angle), radius * torch.sin(angle)])[:n].numpy()

    def gaussian_noise(self, n: int, std: float) -> np.ndarray:
        """``n`` draws of N(0, std^2) for DP-SGD, each the halved sum of four draws."""
        if std == 0.0:
            return np.zeros(n)
        return self.normal(4 * n).reshape(4, n).sum(0) * (std / 2.0)

    def bernoulli(self, n: int, p: float) -> np.ndarray:
        """``n`` independent booleans, each True with probability ``p`` (to 2^-53)."""
        return self.uniform(n) < p
