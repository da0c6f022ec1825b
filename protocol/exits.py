"""The exit codes of every `formation` command and agent process: a process's answer to whoever
started it (a shell, `formation run`, a container's restart policy), so one table for all of them.

- EXIT_OK (0): the work is done (goal reached, plan found, role stopped when asked).
- EXIT_FAIL (1): the work failed (no path, leader gave up, a child died, timeout); trying again may help.
- EXIT_BAD_INPUT (2): the input or the set-up is wrong (scenario, flags, a duplicate role, another
  fleet's world); trying again the same way will not help.
- EXIT_SIGNAL_BASE + n: ended by signal n (130 after Ctrl-C, 143 after SIGTERM), as shells report it.
"""

EXIT_OK = 0
EXIT_FAIL = 1
EXIT_BAD_INPUT = 2
EXIT_SIGNAL_BASE = 128
