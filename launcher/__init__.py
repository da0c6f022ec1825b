"""The `formation` command line: the composition root that dispatches to every shell."""
