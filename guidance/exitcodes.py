"""The exit codes of every command-line tool, in one table (README "Exit codes").

Every CLI (fts-guidance, fts-sim, fts-scenario, fts-swarm, fts-goal, fts-fleet, fts-preflight)
returns one of these, and a number means the same thing in every tool, so a script can act on it
without knowing which tool ran. 2 is argparse's own code for bad arguments, so bad input of any
kind (arguments, config files, values) is 2 everywhere. Pure: imports nothing.
"""

from __future__ import annotations

from enum import IntEnum


class ExitCode(IntEnum):
    OK = 0
    """Done: everything asked for was done (and, for a run, safe)."""
    NOT_DONE = 1
    """It ran, but what was asked was not done: fts-swarm timed out before every vehicle
    arrived; fts-preflight: some vehicle failed its take-off / landing."""
    BAD_INPUT = 2
    """Bad arguments, config or file (unknown key, value out of range, malformed YAML, NaN, unknown
    vehicle); the message names the key, the value and the rule."""
    UNREACHABLE = 3
    """A peer cannot be reached or did not answer in time: the autopilot link cannot be opened or
    sends no heartbeat (fts-guidance), a port cannot be bound (fts-sim), a vehicle or service
    did not answer (fts-goal, fts-fleet --once, fts-preflight)."""
    UNSAFE = 4
    """The true (ground-truth) minimum separation fell below d_m (fts-scenario, fts-swarm)."""
    BUS = 5
    """The Zenoh session cannot be opened (fts-guidance, fts-sim)."""
    REFUSED = 6
    """A request was refused: a goal (fts-goal, locally or by its service), a scenario that
    violates the paper's assumptions under --strict (fts-scenario)."""
    SETUP_FAILED = 7
    """The autopilot answered but the setup did not finish: no GPS_GLOBAL_ORIGIN / HOME_POSITION,
    no LOCAL_POSITION_NED (fts-guidance)."""
    CHILD_FAILED = 8
    """A child process failed: fts-sim did not start, or a process exited on its own (fts-swarm)."""
    INTERNAL = 70
    """An unexpected error, a bug (BSD EX_SOFTWARE); the traceback is in the log (fts-guidance)."""
    INTERRUPTED = 130
    """Stopped by SIGINT / SIGTERM before done (fts-swarm, fts-scenario). fts-guidance and fts-sim
    exit 0 on a signal: a signal is how they are meant to stop."""
