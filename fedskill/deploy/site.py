"""A site directory and the server's roster.

A site directory belongs to one site (hospital) and never leaves its machine. It holds:

- ``identity.key``: the site's long-term Ed25519 private key, 32 raw bytes, mode 0600.
  It signs the site's advertised keys and survivor lists; only the site's own processes
  read it.
- ``input.npy``: the vector the site contributes to a secure aggregation instance.

The server holds a roster: the sites' Ed25519 public keys, one per line in hex, in the
order that gives each site its client index. It is exchanged out of band, like TLS
certificates: each site sends its public key (:func:`public_key`) to the operator.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

from privacy.secagg import crypto
from privacy.secagg.constants import KEY_BYTES

IDENTITY_FILE = "identity.key"
INPUT_FILE = "input.npy"


class SiteError(ValueError):
    """A site directory or roster file is missing or unusable; the message names the file."""


def create_identity(site_dir: Path) -> bytes:
    """Write a fresh identity key into ``site_dir`` (refusing to overwrite one); return its public key."""
    site_dir.mkdir(parents=True, exist_ok=True)
    path = site_dir / IDENTITY_FILE
    key = crypto.new_identity_key()
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    except FileExistsError:
        raise SiteError(f"{path}: an identity already exists; a site keeps its identity") from None
    with os.fdopen(fd, "wb") as out:
        out.write(key.private_bytes_raw())
    return crypto.public_bytes(key)


def load_identity(site_dir: Path) -> Ed25519PrivateKey:
    """The site's identity key (the one place a site's private key is read)."""
    path = site_dir / IDENTITY_FILE
    try:
        raw = path.read_bytes()
    except OSError as error:
        raise SiteError(f"{path}: cannot read the site's identity key ({error.strerror})") from None
    if len(raw) != KEY_BYTES:
        raise SiteError(f"{path}: an identity key is {KEY_BYTES} raw bytes, this file has {len(raw)}")
    return Ed25519PrivateKey.from_private_bytes(raw)


def public_key(site_dir: Path) -> bytes:
    return crypto.public_bytes(load_identity(site_dir))


def load_input(site_dir: Path) -> np.ndarray:
    """The site's input vector (``allow_pickle=False``: a .npy file is data, never code)."""
    path = site_dir / INPUT_FILE
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise SiteError(f"{path}: cannot read the site's input vector ({error})") from None


def write_roster(path: Path, keys: list[bytes]) -> None:
    path.write_text("".join(key.hex() + "\n" for key in keys))


def read_roster(path: Path) -> tuple[bytes, ...]:
    """The public keys in ``path``; refuses a malformed line, a duplicate key or an empty roster."""
    try:
        lines = path.read_text().split()
    except OSError as error:
        raise SiteError(f"{path}: cannot read the roster ({error.strerror})") from None
    keys: list[bytes] = []
    for number, line in enumerate(lines, 1):
        try:
            key = bytes.fromhex(line)
        except ValueError:
            key = b""
        if len(key) != KEY_BYTES:
            raise SiteError(f"{path}, line {number}: not a {KEY_BYTES}-byte public key in hex")
        if key in keys:
            raise SiteError(f"{path}, line {number}: duplicate of line {keys.index(key) + 1}")
        keys.append(key)
    if not keys:
        raise SiteError(f"{path}: the roster is empty")
    return tuple(keys)


def create_sites(root: Path, inputs: Sequence[np.ndarray]) -> tuple[list[Path], Path]:
    """Site directories ``root/site-i`` with fresh identities and ``inputs[i]``, and their roster
    ``root/roster.txt`` (on one machine, standing in for the out-of-band exchange)."""
    sites, keys = [], []
    for i, vector in enumerate(inputs):
        site = root / f"site-{i}"
        keys.append(create_identity(site))
        np.save(site / INPUT_FILE, np.asarray(vector, dtype=np.float64), allow_pickle=False)
        sites.append(site)
    roster = root / "roster.txt"
    write_roster(roster, keys)
    return sites, roster
