"""Exception hierarchy of :mod:`chirl`.

Each class subclasses the builtin that fits, so callers may catch either ours or
the builtin (``ValueError`` for a bad value).
"""

from __future__ import annotations

__all__ = ["CHIRLError", "ContextError", "DemonstrationError"]


class CHIRLError(Exception):
    """Base class of every error raised by :mod:`chirl`."""


class ContextError(CHIRLError, ValueError):
    """A context hierarchy is malformed, or a context label is not one of its root-to-leaf paths."""


class DemonstrationError(CHIRLError, ValueError):
    """Demonstrations are malformed; the message names the trajectory and step at fault."""
