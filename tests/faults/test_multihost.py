"""The mission across hosts: every process in its own Linux network namespace behind a router
namespace (tests/faults/netns.py), and one host's link cut mid-run and restored."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.faults.fleet import Fleet
from tests.faults.netns import Hosts, NetnsUnavailable

pytestmark = pytest.mark.timeout(300)


@pytest.fixture
def hosts():
    names = ["world", "planner", "recorder", "leader", *(f"follower-{k}" for k in range(1, 6))]
    try:
        h = Hosts(names)
    except NetnsUnavailable as e:
        pytest.skip(f"no network namespaces here: {e}")
    yield h
    h.close()


def test_the_mission_runs_across_hosts_and_survives_a_cut_link(tmp_path: Path, hosts: Hosts) -> None:
    fleet = Fleet("narrow_passage", tmp_path, speed=2.0, hosts=hosts)
    try:
        obs = fleet.start_all()
        n = fleet.sc.n
        obs.wait_for(lambda s: s.statuses and s.statuses[-1].state == "executing" and s.statuses[-1].waypoint >= 3, 120, "under way")
        assert obs.seen.references[-1].agents == tuple(range(n))

        hosts.cut("follower-4")
        # a cut link is seen only when the lease runs out (3 s), not at once as a killed process is
        smaller = obs.wait_for(
            lambda s: next((r for r in reversed(s.references) if 4 not in r.agents), None), 60, "a plan without the cut-off follower"
        )
        assert smaller.agents == (0, 1, 2, 3, 5)
        hosts.restore("follower-4")
        obs.wait_for(
            lambda s: s.references[-1].agents == tuple(range(n)) and s.references[-1].plan_id != smaller.plan_id,
            90,
            "follower 4 taken back after its link returned",
        )
        obs.wait_for(lambda s: any(e.kind == "goal_reached" for e in s.events), 150, "the goal")
        collisions = obs.seen.collisions()
        assert not collisions, collisions
        d_s = fleet.sc.model.safety.d_s
        assert fleet.min_pair_distance() >= d_s - 1e-6
        assert {name for name, p in fleet.procs.items() if p.poll() is not None} == set(), fleet.logs_tail()
    finally:
        fleet.close()
