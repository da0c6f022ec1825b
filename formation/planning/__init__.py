"""Global planners over leader position and formation shape: A* (astar) and RRT* (rrtstar)."""

from formation.planning.problem import (
    Deadline,
    PlanResult,
    PlanStats,
    Problem,
    Progress,
    Status,
    Waypoint,
)

__all__ = ["Deadline", "PlanResult", "PlanStats", "Problem", "Progress", "Status", "Waypoint"]
