"""How a process joins the run's Rerun recording (ARCHITECTURE.md: any process may add entities to
the run's recording id): the application and recording id, a file, and a live viewer when one
listens. The recorder, the planner and `formation plan` open their streams here; `formation run
--viewer` probes for a viewer with the same code."""

from __future__ import annotations

import logging
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from protocol.keys import RECORDING_APP

VIEWER_PORT = 9876  # where a Rerun viewer (`rerun`, rr.spawn) listens for gRPC by default


def viewer_url(port: int = VIEWER_PORT) -> str:
    return f"rerun+http://127.0.0.1:{port}/proxy"


_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + bytes([0, 0, 0, 4, 0, 0, 0, 0, 0])  # + an empty SETTINGS frame
_H2_SETTINGS = 4  # the frame type an HTTP/2 server's first frame has


def speaks_grpc(port: int, timeout_s: float = 1.0) -> bool | None:
    """What listens on 127.0.0.1:port: None nothing; True an HTTP/2 server (a Rerun viewer's gRPC
    answers the client preface with its SETTINGS frame); False something else (it accepts and
    says nothing, closes, or answers otherwise)."""
    try:
        conn = socket.create_connection(("127.0.0.1", port), timeout=timeout_s)
    except OSError:
        return None
    try:
        conn.sendall(_H2_PREFACE)
        head = b""
        while len(head) < 9:
            got = conn.recv(9 - len(head))
            if not got:
                break
            head += got
        return len(head) == 9 and head[3] == _H2_SETTINGS
    except OSError:
        return False
    finally:
        conn.close()


def viewer_listening(port: int = VIEWER_PORT, wait_s: float = 0.0, clock: Callable[[], float] = time.monotonic) -> bool:
    """Does a Rerun viewer listen on 127.0.0.1:port (an HTTP/2 server: something else there is no
    viewer)? Tried every 0.2 s for up to wait_s seconds."""
    end = clock() + wait_s
    while True:
        if speaks_grpc(port):
            return True
        if clock() >= end:
            return False
        time.sleep(0.2)


VIEWER_WAIT_S = 3.0  # how long a process looks for the viewer it was told to stream to


def open_recording(
    path: Path | None,
    recording_id: str | None = None,
    blueprint: rrb.Blueprint | None = None,
    flush_s: float | None = None,
    viewer_port: int | None = None,
    log: logging.Logger | None = None,
) -> tuple[rr.RecordingStream, bool]:
    """A recording stream saving to `path` (parent folders created; None: no file) and, with
    viewer_port, streaming to the viewer there if one listens within VIEWER_WAIT_S; and whether it
    streams to one. Only to a viewer that is there: a gRPC sink without one blocks set_sinks for
    5 s (what is logged meanwhile is lost) and fails every flush after 6 s.

    flush_s: seconds between the batcher's flushes of a file-only stream (Rerun's default 0.2 s
    without, and always with a viewer, for a picture that lags a fifth of a second): each flush
    writes a chunk per entity, and a chunk's own overhead is most of a small chunk (a run's file
    was 3.6 MB at 0.2 s, 0.76 MB at 2 s). log: where to warn of a viewer asked for and not found."""
    viewer = viewer_port is not None and viewer_listening(viewer_port, VIEWER_WAIT_S)
    if viewer_port is not None and not viewer and log is not None:
        log.warning("no Rerun viewer on 127.0.0.1:%d: %s", viewer_port, f"recording to {path} only" if path else "not recording")
    config = None if flush_s is None or viewer else rr.ChunkBatcherConfig(flush_tick=flush_s)
    rec = rr.RecordingStream(RECORDING_APP, recording_id=recording_id, batcher_config=config)
    sinks: list[rr.FileSink | rr.GrpcSink] = []
    if path is not None:
        path.parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(path)))
    if viewer:
        assert viewer_port is not None
        sinks.append(rr.GrpcSink(viewer_url(viewer_port)))
    if sinks:
        rec.set_sinks(*sinks, default_blueprint=blueprint)
    return rec, viewer


def close_recording(rec: rr.RecordingStream, timeout_s: float = 5.0) -> str | None:
    """Flush and end a stream opened by open_recording, within about 2 × timeout_s; None, or why a
    live viewer missed the end. A viewer gone fails the flush at once (the file's sink is flushed
    all the same); a viewer frozen (stopped, not gone) lets the flush time out, and ending the
    stream would then wait for it without limit: that is left to a daemon thread, so the process
    still ends (the file then lacks its footer, which Rerun's reader tolerates)."""
    try:
        rec.flush(timeout_sec=timeout_s)
        rec.disconnect()
        return None
    except RuntimeError as e:
        missed = str(e)
    ending = threading.Thread(target=rec.disconnect, name="recording-end", daemon=True)
    ending.start()
    ending.join(timeout_s)
    return missed if not ending.is_alive() else f"{missed}; the viewer does not take the rest either (stuck?)"
