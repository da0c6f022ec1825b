"""Shells around formation.control: the leader and the followers (next issue)."""
