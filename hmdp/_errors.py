"""Exception hierarchy of :mod:`hmdp`.

Every error raised on bad user input is one of these, and each subclasses the
builtin that fits (``ValueError`` for a wrong value, ``TypeError`` for a wrong
kind) so callers may catch either our class or the builtin.
"""

from __future__ import annotations

__all__ = [
    "AbstractionError",
    "ConvergenceError",
    "ConvergenceWarning",
    "ExecutionError",
    "FileFormatError",
    "HMDPError",
    "ModelError",
    "ModelTypeError",
    "SpaceError",
    "TaskGraphError",
    "ValueOverflowWarning",
]


class HMDPError(Exception):
    """Base class of every error raised by :mod:`hmdp`."""


class ModelError(HMDPError, ValueError):
    """An MDP model (probabilities, rewards, discount, masks) has a bad value."""


class ModelTypeError(HMDPError, TypeError):
    """An argument has the wrong kind (type, dimensionality)."""


class FileFormatError(ModelError):
    """A file is not a valid hmdp file: unreadable, truncated, of another kind, or inconsistent.

    The message names the file and what is wrong with it. A subclass of :class:`ModelError`
    (hence ``ValueError``), so code that caught the loaders' earlier errors still does.
    """


class SpaceError(ModelError):
    """A state, variable name or variable value is not part of a :class:`FactoredSpace`."""


class TaskGraphError(HMDPError, ValueError):
    """A MAXQ task graph is malformed; the message names the subtask at fault."""


class AbstractionError(HMDPError, ValueError):
    """A state abstraction is unsafe on the model (see :func:`hmdp.abstraction.check_abstractions`)."""


class ExecutionError(HMDPError, RuntimeError):
    """Call-and-return execution failed (no callable child, step guard exceeded, ...)."""


class ConvergenceError(HMDPError, RuntimeError):
    """An iterative solver stopped at its iteration limit without meeting its tolerance."""


class ConvergenceWarning(UserWarning):
    """Warning issued when an iterative method stops before meeting its tolerance."""


class ValueOverflowWarning(ConvergenceWarning):
    """Warning issued when a solve's values leave the float64 range (inf or nan).

    The solve then reports ``converged=False`` (where its result has the flag); with
    ``strict=True`` it raises :class:`ConvergenceError` instead. Rewards whose scale,
    divided by ``1 - gamma``, exceeds ~1.8e308 overflow this way.
    """
