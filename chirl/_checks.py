"""Argument checks that several chirl modules share: seeds, random generators, counts, tolerances.

numpy only (no torch), and importing nothing else of chirl but its errors, so that any
module, the learners, the tasks, planning and ``chirl.roads``, can use them at import time.
"""

from __future__ import annotations

import numbers
from typing import Any

import numpy as np

from chirl._errors import CHIRLTypeError, ConfigError

__all__ = ["SEED_MAX", "check_count", "check_seed", "check_tol", "rng_of"]

#: the largest seed: numpy's ``SeedSequence`` takes any int >= 0, ``torch.manual_seed`` ints below 2**64
SEED_MAX = 2**64 - 1


def check_seed(seed: Any, name: str = "seed") -> int:
    """Return ``seed`` as an int in ``[0, SEED_MAX]``, the seeds numpy and torch both take.

    A seed reaches ``numpy.random.default_rng`` (the learner's context sampling, the tasks' expert
    trajectories and evaluation episodes) and ``torch.manual_seed`` (the reward network's
    initialisation): numpy refuses negative seeds, torch seeds of 2**64 and above.

    Parameters
    ----------
    seed : int
        A Python or numpy integer (not a bool).
    name : str
        The argument's name in the messages.

    Raises
    ------
    CHIRLTypeError
        When ``seed`` is not an integer (a float, a string, a bool).
    ConfigError
        When it is outside ``[0, 2**64 - 1]``.
    """
    if isinstance(seed, (bool, np.bool_)) or not isinstance(seed, numbers.Integral):
        raise CHIRLTypeError(f"{name} must be an int in [0, 2**64 - 1]; got {seed!r} ({type(seed).__name__})")
    if not 0 <= int(seed) <= SEED_MAX:
        raise ConfigError(
            f"{name} must be an int in [0, 2**64 - 1] (the seeds numpy and torch both take); got {int(seed)}"
        )
    return int(seed)


def rng_of(rng: int | np.random.Generator | None, name: str = "rng") -> np.random.Generator:
    """Return a numpy Generator from a seed (:func:`check_seed`), a Generator or None."""
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is not None and (isinstance(rng, bool) or not isinstance(rng, (int, np.integer))):
        raise CHIRLTypeError(
            f"{name} must be an int seed, a numpy Generator or None; got {type(rng).__name__}"
        )
    return np.random.default_rng(None if rng is None else check_seed(rng, name))


def check_count(n: object, what: str, lo: int = 1) -> int:
    """``n`` as an int >= ``lo``, or a :class:`ConfigError` naming ``what``."""
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or int(n) < lo:
        raise ConfigError(f"{what} must be an int >= {lo}; got {n!r}")
    return int(n)


def check_tol(tol: object) -> float:
    """Return ``tol`` as a finite float > 0, or a CHIRLError."""
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.integer, np.floating)):
        raise CHIRLTypeError(f"tol must be a number > 0; got {tol!r}")
    if not (np.isfinite(tol) and tol > 0):
        raise ConfigError(f"tol must be finite and > 0; got {tol!r}")
    return float(tol)
