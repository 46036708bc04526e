"""The `fedskill-secure` command line.

User mistakes (a bad config, flag or run directory) print one line, ``error: ...``, and
exit with code 2; they never show a traceback.
"""

from __future__ import annotations

import argparse
import shlex
import signal
import sys
import time
from pathlib import Path

from audit import NotARunDir, format_line, open_run, run_checks, write_report
from fedskill.cli_parser import build_parser
from fedskill.config import Config, ConfigError, load_config, override
from fedskill.config.dp_plan import public_units
from fedskill.data.files import DataFileError, new_file_format, random_sites, trajectory_table, write_table
from fedskill.data.source import SOURCES
from fedskill.data.types import SourceUnavailable
from fedskill.deploy.roster import RosterError, build_roster, position_of, read_roster, write_roster
from fedskill.deploy.site_identity import IDENTITY_FILE, PUBLIC_FILE, SiteError, init_site, load_site, public_entry_file
from fedskill.federation_builder import build_federation
from fedskill.rounds.checkpoints import CheckpointError
from fedskill.rounds.site import SiteRefusal
from fedskill.run_dir import ResumableRunDir, RunDirError, prepare_run_dir, resume_run_dir
from fedskill.summary import format_table
from fedskill.train import TrainingInterrupted, train
from privacy.dp.record import adjacency_statement, public_statement

EXIT_USAGE = 2
EXIT_AUDIT_FAILED = 1  # `audit`: some check failed
EXIT_FAILED = 1  # `train --engine flower`: a process of the federation failed
EXIT_INTERRUPTED = 130  # Ctrl-C: 128 + SIGINT, as a shell reports a process it interrupted
# A user's mistake or a run that cannot go on: one line and EXIT_USAGE, never a traceback.
USER_ERRORS = (
    ConfigError,
    DataFileError,
    RunDirError,
    CheckpointError,
    SiteRefusal,
    NotARunDir,
    SiteError,
    RosterError,
)


def _new_run_options(args: argparse.Namespace) -> list:
    """The options that configure a new run (None: not given); ``--resume`` takes none of them."""
    return [
        args.config,
        args.data,
        args.rounds,
        args.clients,
        args.seed,
        args.model,
        args.out,
        args.dropout_rate,
        args.epsilon,
        args.delta,
        args.max_grad_norm,
        args.privacy_unit,
    ]


def _configured(args: argparse.Namespace) -> Config:
    """The configuration of a new run: the config file, then the flags."""
    return override(
        load_config(args.config),
        {
            "data.source": "files" if args.data else None,
            # Absolute: the run's config.yaml then reads the same files from anywhere (--resume).
            "data.paths": [str(path.absolute()) for path in args.data] if args.data else None,
            "federation.rounds": args.rounds,
            "federation.clients": args.clients,
            "federation.dropout_rate": args.dropout_rate,
            "seed": args.seed,
            "model.kind": args.model,
            "secagg.enabled": False if args.no_secagg else None,
            "dp.epsilon": args.epsilon,
            "dp.delta": args.delta,
            "dp.max_grad_norm": args.max_grad_norm,
            "dp.privacy_unit": args.privacy_unit,
        },
    )


def _train(args: argparse.Namespace) -> int:
    if args.engine == "flower":
        return _train_flower(args)
    if args.resume is not None:
        if any(value is not None for value in _new_run_options(args)) or args.no_secagg:
            raise ConfigError("--resume takes the run's own config; drop the other options")
        run_dir = args.resume
        config = resume_run_dir(run_dir)
        federation = None  # train builds it once it has checked the run directory
    else:
        config = _configured(args)
        # The data is read and checked before the run directory exists: a bad file writes nothing.
        federation = build_federation(config)
        try:
            run_dir = prepare_run_dir(config, args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S"))
        except ResumableRunDir as err:
            raise RunDirError(f"{err}; resume it with: {resume_command(err.run_dir)}, or choose a new --out") from None
    print(f"run directory: {run_dir}")
    try:
        metrics = train(config, run_dir, progress=not args.no_progress, federation=federation)
    except TrainingInterrupted as stop:
        done, rounds = stop.rounds_done, stop.rounds
        if done is None:
            where = "while opening the run"
        elif done:
            where = f"after round {done} of {rounds} (the last complete one)"
        else:
            where = f"during round 1 of {rounds} (no round is complete)"
        print(f"interrupted {where}; resume with: {resume_command(run_dir)}", file=sys.stderr)
        return EXIT_INTERRUPTED
    print(format_table(metrics, run_dir, config.model.kind))
    _print_privacy(metrics, config)
    print(f"\nrun directory: {run_dir}")
    tool, run = self_command(), shlex.quote(str(run_dir))
    print(f"audit it:      {tool} audit {run}")
    print(f"report on it:  {tool} report {run} --format html --out {shlex.quote(str(run_dir / 'report.html'))}")
    return 0


def _print_privacy(metrics: dict, config: Config) -> None:
    if "privacy" in metrics:
        unit = config.dp.privacy_unit
        weaker = " (weaker than one trajectory: a stay spans several segments)" if unit == "segment" else ""
        print(
            f"\ndifferential privacy per client: everything a client released over the whole run is "
            f"(epsilon, delta)-DP, where {adjacency_statement(unit)}{weaker}"
        )
        print(f"assumed public: {public_statement(unit, public_units(config))}")
        for client, spent in metrics["privacy"].items():
            print(
                f"client {client}: epsilon = {spent['epsilon']:.3f} at delta = {spent['delta']:.1g}"
                f" (target {config.dp.epsilon})"
            )
    else:
        print("\nno differential privacy (use --epsilon): the released aggregates are not DP")


def _train_flower(args: argparse.Namespace) -> int:
    """``train --engine flower``: every party a separate process on Flower's runtime, here."""
    # Flower: this engine only.
    from fedskill.deploy.launch import SIMULATION_ONLY, prepare_flower_run, resume_flower_run, run_flower
    from fedskill.deploy.local import FederationError

    given = {"--no-secagg": args.no_secagg, "--dropout-rate": args.dropout_rate is not None}
    for flag, (key, why) in SIMULATION_ONLY.items():
        if given[flag]:
            raise ConfigError(f"{flag} is for --engine simulation; --engine flower {why}")

    if args.resume is not None:
        if any(value is not None for value in _new_run_options(args)):
            raise ConfigError("--resume takes the run's own config; drop the other options")
        run = resume_flower_run(args.resume)
        config, out = run.config, args.resume
        print(f"resuming {out}")
    else:
        config = _configured(args)
        out = args.out or Path("runs") / time.strftime("%Y%m%d-%H%M%S")
        run = prepare_flower_run(config, out)
    rounds = config.federation.rounds
    print(f"run directory: {out} (the server's: {run.server_dir}; the sites': {out / 'sites'})")

    def on_round(line: dict) -> None:
        included = line["included"]
        sites = "skipped" if included is None else f"sites {', '.join(map(str, included))} in the sum"
        print(f"round {line['round']}/{rounds}: {sites}, {line['seconds']:.1f} s", flush=True)

    # A `kill` (SIGTERM) ends the federation's processes as Ctrl-C does, not only this one.
    previous_handler = signal.signal(signal.SIGTERM, _interrupt)
    try:
        metrics = run_flower(run, on_round)
    except FederationError as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        resume = f"{self_command()} train --engine flower --resume {shlex.quote(str(out))}"
        print(f"interrupted; resume with: {resume}", file=sys.stderr)
        return EXIT_INTERRUPTED
    finally:
        signal.signal(signal.SIGTERM, previous_handler)
    print(format_table(metrics, out, config.model.kind))
    _print_privacy(metrics, config)
    print(f"\nrun directory: {out}")
    # Each site audits what the server published together with its own directory.
    tool, server = self_command(), shlex.quote(str(run.server_dir))
    for site_dir in run.site_dirs:
        print(f"audit {site_dir.name}:  {tool} audit {server} --site {shlex.quote(str(site_dir))}")
    return 0


def _interrupt(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def self_command() -> str:
    """How to run this tool again from where the user stands: the executable that is running
    (``.venv/bin/fedskill-secure`` is not on the PATH unless the venv is activated), or the
    interpreter with ``-m fedskill.cli`` when it was not started as a script."""
    script = Path(sys.argv[0])
    if script.name == "fedskill-secure" and script.is_file():
        return shlex.quote(str(script.absolute()))
    return f"{shlex.quote(sys.executable)} -m fedskill.cli"


def resume_command(run_dir: Path) -> str:
    """The command line that continues the run in ``run_dir``, quoted to paste into a shell."""
    return f"{self_command()} train --resume {shlex.quote(str(run_dir))}"


def _audit(args: argparse.Namespace) -> int:
    """One line per check; exit 0 if all pass, 1 if any fails, 2 if RUN_DIR (or SITE_DIR) is not a run."""
    run = open_run(args.run_dir, args.site)  # NotARunDir: main prints it and exits with EXIT_USAGE
    if run.simulation:
        print(f"audit of {run.server.path}")
    elif run.site is None:
        print(f"audit of the server's directory {run.server.path} (without --site: a site's own files are not read)")
    else:
        print(f"audit of the site's directory {run.site.path} against the server's {run.server.path}")
    results = run_checks(run)
    for result in results:
        print(format_line(result))
    return 0 if all(result.passed for result in results) else EXIT_AUDIT_FAILED


def _report(args: argparse.Namespace) -> int:
    text = write_report(open_run(args.run_dir), args.format, args.out)
    print(f"report written to {args.out}" if args.out else text)
    return 0


def _export(args: argparse.Namespace) -> int:
    """Write a source's trajectories in the long format, as ``FilesSource`` reads them."""
    new_file_format(args.out)  # refused before anything is generated: an existing file, a bad suffix
    settings = {}
    if args.trajectories is not None:
        if args.trajectories < 1:
            raise ConfigError(f"--trajectories must be at least 1, got {args.trajectories}")
        settings["n_trajectories"] = args.trajectories
    if not 0 <= args.seed < 2**64:
        raise ConfigError(f"--seed must be in [0, 2^64), got {args.seed}")
    try:
        data = SOURCES[args.source](**settings).load(args.seed)
    except SourceUnavailable as err:  # the sepsis MDP is not installed: the message says how to
        raise ConfigError(f"--source {args.source}: {err}") from None
    trajectories = data.trajectories
    if args.sites is not None and not 1 <= args.sites <= len(trajectories):
        raise ConfigError(f"--sites must be in 1..{len(trajectories)} (one trajectory each), got {args.sites}")
    sites = None if args.sites is None else random_sites(trajectories, args.sites, args.seed)
    table = trajectory_table(trajectories, data.metadata, sites)
    write_table(table, args.out)
    in_sites = f", in {args.sites} sites (column 'site')" if sites is not None else ""
    print(
        f"wrote {len(trajectories)} trajectories of {args.source} (seed {args.seed}), "
        f"{table.num_rows} rows{in_sites}, to {args.out}"
    )
    print(f"action ids: {', '.join(f'{i} = {name}' for i, name in enumerate(data.metadata.action_names))}")
    print(f"train on it: {self_command()} train --data {shlex.quote(str(args.out))}")
    return 0


DATA_COMMANDS = {"export": _export}


def _data(args: argparse.Namespace) -> int:
    return DATA_COMMANDS[args.data_command](args)


def _explain(args: argparse.Namespace) -> int:
    from fedskill.explain.page import write_explanation  # scikit-learn's t-SNE: imported only to explain

    written = write_explanation(args.run_dir, args.client, args.trajectory, args.format, args.out)
    print(f"explanation of client {args.client} written to {written.output} (the data it shows: {written.data})")
    return 0


def _site_init(args: argparse.Namespace) -> int:
    site = init_site(args.out, args.data, args.name)
    directory, tool = shlex.quote(str(site.path)), self_command()
    print(f"site {site.record.name!r} created in {site.path}")
    print(f"public key:  {site.record.public_key}")
    print(f"fingerprint: {site.record.fingerprint}")
    print(f"private key: {site.path / IDENTITY_FILE} (mode 0600): it stays here; never copy, send or print it")
    print(
        f"next: send {site.path / PUBLIC_FILE} to the coordinator, and confirm the fingerprint with them"
        " by a second channel you trust (phone, in person)"
    )
    print(f"then check the roster they send back: {tool} site check {directory} ROSTER")
    return 0


def _site_roster(args: argparse.Namespace) -> int:
    roster = build_roster(public_entry_file(path) for path in args.entries)
    write_roster(roster, args.out)
    print(f"roster of {len(roster.entries)} sites written to {args.out} (client id, name, fingerprint):")
    for client, entry in enumerate(roster.entries):
        print(f"  {client}  {entry.name}  {entry.fingerprint}")
    check = f"{self_command()} site check SITE_DIR {shlex.quote(str(args.out))}"
    print(f"next: send it to every site; each checks it with: {check}")
    return 0


def _site_check(args: argparse.Namespace) -> int:
    site, roster = load_site(args.site_dir), read_roster(args.roster)
    me = position_of(roster, site.entry, str(args.roster))
    print(f"{args.roster}: lists this site ({site.record.name}) as client {me} of {len(roster.entries)}")
    print("compare each fingerprint with the one that site gave you by a channel you trust:")
    for client, entry in enumerate(roster.entries):
        print(f"  {client}  {entry.name}  {entry.fingerprint}{'  (this site)' if client == me else ''}")
    return 0


SITE_COMMANDS = {"init": _site_init, "roster": _site_roster, "check": _site_check}


def _site(args: argparse.Namespace) -> int:
    return SITE_COMMANDS[args.site_command](args)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        commands = {
            "train": _train,
            "audit": _audit,
            "report": _report,
            "data": _data,
            "explain": _explain,
            "site": _site,
        }
        return commands[args.command](args)
    except USER_ERRORS as err:
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:  # `train` says where it stopped; `audit` and `report` have nothing to resume
        print("interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
