"""One process of the dead-link test (tests/faults/test_dead_link.py), built with the project's own
Zenoh config (protocol.config.zenoh_config). Prints one JSON object per line.

    router ENDPOINT S        a router listening on ENDPOINT for S seconds
    pub ENDPOINT S           publishes 20 kB must-arrive samples at ~100 Hz for S seconds, then
                             an end sample carrying the count sent, and stays up (until killed)
    sub ENDPOINT NAME S      counts the samples, reports gaps and liveliness changes, and the
                             count when the end sample arrives (exits then, or after S seconds)
"""

from __future__ import annotations

import json
import sys
import threading
import time

import zenoh

from protocol.config import BusOptions, zenoh_config

DATA, END, ALIVE = "stall/data", "stall/end", "stall/alive"


_out = threading.Lock()


def say(**kw: object) -> None:
    """One JSON line; callbacks run on Zenoh's threads, so lines are written whole under a lock."""
    line = json.dumps({"t": time.time(), **kw}) + "\n"
    with _out:
        sys.stdout.write(line)
        sys.stdout.flush()


def main(argv: list[str]) -> int:
    role, endpoint, rest = argv[0], argv[1], argv[2:]
    opts = BusOptions(listen=(endpoint,), mode="router") if role == "router" else BusOptions(connect=(endpoint,), connect_timeout_s=10.0)
    session = zenoh.open(zenoh_config(opts))
    try:
        if role == "router":
            say(ev="up")
            time.sleep(float(rest[0]))  # the router's lifetime; the test kills it earlier when done
        elif role == "pub":
            pub = session.declare_publisher(DATA, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE)
            token = session.liveliness().declare_token(f"{ALIVE}/pub")
            end, sent, payload = time.monotonic() + float(rest[0]), 0, b"x" * 20_000
            while time.monotonic() < end:
                t = time.monotonic()
                pub.put(payload)
                if time.monotonic() - t > 0.2:
                    say(ev="blocked", s=time.monotonic() - t)
                sent += 1
                time.sleep(0.01)  # the publishing rate
            session.put(END, json.dumps(sent), congestion_control=zenoh.CongestionControl.BLOCK)
            say(ev="sent", n=sent)
            time.sleep(60)  # keep the session (and its token) until the test is done with it
            token.undeclare()
        else:
            name, limit = rest[0], float(rest[1])
            done = threading.Event()
            count, last = [0], [time.monotonic()]

            def on_data(_: zenoh.Sample) -> None:
                now = time.monotonic()
                if count[0] and now - last[0] > 0.3:
                    say(ev="gap", s=now - last[0], after=count[0])
                count[0] += 1
                last[0] = now
                if count[0] in (1, 50):
                    say(ev="received", n=count[0])

            def on_end(s: zenoh.Sample) -> None:
                say(ev="end", received=count[0], sent=json.loads(s.payload.to_string()))
                done.set()

            session.liveliness().declare_subscriber(f"{ALIVE}/**", lambda s: say(ev="alive", key=str(s.key_expr), kind=str(s.kind)))
            token = session.liveliness().declare_token(f"{ALIVE}/{name}")
            session.declare_subscriber(DATA, on_data)
            session.declare_subscriber(END, on_end)
            say(ev="ready")
            done.wait(limit)
            token.undeclare()
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
