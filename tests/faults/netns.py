"""Test hosts in Linux network namespaces: a router namespace and one namespace per host, each
host joined to the router by its own veth pair on a private /30 (10.<net>.<k>.0), plus a link from
the test's own namespace (host 0) so the test can watch. Nothing is routed between hosts: every
host reaches only the router, as processes on separate machines behind one Zenoh router would.
`cut(host)` takes one host's link down (and `restore` brings it back) to simulate a network fault.
"""

from __future__ import annotations

import os
import random
import re
import shutil
import subprocess
import uuid

ROUTER_PORT = 7447


class NetnsUnavailable(RuntimeError):
    """Why namespaces cannot be used here (the test skips with this reason)."""


def _ip(*args: str, ns: str | None = None) -> None:
    cmd = (["ip", "netns", "exec", ns, "ip"] if ns else ["ip"]) + list(args)
    r = subprocess.run(cmd, capture_output=True, text=True, timeout=10)
    if r.returncode != 0:
        raise NetnsUnavailable(f"`{' '.join(cmd)}` failed: {r.stderr.strip() or r.returncode}")


def check_available() -> None:
    if not hasattr(os, "geteuid") or os.geteuid() != 0:
        raise NetnsUnavailable("network namespaces need root (CAP_NET_ADMIN)")
    if shutil.which("ip") is None:
        raise NetnsUnavailable("the `ip` command (iproute2) is not installed")
    probe = f"fprobe{uuid.uuid4().hex[:6]}"
    try:
        _ip("netns", "add", probe)
    finally:
        subprocess.run(["ip", "netns", "del", probe], capture_output=True, timeout=10)


def _free_net(rng: random.Random) -> int:
    """A 10.<net>.0.0/16 no interface here uses: the links of a run that was killed before its
    teardown stay behind, and a new run on the same /16 would route to their dead namespace."""
    r = subprocess.run(["ip", "-o", "-4", "addr", "show"], capture_output=True, text=True, timeout=10)
    used = {int(m) for m in re.findall(r"inet 10\.(\d+)\.", r.stdout)}
    free = [n for n in range(100, 200) if n not in used]
    if not free:
        raise NetnsUnavailable("every 10.100-199.0.0/16 is in use here (links left by killed runs? `ip netns list`)")
    return rng.choice(free)


class Hosts:
    def __init__(self, hosts: list[str]) -> None:
        check_available()
        self.tag = uuid.uuid4().hex[:4]
        self.net = _free_net(random.Random(self.tag))  # 10.<net>.0.0/16, private to this test
        self.router_ns = f"fr{self.tag}"
        self.index = {h: i + 1 for i, h in enumerate(hosts)}
        self.ns = {h: f"fh{self.tag}{i}" for h, i in self.index.items()}
        self._made: list[str] = []
        self._root_link: str | None = None
        try:
            self._add_ns(self.router_ns)
            for h, i in self.index.items():
                self._add_ns(self.ns[h])
                self._link(i, self.ns[h])
            self._link(0, None)  # the test's own namespace
        except Exception:
            self.close()
            raise

    def _add_ns(self, ns: str) -> None:
        _ip("netns", "add", ns)
        self._made.append(ns)
        _ip("link", "set", "lo", "up", ns=ns)

    def _link(self, i: int, host_ns: str | None) -> None:
        r, h = f"v{self.tag}r{i}", f"v{self.tag}h{i}"
        _ip("link", "add", r, "type", "veth", "peer", "name", h)
        _ip("link", "set", r, "netns", self.router_ns)
        if host_ns is not None:
            _ip("link", "set", h, "netns", host_ns)
        else:
            self._root_link = h
        _ip("addr", "add", f"10.{self.net}.{i}.1/30", "dev", r, ns=self.router_ns)
        _ip("link", "set", r, "up", ns=self.router_ns)
        _ip("addr", "add", f"10.{self.net}.{i}.2/30", "dev", h, ns=host_ns)
        _ip("link", "set", h, "up", ns=host_ns)

    # --- for the processes ------------------------------------------------------------------------
    def prefix(self, host: str | None) -> list[str]:
        """Command prefix that runs a process on `host` (None: the router's namespace)."""
        return ["ip", "netns", "exec", self.ns[host] if host is not None else self.router_ns]

    def endpoint(self, host: str | None) -> str:
        """The router as seen from `host` (None: the test's own namespace)."""
        i = 0 if host is None else self.index[host]
        return f"tcp/10.{self.net}.{i}.1:{ROUTER_PORT}"

    def cut(self, host: str) -> None:
        _ip("link", "set", f"v{self.tag}r{self.index[host]}", "down", ns=self.router_ns)

    def restore(self, host: str) -> None:
        _ip("link", "set", f"v{self.tag}r{self.index[host]}", "up", ns=self.router_ns)

    def close(self) -> None:
        for ns in reversed(self._made):
            subprocess.run(["ip", "netns", "del", ns], capture_output=True, timeout=10)
        self._made.clear()
        if self._root_link is not None:  # deleting the router namespace removes the pair; be sure
            subprocess.run(["ip", "link", "del", self._root_link], capture_output=True, timeout=10)
            self._root_link = None
