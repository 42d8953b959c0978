"""Exception hierarchy of :mod:`chirl`.

Each class subclasses the builtin that fits, so callers may catch either ours or
the builtin (``ValueError`` for a bad value, ``TypeError`` for a wrong kind).
"""

from __future__ import annotations

__all__ = [
    "CHIRLError",
    "CHIRLTypeError",
    "CheckpointError",
    "ConfigError",
    "ContextError",
    "DemonstrationError",
    "RoadsDataError",
    "RoadsError",
]


class CHIRLError(Exception):
    """Base class of every error raised by :mod:`chirl`."""


class CHIRLTypeError(CHIRLError, TypeError):
    """An argument has the wrong kind (type); the message names the argument and what it got."""


class ConfigError(CHIRLError, ValueError):
    """An argument has a bad value (an epoch count, a learning rate, a scale); the message quotes it."""


class ContextError(CHIRLError, ValueError):
    """A context hierarchy is malformed, or a context label is not one of its root-to-leaf paths."""


class DemonstrationError(CHIRLError, ValueError):
    """Demonstrations are malformed; the message names the trajectory and step (or the file) at fault."""


class CheckpointError(CHIRLError, ValueError):
    """A learner checkpoint is missing, unreadable or inconsistent; the message names the path."""


class RoadsError(CHIRLError, ValueError):
    """The driving pipeline (:mod:`chirl.roads`) got a bad setting or could not run its simulator."""


class RoadsDataError(RoadsError):
    """A driving data set (images, paths, scene table, metadata) is malformed; the message names the file."""
