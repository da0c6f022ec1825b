"""The soak's short version (the long one: `python -m tests.faults.soak`)."""

from __future__ import annotations

from pathlib import Path

import pytest

from tests.faults.soak import one_round, report

pytestmark = pytest.mark.timeout(300)


def test_a_short_soak_round_with_obstacle_churn_and_a_killed_follower_has_no_collision(tmp_path: Path) -> None:
    r = one_round(tmp_path, "follower-3", speed=2.0, period_s=2.0, timeout_s=200.0)
    print(report([r]))
    assert r.outcome == "goal reached", report([r])
    assert r.collisions == 0
    assert sum(r.dropped.values()) == 0, f"messages refused in a run without bad input: {r.dropped}"
    assert r.obstacle_changes >= 3 and r.replans >= 1
    assert r.rss_growth_mb and max(r.rss_growth_mb.values()) < 100, r.rss_growth_mb
