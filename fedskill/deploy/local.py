"""A whole Flower federation on one machine: a SuperLink and one SuperNode per site, as subprocesses.

:class:`LocalFederation` is a context manager. Entering it starts, on 127.0.0.1 with free
ports and a fresh ``FLWR_HOME`` under its work directory,

    flower-superlink --insecure --disable-runtime-dependency-installation --host 127.0.0.1 --port P
    flower-supernode --insecure --superlink 127.0.0.1:P --port Q_i --node-config 'site-dir="SITE_i" roster="ROSTER"'

and waits until each one accepts connections (a clear error naming the process and the
tail of its log if one exits or times out). :meth:`LocalFederation.run` submits a Flower
app with ``flwr run``, follows its log until it ends and returns its final status.
Leaving the context, normally, on an error or on Ctrl-C, ends every process the
federation started and everything they started (SuperExec, ServerApp and ClientApp
processes), process group by process group: SIGTERM, then SIGKILL after a grace period.

``--insecure`` is for the loopback only; a real multi-machine federation uses TLS
(``--ssl-ca-certfile``, ``--ssl-certfile``, ``--ssl-keyfile`` on the SuperLink,
``--root-certificates`` on each SuperNode).

The subprocesses run the same code as this process: the directory this ``fedskill``
package was imported from leads their ``PYTHONPATH``, and the Flower executables next to
this interpreter lead their ``PATH`` (the SuperLink and SuperNodes start
``flower-superexec`` by name).
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Mapping, Sequence

import fedskill

from .secagg_site import ROSTER_KEY, SITE_DIR_KEY

CONNECTION = "local"  # the SuperLink connection's name in FLWR_HOME/config.toml
APP_DIR = Path(__file__).with_name("app")  # the Flower app of one secure aggregation instance
_GRACE_SECONDS = 10.0
_LOG_TAIL_LINES = 20


class FederationError(RuntimeError):
    """A process of the local federation failed; the message names it and ends with its log's tail."""


@dataclass(frozen=True)
class RunOutcome:
    run_id: int
    status: str  # Flower's final status, e.g. "finished:completed"
    seconds: float  # from submission to the end of the run's log
    log: Path  # the run's log as `flwr log` streamed it


@dataclass
class _Process:
    name: str
    popen: subprocess.Popen[bytes]
    log: Path


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now (the OS's choice)."""
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


SITE_ROSTER_FILE = "roster.json"  # in a site's directory: its own copy of the roster


def site_roster(site_dir: Path, roster: Path) -> Path:
    """The site's own copy of the coordinator's ``roster``, made once (as it receives it)."""
    own = site_dir / SITE_ROSTER_FILE
    if not own.exists():
        shutil.copyfile(roster, own)
    return own


class LocalFederation:
    """A SuperLink and one SuperNode per site directory, on 127.0.0.1; use as a context manager.

    Every site is given its own copy of ``roster`` in its directory (``SITE_ROSTER_FILE``,
    made once, as a site receives it in a real federation) and trusts only that copy: a
    server that edits its own file changes nothing any site trusts.
    """

    def __init__(
        self, site_dirs: Sequence[Path], roster: Path, work_dir: Path, *, startup_timeout: float = 120.0
    ) -> None:
        self.site_dirs = [Path(site).resolve() for site in site_dirs]
        self.roster = Path(roster).resolve()
        self.work_dir = Path(work_dir).resolve()
        self.startup_timeout = startup_timeout
        self.flwr_home = self.work_dir / "flwr-home"
        self.logs = self.work_dir / "logs"
        self._processes: list[_Process] = []
        self.superlink: _Process | None = None
        self.supernodes: list[_Process] = []
        self._env: dict[str, str] = {}
        self._cli_calls = 0
        self.started_pids: set[int] = set()  # every process of the federation, as stop() found them
        self.process_groups: set[int] = set()  # and their process groups

    # -- lifecycle ------------------------------------------------------------------------

    def __enter__(self) -> "LocalFederation":
        try:
            self.start()
        except BaseException:
            self.stop()
            raise
        return self

    def __exit__(
        self, kind: type[BaseException] | None, error: BaseException | None, trace: TracebackType | None
    ) -> None:
        self.stop()

    def start(self) -> None:
        """Start the SuperLink, then the SuperNodes; return once every one accepts connections."""
        self.logs.mkdir(parents=True, exist_ok=True)
        self.flwr_home.mkdir(parents=True, exist_ok=True)
        # A work directory used before (a resumed run) keeps its earlier commands' output files.
        self._cli_calls = len(list(self.logs.glob("flwr-cli-*.out")))
        port = free_port()
        (self.flwr_home / "config.toml").write_text(
            f'[superlink]\ndefault = "{CONNECTION}"\n\n[superlink.{CONNECTION}]\n'
            f'address = "127.0.0.1:{port}"\ninsecure = true\n'
        )
        self._env = _child_environment(self.flwr_home)
        self.superlink = self._spawn(
            "SuperLink",
            [
                "flower-superlink",
                "--insecure",
                "--disable-runtime-dependency-installation",
                "--host",
                "127.0.0.1",
                "--port",
                str(port),
            ],
            self.logs / "superlink.log",
        )
        self._wait_until_listening(self.superlink, port)
        node_ports = []
        for i, site in enumerate(self.site_dirs):
            node_ports.append(free_port())
            own_roster = site_roster(site, self.roster)
            node_config = f"{SITE_DIR_KEY}={json.dumps(str(site))} {ROSTER_KEY}={json.dumps(str(own_roster))}"
            self.supernodes.append(
                self._spawn(
                    f"SuperNode {i} ({site})",
                    [
                        "flower-supernode",
                        "--insecure",
                        "--superlink",
                        f"127.0.0.1:{port}",
                        "--port",
                        str(node_ports[-1]),
                        "--node-config",
                        node_config,
                    ],
                    self.logs / f"supernode-{i}.log",
                )
            )
        for process, node_port in zip(self.supernodes, node_ports):
            self._wait_until_listening(process, node_port)

    def stop(self) -> None:
        """End every process started here and all their descendants; idempotent."""
        tree = _descendants([p.popen.pid for p in self._processes])
        groups = {_pgid(pid) for pid in tree} - {None, os.getpgid(0)}
        _signal_groups(groups, signal.SIGTERM)
        deadline = time.monotonic() + _GRACE_SECONDS
        while time.monotonic() < deadline and _alive(tree):
            for process in self._processes:
                process.popen.poll()  # reap our own children
            time.sleep(0.1)
        if _alive(tree):
            tree |= _descendants(sorted(_alive(tree)))
            _signal_groups(groups | ({_pgid(pid) for pid in tree} - {None, os.getpgid(0)}), signal.SIGKILL)
        for process in self._processes:
            process.popen.wait()
        self.started_pids |= tree
        self.process_groups |= {group for group in groups if group is not None}
        self._processes.clear()

    def kill_site(self, i: int) -> None:
        """SIGKILL site i's SuperNode with its SuperExec and ClientApp processes (a crash, for tests)."""
        process = self.supernodes[i]
        _signal_groups({process.popen.pid}, signal.SIGKILL)
        process.popen.wait()

    # -- running an app -------------------------------------------------------------------

    def run(
        self, run_config: Mapping[str, str | int | float], *, app_dir: Path = APP_DIR, timeout: float
    ) -> RunOutcome:
        """Run the Flower app in ``app_dir`` with ``run_config`` overrides; its status once it has ended.

        Raises :class:`FederationError` if the run is not accepted, does not end within
        ``timeout`` seconds, or ends in any status but ``finished:completed``.
        """
        started = time.perf_counter()
        overrides = self.work_dir / f"run-config-{len(list(self.work_dir.glob('run-config-*')))}.toml"
        overrides.write_text("".join(f"{key} = {json.dumps(value)}\n" for key, value in run_config.items()))
        submitted = self._cli(
            ["flwr", "run", str(app_dir), CONNECTION, "--format", "json", "--run-config", str(overrides)],
            timeout=120.0,
        )
        try:
            run_id = int(json.loads(submitted)["run-id"])
        except (ValueError, KeyError, TypeError):
            reply = submitted.strip()[-2000:]
            raise FederationError(f"flwr run did not accept the app in {app_dir}: {reply}") from None
        log = self.logs / f"run-{run_id}.log"
        remaining = max(1.0, timeout - (time.perf_counter() - started))
        self._cli(["flwr", "log", str(run_id), CONNECTION, "--stream"], timeout=remaining, output=log)
        listing = json.loads(self._cli(["flwr", "list", CONNECTION, "--run-id", str(run_id), "--format", "json"]))
        status = str(listing["runs"][0]["status"])
        seconds = time.perf_counter() - started
        if status != "finished:completed":
            raise FederationError(f"run {run_id} ended as {status}; last lines of {log}:\n{_tail(log)}")
        return RunOutcome(run_id, status, seconds, log)

    # -- helpers --------------------------------------------------------------------------

    def _spawn(self, name: str, command: list[str], log: Path, *, stderr: Path | None = None) -> _Process:
        """Start ``command`` in its own session and process group; stdout to ``log``, stderr to ``stderr`` or it."""
        with log.open("ab") as out, (stderr or log).open("ab") as err:
            popen = subprocess.Popen(
                command, stdin=subprocess.DEVNULL, stdout=out, stderr=err, env=self._env,
                start_new_session=True,  # its own process group, so that it and its children end together
            )  # fmt: skip
        process = _Process(name, popen, log)
        self._processes.append(process)
        return process

    def _wait_until_listening(self, process: _Process, port: int) -> None:
        deadline = time.monotonic() + self.startup_timeout
        while True:
            code = process.popen.poll()
            if code is not None:
                raise FederationError(
                    f"{process.name} (pid {process.popen.pid}) exited with code {code} before it was ready; "
                    f"last lines of {process.log}:\n{_tail(process.log)}"
                )
            try:
                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                return
            except OSError:
                pass
            if time.monotonic() > deadline:
                raise FederationError(
                    f"{process.name} (pid {process.popen.pid}) did not listen on port {port} within "
                    f"{self.startup_timeout:.0f} s; last lines of {process.log}:\n{_tail(process.log)}"
                )
            time.sleep(0.2)

    def _cli(self, command: list[str], *, timeout: float = 60.0, output: Path | None = None) -> str:
        """Run one ``flwr`` command in its own process group (ended on timeout or Ctrl-C); its stdout.

        Its stdout goes to ``output`` (or a file under ``logs/``), its stderr to ``logs/flwr-cli.log``.
        """
        self._cli_calls += 1
        stdout = output or self.logs / f"flwr-cli-{self._cli_calls}.out"
        process = self._spawn(" ".join(command[:2]), command, stdout, stderr=self.logs / "flwr-cli.log")
        try:
            process.popen.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            _signal_groups({process.popen.pid}, signal.SIGKILL)
            process.popen.wait()
            raise FederationError(
                f"`{' '.join(command)}` did not finish within {timeout:.0f} s; last lines of {stdout}:\n{_tail(stdout)}"
            ) from None
        self._processes.remove(process)
        return stdout.read_text(errors="replace")


def _child_environment(flwr_home: Path) -> dict[str, str]:
    env = dict(os.environ)
    source_root = str(Path(fedskill.__file__).resolve().parents[1])
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [source_root, env.get("PYTHONPATH", "")]))
    env["PATH"] = os.pathsep.join([str(Path(sys.executable).parent), env.get("PATH", "")])
    env["FLWR_HOME"] = str(flwr_home)
    return env


def _tail(log: Path) -> str:
    try:
        lines = log.read_text(errors="replace").splitlines()
    except OSError:
        return "(no log)"
    return "\n".join(lines[-_LOG_TAIL_LINES:])


# -- processes, from /proc (Linux) ------------------------------------------------------------


def _stat(pid: int) -> tuple[int, int, str] | None:
    """(parent pid, process group, state) of ``pid``, or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    fields = text[text.rindex(")") + 2 :].split()  # the command name may hold spaces and parentheses
    return int(fields[1]), int(fields[2]), fields[0]


def _all_pids() -> list[int]:
    return [int(entry.name) for entry in Path("/proc").iterdir() if entry.name.isdigit()]


def _descendants(roots: Sequence[int]) -> set[int]:
    """``roots`` and every live process below them."""
    children: dict[int, list[int]] = {}
    for pid in _all_pids():
        stat = _stat(pid)
        if stat is not None:
            children.setdefault(stat[0], []).append(pid)
    found, frontier = set(), list(roots)
    while frontier:
        pid = frontier.pop()
        if pid not in found:
            found.add(pid)
            frontier.extend(children.get(pid, []))
    return found


def _pgid(pid: int) -> int | None:
    stat = _stat(pid)
    return None if stat is None else stat[1]


def _alive(pids: set[int]) -> set[int]:
    """The processes of ``pids`` that still run (zombies waiting to be reaped count as ended)."""
    return {pid for pid in pids if (stat := _stat(pid)) is not None and stat[2] != "Z"}


def processes_in_groups(groups: set[int]) -> set[int]:
    """Live processes whose process group is one of ``groups`` (for a no-process-left-behind check)."""
    return {pid for pid in _all_pids() if (stat := _stat(pid)) is not None and stat[1] in groups and stat[2] != "Z"}


def _signal_groups(groups: set[int | None], sig: signal.Signals) -> None:
    for group in groups:
        if group is None:
            continue
        try:
            os.killpg(group, sig)
        except (ProcessLookupError, PermissionError):
            pass
