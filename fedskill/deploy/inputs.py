"""What a site contributes to one secure aggregation instance on the deployment runtime.

A site taking part in the one-instance deployment (:mod:`fedskill.deploy.secagg_app`)
keeps its input vector as ``input.npy`` (:data:`INPUT_FILE`) in its site directory
(:mod:`fedskill.deploy.site_identity`), next to its identity. :func:`write_input` puts it there,
:func:`load_input` reads it back as data only (never pickle).

:func:`create_sites` makes a whole federation's site directories and roster on one
machine, for tests and benchmarks: it stands in for ``fedskill-secure site init`` at every
site and ``site roster`` at the coordinator, through the same functions.
"""

from __future__ import annotations

from pathlib import Path
from typing import Sequence

import numpy as np

from fedskill.deploy.roster import build_roster, write_roster
from fedskill.deploy.site_identity import SiteError, init_site, public_entry_file

INPUT_FILE = "input.npy"
ROSTER_FILE = "roster.json"  # where create_sites writes the roster, under its root


def write_input(site_dir: Path, vector: np.ndarray) -> Path:
    """Save ``vector`` (as float64) as the site's input; refuses to replace one."""
    path = site_dir / INPUT_FILE
    try:
        with path.open("xb") as out:
            np.save(out, np.asarray(vector, dtype=np.float64), allow_pickle=False)
    except FileExistsError:
        raise SiteError(f"{path} already exists; a site's input is written once") from None
    return path


def load_input(site_dir: Path) -> np.ndarray:
    """The site's input vector (``allow_pickle=False``: a .npy file is data, never code)."""
    path = site_dir / INPUT_FILE
    try:
        return np.load(path, allow_pickle=False)
    except (OSError, ValueError) as error:
        raise SiteError(f"{path}: cannot read the site's input vector ({error})") from None


def create_sites(root: Path, inputs: Sequence[np.ndarray]) -> tuple[list[Path], Path]:
    """Site directories ``root/site-i`` (``init_site``) holding ``inputs[i]``, and the roster
    of their public entries in that order, ``root/roster.json``; returns both paths."""
    root.mkdir(parents=True, exist_ok=True)
    sites = []
    for i, vector in enumerate(inputs):
        # These sites have no training data of their own; init_site records an existing path.
        site = init_site(root / f"site-{i}", data=root)
        write_input(site.path, vector)
        sites.append(site.path)
    roster = root / ROSTER_FILE
    write_roster(build_roster(public_entry_file(site) for site in sites), roster)
    return sites, roster
