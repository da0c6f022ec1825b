"""Pure planning core for safe formation reconfiguration (Unnikrishnan, "Safely Reconfiguring
Formations in Cluttered Environments"). numpy / scipy / python-fcl only: no transport, no I/O,
no clocks, no global random state."""
