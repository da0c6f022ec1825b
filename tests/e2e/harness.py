"""End-to-end harness: `formation run` as a user starts it, and an outside client on its endpoint."""

from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from launcher.run_cmd import free_port
from protocol.bus import Bus
from protocol.config import BusOptions
from protocol.messages import LeaderStatus, ObstacleSet, Reference, VelocityCommand, WorldEvent, WorldState

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class Seen:
    references: list[Reference] = field(default_factory=list)
    statuses: list[LeaderStatus] = field(default_factory=list)
    events: list[WorldEvent] = field(default_factory=list)
    states: list[tuple[float, np.ndarray]] = field(default_factory=list)
    cmd_plan: dict[int, tuple[str, float]] = field(default_factory=dict)  # agent -> (plan_id, wall time first seen)
    obstacle_sets: list[ObstacleSet] = field(default_factory=list)
    cmds: list[tuple[float, int, float]] = field(default_factory=list)  # (wall time, agent, speed commanded)
    cmd_plan_ids: set[tuple[int, str]] = field(default_factory=set)  # every (agent, plan_id) a command carried
    world_collisions: int = 0  # the world's running total from its states: right even if an event was missed
    alive: set[tuple[str, str]] = field(default_factory=set)  # (role, id) of the liveliness tokens up now

    def collisions(self) -> list[str]:
        """Every collision: the events' details, and a line for those the world counted but whose
        event this observer did not receive."""
        details = [e.detail for e in self.events if e.kind == "collision"]
        missed = self.world_collisions - len(details)
        return details + ([f"{missed} more counted by the world (their events were not received)"] if missed > 0 else [])


class Observer:
    """A client of a running system that records what it sees; waits are bounded."""

    def __init__(self, endpoint: str, fleet: str, tls: tuple[str, str, str] | None = None) -> None:
        self.bus = Bus(BusOptions(connect=(endpoint,), fleet=fleet, connect_timeout_s=30.0, tls=tls), "tool")
        self.seen = Seen()
        self.cond = threading.Condition()
        k = self.bus.keys
        self.bus.subscribe(k.reference, Reference, lambda _k, m: self._add(self.seen.references, m))
        self.bus.subscribe(k.status, LeaderStatus, lambda _k, m: self._add(self.seen.statuses, m))
        self.bus.subscribe(k.events, WorldEvent, lambda _k, m: self._add(self.seen.events, m))
        self.bus.subscribe(k.obstacle_set, ObstacleSet, lambda _k, m: self._add(self.seen.obstacle_sets, m))
        self.bus.subscribe(k.state, WorldState, self._on_state)
        self.bus.subscribe(k.cmd_all, VelocityCommand, self._on_cmd)
        self.bus.watch_alive(self._on_alive)

    def _on_alive(self, role: str, ident: str, up: bool) -> None:
        with self.cond:
            (self.seen.alive.add if up else self.seen.alive.discard)((role, ident))
            self.cond.notify_all()

    def _add(self, lst: list, item: object) -> None:
        with self.cond:
            lst.append(item)
            self.cond.notify_all()

    def _on_state(self, _k: str, m: WorldState) -> None:
        with self.cond:
            self.seen.world_collisions = max(self.seen.world_collisions, m.collisions)
            self.seen.states.append((m.t, np.array([a.p for a in m.agents])))
            self.cond.notify_all()

    def _on_cmd(self, _k: str, c: VelocityCommand) -> None:
        with self.cond:
            self.seen.cmds.append((time.monotonic(), c.id, math.hypot(c.u[0], c.u[1])))
            self.seen.cmd_plan_ids.add((c.id, c.plan_id))
            cur = self.seen.cmd_plan.get(c.id)
            if cur is None or cur[0] != c.plan_id:
                self.seen.cmd_plan[c.id] = (c.plan_id, time.monotonic())
                self.cond.notify_all()

    def wait_for(self, pred: Callable[[Seen], object], timeout: float, what: str, poke: Callable[[], None] | None = None) -> object:
        """Wait until pred holds. poke, if given, is called at once and then every second while
        waiting: for a message that may be lost on the way (a stream's, dropped for a slow receiver)."""
        deadline = time.monotonic() + timeout
        poked = -math.inf
        while True:
            if poke is not None and time.monotonic() - poked >= 1.0:
                poke()
                poked = time.monotonic()
            with self.cond:
                got = pred(self.seen)
                if got:
                    return got
                left = deadline - time.monotonic()
                if left <= 0:
                    st = self.seen.statuses[-1] if self.seen.statuses else None
                    last = f"; the leader's last status: {st.state}, {st.detail!r}" if st else "; no leader status seen"
                    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}{last}")
                self.cond.wait(min(left, 0.5))
                caught_up = bool(self.seen.references)
            if not caught_up:
                self._catch_up()

    def _catch_up(self) -> None:
        """A plan put before this observer's subscription was up is missed; ask the leader for its
        latest, as a late-joining follower does (PROTOCOL: the leader answers get with the latest)."""
        r = self.bus.get_one(self.bus.keys.reference, Reference, timeout_s=0.5)
        if r is not None:
            with self.cond:
                if not any(x.plan_id == r.plan_id for x in self.seen.references):
                    self.seen.references.insert(0, r)
                    self.cond.notify_all()

    def wait_recording(self, seconds: float = 1.0, timeout: float = 60.0) -> None:
        """Until the recorder is up and `seconds` of world states have passed since: the leader does
        not wait for the recorder, which on a loaded host comes up later (a CI run sent Ctrl-C 1 s
        after it started, with nothing recorded yet)."""
        self.wait_for(lambda s: ("recorder", "0") in s.alive and bool(s.states), timeout, "the recorder")
        t_up = self.seen.states[-1][0]
        self.wait_for(lambda s: s.states[-1][0] >= t_up + seconds, timeout, f"{seconds:.0f} s of states recorded")

    def close(self) -> None:
        self.bus.close()


class RunProcess:
    """`formation run SCENARIO` (a name in scenarios/ or a .toml path) on a free loopback port and a
    fresh fleet, output captured."""

    def __init__(self, scenario: str, tmp: Path, *extra: str, timeout: float = 200.0) -> None:
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        self.fleet = "e2e" + uuid.uuid4().hex[:6]
        self.rrd = tmp / f"{self.fleet}.rrd"
        self.out_path = tmp / f"{self.fleet}.out"
        self.tmp = tmp
        self._out = open(self.out_path, "wb")  # noqa: SIM115 - closed in stop()
        path = scenario if scenario.endswith(".toml") else str(ROOT / "scenarios" / f"{scenario}.toml")
        cmd = [sys.executable, "-m", "launcher.cli", "run", path]
        cmd += [
            "--endpoint",
            self.endpoint,
            "--fleet",
            self.fleet,
            "--rrd",
            str(self.rrd),
            "--out",
            str(tmp),
            "--timeout",
            str(timeout),
            *extra,
        ]
        env = dict(os.environ, PYTHONPATH=str(ROOT), RERUN_TELEMETRY_ENABLED="false")
        self.proc = subprocess.Popen(cmd, stdout=self._out, stderr=subprocess.STDOUT, cwd=ROOT, env=env, start_new_session=True)

    def output(self) -> str:
        self._out.flush()
        return self.out_path.read_text(errors="replace")

    def logs(self, *roles: str, tail: int = 2500) -> str:
        """The ends of these processes' logs (written under the run's output folder), for a failure
        message: what the leader and the planner did says more than the observer's last sight."""
        parts = []
        for role in roles:
            for path in sorted(self.tmp.glob(f"*/logs/{role}.log")):
                parts.append(f"--- {path.name} (last {tail} characters)\n{path.read_text(errors='replace')[-tail:]}")
        return "\n".join(parts) or f"(no logs of {roles} under {self.tmp})"

    @contextmanager
    def explained(self, *roles: str) -> Iterator[None]:
        """A failed assertion inside carries these processes' log ends."""
        try:
            yield
        except AssertionError as e:
            raise AssertionError(f"{e}\n{self.logs(*roles)}") from None

    def wait(self, timeout: float) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.stop()
            raise AssertionError(f"formation run did not finish within {timeout:.0f} s:\n{self.output()[-3000:]}") from None

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)  # the launcher tears its children down
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(self.proc.pid, signal.SIGKILL)
                self.proc.wait(timeout=10)
        self._out.close()
