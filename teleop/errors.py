"""Errors the user can act on. The CLI turns each into one line and an exit code."""

from __future__ import annotations


class TeleopError(Exception):
    """Base of the errors that end a command with a clear message instead of a traceback."""

    exit_code = 1


class ConfigError(TeleopError):
    """A bad scenario, command line or robot file (exit 2)."""

    exit_code = 2


class PeerLost(TeleopError):
    """A peer process died or stopped answering (exit 3)."""

    exit_code = 3
