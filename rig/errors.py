"""One exception tree for the whole project, split by phase (as python-can does).

Inside the control loop nothing raises: functions there return a status. These
exceptions are for set-up, tear-down and the command line.
"""

from __future__ import annotations


class RigError(Exception):
    """Root of every expected error; the CLI prints it as ``error: ...``."""


class ConfigError(RigError):
    """A configuration file is missing, malformed, or holds a bad key or value."""


class InitializationError(RigError):
    """A driver, a logger or the loop could not be set up."""


class OperationError(RigError):
    """A running component failed in a way its caller must handle."""


class LogFormatError(RigError):
    """A recording is missing, unreadable or lacks a channel that was asked for."""
