"""A system started role by role (not by `formation run`), so a test can kill any process and
start it again with the same command line, and watch what the others do meanwhile."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from formation.scenario import Scenario
from launcher.plan_cmd import load_scenario
from launcher.run_cmd import _die_with_parent, free_port
from tests.e2e.harness import ROOT, Observer
from tests.faults.netns import ROUTER_PORT, Hosts


class Secure:
    """Certificates for every role (tests/faults/certs.py) and the secure router's config file
    (protocol.security.router_config) on a free loopback port, for a fleet of its own and a second
    one (`other`) on the same router and CA: common names `<role>.<fleet>`."""

    def __init__(self, folder: Path, max_followers: int = 8) -> None:
        import json

        from protocol.security import router_config
        from tests.faults.certs import CA

        self.ca = CA(folder)
        self.fleet, self.other = "flt" + uuid.uuid4().hex[:6], "oth" + uuid.uuid4().hex[:6]
        self.endpoint = f"tls/127.0.0.1:{free_port()}"
        cert, key = self.ca.issue("router", server=True)
        self.router_config = folder / "router.json5"
        config = router_config([self.endpoint], str(self.ca.path), str(cert), str(key), max_followers, (self.fleet, self.other))
        self.router_config.write_text(json.dumps(config))
        self._issued: dict[str, tuple[Path, Path]] = {}

    def files(self, role: str, fleet: str | None = None) -> tuple[str, str, str]:
        """(CA, certificate, key) of `role` (a process name: world, follower-2, tool, observer, ...) in
        this fleet, or in another."""
        from protocol.security import subject

        cn = subject(role, fleet or self.fleet)
        if cn not in self._issued:
            self._issued[cn] = self.ca.issue(cn)
        cert, key = self._issued[cn]
        return str(self.ca.path), str(cert), str(key)

    def flags(self, name: str) -> list[str]:
        ca, cert, key = self.files(name)  # process names are the certificates' roles
        return ["--tls-ca", ca, "--tls-cert", cert, "--tls-key", key]


ROLE_ORDER = ("router", "world", "planner", "recorder", "follower", "leader")


class Fleet:
    """Router, world, planner, recorder, followers and leader as separate processes on a free
    loopback port and a fresh fleet name; `kill`/`start` by process name ("world", "follower-3")."""

    def __init__(
        self,
        scenario: str,
        tmp: Path,
        speed: float = 2.0,
        world_state: bool = True,
        hosts: Hosts | None = None,
        secure: Secure | None = None,
    ) -> None:
        self.path = ROOT / "scenarios" / f"{scenario}.toml"
        self.sc: Scenario = load_scenario(str(self.path))
        self.tmp = tmp
        self.hosts = hosts  # each process on its own network-namespace host, or all on loopback
        self.secure = secure  # mutual TLS and access control: every process with its role's certificate
        self.endpoint = hosts.endpoint(None) if hosts else secure.endpoint if secure else f"tcp/127.0.0.1:{free_port()}"
        self.fleet = secure.fleet if secure is not None else "flt" + uuid.uuid4().hex[:6]
        self.rrd = tmp / f"{self.fleet}.rrd"
        self.speed = speed
        self.state_file = tmp / f"{self.fleet}-world.msgpack" if world_state else None
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.starts: dict[str, int] = {}
        self.observer: Observer | None = None
        self.lost: dict[tuple[str, str], float] = {}  # (role, id) -> monotonic time the observer saw the token go
        self.joined: dict[tuple[str, str], float] = {}
        self._lock = threading.Lock()

    # --- processes ------------------------------------------------------------------------------
    def command(self, name: str) -> list[str]:
        role, _, ident = name.partition("-")
        if self.secure is not None:
            flag = ["-c", str(self.secure.router_config)] if role == "router" else ["-e", self.endpoint, *self.secure.flags(name)]
            prefix: list[str] = []
        elif self.hosts is None:
            flag = ["-l", self.endpoint] if role == "router" else ["-e", self.endpoint]
            prefix = []
        elif role == "router":
            flag, prefix = ["-l", f"tcp/0.0.0.0:{ROUTER_PORT}"], self.hosts.prefix(None)
        else:
            flag, prefix = ["-e", self.hosts.endpoint(name)], self.hosts.prefix(name)
        cmd = [*prefix, sys.executable, "-m", "launcher.cli", role, *flag, "--fleet", self.fleet]
        if role not in ("router", "planner"):
            cmd += ["--scenario", str(self.path)]
        if role == "world":
            cmd += ["--speed", str(self.speed)] + (["--state", str(self.state_file)] if self.state_file else [])
        if role == "recorder":
            cmd += ["--rrd", str(self.rrd), "--run-id", self.fleet]
        if role == "follower":
            cmd += ["--id", ident]
        return cmd

    def names(self) -> list[str]:
        return ["router", "world", "planner", "recorder", *(f"follower-{k}" for k in range(1, self.sc.n)), "leader"]

    def start(self, name: str) -> subprocess.Popen[bytes]:
        n = self.starts.get(name, 0) + 1
        self.starts[name] = n
        log = open(self.tmp / f"{self.fleet}-{name}-{n}.log", "wb")  # noqa: SIM115 - the child owns it
        env = dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", RERUN_TELEMETRY_ENABLED="false")
        p = subprocess.Popen(
            self.command(name),
            stdout=log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=ROOT,
            env=env,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        log.close()
        self.procs[name] = p
        return p

    def start_all(self, without: tuple[str, ...] = ()) -> Observer:
        self.start("router")
        self.observer = Observer(self.endpoint, self.fleet, self.secure.files("tool") if self.secure else None)
        self.observer.bus.watch_alive(self._on_alive)
        for name in self.names()[1:]:
            if name not in without:
                self.start(name)
        return self.observer

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        with self._lock:
            (self.joined if alive else self.lost)[(role, ident)] = time.monotonic()

    def kill(self, name: str, sig: int = signal.SIGKILL) -> float:
        """Signal the process; returns the monotonic time it was sent."""
        p = self.procs[name]
        t = time.monotonic()
        p.send_signal(sig)
        return t

    def wait_exit(self, name: str, timeout: float) -> int:
        return self.procs[name].wait(timeout=timeout)

    def log(self, name: str) -> str:
        n = self.starts.get(name, 1)
        return "\n".join((self.tmp / f"{self.fleet}-{name}-{i}.log").read_text(errors="replace") for i in range(1, n + 1))

    def logs_tail(self, lines: int = 12) -> str:
        out = []
        for name in self.procs:
            text = self.log(name).splitlines()[-lines:]
            out.append(f"--- {name}\n" + "\n".join(text))
        return "\n".join(out)

    def close(self) -> None:
        if self.observer is not None:
            self.observer.close()
        order = sorted(self.procs, key=lambda nm: -ROLE_ORDER.index(nm.partition("-")[0]))
        for name in order:
            p = self.procs[name]
            if p.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    p.send_signal(signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)

    # --- what happened ----------------------------------------------------------------------------
    def min_pair_distance(self) -> float:
        """Closest pair of robot centres over every world state the observer saw (all robots,
        in the team or not)."""
        assert self.observer is not None
        best = float("inf")
        for _t, x in list(self.observer.seen.states):
            d = np.linalg.norm(x[:, None] - x[None], axis=-1)
            d[np.diag_indices(len(x))] = np.inf
            best = min(best, float(d.min()))
        return best
