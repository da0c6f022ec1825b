"""Faults in a running system (every role its own process): a process killed with SIGKILL or
SIGTERM, then started again. Ground truth for safety is the world's collision events and the
world states an observer recorded. Every wait is bounded."""

from __future__ import annotations

import os
import signal
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

from formation.team import REJOIN_DISTANCE_M
from protocol.convert import to_obstacle
from protocol.messages import AgentState, Obstacle, ObstacleSet, WorldState
from tests.e2e.harness import Observer, RunProcess, Seen
from tests.faults.fleet import Fleet

pytestmark = pytest.mark.timeout(300)


def _executing_at(wp: int):
    return lambda s: s.statuses and s.statuses[-1].state == "executing" and s.statuses[-1].waypoint >= wp


# At speed 2 the team of five finished the mission 18 s after its plan, and a follower process
# restarted under load came up 14 s after the kill, 21 m behind the leader: out of reach (r_s = 20 m).
# It now closes in while the team waits (the next test), but one that came up after the goal would
# not be taken back. At speed 1 it comes up with the mission well under way.
@pytest.mark.fleet_speed(1.0)
def test_follower_killed_leader_replans_for_the_rest_and_takes_it_back(fleet: Fleet) -> None:
    obs = fleet.start_all()
    n = fleet.sc.n
    obs.wait_for(_executing_at(3), 90, "the leader under way")
    first = obs.seen.references[-1]
    assert first.agents == tuple(range(n))

    t_kill = fleet.kill("follower-3")
    obs.wait_for(lambda s: ("follower", "3") in fleet.lost, 5, "the observer to see follower 3's token go")
    detect = fleet.lost[("follower", "3")] - t_kill
    assert detect < 1.0, f"loss seen after {detect:.2f} s"
    obs.wait_for(lambda s: any(e.kind == "agent_lost" and e.agents == (3,) for e in s.events), 5, "the world's agent_lost event")

    smaller = obs.wait_for(
        lambda s: next((r for r in reversed(s.references) if 3 not in r.agents), None), 60, "a reference for the team without follower 3"
    )
    assert smaller.agents == tuple(i for i in range(n) if i != 3)
    assert all(len(w.offsets) == n - 1 for w in smaller.waypoints)
    # the others follow that plan
    obs.wait_for(
        lambda s: all(s.cmd_plan.get(i, ("", 0))[0] == smaller.plan_id for i in smaller.agents), 20, "every team member on the plan"
    )

    fleet.start("follower-3")
    back = obs.wait_for(
        lambda s: next((r for r in reversed(s.references) if r.agents == tuple(range(n)) and r.plan_id != first.plan_id), None),
        90,
        "a reference that takes follower 3 back",
    )
    obs.wait_for(lambda s: s.cmd_plan.get(3, ("", 0))[0] == back.plan_id, 20, "follower 3 on the new plan")

    obs.wait_for(lambda s: any(e.kind == "goal_reached" for e in s.events), 150, "the goal")
    assert not obs.seen.collisions(), obs.seen.collisions()
    d_s = fleet.sc.model.safety.d_s
    assert fleet.min_pair_distance() >= d_s - 1e-6, f"closest pair {fleet.min_pair_distance():.3f} m < d_s {d_s}"


def _world_snapshot(fleet: Fleet, moved: dict[int, tuple[float, float]]) -> None:
    """A state file the world starts from (as a world restarted where its robots stood): the
    scenario's start with these robots elsewhere."""
    sc = fleet.sc
    assert fleet.state_file is not None
    start = sc.library[[f.name for f in sc.library].index(sc.start_formation)]
    x = np.asarray(sc.start, dtype=float)[None] + start.offsets
    for k, p in moved.items():
        x[k] = p
    agents = tuple(AgentState(i, (float(x[i, 0]), float(x[i, 1])), (0.0, 0.0)) for i in range(sc.n))
    (lo, hi) = sc.world.bounds
    obstacles = ObstacleSet(0, tuple(to_obstacle(b) for b in sc.world.obstacles), ((lo[0], lo[1]), (hi[0], hi[1])))
    doc = {"scenario": sc.name, "epoch": 0, "state": WorldState(0.0, 0, agents).to_wire(), "obstacle_set": obstacles.to_wire()}
    fleet.state_file.write_bytes(msgpack.packb(doc, use_bin_type=True))


def test_a_follower_out_of_reach_closes_in_through_the_passage_and_the_team_takes_it_in(fleet: Fleet) -> None:
    """Follower 3's robot stands beyond the wall, 25 m from the team (r_s = 20 m), as after a restart
    far from the team. The leader plans for the others and waits; follower 3 closes in on the team
    along the leader's path, back through the passage; the leader takes it in once a team mate is
    within REJOIN_DISTANCE_M, and the team of six completes the mission without a collision."""
    _world_snapshot(fleet, {3: (29.0, 17.0)})
    obs = fleet.start_all()
    n = fleet.sc.n
    first = obs.wait_for(lambda s: s.references[-1] if s.references else None, 90, "the first reference")
    assert first.agents == tuple(i for i in range(n) if i != 3)
    obs.wait_for(
        lambda s: any(st.state == "holding" and "waiting for follower 3" in st.detail for st in s.statuses), 30, "the team waiting"
    )
    back = obs.wait_for(lambda s: next((r for r in s.references if 3 in r.agents), None), 120, "a reference that takes follower 3 in")
    assert back.agents == tuple(range(n))
    # taken in once near the team (the world state as the plan came; the team held while it was made)
    x = obs.seen.states[-1][1]
    gap = float(np.min(np.linalg.norm(np.delete(x, 3, axis=0) - x[3], axis=1)))
    assert gap <= REJOIN_DISTANCE_M + 0.5, f"follower 3 was taken in {gap:.1f} m from the team"
    _goal_without_collision(fleet)


def _goal_without_collision(fleet: Fleet, timeout: float = 150) -> None:
    obs = fleet.observer
    assert obs is not None
    obs.wait_for(lambda s: any(e.kind == "goal_reached" for e in s.events), timeout, "the goal")
    assert not obs.seen.collisions(), obs.seen.collisions()
    d_s = fleet.sc.model.safety.d_s
    assert fleet.min_pair_distance() >= d_s - 1e-6, f"closest pair {fleet.min_pair_distance():.3f} m < d_s {d_s}"


def _children(pid: int) -> list[int]:
    """The processes whose parent is pid, from /proc (the spawned workers, and their resource tracker)."""
    out = []
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                with open(f"/proc/{d}/stat", encoding="ascii", errors="replace") as f:
                    fields = f.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            if int(fields[1]) == pid and fields[0] != "Z":
                out.append(int(d))
    return out


def _running(pid: int) -> bool:
    """Whether pid exists and is not a zombie."""
    try:
        with open(f"/proc/{pid}/stat", encoding="ascii", errors="replace") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def test_planner_killed_the_leader_keeps_its_plan_retries_and_replans_when_a_planner_is_back(fleet: Fleet) -> None:
    obs = fleet.start_all()
    obs.wait_for(_executing_at(3), 90, "the leader under way")
    plan = obs.seen.references[-1].plan_id
    workers = _children(fleet.procs["planner"].pid)
    assert len(workers) >= 2, f"the planner's worker processes: {workers}"
    fleet.kill("planner")
    obs.wait_for(lambda s: ("planner", "0") in fleet.lost, 5, "the planner's token to go")
    # its worker processes do not outlive it (each checks its parent every second)
    end = time.monotonic() + 10.0
    while (alive := [pid for pid in workers if _running(pid)]) and time.monotonic() < end:
        obs.bus.stop.wait(0.1)
    assert not alive, f"the killed planner's workers {alive} live on"
    wp = obs.seen.statuses[-1].waypoint
    obs.wait_for(_executing_at(wp + 3), 30, "the leader to keep executing without a planner")
    assert obs.seen.statuses[-1].plan_id == plan

    # now the plan needs changing: an obstacle ahead, and no planner to ask
    box = Obstacle("while-no-planner", (12.0, 20.0, 1.0), (1.0, 1.0, 2.0))
    obs.bus.put(obs.bus.keys.obstacle(box.id), box)
    obs.wait_for(
        lambda s: s.statuses[-1].state == "holding" and "no planner" in s.statuses[-1].detail, 30, "the leader holding: no planner"
    )
    fleet.start("planner")
    key = ("planner", "0")
    obs.wait_for(lambda s: key in fleet.joined and fleet.joined[key] > fleet.lost[key], 30, "a planner")
    # up to a few attempts of the planner's time limit: a planner that just started, on a loaded machine
    budget = 3 * (fleet.sc.planner.time_limit_s + 5.0) + 20.0
    new = obs.wait_for(lambda s: next((r for r in s.references if r.obstacle_revision >= 1), None), budget, "a plan around the obstacle")
    assert new.plan_id != plan
    assert fleet.log("leader").count("no planner answered") >= 2, "the leader did not retry while the planner was away"
    _goal_without_collision(fleet)


def test_leader_killed_followers_hold_within_a_second_and_a_new_leader_resumes_from_where_the_team_stands(fleet: Fleet) -> None:
    obs = fleet.start_all()
    n = fleet.sc.n
    obs.wait_for(_executing_at(8), 90, "the leader well under way")
    t_kill = fleet.kill("leader")

    def all_holding(s: Seen) -> float | None:
        last: dict[int, tuple[float, float]] = {}
        for t, i, v in s.cmds:
            if t >= t_kill and i != 0:
                last[i] = (t, v)
        if len(last) == n - 1 and all(v == 0.0 for _t, v in last.values()):
            return max(t for t, _v in last.values())
        return None

    held_at = obs.wait_for(all_holding, 5, "every follower commanding zero")
    assert held_at - t_kill < 1.0, f"followers still moving {held_at - t_kill:.2f} s after the leader died"
    where = obs.seen.states[-1][1][0].copy()

    n_refs = len(obs.seen.references)
    fleet.start("leader")
    new = obs.wait_for(lambda s: s.references[n_refs] if len(s.references) > n_refs else None, 90, "a plan of the new leader")
    start = new.waypoints[0].leader
    assert abs(start[0] - where[0]) < 1.0 and abs(start[1] - where[1]) < 1.0, f"the new plan starts at {start}, the team stood at {where}"
    _goal_without_collision(fleet)


def test_world_killed_agents_stop_commanding_and_resume_when_it_returns(fleet: Fleet) -> None:
    obs = fleet.start_all()
    obs.wait_for(_executing_at(5), 90, "the leader under way")
    t_kill = fleet.kill("world")
    obs.wait_for(lambda s: ("world", "0") in fleet.lost, 5, "the world's token to go")
    obs.wait_for(lambda s: s.cmds and time.monotonic() - s.cmds[-1][0] > 1.0, 10, "the agents to go quiet")
    quiet_from = obs.seen.cmds[-1][0]
    assert quiet_from - t_kill < 1.0, f"commands {quiet_from - t_kill:.2f} s after the world died"
    before = obs.seen.states[-1]

    fleet.start("world")
    obs.wait_for(lambda s: s.cmds and s.cmds[-1][0] > quiet_from + 1.0, 30, "commands again")
    resumed = obs.wait_for(lambda s: next((st for st in reversed(s.states) if st is not before and st[0] > 0), None), 10, "states")
    jump = float(np.max(np.linalg.norm(resumed[1] - before[1], axis=1)))
    assert jump < 1.0, f"the world resumed {jump:.2f} m from where the robots were"
    _goal_without_collision(fleet)


def test_router_killed_everything_reconnects_when_it_is_back(fleet: Fleet) -> None:
    obs = fleet.start_all()
    obs.wait_for(_executing_at(3), 90, "the leader under way")
    fleet.kill("router")
    fleet.wait_exit("router", 5)
    n_cmds = len(obs.seen.cmds)
    fleet.start("router")
    obs.wait_for(lambda s: len(s.cmds) > n_cmds + 100, 60, "commands flowing through the new router")
    _goal_without_collision(fleet)


def test_sigterm_makes_every_role_exit_cleanly_within_two_seconds(fleet: Fleet) -> None:
    """One process after the other, mid-run, the recorder first (its recording must read back, so
    the recorder has been up for a second of states)."""
    obs = fleet.start_all()
    obs.wait_for(_executing_at(2), 90, "the leader under way")
    obs.wait_recording()
    for name in ("recorder", "follower-2", "planner", "world", "leader", "follower-1", "router"):
        t = fleet.kill(name, signal.SIGTERM)
        rc = fleet.wait_exit(name, 10)
        took = time.monotonic() - t
        assert rc == 0, f"{name} exited with {rc}:\n{fleet.log(name)[-2000:]}"
        assert took < 2.0, f"{name} took {took:.2f} s to exit on SIGTERM"
        if name == "recorder":
            import rerun.chunk

            paths = {str(p) for p in rerun.chunk.RrdReader(fleet.rrd).store().schema().entity_paths()}
            assert "/world/robots" in paths and "/metrics/safety/min_pair_distance_m" in paths, sorted(paths)[:20]


def _pid_of(fleet: str, *words: str) -> int:
    """The process of this fleet whose command line has these words (bounded scan of /proc)."""
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            argv = (d / "cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        args = [a.decode(errors="replace") for a in argv]
        if fleet in args and all(w in args for w in words):
            return int(d.name)
    raise AssertionError(f"no process of fleet {fleet} with {words}")


def test_formation_run_with_restart_survives_a_killed_follower(tmp_path: Path) -> None:
    run = RunProcess("narrow_passage", tmp_path, "--speed", "2", "--restart", "-q", timeout=200)
    obs = Observer(run.endpoint, run.fleet)
    try:
        with run.explained("leader", "planner"):
            obs.wait_for(_executing_at(3), 90, "the leader under way")
            first = obs.seen.references[-1].plan_id
            os.kill(_pid_of(run.fleet, "follower", "--id", "2"), signal.SIGKILL)
            # the leader holds for the loss at once; whether a plan for the other five comes out before
            # the restarted follower is back depends on the planner's speed (on a loaded host the restart
            # wins, and the next plan is for all six): either way the run ends with follower 2 in the plan
            held = "the leader holding for follower 2"
            obs.wait_for(lambda s: any(st.state == "holding" and "follower 2 lost" in st.detail for st in s.statuses), 30, held)
            back = "follower 2 back in a new plan"
            obs.wait_for(lambda s: s.references[-1].plan_id != first and s.references[-1].agents == tuple(range(6)), 150, back)
            assert run.wait(200) == 0, run.output()[-3000:]
            out = run.output()
            assert "follower-2 exited with code -9; starting it again (1 of 3)" in out and "restarted: follower-2 (exit -9)" in out
            assert "collisions (world ground truth): 0" in out
    finally:
        run.stop()
        obs.close()
