"""Fixtures of the fault tests."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.faults.fleet import Fleet


@pytest.fixture
def fleet(tmp_path: Path) -> Iterator[Fleet]:
    """The paper's scenario, every role its own process (started by the test), torn down after."""
    f = Fleet("narrow_passage", tmp_path, speed=2.0)
    yield f
    f.close()
