"""The planner process: a Zenoh queryable on `planner/plan` around formation.planning.

Zenoh's callback only checks a request's byte limit (protocol.limits); the request is decoded and
validated on a thread of its own, in arrival order, then planned in worker processes (as many
as --workers: two requests plan in parallel on two cores, the search's Python included), so several
requests can be in flight and the session is never blocked (PITFALLS.md). Every worker loads the
compiled kernels before the process declares its liveliness token. Every query gets exactly one
answer — a PlanReply, or a PlanError whose code and message say what to fix — and is finalised.
"""

from __future__ import annotations

import contextlib
import dataclasses
import gc
import logging
import multiprocessing
import os
import threading
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formation.planning import Deadline, PlanResult, astar, rrtstar
from formation.planning.astar import AStarOptions
from protocol.bus import Bus
from protocol.codec import check_size, decode_as, encode
from protocol.convert import RequestError, problem_from_request, reply_from_result
from protocol.limits import max_bytes
from protocol.messages import DecodeError, PlanError, PlanReply, PlanRequest

if TYPE_CHECKING:
    from planner_service.recording import PlanRecording

log = logging.getLogger("formation.planner")
KEEP_AT_MOST = 50  # failed requests kept per process (a leader retrying for hours must not fill the disk)
WORKER_START_S = 600.0  # a worker loads the kernels in a second; compiles them (a cold cache) in about a minute

_cancel: Any = None  # in a worker process: the service's cancel event (set when the service closes)
_flags: Any = None  # in a worker process: one cancel flag per job slot (a superseded request's search stops)


def _worker_start(cancel: Any, flags: Any, barrier: Any) -> None:
    """A worker process's start: keep the cancel event and flags, load every kernel, then wait
    until all workers have (the barrier: the service declares its token once every worker is ready)."""
    global _cancel, _flags
    _cancel, _flags = cancel, flags
    parent = os.getppid()

    def orphaned() -> None:  # the service killed (kill -9): no worker lives on without it
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(0)

    threading.Thread(target=orphaned, name="orphaned", daemon=True).start()
    from formation.warmup import warm

    warm()
    gc.collect()  # the imports and the kernels live as long as the worker: out of the cyclic collector's passes
    gc.freeze()
    barrier.wait(WORKER_START_S)


def _worker_ready() -> bool:
    return True


def _solve_in_worker(req: PlanRequest, slot: int, received: float) -> PlanResult | PlanError:
    """Plan in a worker: the request's time limit counts from its arrival at the service
    (`received`, the monotonic clock every process on the host shares), not from now."""
    flags = _flags

    def cancelled() -> bool:
        return bool((_cancel is not None and _cancel.is_set()) or (flags is not None and flags[slot]))

    return solve(req, cancelled, received)


@dataclass
class _Job:
    query: Any
    req: PlanRequest
    received: float
    client: str  # who asked: the request id without its sequence number
    leader: bool  # this fleet's leader (its ids are `<fleet>-<incarnation>-<n>`): served first
    seq: int
    slot: int = -1  # its cancel flag while it runs
    superseded: str = ""  # the newer request of the same client that replaced it


def client_of(request_id: str) -> str:
    """A request's client: its id without a trailing `-<number>` (the leader's `<fleet>-<incarnation>`)."""
    head, _, tail = request_id.rpartition("-")
    return head if head and tail.isdigit() else request_id


class PlannerService:
    """Requests queue in arrival order, the leader's ahead of everyone else's. At most `workers`
    plan at once; when there are two or more, other clients' requests may take all but one of them
    (the leader always finds one free) and one of them per client. A client may have `per_client`
    requests in the service and all clients `max_in_flight`; beyond that a request is answered
    `busy` with `retry_after_s`. A newer request from the leader supersedes its older ones (a queued
    one is answered at once, a running one's search stops at its next deadline check), and every
    request's time limit counts from its arrival."""

    def __init__(
        self,
        bus: Bus,
        workers: int = 2,
        max_in_flight: int = 16,
        keep_failed: Path | None = None,
        recording: PlanRecording | None = None,
        per_client: int = 2,
    ) -> None:
        """keep_failed: a folder where each request the planner could not answer with a plan is
        written (msgpack, as received), for `formation plan --request FILE` to replay offline.
        recording: where each search's tree goes (planner_service.recording)."""
        self.bus = bus
        self.keep_failed = keep_failed
        self.recording = recording
        self.kept = 0
        self.workers = workers
        self.max_in_flight = max_in_flight
        self.per_client = per_client
        self.others_at_once = max(1, workers - 1)  # the leader's worker kept free when there are two
        self._ctx = multiprocessing.get_context("spawn")  # no fork of a process with Zenoh's threads running
        self._cancel = self._ctx.Event()
        self._flags = self._ctx.Array("b", max_in_flight, lock=False)  # a cancel flag per running job's slot
        self._free_slots = list(range(max_in_flight))
        self.pool = self._start_pool()
        self._lock = threading.Lock()
        self._ready = threading.Condition(self._lock)
        self._queued: list[_Job] = []
        self._running: list[_Job] = []
        self._seq = 0
        self.in_flight = 0
        self.served = 0
        # a thread per worker takes the next job it may run and waits for its process's answer
        self._threads = [threading.Thread(target=self._work, name=f"plan-{i}", daemon=True) for i in range(workers)]
        for th in self._threads:
            th.start()
        # requests are decoded here, in arrival order, not in Zenoh's callback (a request may be 8 MiB)
        self._decoder = ThreadPoolExecutor(max_workers=1, thread_name_prefix="plan-decode")
        bus.queryable(bus.keys.plan, self._on_query)

    def _start_pool(self) -> ProcessPoolExecutor:
        """The worker processes, every one of them started and with its kernels loaded."""
        barrier = self._ctx.Barrier(self.workers)
        pool = ProcessPoolExecutor(
            self.workers, mp_context=self._ctx, initializer=_worker_start, initargs=(self._cancel, self._flags, barrier)
        )
        # as many jobs as workers, each held at the barrier until all have started: every process is spawned now
        for f in [pool.submit(_worker_ready) for _ in range(self.workers)]:
            f.result(timeout=WORKER_START_S)
        return pool

    def _on_query(self, query: Any) -> None:
        received = time.monotonic()
        payload = query.payload
        if payload is None:
            self.bus.drop(self.bus.keys.plan, "a plan query without a payload")
            return self._error(query, PlanError("", "invalid_request", "the query carries no payload: send a msgpack PlanRequest"))
        try:
            check_size(len(payload), PlanRequest.TYPE)  # before the bytes are copied out of Zenoh's buffer
        except DecodeError as e:
            self.bus.drop(self.bus.keys.plan, str(e))
            return self._error(query, PlanError("", e.code, f"refused the request: {e}"))
        data = payload.to_bytes()
        try:
            self._decoder.submit(self._admit, query, data, received)
        except RuntimeError:  # shutting down
            self._error(query, PlanError("", "internal", "the planner is shutting down; ask another or again"))

    def _admit(self, query: Any, data: bytes, received: float) -> None:
        """Decode a request (on the decoding thread) and queue it, or refuse it: busy when its client
        or everyone has as many in the service as allowed; the leader's supersedes its older ones."""
        try:
            req = decode_as(data, PlanRequest)
        except DecodeError as e:
            self.bus.drop(self.bus.keys.plan, str(e))
            return self._error(query, PlanError(e.request_id, e.code, f"refused the request: {e}"))
        except Exception as e:  # a bug must still answer the caller
            log.exception("decoding a plan request failed")
            return self._error(query, PlanError("", "internal", f"planner failed to decode the request: {type(e).__name__}: {e}"))
        leader = self.bus.keys.leaders_request(req.request_id)
        # the fleet's leader is one client whatever its incarnation: a restarted leader's request supersedes its predecessor's
        client = f"the leader of {self.bus.keys.fleet}" if leader else client_of(req.request_id)
        dropped: list[_Job] = []
        with self._lock:
            # the leader's older requests: a newer one replaces them (it asks anew for the team as it stands now)
            for job in [*self._queued, *self._running] if leader else []:
                if job.client == client and not job.superseded:
                    job.superseded = req.request_id
                    if job in self._queued:
                        self._queued.remove(job)
                        self.in_flight -= 1
                        dropped.append(job)
                    elif job.slot >= 0:
                        self._flags[job.slot] = 1
            mine = sum(1 for j in [*self._queued, *self._running] if j.client == client and not j.superseded)
            full = self.in_flight >= self.max_in_flight
            if (mine >= self.per_client and not leader) or full:
                why = (
                    f"{self.in_flight} requests in the service (limit {self.max_in_flight})"
                    if full
                    else f"client {client!r} has {mine} requests in the service (limit {self.per_client})"
                )
                busy = PlanError(req.request_id, "busy", f"planner busy: {why}; ask again later", self._retry_after())
            else:
                busy = None
                self._seq += 1
                self._queued.append(_Job(query, req, received, client, leader, self._seq))
                self.in_flight += 1
                self._ready.notify_all()
        for job in dropped:
            self._error(
                job.query, PlanError(job.req.request_id, "timeout", f"superseded by the newer request {job.superseded} of the same client")
            )
        if busy is not None:
            log.info("%s: busy (%s)", req.request_id, busy.message)
            self._error(query, busy)

    def _retry_after(self) -> float:
        """When a refused client should ask again (under the lock): the soonest a running request's
        time limit ends, at least half a second."""
        now = time.monotonic()
        ends = [j.received + j.req.time_limit_s - now for j in self._running]
        return round(max(0.5, min(ends, default=0.5)), 1)

    def _next(self) -> _Job | None:
        """The job to run next (under the lock), or None: the leader's first, then in arrival order,
        other clients' only while they hold fewer than `others_at_once` workers and their client none."""
        others = [j for j in self._running if not j.leader]
        for job in sorted(self._queued, key=lambda j: (not j.leader, j.seq)):
            if job.leader:
                return job
            if len(others) < self.others_at_once and all(j.client != job.client for j in others):
                return job
        return None

    def _work(self) -> None:
        while True:
            with self._lock:
                while not self.bus.stop.is_set() and (job := self._next()) is None:
                    self._ready.wait(0.5)
                if self.bus.stop.is_set():
                    return
                assert job is not None
                self._queued.remove(job)
                job.slot = self._free_slots.pop()
                self._flags[job.slot] = 0
                self._running.append(job)
            try:
                self._serve(job)
            finally:
                with self._lock:
                    self._running.remove(job)
                    self._free_slots.append(job.slot)
                    self.in_flight -= 1
                    self.served += 1
                    self._ready.notify_all()

    def _error(self, query: Any, err: PlanError) -> None:
        try:
            query.reply_err(encode(err))
        finally:
            query.drop()

    def _serve(self, job: _Job) -> None:
        query, req, received = job.query, job.req, job.received
        t0 = time.monotonic()
        try:
            result = self.solve(req, job.slot, received)
            if job.superseded and not isinstance(result, PlanError):  # the leader asked anew meanwhile
                result = PlanError(req.request_id, "timeout", f"superseded by the leader's newer request {job.superseded}")
            out = result if isinstance(result, PlanError) else reply_from_result(req.request_id, result)
            data = b""
            if isinstance(out, PlanReply):  # the service's whole time: decoding, queueing, set-up, search, final pass
                out = dataclasses.replace(out, stats={**out.stats, "service_s": time.monotonic() - received})
                data = encode(out)
                if len(data) > max_bytes(PlanReply.TYPE):  # every receiver would drop it unread: say so instead
                    n = len(out.waypoints[0].offsets) if out.waypoints else 0
                    out = PlanError(
                        req.request_id,
                        "internal",
                        f"the plan's {len(out.waypoints)} waypoints for {n} robots take {len(data):,} bytes, more than the "
                        f"{max_bytes(PlanReply.TYPE):,} a PlanReply may (docs/runtime.md); ask for a shorter trip or fewer robots",
                    )
            if isinstance(out, PlanReply):
                query.reply(self.bus.keys.plan, data)
                log.info(
                    "%s: %s, %d waypoints in %.2f s (the search %.2f s)",
                    req.request_id,
                    req.algorithm,
                    len(out.waypoints),
                    time.monotonic() - t0,
                    out.stats.get("time_s", 0.0),
                )
            else:
                query.reply_err(encode(out))
                log.info("%s: %s: %s (%s)%s", req.request_id, req.algorithm, out.code, out.message, self._keep(req))
            query.drop()  # answered: the caller has it before the search is recorded
            query = None
            if not isinstance(result, PlanError):
                self._record(req, result)
        except Exception as e:  # a bug must still answer the caller, with a code it understands
            log.exception("%s: planning failed", req.request_id)
            if query is not None:
                with contextlib.suppress(Exception):
                    query.reply_err(encode(PlanError(req.request_id, "internal", f"planner failed: {type(e).__name__}: {e}")))
        finally:
            if query is not None:
                query.drop()

    def _keep(self, req: PlanRequest) -> str:
        """Write the failed request to keep_failed; the log's pointer to it ("" when not kept)."""
        if self.keep_failed is None:
            return ""
        with self._lock:
            if self.kept >= KEEP_AT_MOST:
                return ""
            self.kept += 1
        name = "".join(c if c.isalnum() or c in "-_." else "_" for c in req.request_id) or "request"
        path = self.keep_failed / f"{name}.msgpack"
        try:
            self.keep_failed.mkdir(parents=True, exist_ok=True)
            path.write_bytes(encode(req))
        except OSError as e:
            log.warning("cannot keep the failed request %s in %s: %s", req.request_id, self.keep_failed, e)
            return ""
        return f"; replay it: formation plan --request {path}"

    def solve(self, req: PlanRequest, slot: int, received: float) -> PlanResult | PlanError:
        """Plan one request in a worker process: its result, or a PlanError."""
        pool = self.pool
        try:
            out: PlanResult | PlanError = pool.submit(_solve_in_worker, req, slot, received).result()
        except BrokenProcessPool:
            # a worker died (killed, out of memory): the pool is of no use any more; start it again
            with self._lock:
                if self.pool is pool and not self.bus.stop.is_set():
                    log.error("%s: a planner worker process died; starting the workers again", req.request_id)
                    self.pool = self._start_pool()
            return PlanError(req.request_id, "internal", "a planner worker process died while planning this request; ask again")
        return out

    def _record(self, req: PlanRequest, result: PlanResult) -> None:
        if self.recording is None:
            return
        try:
            self.recording.log(req, result)
        except Exception:  # the recording is for watching: it never costs a caller its answer
            log.exception("%s: could not record the search", req.request_id)

    def close(self) -> None:
        self.bus.stop.set()
        self._cancel.set()  # a worker's search stops at its next deadline check
        self._decoder.shutdown(wait=True, cancel_futures=True)
        with self._lock:
            queued, self._queued = self._queued, []
            self.in_flight -= len(queued)
            self._ready.notify_all()
        for job in queued:  # answered now, not left to their clients' timeouts
            self._error(job.query, PlanError(job.req.request_id, "busy", "the planner is shutting down; ask again", 1.0))
        for th in self._threads:
            th.join(timeout=5.0)
        self.pool.shutdown(wait=True, cancel_futures=True)


def solve(req: PlanRequest, cancel: Callable[[], bool] | None = None, received: float | None = None) -> PlanResult | PlanError:
    """Plan one decoded request: the planner's result (whatever its status), or a PlanError for a
    request that does not make a problem. With `received` (time.monotonic() at its arrival) its time
    limit counts from then: a request that waited out its limit in the queue is not planned."""
    left = req.time_limit_s if received is None else req.time_limit_s - (time.monotonic() - received)
    if left <= 0:
        return PlanError(req.request_id, "timeout", f"the request waited {req.time_limit_s - left:.1f} s for a worker, past its time limit")
    try:
        problem, opts = problem_from_request(req)
    except RequestError as e:
        return PlanError(req.request_id, e.code, str(e))
    deadline = Deadline(left, time.monotonic, cancel=cancel)
    return astar.plan(problem, opts, deadline) if isinstance(opts, AStarOptions) else rrtstar.plan(problem, opts, deadline)


def answer(req: PlanRequest, cancel: Callable[[], bool] | None = None) -> PlanReply | PlanError:
    """Plan one decoded request: a PlanReply, or a PlanError with the code and a reason."""
    out = solve(req, cancel)
    return out if isinstance(out, PlanError) else reply_from_result(req.request_id, out)


def run(bus: Bus, workers: int = 2, keep_failed: Path | None = None, recording: PlanRecording | None = None) -> int:
    svc = PlannerService(bus, workers, keep_failed=keep_failed, recording=recording)
    bus.mark_ready()
    log.info("planner serving %s with %d workers", bus.keys.plan, workers)
    try:
        bus.stop.wait()
    finally:
        svc.close()
        if recording is not None:
            recording.close()
    return 0
