"""Fixtures of the fault tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from tests.faults.fleet import Fleet


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo[None]) -> Iterator[None]:
    """Keep each phase's report on the test item, so a fixture can tell that its test failed."""
    rep: Any = yield
    setattr(item, f"rep_{rep.when}", rep)
    return rep


@pytest.fixture
def fleet(request: pytest.FixtureRequest, tmp_path: Path) -> Iterator[Fleet]:
    """The paper's scenario, every role its own process (started by the test), torn down after.
    When the test fails, the end of every process's log is printed (CI shows it with the failure)."""
    mark = request.node.get_closest_marker("fleet_speed")  # @pytest.mark.fleet_speed(X): the world's speed (default 3x real time)
    f = Fleet("narrow_passage", tmp_path, speed=float(mark.args[0]) if mark else 3.0)
    yield f
    rep = getattr(request.node, "rep_call", None)
    if rep is not None and rep.failed:
        print(f"\n===== the fleet's logs (last lines of each process), {tmp_path}\n{f.logs_tail(40)}")
    f.close()
