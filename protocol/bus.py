"""A process's connection to the bus: one Zenoh session, typed publish/subscribe with validation
and drop counters, a liveliness token, and shutdown on SIGINT/SIGTERM.

Every role uses this (PITFALLS.md): declared entities are kept referenced, the session is closed on
the way out, bad messages are dropped, counted and logged (never fatal), and the first messages are
not lost to a subscriber that is still being declared when a publisher waits for its match.
"""

from __future__ import annotations

import contextlib
import logging
import os
import queue
import secrets
import signal
import sys
import threading
import time
import weakref
from collections import Counter
from collections.abc import Callable
from types import FrameType
from typing import Any, TypeVar

from protocol.codec import check_size, decode_as, encode
from protocol.config import BusOptions, zenoh_config, zenoh_message
from protocol.keys import ALIVE_ANY_FLEET, ROLES, Keys
from protocol.messages import DecodeError, Health, Message

M = TypeVar("M", bound=Message)
log = logging.getLogger("formation.bus")
LOG_BURST = 5  # log lines a second per key for dropped messages
CLOSE_TIMEOUT_S = 3.0  # for the Zenoh session's close
JOIN_BUDGET_S = 3.0  # for the bus's own threads (latest-only workers, the dispatcher) together
ASK_JOIN_S = 1.0  # for the threads of gets still out when the session has closed, together
SINGLE_ROLES = ("world", "leader", "follower")  # one per fleet (a follower: one per id)
DUPLICATE_WAIT_S = 5.0  # for the token of a process of the same role that has just died to go
DUPLICATE_ASK_S = 1.0  # for one liveliness or health get
CLAIM_POLL_S = 0.2  # between looks while another process of the same role, started at the same moment, gives way
DUPLICATE_WATCH_S = 5.0  # between looks, once running, for another process holding the same role
UPTIME_MARGIN_S = 1.0  # uptimes closer than this do not say which of two is older: the nonces decide
MAX_BACKLOG = 10_000  # received messages waiting for this process's handlers; beyond, new ones are dropped


def holds_role(h: Health) -> bool:
    """Does this Health's process hold its role: it says so, is set up, or predates claims ("")?
    (An unknown claim reads as "held" when decoded.)"""
    return h.claim in ("held", "") or h.ready


class BusError(RuntimeError):
    """The bus cannot be used (router unreachable, bad config): says which endpoint and why."""


def _close_open_buses() -> None:
    """A script that returns without closing its Bus must still exit. zenoh-python runs each
    callback of a subscriber, queryable or liveliness subscriber through a non-daemon Python thread
    that ends only when the entity is undeclared; the interpreter joins non-daemon threads before
    `atexit` runs, so the process waited for good (zenoh-python issue 434). threading's own exit
    hook (the one concurrent.futures uses) runs before that join: the buses still open close there."""
    for bus in list(_OPEN):
        with contextlib.suppress(Exception):
            bus.close()


_OPEN: weakref.WeakSet[Bus] = weakref.WeakSet()  # buses not closed yet
if (_register_atexit := getattr(threading, "_register_atexit", None)) is not None:
    _register_atexit(_close_open_buses)


class Bus:
    def __init__(self, opts: BusOptions, role: str, ident: str | int = 0) -> None:
        import zenoh

        self.zenoh = zenoh
        self.opts = opts
        try:
            self.keys = Keys(opts.fleet)
        except ValueError as e:
            raise BusError(str(e)) from None
        self.role, self.ident = role, str(ident)
        self.stop = threading.Event()
        self.dropped: Counter[str] = Counter()
        self.skipped: Counter[str] = Counter()  # overtaken samples of latest-only subscriptions
        self._threads: list[threading.Thread] = []
        self._log_window: dict[str, tuple[float, int, int]] = {}  # key -> (window start, lines logged, unlogged drops)
        self._drop_lock = threading.Lock()
        self._ask_lock = threading.Lock()
        self._asking: dict[str, threading.Thread] = {}  # key -> the thread of its `ask` out (guarded by _ask_lock)
        self._entities: list[Any] = []
        self._closed: bool | None = None  # None: open; then whether the session closed in time
        # Zenoh's callbacks only queue what arrived; one thread runs the handlers, in arrival order
        # (a slow handler in Zenoh's thread would stall the router's queue towards this process)
        self._inbox: queue.Queue[tuple[Callable[..., None], tuple[Any, ...]] | None] = queue.Queue(MAX_BACKLOG)
        self._dispatcher = threading.Thread(target=self._dispatch, name="bus-dispatch", daemon=True)
        try:
            conf = zenoh_config(opts)
        except ValueError as e:
            raise BusError(str(e)) from None
        try:
            self.session = zenoh.open(conf)
        except Exception as e:
            where = ", ".join(opts.connect) or ", ".join(opts.listen) or opts.config_file or "?"
            why = zenoh_message(e)
            if opts.listen and not opts.connect:  # a router, or a peer that only listens
                hint = "; is another router or program on that port?" if "in use" in why else ""
                raise BusError(f"cannot listen on {where} ({why}){hint}") from None
            raise BusError(f"cannot join the bus at {where} within {opts.connect_timeout_s:g} s ({why}); is the router running?") from None
        self._dispatcher.start()
        _OPEN.add(self)
        self._token: Any = None  # declared by mark_ready: a live token means the process listens
        self._started = time.monotonic()
        self._ready = False
        self.duplicate: str | None = None  # why this process stops: another holds its role (_watch_duplicates)
        self.nonce = secrets.token_hex(8)
        self._claim = "checking" if role in SINGLE_ROLES else ""
        if role in ROLES:
            self.queryable(self.keys.health(role, self.ident), self._on_health)

    # --- lifecycle ------------------------------------------------------------------------------
    def install_signal_handlers(self) -> None:
        """SIGINT/SIGTERM set `stop` (the main loop exits and closes the session)."""

        def handler(signum: int, frame: FrameType | None) -> None:
            self.stop.set()

        signal.signal(signal.SIGINT, handler)
        signal.signal(signal.SIGTERM, handler)

    def close(self) -> None:
        """Stop the handlers and close the session, in bounded time: the bus's threads get
        JOIN_BUDGET_S together (a handler still running then is left behind: they are daemons),
        the session CLOSE_TIMEOUT_S. Before, each thread had 2 s of its own, so a process with a
        few busy handlers could take longer to stop than its supervisor waits."""
        self.stop.set()
        _OPEN.discard(self)
        end = time.monotonic() + JOIN_BUDGET_S

        def left() -> float:
            return max(0.0, end - time.monotonic())

        for th in self._threads:
            if th is not threading.current_thread():
                th.join(timeout=left())
        for e in reversed(self._entities):
            with contextlib.suppress(Exception):  # already gone with the session
                e.undeclare()
        self._entities.clear()
        if self._dispatcher is not threading.current_thread():
            with contextlib.suppress(queue.Full):
                self._inbox.put(None, timeout=min(1.0, left()))
            self._dispatcher.join(timeout=left())
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
            self._token = None
        if self._closed is None:
            # a session close that hangs (seen once for a router whose clients were all going away
            # at the same moment) must not keep the process from exiting: give it CLOSE_TIMEOUT_S
            done = threading.Event()

            def close() -> None:
                with contextlib.suppress(Exception):
                    self.session.close()
                done.set()

            threading.Thread(target=close, name="session-close", daemon=True).start()
            self._closed = done.wait(CLOSE_TIMEOUT_S)
            if not self._closed:
                log.warning("the Zenoh session did not close within %.0f s; exiting without it", CLOSE_TIMEOUT_S)
        # gets still out end with the session: let their threads leave Zenoh's code now, not while
        # the interpreter exits (a thread coming back from Rust into a finalized interpreter is ended
        # by a forced unwind through Rust's frames, and the process aborts: "FATAL: exception not
        # rethrown", seen once at the end of a local test run)
        with self._ask_lock:
            asks = list(self._asking.values())
        end = time.monotonic() + ASK_JOIN_S  # one budget for them all
        for th in asks:
            if th is not threading.current_thread():
                th.join(timeout=max(0.0, end - time.monotonic()))

    @property
    def closed_cleanly(self) -> bool:
        return self._closed is not False

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def mark_ready(self) -> None:
        """The role has declared everything it listens to: declare its liveliness token (so anyone
        who waits for a role's token may talk to it at once) and say so in its Health."""
        if self._token is None and self.role in ROLES:
            self._token = self.session.liveliness().declare_token(self.keys.alive(self.role, self.ident))
        self._ready = True
        if self._claim:
            self._claim = "held"
            th = threading.Thread(target=self._watch_duplicates, name="duplicate-watch", daemon=True)
            th.start()
            self._threads.append(th)

    def _watch_duplicates(self) -> None:
        """Every DUPLICATE_WATCH_S, look for another process holding this role, which the start-up
        check cannot always prevent (peers that did not see each other yet, several routers, two
        systems joined): the younger of two (by uptime; the nonce when they are within
        UPTIME_MARGIN_S) sets `duplicate` and stops the process, which exits 2."""
        key = self.keys.health(self.role, self.ident)
        while not self.stop.wait(DUPLICATE_WATCH_S):
            try:
                others = [h for h in self.healths(key) if h.nonce != self.nonce and holds_role(h)]
            except Exception:  # the session closing under the get
                continue
            mine = time.monotonic() - self._started
            older = next(
                (
                    h
                    for h in others
                    if h.uptime_s > mine + UPTIME_MARGIN_S or (abs(h.uptime_s - mine) <= UPTIME_MARGIN_S and h.nonce < self.nonce)
                ),
                None,
            )
            if older is not None:
                self.duplicate = (
                    f"{self._who} is also running on fleet {self.keys.fleet!r} (pid {older.pid}, up {older.uptime_s:.0f} s, this one"
                    f" {mine:.0f} s): this one, the younger, stops; start one process of each role per fleet"
                )
                log.error("%s", self.duplicate)
                self.stop.set()
                return

    def refuse_duplicate(self) -> None:
        """There is one world, one leader and one follower of each id in a fleet: ValueError if
        another process of this role holds it already (started twice by mistake), or started at
        the same moment and wins the tie-break. Call it first, before declaring anything.

        (1) This role's liveliness token: alive and its owner answers, refused at once; alive and
        nobody answers (a process just killed: its token stays until the router notices), waited
        for up to DUPLICATE_WAIT_S, with claim "checking" (not contending). This get comes first:
        one from a session that has just declared a liveliness subscriber can miss live tokens
        (zenoh 1.x). (2) The claim, for processes started within a second, before any has a token:
        each serves its Health from the moment its bus opens, with a random nonce, says "pending"
        and asks everyone on its own health key. A rival that holds the role wins. Of two pending
        ones the higher nonce gives way ("yielded") and the lower waits for it to yield or go, or to
        hold (then the lower gives way: the other had asked before the lower's Health was there).
        One that gave way stays until a rival holds (then it is refused) or every rival it gave way
        to has gone without holding (killed in the contest: then it contends again). Clients of one
        router always have one of the two see the other, so exactly one keeps the role; peers not
        linked yet may both pass, which `_watch_duplicates` mends once they run."""
        if self.role not in SINGLE_ROLES:
            return
        try:
            self._claim_role()
        except ValueError:
            self._claim = "yielded"  # a rival waiting for this one to give way need not wait for its exit
            raise

    @property
    def _who(self) -> str:
        return f"follower {self.ident}" if self.role == "follower" else f"a {self.role}"

    def _claim_role(self) -> None:
        who = self._who
        where = f"on fleet {self.keys.fleet!r}"
        fix = "stop it first, or start this one with another --fleet"

        def rivals() -> tuple[list[Health], Health | None]:
            """The other processes contending on this role's health key (not yet past their token
            check, or given way: not contending), and one that holds the role, if any."""
            skip = ("yielded", "checking")
            them = [h for h in self.healths(self.keys.health(self.role, self.ident)) if h.nonce != self.nonce and h.claim not in skip]
            return them, next((h for h in them if holds_role(h)), None)

        def running(holder: Health) -> ValueError:
            return ValueError(f"{who} is already running {where} (pid {holder.pid}, up {holder.uptime_s:.1f} s): {fix}")

        key = self.keys.alive(self.role, self.ident)
        end = time.monotonic() + DUPLICATE_WAIT_S
        while any(r.ok is not None for r in self.session.liveliness().get(key, timeout=DUPLICATE_ASK_S)):
            holder = rivals()[1]  # a live holder: refused at once; none answering: the token of a process just gone
            if holder is not None:
                raise running(holder)
            if time.monotonic() >= end:  # (the token was looked at just now)
                raise ValueError(f"{who} is already running {where} (its liveliness token {key} is alive): {fix}")
            if self.stop.wait(0.5):
                return  # told to stop while waiting (the caller sees bus.stop set)
        self._claim = "pending"  # contending from here: before, a process waiting on a stale token made others give way
        end = time.monotonic() + DUPLICATE_WAIT_S
        while True:
            them, holder = rivals()
            if holder is not None:
                if self._claim == "yielded":  # (it gave way to a rival of lower nonce, and waited for one to hold)
                    same = f"{who} was started {where} at the same moment as this one (pid {holder.pid})"
                    raise ValueError(f"{same}; that one keeps the role: {fix}")
                raise running(holder)
            if any(h.nonce < self.nonce for h in them):
                self._claim = "yielded"  # this one gives way, and waits until one holds
            elif self._claim == "yielded":
                # those it gave way to went (killed in their contest) without taking the role, which
                # nobody would hold if this one gave up: it contends again, asking afresh
                self._claim = "pending"
                continue
            elif not them:
                self._claim = "held"
                return
            if self.stop.wait(CLAIM_POLL_S):
                return
            if time.monotonic() >= end:
                pids = ", ".join(str(h.pid) for h in them)
                raise ValueError(f"{who} started {where} at the same moment (pid {pids}) has neither gone nor taken the role: {fix}")

    def healths(self, key: str, timeout_s: float = DUPLICATE_ASK_S) -> list[Health]:
        """Every valid Health reply to a get on key (this process's own included; unconsolidated:
        by default Zenoh keeps one reply per key); invalid ones are dropped and counted."""
        out = []
        for r in self.session.get(key, timeout=timeout_s, consolidation=self.zenoh.ConsolidationMode.NONE):
            if r.ok is None:
                continue
            try:
                out.append(decode_as(r.ok.payload.to_bytes(), Health))
            except DecodeError as e:
                self.drop(key, str(e))
        return out

    def health(self) -> Health:
        up = time.monotonic() - self._started
        return Health(self.role, self.ident, os.getpid(), up, dict(self.dropped), dict(self.skipped), self._ready, self._claim, self.nonce)

    def _on_health(self, query: Any) -> None:
        with query:
            query.reply(self.keys.health(self.role, self.ident), encode(self.health()))

    # --- messages -------------------------------------------------------------------------------
    def drop(self, key: str, reason: str) -> None:
        """Count a refused message and log it: every one, up to LOG_BURST a second per key (a flood
        must not fill the disk); the next line then says how many went unlogged."""
        with self._drop_lock:
            self.dropped[key] += 1
            now = time.monotonic()
            start, logged, quiet = self._log_window.get(key, (now, 0, 0))
            if now - start >= 1.0:
                start, logged = now, 0
            if logged >= LOG_BURST:
                self._log_window[key] = (start, logged, quiet + 1)
                return
            self._log_window[key] = (start, logged + 1, 0)
        more = f"; {quiet} more dropped without a log line" if quiet else ""
        log.warning("dropped a message on %s (%d so far%s): %s", key, self.dropped[key], more, reason)

    def put(self, key: str, msg: Message, express: bool = False) -> None:
        """Publish msg on key. express: no batching (the world state). The message's class decides
        what happens when a receiver's queue is full: the 50 Hz streams (`Message.STREAM`: world
        state, commands) keep Zenoh's default of dropping for a slow receiver, who wants the newest
        anyway; every other message (events, references, status, obstacles, obstacle sets) blocks
        rather than drops, for nobody may miss it.

        The roles publish with session puts, not declared publishers: behind a router with access
        control (zenoh 1.10), only the first put of a declared publisher gets through
        (docs/security.md)."""
        z = self.zenoh
        if msg.STREAM:  # ahead of any bulk in the links' queues: a plan of megabytes in transit must not hold up the 50 Hz streams
            self.session.put(
                key, encode(msg), express=express, congestion_control=z.CongestionControl.DROP, priority=z.Priority.INTERACTIVE_HIGH
            )
        else:
            self.session.put(key, encode(msg), express=express, congestion_control=z.CongestionControl.BLOCK)

    def delete(self, key: str) -> None:
        self.session.delete(key, congestion_control=self.zenoh.CongestionControl.BLOCK)

    def publisher(self, key: str, express: bool = False) -> Any:
        """A declared publisher (benchmarks and tests use its matching status; see `put`)."""
        pub = self.session.declare_publisher(key, express=express)
        self._entities.append(pub)
        return pub

    def subscribe(
        self,
        key: str,
        cls: type[M],
        handler: Callable[[str, M], None],
        on_delete: Callable[[str], None] | None = None,
        inline: bool = False,
    ) -> None:
        """Decode every sample on key as cls and call handler(key, msg); refused samples are counted.
        A handler error is logged and counted, never propagated into Zenoh's thread.

        Handlers run on this bus's dispatcher thread, one at a time in arrival order (liveliness
        changes included); Zenoh's callback only queues the bytes (up to MAX_BACKLOG, then drops and
        counts). Zenoh feeds each callback through a channel of 256 samples: a handler that falls
        that far behind blocks Zenoh's receiving, the router's queue towards this process fills,
        and the router then drops the 50 Hz streams and, with must-arrive messages waiting, closes
        the link -- the events sent meanwhile are lost (tests/integration/test_bus.py shows it).
        inline=True runs the handler in Zenoh's callback thread instead, for a handler that only
        stores the message (the world's commands: no extra thread hop in the lockstep loop)."""
        zenoh = self.zenoh

        def handle(k: str, kind: Any, data: bytes) -> None:
            if kind == zenoh.SampleKind.DELETE:
                if on_delete is not None:
                    self._guard(k, lambda: on_delete(k))
                return
            try:
                msg = decode_as(data, cls)
            except DecodeError as e:
                self.drop(k, str(e))
                return
            self._guard(k, lambda: handler(k, msg))

        def cb(sample: Any) -> None:
            k = str(sample.key_expr)
            if sample.kind != zenoh.SampleKind.DELETE and not self._fits(k, sample.payload, cls):
                return
            args = (k, sample.kind, sample.payload.to_bytes())
            if inline:
                handle(*args)
            else:
                self.dispatch(args[0], handle, args)

        self._entities.append(self.session.declare_subscriber(key, cb))

    def _fits(self, key: str, payload: Any, cls: type[Message]) -> bool:
        """Whether a received payload (Zenoh's bytes, not yet copied) is within its key's byte limit
        (protocol.limits); a larger or empty one is dropped unread and counted."""
        try:
            check_size(len(payload), cls.TYPE)
        except DecodeError as e:
            self.drop(key, str(e))
            return False
        return True

    def dispatch(self, key: str, fn: Callable[..., None], args: tuple[Any, ...]) -> None:
        """Run fn(*args) on the dispatcher thread, after what arrived before (a received sample of
        key; the subscriptions use it, and so may a caller with its own Zenoh entity: the benchmark)."""
        try:
            self._inbox.put_nowait((fn, args))
        except queue.Full:
            self.drop(key, f"this process's handlers are {MAX_BACKLOG} messages behind")

    def _dispatch(self) -> None:
        while (item := self._inbox.get()) is not None:
            fn, args = item
            try:
                fn(*args)
            except Exception:  # the handlers guard themselves; this thread must outlive any surprise
                log.exception("dispatching a message on %s failed", args[0] if args else "?")

    def subscribe_latest(self, key: str, cls: type[M], handler: Callable[[str, M], None]) -> None:
        """For streams where only the newest sample matters (world state): Zenoh's callback only
        stores the raw bytes, a worker thread decodes and handles the newest one, and samples
        overtaken meanwhile are skipped and counted. A slow process then acts on fresh state
        instead of working through a growing backlog."""
        cv = threading.Condition()
        slot: list[tuple[str, bytes] | None] = [None]

        def cb(sample: Any) -> None:
            k = str(sample.key_expr)
            if not self._fits(k, sample.payload, cls):
                return
            item = (k, sample.payload.to_bytes())
            with cv:
                if slot[0] is not None:
                    self.skipped[key] += 1
                slot[0] = item
                cv.notify()

        def worker() -> None:
            while not self.stop.is_set():
                with cv:
                    cv.wait_for(lambda: slot[0] is not None or self.stop.is_set(), timeout=0.5)
                    item, slot[0] = slot[0], None
                if item is None:
                    continue
                k, data = item
                try:
                    msg = decode_as(data, cls)
                except DecodeError as e:
                    self.drop(k, str(e))
                    continue
                self._guard(k, lambda k=k, msg=msg: handler(k, msg))  # type: ignore[misc]

        th = threading.Thread(target=worker, name=f"latest:{key.rsplit('/', 1)[-1]}", daemon=True)
        th.start()
        self._threads.append(th)
        self._entities.append(self.session.declare_subscriber(key, cb))

    def _guard(self, key: str, fn: Callable[[], None]) -> None:
        try:
            fn()
        except Exception as e:  # a bug or an unusable message: keep the process alive, say so
            if self.stop.is_set():
                return  # shutting down: the session is closing under the callback
            self.drop(key, f"handler failed: {type(e).__name__}: {e}")
            log.debug("handler failure", exc_info=True)

    def queryable(self, key: str, handler: Callable[[Any], None]) -> None:
        self._entities.append(self.session.declare_queryable(key, handler))

    def asks_for(self, query: Any, key: str) -> bool:
        """Whether a query (on a key or a pattern) asks for key: Zenoh refuses a reply off the
        query's key, and the first refusal ends the answer."""
        return bool(query.key_expr.intersects(self.zenoh.KeyExpr(key)))

    def get_one(self, key: str, cls: type[M], timeout_s: float = 2.0, payload: bytes | None = None) -> M | None:
        """First valid reply of cls to a get on key, or None (no replier, error reply or timeout)."""
        replies = self.session.get(key, payload=payload, timeout=timeout_s)
        for r in replies:
            if r.ok is None or not self._fits(key, r.ok.payload, cls):
                continue
            try:
                return decode_as(r.ok.payload.to_bytes(), cls)
            except DecodeError as e:
                self.drop(key, str(e))
        return None

    def ask(self, key: str, cls: type[M], handler: Callable[[M], None], timeout_s: float = 2.0) -> threading.Thread | None:
        """`get_one` in a background thread, its answer (if any) handed to handler on the dispatcher
        thread, in order with what the subscriptions deliver (so handler may assume the handlers'
        usual single thread and drop an answer older than what they already have). For what was
        published before this process subscribed, without holding up the caller. One get per key
        at a time: None (nothing started) while one is out or the bus is closing; else the thread
        (tests join it; `close` does too)."""

        def work() -> None:
            try:
                got = self.get_one(key, cls, timeout_s=timeout_s)
                if got is not None:
                    self.dispatch(key, self._guard, (key, lambda: handler(got)))
            except Exception as e:  # the session closing under it at shutdown
                log.debug("asking for %s failed: %s", key, e)
            finally:
                with self._ask_lock:
                    self._asking.pop(key, None)

        th = threading.Thread(target=work, name=f"ask {key.rsplit('/', 1)[-1]}", daemon=True)
        with self._ask_lock:
            if key in self._asking or self.stop.is_set():
                return None
            self._asking[key] = th
            try:
                th.start()  # under the lock: close never sees a thread of _asking that has not started
            except RuntimeError:  # no thread to be had (the interpreter shutting down, or none left)
                del self._asking[key]
                raise
        return th

    def fleets_alive(self, timeout_s: float = 1.0) -> set[str]:
        """The fleets whose processes hold liveliness tokens on this router (any fleet's: for a tool
        that found nobody on its own fleet to say which fleets are there)."""
        fleets = set()
        for r in self.session.liveliness().get(ALIVE_ANY_FLEET, timeout=timeout_s):
            fleet = Keys.fleet_of_alive(str(r.ok.key_expr)) if r.ok is not None else None
            if fleet is not None:
                fleets.add(fleet)
        return fleets

    def watch_alive(self, handler: Callable[[str, str, bool], None]) -> None:
        """handler(role, id, alive) for every liveliness token of the fleet, current ones first;
        on the dispatcher thread, in order with the messages (see `subscribe`)."""
        zenoh = self.zenoh

        def handle(k: str, up: bool) -> None:
            parsed = self.keys.parse_alive(k)
            if parsed is not None:
                self._guard(k, lambda: handler(parsed[0], parsed[1], up))

        def cb(sample: Any) -> None:
            k = str(sample.key_expr)
            self.dispatch(k, handle, (k, sample.kind == zenoh.SampleKind.PUT))

        self._entities.append(self.session.liveliness().declare_subscriber(self.keys.alive_all, cb, history=True))

    def wait_matching(self, pub: Any, timeout_s: float) -> bool:
        """Wait (bounded) until a publisher has a matching subscriber (or a querier a matching
        queryable): whether it has one at the end."""
        deadline = time.monotonic() + timeout_s
        while not pub.matching_status.matching:
            if self.stop.wait(0.01) or time.monotonic() > deadline:
                return bool(pub.matching_status.matching)
        return True

    def wait_queryable(self, key: str, timeout_s: float) -> bool:
        """Wait (bounded) until this session knows of a queryable on key: whether it does. A get
        sent before the router has told this session of a queryable just declared elsewhere finds
        none and ends at once with no reply (for a process that starts one and asks it at once, as
        tests do; a role asks again on its own schedule). Behind a router with access control the
        match never came (zenoh 1.10): there, ask until answered."""
        querier = self.session.declare_querier(key)
        try:
            return self.wait_matching(querier, timeout_s)
        finally:
            querier.undeclare()


def setup_logging(role: str, ident: str | int = "", verbose: bool = False) -> None:
    """The process's log lines (stderr). With RUST_LOG set (say RUST_LOG=zenoh=debug), zenoh's own
    log goes to stdout too, uncoloured unless stdout is a terminal: transports opened, closed and
    timed out, which the process's own log does not see."""
    tag = f"{role}[{ident}]" if ident != "" else role
    logging.basicConfig(
        level=logging.DEBUG if verbose else logging.INFO, format=f"%(asctime)s {tag} %(levelname)s %(message)s", datefmt="%H:%M:%S"
    )
    if os.environ.get("RUST_LOG"):
        import zenoh

        if not sys.stdout.isatty():
            os.environ.setdefault("NO_COLOR", "1")  # zenoh's tracing output is coloured even into a file otherwise
        zenoh.try_init_log_from_env()
