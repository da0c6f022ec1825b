"""What a live Rerun viewer receives: the rerun CLI as a headless viewer (`rerun --port P --save F`
serves the viewer's gRPC endpoint and writes what arrives to F), read back with rerun's reader."""

from __future__ import annotations

import contextlib
import dataclasses
import os
import signal
import subprocess
from collections.abc import Iterator
from pathlib import Path

import pytest
import rerun

from launcher.run_cmd import free_port
from planner_service.recording import PlanRecording
from planner_service.service import solve
from protocol.keys import RECORDING_APP
from protocol.recording import viewer_listening
from tests.conftest import load
from tests.integration.test_planner_service import request_for
from tests.unit.test_recorder import _NoBus, _states
from world_sim.recorder import Recorder
from world_sim.recording import rerun_cli

pytestmark = [pytest.mark.timeout(120), pytest.mark.filterwarnings("ignore:RRD file has no footer")]  # (the viewer's saved stream)


@contextlib.contextmanager
def headless_viewer(tmp_path: Path) -> Iterator[tuple[int, Path, subprocess.Popen[bytes]]]:
    port, out = free_port(), tmp_path / "viewer.rrd"
    env = dict(os.environ, RERUN_TELEMETRY_ENABLED="false")
    cmd = [rerun_cli(), "--port", str(port), "--save", str(out)]
    log = tmp_path / "viewer.log"  # (a pipe nobody reads could fill and stall it)
    with log.open("wb") as err:
        proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=err)
    try:
        if not viewer_listening(port, 20.0):
            pytest.fail(f"the headless viewer did not listen on {port}: {log.read_text()[-2000:]}")
        yield port, out, proc
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)  # it finishes writing what it received
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=10)


def _entities(rrd: Path) -> set[str]:
    return {str(ch.entity_path) for ch in rerun.chunk.RrdReader(rrd).stream().to_chunks()}


def test_the_recorder_and_the_planner_stream_to_one_live_recording_in_the_viewer(tmp_path):
    # ARCHITECTURE: any process may add entities to the run's recording id; with a viewer, the
    # planner's searches join the recorder's picture live (before, they reached the files only)
    sc = load("single_file")
    req = dataclasses.replace(request_for("single_file", "r-1"), t=1.5)
    result = solve(req)
    assert not isinstance(result, Exception) and hasattr(result, "tree"), result
    with headless_viewer(tmp_path) as (port, saved, _proc):
        rec = Recorder(_NoBus(), sc, tmp_path / "run.rrd", "run-v", viewer=True, viewer_port=port)  # type: ignore[arg-type]
        plans = PlanRecording(None, "run-v", viewer_port=port)
        assert rec.viewer and plans.viewer
        _states(rec, sc, 10)
        plans.log(req, result)  # type: ignore[arg-type]
        plans.close()
        rec.close()
    got = _entities(saved)
    assert "/world/robots" in got and "/log/planner" in got, sorted(got)
    assert any(e.startswith("/planner/search_tree/") for e in got), sorted(got)
    ids = {(r.application_id, r.recording_id) for r in rerun.chunk.RrdReader(saved).recordings()}
    assert ids == {(RECORDING_APP, "run-v")}, ids  # one recording, not two side by side
    assert "/world/robots" in _entities(tmp_path / "run.rrd")  # and the recorder's file as well


def test_a_planner_told_to_stream_to_a_viewer_that_is_not_there_says_so_and_keeps_its_file(tmp_path, caplog):
    import logging

    req = dataclasses.replace(request_for("single_file", "r-1"), t=1.5)
    with caplog.at_level(logging.WARNING, logger="formation.planner"):
        plans = PlanRecording(tmp_path / "planner.rrd", "run-v", viewer_port=free_port())
    assert not plans.viewer and "no Rerun viewer on 127.0.0.1:" in caplog.text and "planner.rrd only" in caplog.text
    plans.log(req, solve(req))  # type: ignore[arg-type]
    plans.close()
    assert "/log/planner" in _entities(tmp_path / "planner.rrd")
    nowhere = PlanRecording(None, "run-v", viewer_port=free_port())  # --viewer alone, and no viewer
    nowhere.log(req, solve(req))  # type: ignore[arg-type]
    assert nowhere.plans == 0  # not kept in memory for ever
    nowhere.close()


def test_a_viewer_killed_while_the_planner_streams_to_it_costs_the_planners_file_nothing(tmp_path):
    req = dataclasses.replace(request_for("single_file", "r-1"), t=1.5)
    result = solve(req)
    rrd = tmp_path / "planner.rrd"
    with headless_viewer(tmp_path) as (port, _saved, proc):
        plans = PlanRecording(rrd, "run-v", viewer_port=port)
        assert plans.viewer
        plans.log(req, result)  # type: ignore[arg-type]
        proc.kill()
        proc.wait(timeout=10)
        plans.log(dataclasses.replace(req, request_id="r-2", t=2.5), result)  # type: ignore[arg-type]
        plans.close()  # (a viewer gone fails a flush after a while, which close_recording says)
    texts = [
        t
        for ch in rerun.chunk.RrdReader(rrd).store().stream().to_chunks()
        if str(ch.entity_path) == "/log/planner"
        for t in ch.to_record_batch().column("TextLog:text").to_pylist()
        if t is not None
    ]
    assert len(texts) == 2, texts  # both searches in the file


def test_the_rerun_cli_run_is_the_binary_itself_so_a_kill_or_a_timeout_ends_it():
    # the venv's `rerun` is a Python script that runs the binary as a child: killing it (the merge's
    # timeout, a test's teardown) left the binary running
    exe = Path(rerun_cli())
    with exe.open("rb") as f:  # (two bytes of a 290 MB binary)
        assert f.read(2) != b"#!", f"{exe} is a script, not the binary"


def test_a_frozen_viewer_does_not_keep_a_recording_process_from_ending(tmp_path):
    # a viewer stopped (SIGSTOP), not gone: the flush times out, and ending the stream used to wait
    # for the viewer without limit (the planner was then killed by its exit watchdog)
    import numpy as np

    from protocol.recording import close_recording, open_recording

    with headless_viewer(tmp_path) as (port, _saved, proc):
        rec, viewer = open_recording(tmp_path / "r.rrd", "run-v", viewer_port=port)
        assert viewer
        proc.send_signal(signal.SIGSTOP)
        try:
            pts = np.random.default_rng(0).random((20_000, 3))
            for k in range(100):  # more than the connection's buffers take
                rec.log(f"cloud/{k}", rerun.Points3D(pts))
            missed = close_recording(rec, timeout_s=1.0)  # returns (the test's timeout guards a hang)
        finally:
            proc.send_signal(signal.SIGCONT)
    assert missed is not None and "timed out" in missed.lower(), missed
