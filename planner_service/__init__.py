"""Shell around formation.planning: the Zenoh queryable planner (next issue)."""
