"""A dead link must not take the healthy sessions down with it.

A publisher sends must-arrive (BLOCK) samples through a router to two subscribers on their own test
hosts; one subscriber's link is cut. The router's queue towards the dead link fills, and the
routing of the publisher's samples waits for room in it. With zenoh's default wait (5 s, longer
than the 3 s lease) the router stopped reading the publisher for so long that the publisher's and
the healthy subscriber's sessions expired as well, and samples were lost (the multi-host mission
test failed so, now and then). protocol.config sets the wait to half the lease: the router closes
the dead link instead, and the healthy subscriber receives every sample.
"""

from __future__ import annotations

import contextlib
import json
import subprocess
import sys
import threading
import time
from collections.abc import Callable

import pytest

from tests.e2e.harness import ROOT
from tests.faults.netns import ROUTER_PORT, Hosts, NetnsUnavailable

pytestmark = pytest.mark.timeout(120)

LEASE_S = 3.0


class Node:
    """A stall_node process on a test host; its JSON lines are collected as they come."""

    def __init__(self, prefix: list[str], *args: str) -> None:
        cmd = [*prefix, sys.executable, "-m", "tests.faults.stall_node", *args]
        self.proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        self.lines: list[dict] = []
        self.raw: list[str] = []
        self._cv = threading.Condition()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            with self._cv:
                self.raw.append(line.rstrip())
                with contextlib.suppress(ValueError):  # a line that is not JSON stays in raw only
                    self.lines.append(json.loads(line))
                self._cv.notify_all()

    def wait_for(self, pred: Callable[[dict], bool], timeout: float, what: str) -> dict:
        end = time.monotonic() + timeout
        with self._cv:
            while True:
                hit = next((d for d in self.lines if pred(d)), None)
                if hit is not None:
                    return hit
                left = end - time.monotonic()
                if left <= 0:
                    raise AssertionError(f"no {what} within {timeout} s; output: {self.raw[-20:]}")
                self._cv.wait(left)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)


@pytest.fixture
def hosts():
    try:
        h = Hosts(["pub", "good", "dead"])
    except NetnsUnavailable as e:
        pytest.skip(f"no network namespaces here: {e}")
    yield h
    h.close()


def test_a_cut_link_leaves_the_other_sessions_and_their_samples_intact(hosts: Hosts) -> None:
    nodes: list[Node] = []
    try:
        router = Node(hosts.prefix(None), "router", f"tcp/0.0.0.0:{ROUTER_PORT}", "100")
        nodes.append(router)
        router.wait_for(lambda d: d.get("ev") == "up", 20, "router")
        good = Node(hosts.prefix("good"), "sub", hosts.endpoint("good"), "good", "60")
        dead = Node(hosts.prefix("dead"), "sub", hosts.endpoint("dead"), "dead", "60")
        nodes += [good, dead]
        for sub in (good, dead):
            sub.wait_for(lambda d: d.get("ev") == "ready", 20, "subscriber ready")
        pub = Node(hosts.prefix("pub"), "pub", hosts.endpoint("pub"), "10")
        nodes.append(pub)
        for sub in (good, dead):
            sub.wait_for(lambda d: d.get("ev") == "received" and d["n"] >= 50, 20, "50 samples")
        t_cut = time.time()
        hosts.cut("dead")
        end = good.wait_for(lambda d: d.get("ev") == "end", 40, "the publisher's end sample")
        # the publisher keeps its session until it is killed below: any loss of its token is an expiry
        lost = [d for d in good.lines if d.get("ev") == "alive" and "DELETE" in d["kind"] and d["key"].endswith("/pub")]
        assert not lost, f"the healthy subscriber saw the publisher's session expire {lost[0]['t'] - t_cut:.2f} s after the cut"
        assert end["received"] == end["sent"], f"the healthy subscriber received {end['received']} of {end['sent']} samples"
        gaps = [d["s"] for d in good.lines if d.get("ev") == "gap"]
        assert max(gaps, default=0.0) < LEASE_S, f"delivery stalled for {max(gaps):.2f} s (lease {LEASE_S} s)"
    finally:
        for n in nodes:
            n.stop()
