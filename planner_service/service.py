"""The planner process: a Zenoh queryable on `planner/plan` around formation.planning.

Requests are decoded and validated in the Zenoh callback, then planned on a worker pool, so several
requests can be in flight and the session is never blocked (PITFALLS.md). Every query gets exactly one
answer — a PlanReply, or a PlanError whose code and message say what to fix — and is finalised.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import TYPE_CHECKING, Any

from formation.planning import Deadline, PlanResult, astar, rrtstar
from formation.planning.astar import AStarOptions
from protocol.bus import Bus
from protocol.codec import decode_as, encode, peek_id
from protocol.convert import RequestError, problem_from_request, reply_from_result
from protocol.messages import DecodeError, PlanError, PlanReply, PlanRequest

if TYPE_CHECKING:
    from planner_service.recording import PlanRecording

log = logging.getLogger("formation.planner")
KEEP_AT_MOST = 50  # failed requests kept per process (a leader retrying for hours must not fill the disk)


class PlannerService:
    def __init__(
        self,
        bus: Bus,
        workers: int = 2,
        max_in_flight: int = 16,
        keep_failed: Path | None = None,
        recording: PlanRecording | None = None,
    ) -> None:
        """keep_failed: a folder where each request the planner could not answer with a plan is
        written (msgpack, as received), for `formation plan --request FILE` to replay offline.
        recording: where each search's tree goes (planner_service.recording)."""
        self.bus = bus
        self.keep_failed = keep_failed
        self.recording = recording
        self.kept = 0
        self.pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="plan")
        self.max_in_flight = max_in_flight
        self._lock = threading.Lock()
        self.in_flight = 0
        self.served = 0
        bus.queryable(bus.keys.plan, self._on_query)

    def _on_query(self, query: Any) -> None:
        received = time.monotonic()
        payload = query.payload
        if payload is None:
            self.bus.drop(self.bus.keys.plan, "a plan query without a payload")
            return self._error(query, PlanError("", "invalid_request", "the query carries no payload: send a msgpack PlanRequest"))
        data = payload.to_bytes()
        try:
            req = decode_as(data, PlanRequest)
        except DecodeError as e:
            self.bus.drop(self.bus.keys.plan, str(e))
            return self._error(query, PlanError(peek_id(data), e.code, f"refused the request: {e}"))
        with self._lock:
            if self.in_flight >= self.max_in_flight:
                busy = PlanError(
                    req.request_id,
                    "internal",
                    f"planner busy: {self.in_flight} requests in flight (limit {self.max_in_flight}); retry later",
                )
                return self._error(query, busy)
            self.in_flight += 1
        self.pool.submit(self._serve, query, req, received)

    def _error(self, query: Any, err: PlanError) -> None:
        try:
            query.reply_err(encode(err))
        finally:
            query.drop()

    def _serve(self, query: Any, req: PlanRequest, received: float) -> None:
        t0 = time.monotonic()
        try:
            out = self.plan(req)
            if isinstance(out, PlanReply):  # the service's whole time: decoding, queueing, set-up, search, final pass
                out = dataclasses.replace(out, stats={**out.stats, "service_s": time.monotonic() - received})
            if isinstance(out, PlanReply):
                query.reply(self.bus.keys.plan, encode(out))
                log.info("%s: %s, %d waypoints in %.2f s", req.request_id, req.algorithm, len(out.waypoints), time.monotonic() - t0)
            else:
                query.reply_err(encode(out))
                log.info("%s: %s: %s (%s)%s", req.request_id, req.algorithm, out.code, out.message, self._keep(req))
        except Exception as e:  # a bug must still answer the caller, with a code it understands
            log.exception("%s: planning failed", req.request_id)
            with contextlib.suppress(Exception):
                query.reply_err(encode(PlanError(req.request_id, "internal", f"planner failed: {type(e).__name__}: {e}")))
        finally:
            query.drop()
            with self._lock:
                self.in_flight -= 1
                self.served += 1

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

    def plan(self, req: PlanRequest) -> PlanReply | PlanError:
        out = solve(req, self.bus.stop.is_set)
        if isinstance(out, PlanError):
            return out
        if self.recording is not None:
            try:
                self.recording.log(req, out)
            except Exception:  # the recording is for watching: it never costs a caller its answer
                log.exception("%s: could not record the search", req.request_id)
        return reply_from_result(req.request_id, out)

    def close(self) -> None:
        self.bus.stop.set()
        self.pool.shutdown(wait=True, cancel_futures=True)


def solve(req: PlanRequest, cancel: Callable[[], bool] | None = None) -> PlanResult | PlanError:
    """Plan one decoded request: the planner's result (whatever its status), or a PlanError for a
    request that does not make a problem."""
    try:
        problem, opts = problem_from_request(req)
    except RequestError as e:
        return PlanError(req.request_id, e.code, str(e))
    deadline = Deadline(req.time_limit_s, time.monotonic, cancel=cancel)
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
