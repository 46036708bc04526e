"""What only a site may hold, searched for in everything the server holds.

A deployed run's server directory (``OUT/server``: its ledger, checkpoints, view and the
runtime's logs) must hold nothing that only a site may hold: the site's private key (raw,
hex or PEM), the path of its data, the bytes of its trajectories, its DP accountant's
state, or its projected prototypes (real patient segments' representations). Its
checkpointed prototypes are not among them: each was matched to a centroid the server
computed from the sums, so the server holds them by design.

    python -m fedskill.deploy.secrets_scan OUT

prints, as JSON, every site's secrets found in the server's files (none, in a sound run)
and exits with code 1 if any is found.
"""

from __future__ import annotations

import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from audit.matching import Needles
from audit.schema import ACCOUNTANT_FILE, PROJECTION_FILE
from privacy.secagg import crypto

from .launch import SERVER_DIR, SITES_DIR
from .site_data import TRAJECTORIES_FILE
from .site_identity import load_site


@dataclass(frozen=True)
class SiteSecrets:
    texts: dict[str, bytes]  # what it is -> its bytes
    vectors: list[np.ndarray]  # float64 vectors, searched for as bytes: the projected prototypes, each and all


def site_secrets(site_dir: Path) -> SiteSecrets:
    site = load_site(site_dir)
    raw = site.identity.private_bytes_raw()
    with np.load(Path(site.record.data) / TRAJECTORIES_FILE, allow_pickle=False) as data:
        first = data["train_states"][: int(data["train_lengths"][0])].tobytes()
    texts = {
        "private key (raw)": raw,
        "private key (hex)": raw.hex().encode(),
        "private key (PEM)": crypto.identity_to_pem(site.identity),
        "data path": site.record.data.encode(),
        "first training trajectory": first,
    }
    if (site_dir / ACCOUNTANT_FILE).is_file():  # a DP site's
        texts["accountant state"] = (site_dir / ACCOUNTANT_FILE).read_bytes()
    vectors: list[np.ndarray] = []
    if (site_dir / PROJECTION_FILE).is_file():  # a model kind with prototypes
        with np.load(site_dir / PROJECTION_FILE) as projection:
            projected = projection["prototypes"]
        vectors = [projected.ravel(), *projected]
    return SiteSecrets(texts, vectors)


def find_site_secrets(server_dir: Path, site_dir: Path) -> list[str]:
    """Every secret of the site found in a file under ``server_dir``: "what in which file"."""
    secrets = site_secrets(site_dir)
    needles = Needles(secrets.vectors) if secrets.vectors else None
    found = []
    for path in sorted(p for p in server_dir.rglob("*") if p.is_file()):
        payload = path.read_bytes()
        found += [f"{name} in {path}" for name, secret in secrets.texts.items() if secret in payload]
        if needles is not None and needles.find_bytes(payload):
            found.append(f"projected prototypes in {path}")
    return found


def main(argv: list[str]) -> int:
    if len(argv) != 1 or not (Path(argv[0]) / SERVER_DIR).is_dir():
        print("usage: python -m fedskill.deploy.secrets_scan OUT (a run directory of --engine flower)", file=sys.stderr)
        return 2
    server, sites = Path(argv[0]) / SERVER_DIR, Path(argv[0]) / SITES_DIR
    found = {site.name: find_site_secrets(server, site) for site in sorted(sites.iterdir())}
    print(json.dumps({"server_files": sum(1 for p in server.rglob("*") if p.is_file()), "found": found}, indent=2))
    return 1 if any(found.values()) else 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
