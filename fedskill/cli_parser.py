"""The `fedskill-secure` command line's arguments: what each command takes; ``fedskill.cli`` runs them."""

from __future__ import annotations

import argparse
from pathlib import Path

from audit.report import FORMATS
from fedskill.data.source import SOURCES
from fedskill.deploy.site_identity import PUBLIC_FILE
from fedskill.explain import FORMATS as EXPLAIN_FORMATS

DESCRIPTION = "The `fedskill-secure` command line."
ENGINES = ("simulation", "flower")
# The sources `data export` writes: every source but the files themselves.
EXPORTABLE_SOURCES = tuple(sorted(name for name in SOURCES if name != "files"))


def build_parser() -> argparse.ArgumentParser:
    """Every command, option and help text of `fedskill-secure`."""
    parser = argparse.ArgumentParser(prog="fedskill-secure", description=DESCRIPTION)
    commands = parser.add_subparsers(dest="command", required=True)
    run = commands.add_parser("train", help="train FedSkill across simulated clients")
    run.add_argument("--config", type=Path, help="YAML config (default: built-in grid-world defaults)")
    run.add_argument(
        "--data",
        type=Path,
        action="append",
        metavar="PATH",
        help="a site's data file (.parquet or .csv; repeat once per site), or one file for all (docs/data_files.md)",
    )
    run.add_argument("--rounds", type=int, help="federated rounds")
    run.add_argument("--clients", type=int, help="number of clients")
    run.add_argument("--seed", type=int, help="seed for model init and training order")
    run.add_argument(
        "--model",
        metavar="KIND",
        help="the model: fedskill (default), or a baseline without prototypes: bc, convbc, gail or acil",
    )
    run.add_argument(
        "--no-secagg",
        action="store_true",
        help="plaintext aggregation (the paper's reference; the server sees every upload)",
    )
    run.add_argument(
        "--dropout-rate", type=float, metavar="P", help="simulate each client vanishing in a round with probability P"
    )
    run.add_argument("--epsilon", type=float, help="DP-SGD: each client's (epsilon, delta) target for the run")
    run.add_argument("--delta", type=float, help="DP delta (default: 1 / (10 x each site's public size), one digit)")
    run.add_argument("--max-grad-norm", type=float, help="DP-SGD clipping norm of one unit's gradient")
    run.add_argument(
        "--privacy-unit",
        choices=("trajectory", "segment"),
        help="what DP protects: one trajectory (default) or one segment (weaker)",
    )
    run.add_argument("--out", type=Path, help="run directory (default: runs/<timestamp>)")
    run.add_argument("--resume", type=Path, metavar="RUN_DIR", help="continue an interrupted run")
    run.add_argument("--no-progress", action="store_true", help="no progress bars")
    run.add_argument(
        "--engine",
        choices=ENGINES,
        default="simulation",
        help="simulation (default): every party in this process; flower: the server and each site as separate "
        "processes on Flower's deployment runtime, on this machine (docs/deployment.md)",
    )
    check = commands.add_parser(
        "audit", help="re-check a run's privacy claims from its directory (exit 0: all pass, 1: a check fails)"
    )
    check.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a simulation's run directory, or a server's")
    check.add_argument(
        "--site",
        type=Path,
        metavar="SITE_DIR",
        help="with a deployed server's directory: the site's own directory, audited against what the server published",
    )
    report = commands.add_parser("report", help="write a run's privacy-budget report")
    report.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    report.add_argument("--format", choices=FORMATS, default="md", help="md (default), html or json")
    report.add_argument("--out", type=Path, help="file to write (default: print); md also writes OUT.png")
    data = commands.add_parser("data", help="data files in the format `train --data` reads")
    data_commands = data.add_subparsers(dest="data_command", metavar="{export}", required=True)
    export = data_commands.add_parser("export", help="write a built-in source's trajectories as a data file")
    export.add_argument("--source", choices=EXPORTABLE_SOURCES, required=True, help="the built-in source to write")
    export.add_argument("--out", type=Path, required=True, metavar="PATH", help="PATH.parquet or PATH.csv (a new file)")
    export.add_argument(
        "--sites", type=int, metavar="N", help="add a site column: the trajectories split at random into N sites"
    )
    export.add_argument("--trajectories", type=int, metavar="N", help="how many (default: the source's own number)")
    export.add_argument("--seed", type=int, default=0, help="the source's seed (default 0, as data.seed)")
    explain = commands.add_parser(
        "explain", help="explain a site's model from its own files: one HTML page, or a folder of PNGs"
    )
    explain.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    explain.add_argument("--client", type=int, required=True, help="the site to explain (its client id)")
    explain.add_argument(
        "--trajectory", type=int, metavar="ID", help="the trajectory to follow step by step (default: docs/explain.md)"
    )
    explain.add_argument("--format", choices=EXPLAIN_FORMATS, default="html", help="html (default) or png")
    explain.add_argument(
        "--out",
        type=Path,
        help="the page or the folder to write, in the client's own explanations folder (default: numbered, "
        "there); anywhere else is refused",
    )
    site = commands.add_parser("site", help="a site's own identity, and the roster of every site's public key")
    site_commands = site.add_subparsers(dest="site_command", metavar="{init,roster,check}", required=True)
    init = site_commands.add_parser("init", help="at a site: create its directory and long-term identity key")
    init.add_argument("--data", type=Path, required=True, metavar="PATH", help="the site's data (an existing path)")
    init.add_argument("--out", type=Path, required=True, metavar="SITE_DIR", help="the site directory (new or empty)")
    init.add_argument("--name", help="the site's name in the roster (default: SITE_DIR's name)")
    roster = site_commands.add_parser("roster", help="at the coordinator: the roster of the sites' public entries")
    roster.add_argument(
        "entries", type=Path, nargs="+", metavar="PUBLIC", help=f"a site's {PUBLIC_FILE} or directory, in id order"
    )
    roster.add_argument("--out", type=Path, required=True, metavar="ROSTER", help="the roster file (a new file)")
    site_check = site_commands.add_parser("check", help="at a site: check the roster it was sent")
    site_check.add_argument("site_dir", type=Path, metavar="SITE_DIR")
    site_check.add_argument("roster", type=Path, metavar="ROSTER")
    return parser
