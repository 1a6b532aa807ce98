"""Exception hierarchy of the engine: one root, a few children.

Command-line and app layers catch :class:`PortOptError` and print its message;
anything else is an internal failure (exit code 1).
"""

from __future__ import annotations


class PortOptError(Exception):
    """Root of every error that portopt raises on purpose."""


class SceneError(PortOptError, ValueError):
    """A scene document (or an override of it) is invalid. The message names the field."""


class InputError(PortOptError, ValueError):
    """A command-line flag or another user input is invalid. The message names it."""


class SolverError(PortOptError, RuntimeError):
    """A QP level could not be solved and no fallback applies."""


class InfeasiblePort(PortOptError):
    """The surgical task cannot be executed from this port (reason in the message)."""
