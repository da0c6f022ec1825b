"""Shells around formation.geometry: the world simulator and the Rerun recorder."""
