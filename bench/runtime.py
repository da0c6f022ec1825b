"""Runtime benchmarks: `python -m bench.runtime [--quick] [--repeats R]`. Prints numbers; asserts nothing.

Every role is its own OS process on loopback, as `formation run` starts them.

1. Bus latency leader -> followers: one publisher process and K subscriber processes (K = 5, and 19
   unless --quick skips it) behind a router process; Reference payloads (a real narrow_passage plan
   for N = 6, a synthetic 20-agent one of the same length) at 20 Hz beside a tiny VelocityCommand at
   20 Hz as the baseline. The send time (CLOCK_MONOTONIC, system-wide on Linux) travels in the
   attachment; each subscriber records the latency at the start of its callback ("transport") and
   after the roles' path: queued to the bus's dispatcher thread, decoded and validated ("decoded").
2. World-state fan-out at 50 Hz (express publisher, as the world): a WorldState of 6 agents to 5
   subscribers and of 20 agents to 19; delivered vs. sent per subscriber and latency, beside a tiny
   payload at 50 Hz. Phases are interleaved and repeated R times; each figure is the median over the
   repeats of the statistic pooled over the subscribers.
3. Obstacle put -> new reference at every follower: live narrow_passage runs (real time, --speed 2);
   once the leader is under way an obstacle is put ahead of it, and later removed again; the time
   from the put (delete) until every follower's VelocityCommand carries the new plan_id, and that
   minus the new Reference's plan_time_s (the planner's own time) = the system overhead.
4. and 5. Live runs: narrow_passage (N = 6) real time --speed 2; crowd20 (N = 20) in lock step
   --speed 2 (repeated), and once in real time at --speed 2 (and, unless --quick, at --speed 1):
   outcome, wall and simulated time, collisions, how far two followers' commands trail the world,
   and per role the peak resident memory and mean CPU, sampled from /proc four times a second.

6. Obstacle bursts: a router and a world process (narrow_passage, real time); a client puts B
   obstacles at once (B = 1 as the baseline, 100, 300) well away from the team: the time until the
   world's obstacle set holds them all, and over that time (at least 1 s from the first put) the
   world's simulated seconds per wall second and the longest gap between two states (50 Hz:
   0.02 s), medians over the repeats.

7. Replan holds: live narrow_passage runs (real time x2, A*); while the leader is under way, a
   0.6 m box is dropped onto its planned path 3.5 m ahead of it (on the approach: a box in the
   passage would close the only way), removed once the leader is past, and the next dropped 1.5 m
   further on; runs follow each other until DROPS drops (24; --quick 10) have been measured: the
   team's hold at each, from the world's ObstacleSet that holds the box to the leader's new
   Reference, both as this observer receives them; p50 and p95.

--quick: 4 s phases (3 s for K = 19), 2 fan-out repeats, 2 obstacle runs, one live run of each kind
(about 8-10 minutes on a loaded 2-core VM). The full run (repeats 3) took about 20 minutes on a loaded
2-core VM; live runs that fail run into their timeouts (150-240 s) and make it longer.
Every process started here is torn down in a finally block (SIGTERM, bounded wait, SIGKILL).
"""

from __future__ import annotations

import argparse
import contextlib
import ctypes
import itertools
import json
import math
import os
import platform
import re
import signal
import socket
import statistics
import struct
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
ATT = struct.Struct("<iqd")  # phase, sequence number, send time (time.monotonic())
END_PHASE = -1
BARRIER = -2
BARRIER_WAIT_S = 60.0  # the longest a phase may take to drain
CLK_TCK = os.sysconf("SC_CLK_TCK")
PAGE_KB = os.sysconf("SC_PAGE_SIZE") // 1024


# --- small helpers -------------------------------------------------------------------------------


def machine() -> str:
    cpu = "unknown CPU"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    mem = ""
    with contextlib.suppress(OSError, ValueError, IndexError):
        kb = int(Path("/proc/meminfo").read_text().split("\n")[0].split()[1])
        mem = f", {kb / 2**20:.0f} GB RAM"
    return f"{cpu}, {os.cpu_count()} cores{mem}, Python {platform.python_version()}, numpy {np.__version__}"


def revision() -> str:
    try:
        out = subprocess.run(["git", "describe", "--always", "--dirty"], cwd=ROOT, capture_output=True, text=True, timeout=10)
        return out.stdout.strip() or "?"
    except (OSError, subprocess.TimeoutExpired):
        return "?"


def load_note() -> str:
    """Load average and any formation processes not started by this benchmark (they skew numbers)."""
    la = " ".join(f"{x:.2f}" for x in os.getloadavg())
    others = 0
    me = os.getpid()
    for d in Path("/proc").iterdir():
        if not d.name.isdigit() or int(d.name) == me:
            continue
        with contextlib.suppress(OSError):
            cmd = (d / "cmdline").read_bytes().split(b"\0")
            if b"launcher.cli" in cmd and b"bench-" not in b" ".join(cmd):
                others += 1
    return f"load average {la}; other formation processes running: {others}"


def _pdeathsig() -> None:
    """In a child before exec: SIGTERM it when this benchmark dies, so nothing is left behind."""
    with contextlib.suppress(Exception):
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG


def _env() -> dict[str, str]:
    return dict(os.environ, PYTHONPATH=str(ROOT), PYTHONUNBUFFERED="1", RERUN_TELEMETRY_ENABLED="false")


def spawn(cmd: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "wb") as f:  # the child keeps its own descriptor
        return subprocess.Popen(
            cmd,
            stdout=f,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            cwd=ROOT,
            env=_env(),
            start_new_session=True,
            preexec_fn=_pdeathsig,
        )


def stop_all(procs: list[subprocess.Popen[bytes]], grace_s: float = 5.0) -> None:
    """SIGTERM, a bounded wait, then SIGKILL: only the processes this benchmark started."""
    for p in procs:
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                p.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + grace_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            with contextlib.suppress(ProcessLookupError):
                p.kill()
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def wait_port(port: int, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        with socket.socket() as s:
            s.settimeout(0.5)
            if s.connect_ex(("127.0.0.1", port)) == 0:
                return True
        time.sleep(0.1)
    return False


def pct(v: Sequence[float] | np.ndarray, q: float) -> float:
    return float(np.percentile(np.asarray(v, dtype=float), q)) if len(v) else float("nan")


def med(v: list[float]) -> float:
    v = [x for x in v if x == x]
    return statistics.median(v) if v else float("nan")


def ms(x: float) -> str:
    return f"{x * 1e3:8.2f}" if x == x else "     n/a"


def ratio(a: float, b: float) -> str:
    return f"{a / b:5.1f}x" if a == a and b == b and b > 0 else "  n/a"


# --- payloads ------------------------------------------------------------------------------------


def payloads(tmp: Path) -> dict[str, tuple[Path, str]]:
    """name -> (file with the encoded message, message type the subscriber decodes it as)."""
    from formation.planning import Deadline, astar
    from formation.scenario import loads
    from formation.shapes import make
    from protocol.codec import encode
    from protocol.convert import reference_from_reply, reply_from_result
    from protocol.messages import AgentState, PlanReply, Reference, RefWaypoint, VelocityCommand, WorldState

    path = ROOT / "scenarios" / "narrow_passage.toml"
    sc = loads(path.read_text(), str(path))
    res = astar.plan(sc.problem(), sc.planner.astar, Deadline(120.0, time.monotonic))
    if not res.ok:
        raise SystemExit(f"narrow_passage did not plan ({res.status}); cannot build the reference payload")
    reply = reply_from_result("bench-1", res)
    assert isinstance(reply, PlanReply)
    ref6 = reference_from_reply("bench-1", 0, reply)
    grid = make("grid", 20, 1.2).offsets
    wps = tuple(
        RefWaypoint((6.0 + 22.0 * i / (len(ref6.waypoints) - 1), 11.0), "grid", tuple((float(a), float(b)) for a, b in grid))
        for i in range(len(ref6.waypoints))
    )
    ref20 = Reference("bench-2", 0, tuple(range(20)), wps, 1.0)

    def ws(n: int) -> WorldState:
        rng = np.random.default_rng(n)
        p = rng.uniform(0, 30, (n, 2))
        return WorldState(12.34, 617, tuple(AgentState(i, (float(p[i, 0]), float(p[i, 1])), (0.5, -0.25)) for i in range(n)))

    msgs = {
        "tiny": (VelocityCommand(3, 617, (0.123, -0.456), "bench-1"), "VelocityCommand"),
        "ref6": (ref6, "Reference"),
        "ref20": (ref20, "Reference"),
        "ws6": (ws(6), "WorldState"),
        "ws20": (ws(20), "WorldState"),
    }
    out = {}
    for name, (m, typ) in msgs.items():
        f = tmp / f"payload-{name}.bin"
        f.write_bytes(encode(m))
        out[name] = (f, typ)
    return out


# --- helper processes (hidden subcommands) -------------------------------------------------------


def _bus(endpoint: str, fleet: str) -> Any:
    from protocol.bus import Bus
    from protocol.config import BusOptions

    return Bus(BusOptions(connect=(endpoint,), fleet=fleet, connect_timeout_s=20.0), "tool")


def sub_main(argv: list[str]) -> int:
    """Subscriber: record (phase, seq, transport latency, decoded latency) until the end marker;
    answer each phase's barrier on its ack key once everything before it was handled."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--ack", required=True)
    ap.add_argument("--types", required=True, help="JSON list: message type per phase")
    ap.add_argument("--out", required=True)
    ap.add_argument("--timeout", type=float, required=True)
    a = ap.parse_args(argv)
    from launcher.roles import freeze_startup_heap
    from protocol.codec import decode_as
    from protocol.messages import TYPES

    classes = [TYPES.get(t) for t in json.loads(a.types)]
    bus = _bus(a.endpoint, a.fleet)
    freeze_startup_heap()  # as every role does
    rec: list[tuple[int, int, float, float]] = []
    done = threading.Event()

    def handle(t: float, phase: int, seq: int, t_send: float, data: bytes) -> None:
        if phase == END_PHASE:
            done.set()
            return
        if phase == BARRIER:
            bus.session.put(a.ack, struct.pack("<i", seq))
            return
        cls = classes[phase] if 0 <= phase < len(classes) else None
        if cls is not None:
            decode_as(data, cls)
        rec.append((phase, seq, t - t_send, time.monotonic() - t_send))

    def cb(sample: Any) -> None:
        t = time.monotonic()
        att = sample.attachment
        if att is None:
            return
        phase, seq, t_send = ATT.unpack(att.to_bytes())
        # the roles' path (Bus.subscribe): the callback queues, the bus's dispatcher thread decodes
        bus.dispatch(a.key, handle, (t, phase, seq, t_send, sample.payload.to_bytes()))

    try:
        _sub = bus.session.declare_subscriber(a.key, cb)
        Path(a.out + ".ready").write_text("ready")
        done.wait(a.timeout)
        time.sleep(0.2)
        Path(a.out).write_text(json.dumps({"records": rec, "ended": done.is_set()}))
    finally:
        bus.close()
    return 0


def pub_main(argv: list[str]) -> int:
    """Publisher: every phase at its rate for its duration (absolute schedule), then a barrier that
    every subscriber acknowledges once it has handled the phase (bounded wait), so a backlog never
    leaks into the next phase; finally the end marker."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--endpoint", required=True)
    ap.add_argument("--fleet", required=True)
    ap.add_argument("--key", required=True)
    ap.add_argument("--acks", required=True, help="key expression of the subscribers' acks")
    ap.add_argument("--subs", type=int, required=True)
    ap.add_argument("--phases", required=True, help="JSON list of [payload file, rate Hz, duration s, express]")
    ap.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    phases = json.loads(a.phases)
    bus = _bus(a.endpoint, a.fleet)
    from launcher.roles import freeze_startup_heap

    freeze_startup_heap()  # as every role does
    sent: list[int] = []
    drain: list[float] = []
    acks: dict[int, set[str]] = {}
    cond = threading.Condition()

    def on_ack(sample: Any) -> None:
        (idx,) = struct.unpack("<i", sample.payload.to_bytes())
        with cond:
            acks.setdefault(idx, set()).add(str(sample.key_expr))
            cond.notify_all()

    try:
        _acks = bus.session.declare_subscriber(a.acks, on_ack)
        pubs = {False: bus.publisher(a.key), True: bus.publisher(a.key, express=True)}
        bus.wait_matching(pubs[False], 10.0)
        for i, (file, rate, dur, express) in enumerate(phases):
            data = Path(file).read_bytes()
            pub = pubs[bool(express)]
            n = round(rate * dur)
            period = 1.0 / rate
            t_next = time.monotonic()
            for seq in range(n):
                delay = t_next - time.monotonic()
                if delay > 0:
                    time.sleep(delay)
                pub.put(data, attachment=ATT.pack(i, seq, time.monotonic()))
                t_next += period
            sent.append(n)
            t_end = time.monotonic()
            deadline, resend = t_end + BARRIER_WAIT_S, 0.0
            with cond:
                while len(acks.get(i, ())) < a.subs and time.monotonic() < deadline:
                    if time.monotonic() >= resend:  # re-sent every 2 s: a copy may be dropped
                        pub.put(b"barrier", attachment=ATT.pack(BARRIER, i, time.monotonic()))
                        resend = time.monotonic() + 2.0
                    cond.wait(0.2)
            drain.append(time.monotonic() - t_end)
            time.sleep(0.2)
        for _ in range(10):
            pubs[False].put(b"end", attachment=ATT.pack(END_PHASE, 0, time.monotonic()))
            time.sleep(0.05)
        Path(a.out).write_text(json.dumps({"sent": sent, "drain": drain}))
    finally:
        bus.close()
    return 0


# --- 1 and 2: fan-out groups ---------------------------------------------------------------------


@dataclass(frozen=True)
class Phase:
    name: str  # what the tables call it
    payload: str  # key of payloads()
    rate: float
    express: bool = False
    max_s: float = 1e9  # cap on the phase's duration


@dataclass
class PhaseResult:
    size: int
    sent: list[int] = field(default_factory=list)  # per repeat
    delivered: list[list[int]] = field(default_factory=list)  # per repeat, per subscriber
    transport: list[np.ndarray] = field(default_factory=list)  # per repeat, pooled over subscribers (s)
    decoded: list[np.ndarray] = field(default_factory=list)
    drain: list[float] = field(default_factory=list)  # per repeat: end of the phase -> every subscriber done (s)


def fanout_group(
    k: int, phases: list[Phase], repeats: int, dur_s: float, pl: dict[str, tuple[Path, str]], tmp: Path
) -> dict[str, PhaseResult]:
    """K subscriber processes and one publisher behind a router; phases interleaved, repeated."""
    port = free_port()
    ep, fleet = f"tcp/127.0.0.1:{port}", f"bench-fan{uuid.uuid4().hex[:6]}"
    key = f"formation/@v1/{fleet}/bench/fanout"
    acks = f"formation/@v1/{fleet}/bench/ack"
    sched: list[tuple[int, Phase]] = [(-1, Phase("warmup", "tiny", 20.0))]
    sched += [(r, p) for r in range(repeats) for p in phases]
    durations = [2.0 if r < 0 else min(dur_s, p.max_s) for r, p in sched]
    plist = [[str(pl[p.payload][0]), p.rate, dt, p.express] for (_, p), dt in zip(sched, durations, strict=True)]
    types = json.dumps([pl[p.payload][1] for _, p in sched])
    budget_s = sum(dt + 0.2 + BARRIER_WAIT_S for dt in durations) + 30
    procs: list[subprocess.Popen[bytes]] = []
    d = tmp / f"fan{k}-{uuid.uuid4().hex[:4]}"
    d.mkdir()
    try:
        me = [sys.executable, "-m", "bench.runtime"]
        procs.append(spawn([sys.executable, "-m", "launcher.cli", "router", "-l", ep, "--fleet", fleet], d / "router.log"))
        if not wait_port(port, 30):
            raise RuntimeError(f"router on {ep} did not come up")
        outs = [d / f"sub{i}.json" for i in range(k)]
        for i, out in enumerate(outs):
            cmd = [*me, "_sub", "--endpoint", ep, "--fleet", fleet, "--key", key, "--ack", f"{acks}/{i}", "--types", types]
            procs.append(spawn([*cmd, "--out", str(out), "--timeout", str(budget_s)], d / f"sub{i}.log"))
        deadline = time.monotonic() + 120
        while not all(Path(str(o) + ".ready").exists() for o in outs):
            if time.monotonic() > deadline or any(p.poll() is not None for p in procs):
                raise RuntimeError(f"subscribers did not come up; see {d}")
            time.sleep(0.1)
        pub_out = d / "pub.json"
        cmd = [*me, "_pub", "--endpoint", ep, "--fleet", fleet, "--key", key, "--acks", f"{acks}/*", "--subs", str(k)]
        pub = spawn([*cmd, "--phases", json.dumps(plist), "--out", str(pub_out)], d / "pub.log")
        procs.append(pub)
        pub.wait(timeout=budget_s)
        pub_res = json.loads(pub_out.read_text())
        deadline = time.monotonic() + 30
        for proc in procs[1 : k + 1]:
            with contextlib.suppress(subprocess.TimeoutExpired):
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        recs = [
            np.array(json.loads(o.read_text())["records"], dtype=float).reshape(-1, 4) if o.exists() else np.zeros((0, 4)) for o in outs
        ]
    finally:
        stop_all(procs)
    res: dict[str, PhaseResult] = {p.name: PhaseResult(pl[p.payload][0].stat().st_size) for p in phases}
    for idx, (r, p) in enumerate(sched):
        if r < 0:
            continue
        pr = res[p.name]
        sel = [rec[rec[:, 0] == idx] for rec in recs]
        pr.sent.append(pub_res["sent"][idx])
        pr.drain.append(pub_res["drain"][idx])
        pr.delivered.append([len(s) for s in sel])
        pooled = np.concatenate(sel) if sel else np.zeros((0, 4))
        pr.transport.append(pooled[:, 2])
        pr.decoded.append(pooled[:, 3])
    return res


def stats_over_repeats(arrs: list[np.ndarray], q: float) -> float:
    return med([pct(a, q) for a in arrs if len(a)])


def decode_cost(pl: dict[str, tuple[Path, str]], repeats: int = 30) -> dict[str, tuple[float, float]]:
    """name -> (median decode_as time, median msgpack-only time) in this process (s)."""
    import msgpack

    from protocol.codec import decode_as
    from protocol.messages import TYPES

    out = {}
    for name, (f, typ) in pl.items():
        data, cls = f.read_bytes(), TYPES[typ]
        full, raw = [], []
        for _ in range(repeats):
            t0 = time.perf_counter()
            decode_as(data, cls)
            t1 = time.perf_counter()
            msgpack.unpackb(data, raw=False)
            full.append(t1 - t0)
            raw.append(time.perf_counter() - t1)
        out[name] = (med(full), med(raw))
    return out


def bench_fanout(quick: bool, repeats: int, tmp: Path) -> dict[str, Any]:
    pl = payloads(tmp)
    dur = 4.0 if quick else 10.0
    cost = decode_cost(pl)
    print("\n## 0. decode + validate (protocol.codec.decode_as) in one process, median of 30")
    for name, (f, _typ) in pl.items():
        full, raw = cost[name]
        print(f"   {name:<6} {f.stat().st_size:6d} bytes: decode_as {ms(full)} ms   (msgpack alone {ms(raw)} ms)")
    base = [Phase("tiny@20", "tiny", 20.0), Phase("ref6@20", "ref6", 20.0), Phase("ref20@20", "ref20", 20.0)]
    groups: dict[int, dict[str, PhaseResult]] = {}
    plan = {
        5: [*base, Phase("tiny@50", "tiny", 50.0, True), Phase("ws6@50", "ws6", 50.0, True)],
        # 19 decoders of a 20-agent reference at 20 Hz need more CPU than 2 cores have: capped at 4 s
        # (the backlog drains before the next phase); at 2 Hz, about a replan every 0.5 s, it fits
        19: [
            Phase("tiny@20", "tiny", 20.0),
            Phase("ref20@2", "ref20", 2.0),
            Phase("ref20@20", "ref20", 20.0, max_s=4.0),
            Phase("tiny@50", "tiny", 50.0, True),
            Phase("ws20@50", "ws20", 50.0, True),
        ],
    }
    print(f"\n(fan-out: {repeats} repeat(s) of {dur:.0f} s per phase, phases interleaved; figures are medians over the repeats)")
    for k, phases in plan.items():
        t0 = time.monotonic()
        groups[k] = fanout_group(k, phases, repeats, dur if k == 5 or not quick else 3.0, pl, tmp)
        print(f"(K = {k} done in {time.monotonic() - t0:.0f} s)")

    print("\n## 1. bus latency leader -> K followers (loopback, router process, one publisher process)")
    print("   latency = subscriber callback start (transport) / after decode_as (decoded), minus the send time;")
    print("   drain = end of the phase until every subscriber has handled it (a backlog)")
    print(" K | payload@Hz |  bytes | transport p50 / p95 / p99 (ms) | decoded p50 / p95 / p99 (ms)  | p99 vs tiny | drain (s)")
    out: dict[str, Any] = {"decode_cost": cost}
    for k, res in groups.items():
        b99 = stats_over_repeats(res["tiny@20"].transport, 99)
        bd99 = stats_over_repeats(res["tiny@20"].decoded, 99)
        for name in [p.name for p in plan[k] if not p.name.startswith(("tiny@50", "ws"))]:
            r = res[name]
            t = [stats_over_repeats(r.transport, q) for q in (50, 95, 99)]
            dd = [stats_over_repeats(r.decoded, q) for q in (50, 95, 99)]
            out[f"lat/{k}/{name}"] = {"bytes": r.size, "transport": t, "decoded": dd, "drain": r.drain}
            print(
                f"{k:2d} | {name:<10} | {r.size:6d} | {ms(t[0])} {ms(t[1])} {ms(t[2])} | {ms(dd[0])} {ms(dd[1])} {ms(dd[2])}"
                f" | {ratio(t[2], b99)} {ratio(dd[2], bd99)} | {med(r.drain):6.2f}"
            )
    print("   (p99 vs tiny: transport, decoded; target: p99 <= 5 ms)")

    print("\n## 2. world-state fan-out at 50 Hz (express), delivered vs. sent per subscriber")
    print("   latencies in ms; dropped = sent x K - delivered, over all repeats")
    print(" K | payload@Hz |  bytes | sent/sub | delivered min / median | dropped | transport p50 / p99 | decoded p50 / p99 | p99 vs tiny")
    for k, res in groups.items():
        bd99 = stats_over_repeats(res["tiny@50"].decoded, 99)
        for name in ("tiny@50", f"ws{6 if k == 5 else 20}@50"):
            r = res[name]
            sent = int(med([float(x) for x in r.sent]))
            per_sub = [d for rep in r.delivered for d in rep]
            dropped = sum(s * len(rep) - sum(rep) for s, rep in zip(r.sent, r.delivered, strict=True))
            t = [stats_over_repeats(r.transport, q) for q in (50, 99)]
            dd = [stats_over_repeats(r.decoded, q) for q in (50, 99)]
            out[f"ws/{k}/{name}"] = {"sent": r.sent, "delivered": r.delivered, "dropped": dropped, "transport": t, "decoded": dd}
            print(
                f"{k:2d} | {name:<10} | {r.size:6d} | {sent:8d} | {min(per_sub):6d} / {med([float(x) for x in per_sub]):6.0f}"
                f"        | {dropped:5d} of {sum(r.sent) * k:<6d} | {ms(t[0])} {ms(t[1])} | {ms(dd[0])} {ms(dd[1])} | {ratio(dd[1], bd99)}"
            )
    return out


# --- /proc sampling ------------------------------------------------------------------------------


def _children(pid: int) -> list[int]:
    kids: list[int] = []
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            with contextlib.suppress(OSError):
                kids += [int(x) for x in (task / "children").read_text().split()]
    if kids:
        return kids
    for d in Path("/proc").iterdir():  # no CONFIG_PROC_CHILDREN: scan for the parent pid
        if d.name.isdigit():
            with contextlib.suppress(OSError, ValueError, IndexError):
                if int((d / "stat").read_text().rsplit(")", 1)[1].split()[1]) == pid:
                    kids.append(int(d.name))
    return kids


def _role(pid: int) -> str | None:
    try:
        argv = [a.decode(errors="replace") for a in Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0") if a]
    except OSError:
        return None
    if "launcher.cli" not in argv:
        return None
    i = argv.index("launcher.cli")
    role = argv[i + 1] if i + 1 < len(argv) else "?"
    if role == "run":
        return "launcher"
    if role == "follower" and "--id" in argv:
        return f"follower-{argv[argv.index('--id') + 1]}"
    return role


@dataclass
class ProcStat:
    role: str
    start_s: float  # since boot
    cpu_s: float = 0.0
    last_s: float = 0.0  # since boot, of the last sample
    rss_kb: int = 0
    hwm_kb: int = 0
    anon_kb: int = 0


class Sampler:
    """Peak resident memory and CPU time of a launcher and its children, 4 times a second."""

    def __init__(self, root_pid: int, period_s: float = 0.25) -> None:
        self.root, self.period = root_pid, period_s
        self.procs: dict[int, ProcStat] = {}
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._loop, name="sampler", daemon=True)

    def start(self) -> Sampler:
        self._th.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._th.join(timeout=5)

    def _loop(self) -> None:
        while not self._stop.is_set():
            with contextlib.suppress(Exception):
                self.sample()
            self._stop.wait(self.period)

    def sample(self) -> None:
        up = float(Path("/proc/uptime").read_text().split()[0])
        for pid in [self.root, *_children(self.root)]:
            try:
                stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                status = Path(f"/proc/{pid}/status").read_text()
            except OSError:
                continue
            ps = self.procs.get(pid)
            if ps is None:
                role = _role(pid)
                # a child between fork and exec still shows the launcher's command line: not yet
                if role is None or (role == "launcher") != (pid == self.root):
                    continue
                ps = self.procs[pid] = ProcStat(role, int(stat[19]) / CLK_TCK)
            ps.cpu_s = (int(stat[11]) + int(stat[12])) / CLK_TCK
            ps.last_s = up
            vals = dict(re.findall(r"^(VmRSS|VmHWM|RssAnon):\s+(\d+) kB", status, re.M))
            ps.rss_kb = max(ps.rss_kb, int(vals.get("VmRSS", 0)))
            ps.hwm_kb = max(ps.hwm_kb, int(vals.get("VmHWM", 0)), ps.rss_kb)
            ps.anon_kb = max(ps.anon_kb, int(vals.get("RssAnon", 0)))

    def kill_leftovers(self, fleet: str) -> int:
        """SIGKILL any child of the run still alive (checked to be ours by its --fleet argument)."""
        n = 0
        for pid in self.procs:
            if pid == self.root:
                continue
            with contextlib.suppress(OSError):
                if fleet.encode() in Path(f"/proc/{pid}/cmdline").read_bytes():
                    os.kill(pid, signal.SIGKILL)
                    n += 1
        return n

    def by_role(self) -> dict[str, dict[str, float]]:
        """role -> count, peak RSS (MB, max over its processes), private anon peak, mean CPU % per process, CPU s total."""
        groups: dict[str, list[ProcStat]] = {}
        for ps in self.procs.values():
            groups.setdefault("follower" if ps.role.startswith("follower-") else ps.role, []).append(ps)
        out = {}
        for role, ps_list in groups.items():
            cpu_pct = [100.0 * p.cpu_s / max(p.last_s - p.start_s, 1e-3) for p in ps_list]
            out[role] = {
                "n": len(ps_list),
                "peak_rss_mb": max(p.hwm_kb for p in ps_list) / 1024,
                "median_rss_mb": med([p.hwm_kb / 1024 for p in ps_list]),
                "peak_anon_mb": max(p.anon_kb for p in ps_list) / 1024,
                "cpu_pct": statistics.fmean(cpu_pct),
                "cpu_s": sum(p.cpu_s for p in ps_list),
            }
        return out


# --- live runs -----------------------------------------------------------------------------------

SUMMARY = re.compile(r"simulated ([\d.]+) s in ([\d.]+) s wall; (\d+) plan\(s\); collisions \(world ground truth\): (\d+)")
OUTCOME = re.compile(r"^run \S+: (.*)$", re.M)
PROGRESS = re.compile(r"t = +([\d.]+) s +leader (\w+) +waypoint +(\d+)/(\d+)")


@dataclass
class LiveResult:
    scenario: str
    mode: str
    code: int | None
    outcome: str
    wall_s: float
    sim_s: float
    plans: int
    collisions: int | None
    roles: dict[str, dict[str, float]]
    last_progress: str
    lag: dict[str, Any] = field(default_factory=dict)  # follower command lag behind the world, ticks


def _parse(out: str) -> tuple[str, float, int, int | None, str]:
    m = SUMMARY.search(out)
    o = OUTCOME.findall(out)
    prog = PROGRESS.findall(out)
    last = f"leader {prog[-1][1]} at waypoint {prog[-1][2]}/{prog[-1][3]}" if prog else ""
    if m is None:
        return (o[-1] if o else "no summary printed"), float("nan"), 0, None, last
    return (o[-1] if o else "?"), float(m.group(1)), int(m.group(3)), int(m.group(4)), last


class LagProbe:
    """How far two followers' commands trail the world: every 0.25 s, the world's last tick minus
    the tick of each probed follower's last command (msgpack only, no validation, to stay light).
    The world applies a command for cmd_ttl_s simulated seconds (carried in WorldState; ticks =
    cmd_ttl_s / dt); a command that trails by more is stale and the robot stops."""

    def __init__(self, endpoint: str, fleet: str, agents: tuple[int, ...]) -> None:
        import msgpack

        self.bus = _bus(endpoint, fleet)
        self.last: dict[str, int] = {}
        self.lags: list[int] = []
        self.ttl_ticks = 0
        self._stop = threading.Event()

        def on_state(sample: Any) -> None:
            with contextlib.suppress(Exception):
                d = msgpack.unpackb(sample.payload.to_bytes(), raw=False)
                self.last["world"] = int(d["tick"])
                if not self.ttl_ticks and d["tick"] > 0 and d["t"] > 0:
                    self.ttl_ticks = max(1, round(float(d.get("cmd_ttl_s", 0.25)) / (float(d["t"]) / int(d["tick"]))))

        def on(name: str) -> Callable[[Any], None]:
            def cb(sample: Any) -> None:
                with contextlib.suppress(Exception):
                    self.last[name] = int(msgpack.unpackb(sample.payload.to_bytes(), raw=False)["tick"])

            return cb

        k = self.bus.keys
        self._subs = [self.bus.session.declare_subscriber(k.state, on_state)]
        self._subs += [self.bus.session.declare_subscriber(k.cmd(a), on(str(a))) for a in agents]
        self.agents = agents
        self._th = threading.Thread(target=self._loop, daemon=True)
        self._th.start()

    def _loop(self) -> None:
        while not self._stop.wait(0.25):
            w = self.last.get("world")
            for a in self.agents:
                c = self.last.get(str(a))
                if w is not None and c is not None and w > 50:  # after start-up
                    self.lags.append(w - c)

    def close(self) -> dict[str, Any]:
        self._stop.set()
        self._th.join(timeout=2)
        self.bus.close()
        v, ttl = self.lags, self.ttl_ticks or 5
        stale = sum(1 for x in v if x >= ttl) / len(v) if v else float("nan")
        return {
            "p50": pct(v, 50),
            "p95": pct(v, 95),
            "max": float(max(v)) if v else float("nan"),
            "ttl_ticks": ttl,
            "stale": stale,
            "raw": v,
        }


def live_run(scenario: str, tmp: Path, speed: float, lockstep: bool, timeout_s: float) -> LiveResult:
    from tests.e2e.harness import RunProcess

    extra = ["--speed", str(speed), *(["--lockstep"] if lockstep else [])]
    run = RunProcess(scenario, tmp, *extra, timeout=timeout_s)
    n = 20 if scenario == "crowd20" else 6
    sampler = Sampler(run.proc.pid).start()
    probe: LagProbe | None = None
    lag: dict[str, Any] = {}
    t0 = time.monotonic()
    code: int | None = None
    try:
        with contextlib.suppress(Exception):
            probe = LagProbe(run.endpoint, run.fleet, (1, n - 1))
        try:
            code = run.proc.wait(timeout=timeout_s + 60)
        except subprocess.TimeoutExpired:
            code = None
        wall = time.monotonic() - t0
    finally:
        if probe is not None:
            lag = probe.close()
        sampler.stop()
        run.stop()
        time.sleep(0.5)
        sampler.kill_leftovers(run.fleet)
    out = run.out_path.read_text(errors="replace")
    outcome, sim, plans, coll, last = _parse(out)
    mode = f"{'lock step' if lockstep else 'real time'} x{speed:g}"
    return LiveResult(scenario, mode, code, outcome, wall, sim, plans, coll, sampler.by_role(), last, lag)


@dataclass
class ObstacleEvent:
    what: str
    latency_s: float
    plan_time_s: float
    to_ref_s: float  # put -> the new Reference at the observer
    ref_to_all_s: float  # the Reference at the observer -> the last follower's command on it

    @property
    def overhead_s(self) -> float:
        return self.latency_s - self.plan_time_s


def obstacle_run(
    tmp: Path, pos: tuple[float, float], trigger_x: float, timeout_s: float
) -> tuple[list[ObstacleEvent], list[str], LiveResult, float]:
    """One narrow_passage run (real time x2): put an obstacle ahead of the leader, later delete it."""
    from protocol.messages import Obstacle, Reference, VelocityCommand
    from tests.e2e.harness import Observer, RunProcess

    n = 6
    run = RunProcess("narrow_passage", tmp, "--speed", "2", "-q", timeout=timeout_s)
    sampler = Sampler(run.proc.pid).start()
    events: list[ObstacleEvent] = []
    notes: list[str] = []
    obs = None
    first_plan_s = float("nan")
    t0 = time.monotonic()
    code: int | None = None
    try:
        obs = Observer(run.endpoint, run.fleet)
        first_cmd: dict[tuple[int, str], float] = {}
        ref_at: dict[str, float] = {}

        def on_cmd(_k: str, c: VelocityCommand) -> None:
            first_cmd.setdefault((c.id, c.plan_id), time.monotonic())

        def on_ref(_k: str, r: Reference) -> None:
            ref_at.setdefault(r.plan_id, time.monotonic())

        obs.bus.subscribe(obs.bus.keys.cmd_all, VelocityCommand, on_cmd)
        obs.bus.subscribe(obs.bus.keys.reference, Reference, on_ref)
        obs.wait_for(lambda s: s.references, 120, "the first plan")
        first_plan_s = obs.seen.references[0].plan_time_s
        obs.wait_for(lambda s: s.states and s.states[-1][1][0, 0] > trigger_x, 90, f"the leader past x = {trigger_x}")
        box = Obstacle("bench-drop", (pos[0], pos[1], 1.0), (1.0, 1.0, 2.0))
        key = obs.bus.keys.obstacle(box.id)

        def newest_revision() -> int:
            assert obs is not None
            with obs.cond:
                return max((o.revision for o in obs.seen.obstacle_sets), default=-1)

        def measure(what: str, t_put: float, rev_before: int) -> None:
            """The first Reference made for an obstacle set newer than rev_before, first seen after t_put,
            and the moment every follower's command carried it."""
            assert obs is not None
            s_new = obs.wait_for(
                lambda s: next((o for o in s.obstacle_sets if o.revision > rev_before), None), 20, f"the obstacle set after the {what}"
            )
            rev = s_new.revision  # type: ignore[attr-defined]
            try:
                new = obs.wait_for(
                    lambda s: next((r for r in s.references if r.obstacle_revision >= rev and ref_at.get(r.plan_id, 0.0) > t_put), None),
                    90,
                    f"a plan after the {what}",
                )
            except AssertionError:
                st = obs.seen.statuses[-1] if obs.seen.statuses else None
                where = f"leader {st.state}: {st.detail}" if st else "no leader status"
                notes.append(f"{what}: no new plan within 90 s ({where[:120]})")
                return
            pid = new.plan_id  # type: ignore[attr-defined]
            try:
                obs.wait_for(lambda s: all((k, pid) in first_cmd for k in range(1, n)), 30, "every follower on the new plan")
            except AssertionError:
                missing = [k for k in range(1, n) if (k, pid) not in first_cmd]
                notes.append(f"{what}: followers {missing} never sent a command on plan {pid} within 30 s")
                return
            t_all = max(first_cmd[(k, pid)] for k in range(1, n))
            t_ref = ref_at.get(pid, float("nan"))
            events.append(ObstacleEvent(what, t_all - t_put, new.plan_time_s, t_ref - t_put, t_all - t_ref))  # type: ignore[attr-defined]

        rev0 = newest_revision()
        t_put = time.monotonic()
        obs.bus.put(key, box)
        measure(f"put at ({pos[0]:g}, {pos[1]:g})", t_put, rev0)
        # remove it once the leader is past it: a removal near the path is replanned in the background
        with contextlib.suppress(AssertionError):
            obs.wait_for(lambda s: s.states and s.states[-1][1][0, 0] > pos[0] + 1.0, 60, "the leader past the obstacle")
        rev1 = newest_revision()
        t_del = time.monotonic()
        obs.bus.delete(key)
        measure("delete", t_del, rev1)
        try:
            code = run.proc.wait(timeout=timeout_s + 30)
        except subprocess.TimeoutExpired:
            code = None
    except AssertionError as e:
        notes.append(f"run aborted: {e}")
    finally:
        wall = time.monotonic() - t0
        if obs is not None:
            obs.close()
        sampler.stop()
        run.stop()
        time.sleep(0.5)
        sampler.kill_leftovers(run.fleet)
    outcome, sim, plans, coll, last = _parse(run.out_path.read_text(errors="replace"))
    lr = LiveResult("narrow_passage+obstacle", "real time x2", code, outcome, wall, sim, plans, coll, sampler.by_role(), last)
    return events, notes, lr, first_plan_s


def offline_astar(repeats: int) -> float:
    """Median wall time of the narrow_passage A* in this process (the planner's problem at the start)."""
    from formation.planning import Deadline, astar
    from formation.scenario import loads

    path = ROOT / "scenarios" / "narrow_passage.toml"
    sc = loads(path.read_text(), str(path))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        astar.plan(sc.problem(), sc.planner.astar, Deadline(120.0, time.monotonic))
        times.append(time.perf_counter() - t0)
    return med(times)


def bench_obstacles(runs: int, tmp: Path) -> dict[str, Any]:
    positions = [(12.0, 20.0), (13.0, 19.7), (11.5, 20.3), (14.0, 20.0), (12.5, 19.8)]
    events: list[ObstacleEvent] = []
    lives: list[LiveResult] = []
    first_plans: list[float] = []
    offline = offline_astar(2)
    print("\n## 3. obstacle put/delete -> every follower's command on the new plan (narrow_passage, real time x2)")
    print("   times in ms; overhead = latency - plan_time_s; the last two split the latency at the Reference's arrival here")
    print("   event              | latency    | plan_time_s | overhead    | put -> ref     | ref -> last follower")
    for i in range(runs):
        pos = positions[i % len(positions)]
        ev, notes, lr, fp = obstacle_run(tmp, pos, pos[0] - 6.0, 200.0)
        first_plans.append(fp)
        for e in ev:
            cells = [ms(e.latency_s), ms(e.plan_time_s), ms(e.overhead_s), ms(e.to_ref_s), ms(e.ref_to_all_s)]
            print(f"   {e.what:<18} | {cells[0]}   | {cells[1]}     | {cells[2]}    | {cells[3]}      | {cells[4]}")
        for note in notes:
            print(f"   ({note})")
        print(f"   run {i + 1}: exit {lr.code}, {lr.outcome}; collisions {lr.collisions}; its first plan took {fp:.2f} s in the planner")
        events += ev
        lives.append(lr)
    lat = [e.latency_s for e in events]
    ovh = [e.overhead_s for e in events]
    pt = [e.plan_time_s for e in events]
    print(
        f"   over {len(events)} events in {runs} runs: latency p50 {ms(pct(lat, 50))} p95 {ms(pct(lat, 95))} ms;"
        f" plan time p50 {ms(pct(pt, 50))}; overhead p50 {ms(pct(ovh, 50))} p95 {ms(pct(ovh, 95))} ms   (target: overhead p95 <= 100 ms)"
    )
    print(f"   ref -> last follower p50 {ms(pct([e.ref_to_all_s for e in events], 50))} ms (includes one bus hop back to this observer)")
    fp = med(first_plans)
    print(
        f"   planner under load: the runs' first plan (the same problem as offline) median {fp:.2f} s vs. {offline:.2f} s"
        f" offline in this benchmark process, no live system running ({ratio(fp, offline).strip()})"
    )
    return {
        "events": [e.__dict__ | {"overhead_s": e.overhead_s} for e in events],
        "runs": [lr.__dict__ for lr in lives],
        "first_plan_s": first_plans,
        "offline_astar_s": offline,
    }


@dataclass
class Hold:
    at: tuple[float, float]
    hold_s: float  # the ObstacleSet holding the drop -> the new Reference, at the observer
    plan_time_s: float  # the planner's own time for that Reference
    plan_id: str = ""
    leader_hold_s: float | None = None  # the leader's own: its request for the replan -> the Reference put (its log)


def _ahead_on(ref: Any, leader: np.ndarray, dist: float) -> np.ndarray | None:
    """The point `dist` m along the reference's leader path ahead of the waypoint nearest the leader."""
    pts = np.array([w.leader for w in ref.waypoints], dtype=float).reshape(-1, 2)
    if len(pts) < 2:
        return None
    i = int(np.argmin(np.linalg.norm(pts - leader, axis=1)))
    left = dist
    for a, b in zip(pts[i:-1], pts[i + 1 :], strict=True):
        seg = float(np.linalg.norm(b - a))
        if seg >= left:
            return a + (b - a) * (left / max(seg, 1e-12))
        left -= seg
    return None


PASSAGE_X0 = 19.5  # narrow_passage's wall begins here


def replan_run(tmp: Path, want: int, timeout_s: float) -> tuple[list[Hold], list[str], int | None]:
    """One narrow_passage run with drops onto the path (see the module docstring, section 7)."""
    from protocol.messages import Obstacle, ObstacleSet, Reference
    from tests.e2e.harness import Observer, RunProcess

    run = RunProcess("narrow_passage", tmp, "--speed", "2", "-q", timeout=timeout_s)
    holds: list[Hold] = []
    notes: list[str] = []
    obs = None
    code: int | None = None
    ref_at: dict[str, float] = {}
    set_at: dict[int, float] = {}  # an ObstacleSet revision -> when it arrived here
    try:
        obs = Observer(run.endpoint, run.fleet)

        def on_ref(_k: str, r: Reference) -> None:
            ref_at.setdefault(r.plan_id, time.monotonic())

        def on_set(_k: str, o: ObstacleSet) -> None:
            set_at.setdefault(o.revision, time.monotonic())

        obs.bus.subscribe(obs.bus.keys.reference, Reference, on_ref)
        obs.bus.subscribe(obs.bus.keys.obstacle_set, ObstacleSet, on_set)
        obs.wait_for(lambda s: s.references, 120, "the first plan")
        last_x = -math.inf
        k = 0
        while len(holds) < want:

            def moved_on(s: Any, lx: float = last_x) -> bool:
                return bool(s.states) and float(s.states[-1][1][0, 0]) >= lx + 1.5

            obs.wait_for(moved_on, 60, "the leader 1.5 m further on")
            with obs.cond:
                leader = obs.seen.states[-1][1][0].copy()
                ref = obs.seen.references[-1]
            if leader[0] > PASSAGE_X0 - 4.0:
                break  # the rest of the way is the passage and the goal: no room for a detour
            at = _ahead_on(ref, leader, 3.5)
            last_x = float(leader[0])
            if at is None or at[0] > PASSAGE_X0 - 3.0:
                continue  # no room ahead, or at the passage: a box there would close the only way through
            k += 1
            box = Obstacle(f"drop-{k}", (float(at[0]), float(at[1]) + 0.25, 1.0), (0.6, 0.6, 2.0))
            with obs.cond:
                rev_before = max((o.revision for o in obs.seen.obstacle_sets), default=-1)
            obs.bus.put(obs.bus.keys.obstacle(box.id), box)

            def holding(s: Any, rb: int = rev_before, bid: str = box.id) -> Any:
                return next((o for o in s.obstacle_sets if o.revision > rb and any(b.id == bid for b in o.obstacles)), None)

            s_new = obs.wait_for(holding, 20, f"the obstacle set with {box.id}")
            rev = s_new.revision  # type: ignore[attr-defined]
            t_set = set_at.get(rev, time.monotonic())
            try:

                def replanned(s: Any, rv: int = rev, ts: float = t_set) -> Any:
                    return next((r for r in s.references if r.obstacle_revision >= rv and ref_at.get(r.plan_id, 0.0) > ts), None)

                new = obs.wait_for(replanned, 30, f"a plan after {box.id}")
                pid = new.plan_id  # type: ignore[attr-defined]
                holds.append(Hold((float(at[0]), float(at[1])), ref_at[pid] - t_set, new.plan_time_s, pid))  # type: ignore[attr-defined]
            except AssertionError as e:
                notes.append(f"{box.id} at ({at[0]:.1f}, {at[1]:.1f}): {str(e)[:160]}")
            # the box goes once the leader is past it (a removal is replanned in the background)
            with contextlib.suppress(AssertionError):

                def past(s: Any, x: float = float(at[0])) -> bool:
                    return bool(s.states) and float(s.states[-1][1][0, 0]) > x + 1.0

                obs.wait_for(past, 30, "the leader past the drop")
            obs.bus.delete(obs.bus.keys.obstacle(box.id))
        try:
            code = run.proc.wait(timeout=timeout_s + 30)
        except subprocess.TimeoutExpired:
            code = None
    except AssertionError as e:
        notes.append(f"run aborted: {str(e)[:200]}")
    finally:
        if obs is not None:
            obs.close()
        run.stop()
    held: dict[str, str] = {}  # plan id -> the hold the leader logged for it
    for path in tmp.glob("*/logs/leader.log"):
        held.update(re.findall(r"plan (\S+) adopted \([\d.]+ s; the team held ([\d.]+) s\)", path.read_text(errors="replace")))
    holds = [replace(h, leader_hold_s=float(held[h.plan_id])) if h.plan_id in held else h for h in holds]
    return holds, notes, code


def bench_replans(drops: int, tmp: Path) -> dict[str, Any]:
    print(f"\n## 7. the team's hold at a replan: {drops} drops onto the planned path (narrow_passage, A*, real time x2)")
    print("   hold = the world's ObstacleSet holding the drop -> the leader's new Reference, both as received here")
    holds: list[Hold] = []
    runs = 0
    while len(holds) < drops and runs < drops:
        runs += 1
        got, notes, code = replan_run(tmp, drops - len(holds), 240.0)
        holds += got
        print(f"   run {runs}: {len(got)} drops measured, exit {code}" + "".join(f"\n      ({n})" for n in notes))
        if not got and runs >= 3:
            break
    h = [x.hold_s for x in holds]
    pt = [x.plan_time_s for x in holds]
    lh = [x.leader_hold_s for x in holds if x.leader_hold_s is not None]
    if h:
        print(
            f"   over {len(h)} drops in {runs} runs: hold p50 {ms(pct(h, 50))} p95 {ms(pct(h, 95))} max {ms(max(h))} ms;"
            f" planner time p50 {ms(pct(pt, 50))} p95 {ms(pct(pt, 95))} ms   (target: hold p95 <= 300 ms)"
        )
    if lh:
        n_lh = len(lh)
        print(f"   the leader's own log (its request -> its Reference put), {n_lh} of them: p50 {ms(pct(lh, 50))} p95 {ms(pct(lh, 95))} ms")
    return {"holds": [x.__dict__ for x in holds], "runs": runs}


def print_live(lives: list[LiveResult]) -> None:
    print("   lag = world tick - tick of the last command of followers 1 and N-1, sampled 4/s:")
    print("   p50 / max ticks, share of samples at or beyond the command time-to-live (stale: the world stops that robot)")
    print(
        " scenario       | mode         | exit | outcome                                  | wall s | sim s | sim/wall | plans | coll. | lag"
    )
    for r in lives:
        sw = r.sim_s / r.wall_s if r.wall_s > 0 else float("nan")
        lag = f"{r.lag['p50']:.0f} / {r.lag['max']:.0f}, {100 * r.lag['stale']:.0f} % >= {r.lag['ttl_ticks']}" if r.lag else "n/a"
        print(
            f" {r.scenario:<14} | {r.mode:<12} | {r.code!s:>4} | {r.outcome[:40]:<40} | {r.wall_s:6.1f} | {r.sim_s:5.1f} | {sw:8.2f} |"
            f" {r.plans:5d} | {r.collisions!s:>5} | {lag}"
        )
        if r.code != 0 and r.last_progress:
            print(f"{'':17}(last progress: {r.last_progress})")


def print_roles(label: str, lives: list[LiveResult]) -> None:
    """Per role: the peak over the runs of peak RSS, the median over runs of mean CPU %."""
    roles: dict[str, list[dict[str, float]]] = {}
    for r in lives:
        for role, v in r.roles.items():
            roles.setdefault(role, []).append(v)
    order = ["launcher", "router", "world", "planner", "recorder", "leader", "follower"]
    print(f"   {label}, {len(lives)} run(s); RSS in MB: peak over processes and runs, median per-process peak, peak RssAnon")
    print("   role      | procs | peak RSS | median  | RssAnon | mean CPU %/process | CPU s/run (all processes of the role)")
    total = [sum(v["cpu_s"] for v in r.roles.values()) for r in lives]
    for role in sorted(roles, key=lambda x: order.index(x) if x in order else 99):
        vs = roles[role]
        print(
            f"   {role:<9} | {int(vs[0]['n']):5d} | {max(v['peak_rss_mb'] for v in vs):8.1f} | {med([v['median_rss_mb'] for v in vs]):7.1f}"
            f" | {max(v['peak_anon_mb'] for v in vs):7.1f} | {med([v['cpu_pct'] for v in vs]):18.1f} | {med([v['cpu_s'] for v in vs]):7.1f}"
        )
    print(f"   total CPU per run: median {med(total):.1f} s (of {2 * med([r.wall_s for r in lives]):.0f} core-seconds available)")


def bench_live(quick: bool, repeats: int, tmp: Path) -> dict[str, Any]:
    """N = 6 real time x2; N = 20 lock step x2 (repeated) and real time (once, at x2 and, unless quick, at x1)."""
    runs = 1 if quick else repeats
    lives6 = [live_run("narrow_passage", tmp, 2.0, False, 150.0) for _ in range(runs)]
    lock20 = [live_run("crowd20", tmp, 2.0, True, 240.0) for _ in range(runs)]
    rt20 = [live_run("crowd20", tmp, 2.0, False, 90.0 if quick else 120.0)]
    rt20_1 = [] if quick else [live_run("crowd20", tmp, 1.0, False, 150.0)]
    print("\n## 5. live runs (`formation run`, every role its own process)")
    print_live(lives6 + lock20 + rt20 + rt20_1)
    print("   (target: the 20-agent run completes with zero collisions)")
    print("\n## 4. memory and CPU per process during the live runs (/proc, 4 samples/s; RSS = VmHWM, shared pages included)")
    print_roles("narrow_passage N = 6, real time x2", lives6)
    print_roles("crowd20 N = 20, lock step x2", lock20)
    print_roles("crowd20 N = 20, real time x2", rt20)
    if rt20_1:
        print_roles("crowd20 N = 20, real time x1", rt20_1)
    print("   (target: <= 120 MB resident per follower process)")
    return {k: [r.__dict__ for r in v] for k, v in (("n6_rt2", lives6), ("n20_lock2", lock20), ("n20_rt2", rt20), ("n20_rt1", rt20_1))}


BURSTS = (1, 100, 300)
BURST_WINDOW_S = 1.0


def burst_once(endpoint: str, fleet: str, b: int, tag: str) -> tuple[float, float, float]:
    """Put b obstacles at once; (seconds until the world's set holds them all, simulated seconds per
    wall second meanwhile, longest wall gap between states), then delete them and wait for that."""
    from protocol.messages import Obstacle, ObstacleSet, WorldState

    bus = _bus(endpoint, fleet)
    try:
        states: list[tuple[float, float]] = []
        sets: list[ObstacleSet] = []
        cond = threading.Condition()

        def on_state(_k: str, st: WorldState) -> None:
            with cond:
                states.append((time.monotonic(), st.t))

        def on_set(_k: str, o: ObstacleSet) -> None:
            with cond:
                sets.append(o)
                cond.notify_all()

        bus.subscribe(bus.keys.state, WorldState, on_state)
        bus.subscribe(bus.keys.obstacle_set, ObstacleSet, on_set)

        def holding(k: int, timeout_s: float) -> float:
            end = time.monotonic() + timeout_s
            with cond:
                while not (sets and sum(o.id.startswith(tag) for o in sets[-1].obstacles) == k):
                    if not cond.wait(max(0.0, end - time.monotonic())):
                        raise RuntimeError(f"the world did not hold {k} burst obstacles within {timeout_s:.0f} s")
                return time.monotonic()

        holding(0, 20.0)
        t0 = time.monotonic()
        for i in range(b):
            bus.put(bus.keys.obstacle(f"{tag}{i}"), Obstacle(f"{tag}{i}", (35.0, 10.0 + 0.01 * i, 0.1), (0.2, 0.2, 0.2)))
        t1 = holding(b, 120.0)
        t_end = max(t1, t0 + BURST_WINDOW_S)  # the states of at least a second from the burst on
        with cond:
            while time.monotonic() < t_end:
                cond.wait(t_end - time.monotonic())
            during = [s for s in states if t0 <= s[0] <= t_end]
        rate = (during[-1][1] - during[0][1]) / (during[-1][0] - during[0][0]) if len(during) > 1 else float("nan")
        gap = max((q[0] - p[0] for p, q in itertools.pairwise(during)), default=float("nan"))
        for i in range(b):
            bus.delete(bus.keys.obstacle(f"{tag}{i}"))
        holding(0, 120.0)
        return t1 - t0, rate, gap
    finally:
        bus.close()


def bench_bursts(repeats: int, tmp: Path) -> dict[str, Any]:
    port = free_port()
    endpoint, fleet = f"tcp/127.0.0.1:{port}", f"burst{os.getpid()}"
    cli = [sys.executable, "-m", "launcher.cli"]
    procs = [spawn([*cli, "router", "-l", endpoint], tmp / "burst-router.log")]
    out: dict[str, Any] = {}
    try:
        if not wait_port(port, 20.0):
            raise RuntimeError("the router did not come up")
        world = [*cli, "world", "-e", endpoint, "--fleet", fleet, "--scenario", "scenarios/narrow_passage.toml"]
        procs.append(spawn(world, tmp / "burst-world.log"))
        runs = {b: [burst_once(endpoint, fleet, b, f"burst{r}-") for r in range(repeats)] for b in BURSTS}
    finally:
        stop_all(procs)
    print("\n## 6. obstacle bursts: B puts at once to a running world (router + world processes, real time)")
    print("     B | until all applied (s) | ratio to B = 1 | sim s per wall s (>= 1 s) | longest gap between states (s)")
    base = med([r[0] for r in runs[1]])
    for b, rs in runs.items():
        t = med([r[0] for r in rs])
        print(f"   {b:3d} | {t:21.3f} | {ratio(t, base):>14} | {med([r[1] for r in rs]):24.2f} | {med([r[2] for r in rs]):30.3f}")
        out[str(b)] = rs
    print(f"   (medians of {repeats}; the world ticks at 50 Hz: a gap of 0.02 s is none)")
    return out


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["_sub"]:
        return sub_main(argv[1:])
    if argv[:1] == ["_pub"]:
        return pub_main(argv[1:])
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=3, help="fan-out repeats and live runs per scenario (default 3)")
    ap.add_argument("--quick", action="store_true", help="short phases, 2 fan-out repeats, 2 obstacle runs, one live run each")
    ap.add_argument("--json", metavar="FILE", help="also write the raw results here")
    ap.add_argument(
        "--only", choices=["fanout", "obstacle", "live", "burst", "replan"], action="append", help="run only these sections (repeatable)"
    )
    ap.add_argument("--drops", type=int, default=24, help="obstacle drops measured by the replan section (default 24; --quick 10)")
    args = ap.parse_args(argv)
    # SIGTERM (e.g. from `timeout`) unwinds like Ctrl-C, so every finally block tears its processes down
    signal.signal(signal.SIGTERM, lambda signum, frame: sys.exit(128 + signum))
    r = max(1, args.repeats)
    only = set(args.only or ["fanout", "obstacle", "live", "burst", "replan"])
    print(
        f"# runtime benchmarks\nmachine: {machine()}\ndate: {time.strftime('%Y-%m-%d %H:%M %Z')}, code {revision()}\nbefore: {load_note()}"
    )
    t_start = time.monotonic()
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory(prefix="bench-runtime-") as d:
        tmp = Path(d)
        if "fanout" in only:
            results["fanout"] = bench_fanout(args.quick, 2 if args.quick else r, tmp)
        if "obstacle" in only:
            results["obstacle"] = bench_obstacles(2 if args.quick else r + 1, tmp)
        if "live" in only:
            results["live"] = bench_live(args.quick, r, tmp)
        if "burst" in only:
            results["burst"] = bench_bursts(2 if args.quick else r, tmp)
        if "replan" in only:
            results["replan"] = bench_replans(10 if args.quick else max(1, args.drops), tmp)
    print(f"\nafter: {load_note()}; total {time.monotonic() - t_start:.0f} s")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1, default=lambda o: o.tolist() if hasattr(o, "tolist") else str(o)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
