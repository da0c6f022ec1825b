"""The planner's own entities in the run's recording: each plan's search tree, at the simulated
time the request was made (`PlanRequest.t`), and a line per request.

ARCHITECTURE.md: any process may add entities to the run's recording id. The planner saves them to
a file of its own (`formation planner --rrd-dir DIR --run-id ID` writes DIR/planner-<pid>.rrd);
`formation run` merges it into the run's recording at the end (or open both: `rerun run.rrd DIR/planner-*.rrd`).
With `--viewer` it also streams them to a live Rerun viewer, where they join the recorder's."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import rerun as rr

from formation.planning import PlanResult
from formation.planning.summary import tree_by_formation
from formation.shapes import shape_color
from protocol.messages import PlanRequest
from protocol.recording import close_recording, open_recording

log = logging.getLogger("formation.planner")
FLUSH_S = 2.0  # the batcher's flush period: plans are rare, few large chunks


class PlanRecording:
    """Thread-safe: the planner's workers log their plans here as they end."""

    def __init__(self, path: Path | None, recording_id: str, viewer_port: int | None = None) -> None:
        """To the file `path` (None: none) and, with viewer_port, to the live viewer there if one
        listens (a warning if none does)."""
        self.path = path
        self.rec, self.viewer = open_recording(path, recording_id, flush_s=FLUSH_S, viewer_port=viewer_port, log=log)
        self.plans = 0
        self._lock = threading.Lock()

    def log(self, req: PlanRequest, result: PlanResult) -> None:
        """The search tree of one answered request (replacing the one before), where and when it was
        asked; a request without `t` goes on the `plan_request` timeline only."""
        if self.path is None and not self.viewer:
            return  # nowhere to go (a stream without sinks would keep every search in memory)
        with self._lock:
            self.plans += 1
            self.rec.reset_time()
            self.rec.set_time("plan_request", sequence=self.plans)
            if req.t is not None:
                self.rec.set_time("sim_time", duration=req.t)
            self.rec.log("planner/search_tree", rr.Clear(recursive=True))  # the shapes of the tree before
            for name, strips in tree_by_formation(result.tree, z=0.01).items():
                self.rec.log(f"planner/search_tree/{name}", rr.LineStrips3D(strips, colors=[(*shape_color(name), 110)], radii=0.012))
            s = result.stats
            self.rec.log(
                "log/planner",
                rr.TextLog(
                    f"{req.request_id}: {result.status} ({result.algorithm}, {s.nodes_expanded} nodes, {s.edges_evaluated} edges,"
                    f" {s.time_s:.2f} s) from ({req.start[0]:.2f}, {req.start[1]:.2f})",
                    level="INFO" if result.status == "ok" else "WARN",
                ),
            )

    def close(self) -> None:
        with self._lock:
            missed = close_recording(self.rec)
        if missed is not None:
            log.warning("the live viewer missed the planner's last searches (%s)", missed)
        viewer = ["the live viewer"] if self.viewer and missed is None else []
        where = " and ".join(([str(self.path)] if self.path else []) + viewer)
        log.info("planner's searches recorded to %s: %d plans", where or "nowhere", self.plans)
