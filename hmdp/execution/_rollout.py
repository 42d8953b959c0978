"""Flat rollouts: successor sampling from CSR rows, and episodes of flat policies.

The one home of these two mechanisms; domains, the executor, the gymnasium environment and
chirl call them.

Successor sampling (inverse CDF). Row ``r = s*A + a`` of ``T = mdp.transitions`` holds the
probabilities ``p_1 .. p_m`` (in CSR order) of its successors ``j_1 .. j_m``. With the running
sums ``c_k = p_1 + ... + p_k`` (accumulated per row from 0, as ``np.cumsum`` of the row alone, so
a row's draw does not depend on the other rows sampled with it) and a uniform ``u`` in [0, 1),
the draw is ``j_k`` for the first ``k`` with ``c_k > u * c_m``: successor ``j_k`` comes with
probability ``p_k / c_m``. Scaling by the row total ``c_m`` makes rows that sum to slightly below
or above 1 (round-off) exact distributions. Where ``u * c_m`` rounds up to ``c_m`` the draw is
the first ``k`` with ``c_k = c_m``, so a drawn entry always has ``p_k > 0`` and lies in the row.
For a single row this is gymnasium's ``categorical_sample`` with ``u`` scaled by the total. The
loop is a numba kernel (``_draw``), so one row costs a few microseconds, as the executor and the
gymnasium environment need (one draw a step).

Rollouts. Episode ``i`` starts in ``starts[i]`` and follows policy ``which[i]``; at every step
each live episode takes its action (deterministic: ``policies[k, s]``; stochastic: drawn by the
same inverse-CDF rule from ``policies[k, s, :]``) and moves to a sampled successor. It ends on
entering a state where its policy's episodes end (``terminal[k]``, and always a terminal state
of the model, which has no transitions) or after ``max_steps`` steps. The generator is drawn in
this order, one step at a time: the live episodes' action uniforms (stochastic policies only),
then their successor uniforms, one each, in episode order.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.sparse as sp
from numba import njit

from hmdp._errors import ModelError, ModelTypeError
from hmdp._mdp import TabularMDP

__all__ = ["Rollouts", "rollouts", "sample_successors"]

_PROB_TOL = 1e-8  # |sum_a pi(a|s) - 1| allowed in a stochastic policy
_BAD_ROW, _BAD_U, _EMPTY, _BAD_P = 1, 2, 3, 4  # what _draw found wrong


@dataclass(frozen=True, eq=False)
class Rollouts:
    """Episodes of flat policies (:func:`rollouts`), one array per episode.

    Episode ``i`` visits ``states[i][0], states[i][1], ...`` taking ``actions[i][t]`` in
    ``states[i][t]``; its last state has no action.
    """

    states: tuple[np.ndarray, ...]  # [n] of [T_i + 1] int64: visited states, the start first
    actions: tuple[np.ndarray, ...]  # [n] of [T_i] int64: action index taken at each step
    ended: np.ndarray  # [n] bool: the episode entered a state where it ends (not cut by max_steps)

    def __post_init__(self) -> None:
        n = len(self.states)
        if len(self.actions) != n or self.ended.shape != (n,):
            raise ModelError(
                f"Rollouts needs as many actions arrays and ended flags as states arrays ({n}); "
                f"got {len(self.actions)} and ended of shape {self.ended.shape}"
            )
        for i, (s, a) in enumerate(zip(self.states, self.actions, strict=True)):
            if s.shape != (a.shape[0] + 1,):
                raise ModelError(
                    f"Rollouts episode {i}: states must have one entry more than actions; "
                    f"got {s.shape[0]} states and {a.shape[0]} actions"
                )

    @property
    def n_episodes(self) -> int:
        """Number of episodes."""
        return len(self.states)


def _int_array(x: Any, name: str, ndim: int) -> np.ndarray:
    a = np.asarray(x)
    if a.dtype.kind not in "iu":
        raise ModelTypeError(f"{name} must be an integer array; got dtype {a.dtype}")
    if a.ndim != ndim:
        raise ModelTypeError(f"{name} must be {ndim}-dimensional; got shape {a.shape}")
    return a.astype(np.int64, copy=False)


def sample_successors(transitions: sp.csr_matrix, rows: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Draw one successor from each of the given CSR rows by inverse CDF (module docstring).

    Parameters
    ----------
    transitions : scipy.sparse CSR matrix, shape (S*A, S)
        Transition probabilities, row ``s*A + a`` (``mdp.transitions``).
    rows : int array, shape (n,)
        The rows to sample, ``s * A + a``; repeats allowed.
    u : float array, shape (n,)
        One uniform in [0, 1) per row (``rng.random(n)``).

    Returns
    -------
    numpy.ndarray
        Next-state indices, shape (n,) int64; entry ``i`` depends on ``rows[i]`` and ``u[i]`` only.

    Raises
    ------
    ModelTypeError
        ``transitions`` is not CSR, or ``rows`` / ``u`` have the wrong kind or dimensionality.
    ModelError
        A row index out of range, ``u`` outside [0, 1) or of another length than ``rows``, or a
        sampled row that is empty or holds a negative or non-finite probability.
    """
    if not sp.issparse(transitions) or transitions.format != "csr":
        raise ModelTypeError(
            "transitions must be a scipy.sparse CSR matrix (mdp.transitions); "
            f"got {type(transitions).__name__}"
        )
    r = _int_array(rows, "rows", 1)
    uu = np.asarray(u)
    if uu.dtype.kind != "f":
        raise ModelTypeError(f"u must be a float array of uniforms; got dtype {uu.dtype}")
    if uu.shape != r.shape:
        raise ModelError(f"u must have the shape of rows {r.shape}; got {uu.shape}")
    out = np.empty(r.shape[0], dtype=np.int64)
    T = transitions
    bad, code = _draw(T.indptr, T.indices, T.data, r, uu.astype(np.float64, copy=False), out)
    if bad >= 0:
        row = int(r[bad])
        if code == _BAD_ROW:
            raise ModelError(f"rows must be in [0, {T.shape[0]}); got row {row} (rows[{bad}])")
        if code == _BAD_U:
            raise ModelError(f"u must hold uniforms in [0, 1); got u[{bad}] = {float(uu[bad])!r}")
        if code == _EMPTY:
            raise ModelError(
                f"row {row} of transitions (rows[{bad}]) is empty: a terminal state or an unavailable action"
            )
        raise ModelError(
            f"row {row} of transitions (rows[{bad}]) holds a negative or non-finite probability, "
            "or no positive one"
        )
    return out


@njit(cache=True)
def _draw(indptr, indices, data, rows, u, out):  # pragma: no cover - jitted
    """Inverse-CDF draws into ``out``; returns ``(i, code)`` of the first bad input, ``(-1, 0)`` if none.

    The running sum of a row is accumulated from 0 in CSR order, as ``np.cumsum`` of the row
    alone; the draw is the first entry whose running sum exceeds ``u * total``, or (when the
    product rounds up to the total) the first entry whose running sum reaches the total, so a
    drawn entry always has a positive probability.
    """
    n_rows = indptr.shape[0] - 1
    for i in range(rows.shape[0]):
        r = rows[i]
        if r < 0 or r >= n_rows:
            return i, _BAD_ROW
        ui = u[i]
        if not (ui >= 0.0 and ui < 1.0):
            return i, _BAD_U
        lo = indptr[r]
        hi = indptr[r + 1]
        if hi <= lo:
            return i, _EMPTY
        total = 0.0
        for k in range(lo, hi):
            p = data[k]
            if not (p >= 0.0 and p < np.inf):  # NaN fails too
                return i, _BAD_P
            total += p
        if not (total > 0.0 and total < np.inf):
            return i, _BAD_P
        target = ui * total
        c = 0.0
        k = lo
        while k < hi - 1:
            c += data[k]
            if c > target or c >= total:
                break
            k += 1
        out[i] = indices[k]
    return -1, 0


def _as_rng(rng: Any) -> np.random.Generator:
    if isinstance(rng, np.random.Generator):
        return rng
    if rng is None or (isinstance(rng, (int, np.integer)) and not isinstance(rng, bool)):
        return np.random.default_rng(rng)
    raise ModelTypeError(f"rng must be an int, a numpy Generator or None; got {type(rng).__name__}")


def _check_policies(policies: Any, S: int, A: int) -> tuple[np.ndarray, bool]:
    """``(policies as (K, S) int64 or (K, S, A) float64, stochastic)``; shapes checked."""
    p = np.asarray(policies)
    if p.dtype.kind in "iu":
        if p.ndim == 1:
            p = p[None, :]
        if p.ndim != 2 or p.shape[1] != S:
            raise ModelError(
                f"policies of actions must have shape (S,) or (K, S) with S = {S}; got {np.shape(policies)}"
            )
        return p.astype(np.int64, copy=False), False
    if p.dtype.kind == "f":
        if p.ndim == 2:
            p = p[None, :, :]
        if p.ndim != 3 or p.shape[1:] != (S, A):
            raise ModelError(
                f"policies of probabilities must have shape (S, A) or (K, S, A) with (S, A) = ({S}, {A}); "
                f"got {np.shape(policies)}"
            )
        return p.astype(np.float64, copy=False), True
    raise ModelTypeError(
        f"policies must be an int array of actions or a float array of probabilities; got dtype {p.dtype}"
    )


def _check_stochastic(p: np.ndarray, end: np.ndarray, available: np.ndarray) -> None:
    """Rows of a stochastic policy are distributions over available actions where episodes go on."""
    live = ~end  # [K, S]
    bad_value = live[:, :, None] & ~(np.isfinite(p) & (p >= 0.0))
    if bad_value.any():
        k, s, a = (int(x[0]) for x in np.nonzero(bad_value))
        raise ModelError(
            f"policies: policy {k} has probability {float(p[k, s, a])!r} for action {a} in state {s}"
        )
    off = live & ~np.isclose(p.sum(axis=2), 1.0, rtol=0.0, atol=_PROB_TOL)
    if off.any():
        k, s = (int(x[0]) for x in np.nonzero(off))
        raise ModelError(
            f"policies: the probabilities of policy {k} in state {s} sum to {float(p[k, s].sum())!r}, not 1"
        )
    masked = live[:, :, None] & ~available[None, :, :] & (p > 0.0)
    if masked.any():
        k, s, a = (int(x[0]) for x in np.nonzero(masked))
        raise ModelError(
            f"policies: policy {k} gives probability {float(p[k, s, a])!r} to action {a} in state {s}, "
            "where it is not available"
        )


def _draw_actions(probs: np.ndarray, u: np.ndarray) -> np.ndarray:
    """Inverse-CDF action draws from rows of probabilities (n, A), one uniform each."""
    cum = np.cumsum(probs, axis=1)
    total = cum[:, -1]
    target = np.minimum(u * total, np.nextafter(total, 0.0))
    k = np.count_nonzero(cum <= target[:, None], axis=1)
    return np.minimum(k, probs.shape[1] - 1).astype(np.int64)


def rollouts(
    mdp: TabularMDP,
    policies: np.ndarray,
    starts: np.ndarray,
    which: np.ndarray | None = None,
    rng: int | np.random.Generator | None = None,
    *,
    max_steps: int = 200,
    terminal: np.ndarray | None = None,
) -> Rollouts:
    """Run episodes of flat policies on the model, vectorized over episodes (module docstring).

    Parameters
    ----------
    mdp : TabularMDP
        The model; successors are drawn from ``mdp.transitions`` (:func:`sample_successors`).
    policies : int array, shape (K, S) or (S,); or float array, shape (K, S, A) or (S, A)
        Deterministic policies (action index in [0, A) per state) or stochastic ones (action
        probabilities per state, rows summing to 1 and zero on unavailable actions wherever
        the policy's episodes go on); a single policy means ``K = 1``.
    starts : int array, shape (n,)
        Start state of each episode; an episode starting where it ends has no step.
    which : int array, shape (n,), optional
        Policy index (in [0, K)) of each episode; all 0 by default.
    rng : int, numpy.random.Generator or None
        Seeds the action draws (stochastic policies) and the successors; same seed, same episodes.
    max_steps : int
        Cap on the steps of an episode (>= 0).
    terminal : bool array, shape (S,) or (K, S), optional
        Where each policy's episodes end (default ``mdp.terminal``); the model's terminal
        states always end an episode (nothing continues out of them).

    Returns
    -------
    Rollouts
        Per episode the states (T_i + 1,) and actions (T_i,), and whether it ended (``ended``).

    Raises
    ------
    ModelTypeError
        An argument of the wrong kind (not a TabularMDP, policies neither int nor float, ...).
    ModelError
        A bad shape or value, naming the argument: a policy of the wrong shape, an action out
        of range or probabilities that are negative, do not sum to 1 or are given to unavailable
        actions (checked wherever the policy's episodes go on), a start or policy index out of
        range; or a deterministic policy that takes an unavailable action in a state an episode
        visits.
    """
    if not isinstance(mdp, TabularMDP):
        raise ModelTypeError(f"mdp must be a hmdp.TabularMDP; got {type(mdp).__name__}")
    S, A = mdp.n_states, mdp.n_actions
    pol, stochastic = _check_policies(policies, S, A)
    K = pol.shape[0]
    start = _int_array(starts, "starts", 1)
    n = start.shape[0]
    if n and (start.min() < 0 or start.max() >= S):
        raise ModelError(
            f"starts must be state indices in [0, {S}); got {int(start[(start < 0) | (start >= S)][0])}"
        )
    if which is None:
        wh = np.zeros(n, dtype=np.int64)
    else:
        wh = _int_array(which, "which", 1)
        if wh.shape != (n,):
            raise ModelError(f"which must have the shape of starts ({n},); got {wh.shape}")
        if n and (wh.min() < 0 or wh.max() >= K):
            raise ModelError(
                f"which must be policy indices in [0, {K}); got {int(wh[(wh < 0) | (wh >= K)][0])}"
            )
    gen = _as_rng(rng)
    if isinstance(max_steps, bool) or not isinstance(max_steps, (int, np.integer)):
        raise ModelTypeError(f"max_steps must be an int; got {type(max_steps).__name__}")
    if max_steps < 0:
        raise ModelError(f"max_steps must be >= 0; got {max_steps}")
    if terminal is None:
        end = np.broadcast_to(mdp.terminal, (K, S))
    else:
        tm = np.asarray(terminal)
        if tm.dtype != np.bool_:
            raise ModelTypeError(f"terminal must be a bool array; got dtype {tm.dtype}")
        if tm.shape not in ((S,), (K, S)):
            raise ModelError(f"terminal must have shape (S,) or (K, S) = ({K}, {S}); got {tm.shape}")
        end = np.broadcast_to(tm, (K, S)) | mdp.terminal[None, :]
    if stochastic:
        _check_stochastic(pol, end, mdp.available)
    else:
        out_of_range = ~end & ((pol < 0) | (pol >= A))
        if out_of_range.any():
            k0, s0 = (int(x[0]) for x in np.nonzero(out_of_range))
            raise ModelError(
                f"policies: policy {k0} takes action {int(pol[k0, s0])} in state {s0}; "
                f"actions are 0 .. {A - 1}"
            )

    T = mdp.transitions
    state = start.copy()
    alive = ~end[wh, state]
    step_ids: list[np.ndarray] = []
    step_actions: list[np.ndarray] = []
    step_next: list[np.ndarray] = []
    for _ in range(int(max_steps)):
        ids = np.flatnonzero(alive)
        if ids.size == 0:
            break
        s = state[ids]
        k = wh[ids]
        if stochastic:
            a = _draw_actions(pol[k, s], gen.random(ids.size))
        else:
            a = pol[k, s]
            unavailable = ~mdp.available[s, a]
            if unavailable.any():
                j = int(np.flatnonzero(unavailable)[0])
                raise ModelError(
                    f"policies: policy {int(k[j])} takes action {int(a[j])} ({mdp.actions[int(a[j])]!r}) "
                    f"in state {int(s[j])}, where it is not available (episode {int(ids[j])})"
                )
        nxt = sample_successors(T, s * A + a, gen.random(ids.size))
        state[ids] = nxt
        alive[ids] = ~end[k, nxt]
        step_ids.append(ids)
        step_actions.append(a)
        step_next.append(nxt)
    return _assemble(start, step_ids, step_actions, step_next, end[wh, state])


def _assemble(
    start: np.ndarray,
    step_ids: list[np.ndarray],
    step_actions: list[np.ndarray],
    step_next: list[np.ndarray],
    ended: np.ndarray,
) -> Rollouts:
    """Per-episode arrays from the per-step records (episode ids ascending within a step)."""
    n = start.shape[0]
    if step_ids:
        ep = np.concatenate(step_ids)
        order = np.argsort(ep, kind="stable")  # episode-major, time order kept
        ep = ep[order]
        acts = np.concatenate(step_actions)[order]
        nxts = np.concatenate(step_next)[order]
    else:
        ep = acts = nxts = np.zeros(0, dtype=np.int64)
    counts = np.bincount(ep, minlength=n)  # [n] steps per episode
    a_off = np.concatenate([[0], np.cumsum(counts)]).astype(np.int64)
    s_off = a_off + np.arange(n + 1, dtype=np.int64)  # episode i's states start at s_off[i]
    flat = np.empty(int(s_off[-1]), dtype=np.int64)
    flat[s_off[:-1]] = start
    flat[np.repeat(s_off[:-1] + 1, counts) + np.arange(ep.size) - np.repeat(a_off[:-1], counts)] = nxts
    states = tuple(flat[s_off[i] : s_off[i + 1]] for i in range(n))
    actions = tuple(acts[a_off[i] : a_off[i + 1]] for i in range(n))
    return Rollouts(states=states, actions=actions, ended=np.asarray(ended, dtype=bool).copy())
