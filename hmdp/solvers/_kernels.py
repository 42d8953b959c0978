"""Numba kernels of the flat solvers, over the plain arrays of the weight form.

Every kernel takes the CSR arrays of :class:`hmdp.SMDP` with fixed dtypes
(``indptr`` int64, ``indices`` int32, ``weights`` float64, ``rewards`` float64
(S, A) C-contiguous, ``terminal`` / ``available`` bool) so each compiles once
and is cached on disk (``cache=True``). Callers validate inputs first: no
kernel checks bounds. Parallel kernels split the states into ``n_chunks``
contiguous chunks (``prange`` over chunks) and return per-chunk reductions, so
results do not depend on the number of threads.

Row ``s * A + a`` holds ``W(s, a, .)``; unavailable pairs and terminal states
have empty rows in a canonical SMDP. The hard (max) kernels take ``rmask``, the
rewards with -inf at unavailable and terminal pairs, so a stray weight in such a
row can never be chosen and no availability test is needed in the inner loop;
the soft kernels take the (possibly overridden) rewards and test ``available``.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numba import njit, prange

from hmdp.solvers._prefetch import AHEAD, prefetch

# ---- allocation ---------------------------------------------------------------------------------
# np.zeros / np.full inside a kernel compile numba's allocation overloads for every dtype and shape
# they meet (about 1 s of a cold hierarchical solve, measured); kernels allocate through these four
# instead, each with one signature (a length), compiled once. The fill value is not an argument: a
# constant argument can compile a specialisation of its own.


@njit(cache=True)
def zeros_i64(n):  # pragma: no cover - jitted
    """``np.zeros(n, np.int64)``."""
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = 0
    return out


@njit(cache=True)
def minus_ones_i64(n):  # pragma: no cover - jitted
    """``np.full(n, -1, np.int64)``."""
    out = np.empty(n, dtype=np.int64)
    for i in range(n):
        out[i] = -1
    return out


@njit(cache=True)
def zeros_f64(n):  # pragma: no cover - jitted
    """``np.zeros(n)``."""
    out = np.empty(n, dtype=np.float64)
    for i in range(n):
        out[i] = 0.0
    return out


@njit(cache=True)
def falses(n):  # pragma: no cover - jitted
    """``np.zeros(n, np.bool_)``."""
    out = np.empty(n, dtype=np.bool_)
    for i in range(n):
        out[i] = False
    return out


# ---- checks and row statistics ---------------------------------------------------------


@njit(cache=True)
def row_mass(indptr, indices, weights, terminal, total_out, live_out):  # pragma: no cover - jitted
    """Row sums of W (``total_out``) and of the weight into non-terminal states (``live_out``).

    Returns the position of the first weight that is negative or not finite or whose
    successor index is out of range, or -1 when every entry is valid.
    """
    n_states = terminal.shape[0]
    n_rows = indptr.shape[0] - 1
    for r in range(n_rows):
        tot = 0.0
        live = 0.0
        for k in range(indptr[r], indptr[r + 1]):
            w = weights[k]
            j = indices[k]
            if not (w >= 0.0 and w < np.inf) or j < 0 or j >= n_states:
                return k
            tot += w
            if not terminal[j]:
                live += w
        total_out[r] = tot
        live_out[r] = live
    return -1


@njit(cache=True)
def bfs_levels(indptr, indices, seeds, n):  # pragma: no cover - jitted
    """Breadth-first distance [n] from ``seeds`` along the CSR graph; n + 1 where unreached."""
    dist = np.empty(n, dtype=np.int64)
    for _i in range(dist.shape[0]):  # not np.full: one allocation overload fewer to compile
        dist[_i] = n + 1
    queue = np.empty(n, dtype=np.int64)
    tail = 0
    for i in range(seeds.shape[0]):
        s = seeds[i]
        if dist[s] > 0:
            dist[s] = 0
            queue[tail] = s
            tail += 1
    head = 0
    while head < tail:
        s = queue[head]
        head += 1
        for k in range(indptr[s], indptr[s + 1]):
            j = indices[k]
            if dist[j] > dist[s] + 1:
                dist[j] = dist[s] + 1
                queue[tail] = j
                tail += 1
    return dist


# ---- hard Bellman sweeps -----------------------------------------------------------------
# Each sweep is a serial kernel over a state range [lo, hi) plus a parallel wrapper that
# runs it on n_chunks chunks; callers use the serial kernel directly for small models or
# one thread (no parallel launch). Keeping the loop in a separate serial function also
# lets LLVM optimize it as well as a plain @njit loop (inlined prange bodies ran ~1.5x
# slower). Indices are read as uint32 (validated non-negative), which drops the
# negative-index wraparound test from the gather; argmax is branch-free.
# Each serial kernel comes in two compiled forms from one source: without prefetching, and
# (``*_far``, for large scattered models: hmdp.solvers._prefetch.scattered) prefetching the
# value AHEAD entries ahead (hmdp.solvers._prefetch says why), and so does each parallel
# wrapper (``far``). ``ahead`` and ``far`` are closure constants, so the forms without
# prefetching compile to the plain loops (numba prunes the other branch); all cache on disk.


def _make_sweep_range(ahead: int) -> Any:
    @njit(cache=True)
    def sweep_range(
        indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, lo, hi
    ):  # pragma: no cover
        """Jacobi sweep ``v_out = max_a R + W v`` on states [lo, hi); returns (min, max) of ``v_out - v``.

        ``rmask`` [S, A] is the reward with -inf at unavailable pairs (so no availability test
        is needed); the min / max run over non-terminal states (+inf / -inf when there are none).
        """
        n_actions = rmask.shape[1]
        stop = indices.shape[0] - ahead  # prefetch while k + ahead is an entry
        dmin = np.inf
        dmax = -np.inf
        row = lo * n_actions
        k = indptr[row]
        for s in range(lo, hi):
            best = -np.inf
            for a in range(n_actions):
                end = indptr[row + 1]
                acc = rmask[s, a]
                while k < end:
                    if ahead > 0 and k < stop:
                        prefetch(v, np.uint32(indices[k + ahead]))
                    acc += weights[k] * v[np.uint32(indices[k])]
                    k += 1
                best = max(best, acc)
                row += 1
            if terminal[s]:
                best = terminal_values[s]
            else:
                d = best - v[s]
                dmin = min(dmin, d)
                dmax = max(dmax, d)
            v_out[s] = best
        return dmin, dmax

    return sweep_range


def _make_greedy_range(ahead: int) -> Any:
    @njit(cache=True)
    def greedy_range(
        indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, policy_out, lo, hi
    ):  # pragma: no cover - jitted
        """:func:`sweep_range` that also writes the greedy action (first maximizer) to ``policy_out``.

        At terminal states the action is 0.
        """
        n_actions = rmask.shape[1]
        stop = indices.shape[0] - ahead
        dmin = np.inf
        dmax = -np.inf
        row = lo * n_actions
        k = indptr[row]
        for s in range(lo, hi):
            best = -np.inf
            arg = 0
            for a in range(n_actions):
                end = indptr[row + 1]
                acc = rmask[s, a]
                while k < end:
                    if ahead > 0 and k < stop:
                        prefetch(v, np.uint32(indices[k + ahead]))
                    acc += weights[k] * v[np.uint32(indices[k])]
                    k += 1
                arg = a if acc > best else arg
                best = max(best, acc)
                row += 1
            if terminal[s]:
                best = terminal_values[s]
                arg = 0
            else:
                d = best - v[s]
                dmin = min(dmin, d)
                dmax = max(dmax, d)
            v_out[s] = best
            policy_out[s] = arg
        return dmin, dmax

    return greedy_range


sweep_range = _make_sweep_range(0)
sweep_range_far = _make_sweep_range(AHEAD)
greedy_range = _make_greedy_range(0)
greedy_range_far = _make_greedy_range(AHEAD)


def _make_bellman_sweep(far: bool) -> Any:
    @njit(cache=True, parallel=True)
    def bellman_sweep(
        indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, n_chunks, dmin_out, dmax_out
    ):  # pragma: no cover - jitted
        """:func:`sweep_range` (``far``: :func:`sweep_range_far`) over ``n_chunks`` chunks in parallel.

        Per-chunk min / max in ``d*_out``. ``far`` is a closure constant: the other branch and its
        kernel are pruned.
        """
        n_states = rmask.shape[0]
        for c in prange(n_chunks):
            lo = n_states * c // n_chunks
            hi = n_states * (c + 1) // n_chunks
            if far:
                a, b = sweep_range_far(
                    indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, lo, hi
                )
            else:
                a, b = sweep_range(
                    indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, lo, hi
                )
            dmin_out[c] = a
            dmax_out[c] = b

    return bellman_sweep


def _make_greedy_sweep(far: bool) -> Any:
    @njit(cache=True, parallel=True)
    def greedy_sweep(
        indptr,
        indices,
        weights,
        rmask,
        terminal,
        terminal_values,
        v,
        v_out,
        policy_out,
        n_chunks,
        dmin_out,
        dmax_out,
    ):  # pragma: no cover - jitted
        """:func:`greedy_range` (``far``: :func:`greedy_range_far`) over ``n_chunks`` chunks in parallel."""
        n_states = rmask.shape[0]
        for c in prange(n_chunks):
            lo = n_states * c // n_chunks
            hi = n_states * (c + 1) // n_chunks
            if far:
                a, b = greedy_range_far(
                    indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, policy_out, lo, hi
                )
            else:
                a, b = greedy_range(
                    indptr, indices, weights, rmask, terminal, terminal_values, v, v_out, policy_out, lo, hi
                )
            dmin_out[c] = a
            dmax_out[c] = b

    return greedy_sweep


bellman_sweep = _make_bellman_sweep(False)
bellman_sweep_far = _make_bellman_sweep(True)
greedy_sweep = _make_greedy_sweep(False)
greedy_sweep_far = _make_greedy_sweep(True)


def hard_sweeps(far: bool, greedy: bool) -> tuple[Any, Any]:
    """Return the (serial, parallel) Jacobi sweep kernels (``far``: prefetching; ``greedy``: with argmax)."""
    if far:
        return (greedy_range_far, greedy_sweep_far) if greedy else (sweep_range_far, bellman_sweep_far)
    return (greedy_range, greedy_sweep) if greedy else (sweep_range, bellman_sweep)


@njit(cache=True)
def gs_range(
    indptr, indices, weights, rmask, terminal, terminal_values, v, v_old, lo, hi
):  # pragma: no cover
    """Gauss-Seidel on block [lo, hi), in place on ``v``; other blocks are read from ``v_old``.

    Returns max |change| over the block. With lo = 0, hi = S this is plain Gauss-Seidel
    (``v_old`` unused).
    """
    n_actions = rmask.shape[1]
    dabs = 0.0
    for s in range(lo, hi):
        if terminal[s]:
            v[s] = terminal_values[s]
            continue
        best = -np.inf
        for a in range(n_actions):
            row = s * n_actions + a
            acc = rmask[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                j = np.uint32(indices[k])
                acc += weights[k] * (v[j] if (j >= lo and j < hi) else v_old[j])
            best = max(best, acc)
        dabs = max(dabs, abs(best - v[s]))
        v[s] = best
    return dabs


@njit(cache=True)
def gs_ordered(indptr, indices, weights, rmask, terminal, terminal_values, order, v):  # pragma: no cover
    """Gauss-Seidel in place on ``v``, visiting states in ``order`` [S]; returns max |change|."""
    n_actions = rmask.shape[1]
    dabs = 0.0
    for i in range(order.shape[0]):
        s = order[i]
        if terminal[s]:
            v[s] = terminal_values[s]
            continue
        best = -np.inf
        for a in range(n_actions):
            row = s * n_actions + a
            acc = rmask[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v[np.uint32(indices[k])]
            best = max(best, acc)
        dabs = max(dabs, abs(best - v[s]))
        v[s] = best
    return dabs


@njit(cache=True, parallel=True)
def gs_sweep(
    indptr, indices, weights, rmask, terminal, terminal_values, v, v_old, n_blocks, dabs_out
):  # pragma: no cover - jitted
    """Block Gauss-Seidel: blocks run in parallel, each reads its own new values, others' old ones.

    ``v_old`` is overwritten with ``v`` first; ``dabs_out`` [n_blocks] gets max |change|.
    """
    n_states = rmask.shape[0]
    for b in prange(n_blocks):
        lo = n_states * b // n_blocks
        hi = n_states * (b + 1) // n_blocks
        for s in range(lo, hi):
            v_old[s] = v[s]
    for b in prange(n_blocks):
        lo = n_states * b // n_blocks
        hi = n_states * (b + 1) // n_blocks
        dabs_out[b] = gs_range(indptr, indices, weights, rmask, terminal, terminal_values, v, v_old, lo, hi)


@njit(cache=True)
def q_range(indptr, indices, weights, rmask, terminal, terminal_values, v, q_out, lo, hi):  # pragma: no cover
    """``q_out[s, a] = R(s, a) + sum_s' W(s, a, s') v(s')`` on [lo, hi); -inf where unavailable.

    At a terminal state every entry is its fixed value ``terminal_values[s]``.
    """
    n_actions = rmask.shape[1]
    for s in range(lo, hi):
        if terminal[s]:
            for a in range(n_actions):
                q_out[s, a] = terminal_values[s]
            continue
        for a in range(n_actions):
            row = s * n_actions + a
            acc = rmask[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v[np.uint32(indices[k])]
            q_out[s, a] = acc


@njit(cache=True, parallel=True)
def q_values(
    indptr, indices, weights, rmask, terminal, terminal_values, v, q_out, n_chunks
):  # pragma: no cover
    """:func:`q_range` over ``n_chunks`` chunks in parallel."""
    n_states = rmask.shape[0]
    for c in prange(n_chunks):
        lo = n_states * c // n_chunks
        hi = n_states * (c + 1) // n_chunks
        q_range(indptr, indices, weights, rmask, terminal, terminal_values, v, q_out, lo, hi)


# ---- fixed-policy sweeps -------------------------------------------------------------------


def _make_policy_range(ahead: int) -> Any:
    @njit(cache=True)
    def policy_range(
        indptr, indices, weights, rewards, terminal, terminal_values, policy, v, v_out, lo, hi
    ):  # pragma: no cover - jitted
        """Jacobi sweep of a deterministic policy on [lo, hi): ``v_out = R_pi + W_pi v``.

        Returns (min, max) of the change. ``ahead > 0`` (a closure constant): first prefetch
        the values that the row of state ``s + ahead`` reads (its entries are not contiguous
        with this row's).
        """
        n_actions = rewards.shape[1]
        dmin = np.inf
        dmax = -np.inf
        for s in range(lo, hi):
            if ahead > 0 and s + ahead < hi:
                t = s + ahead
                r = t * n_actions + policy[t]
                for k in range(indptr[r], indptr[r + 1]):
                    prefetch(v, np.uint32(indices[k]))
            if terminal[s]:
                v_out[s] = terminal_values[s]
                continue
            a = policy[s]
            row = s * n_actions + a
            acc = rewards[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v[np.uint32(indices[k])]
            v_out[s] = acc
            d = acc - v[s]
            dmin = min(dmin, d)
            dmax = max(dmax, d)
        return dmin, dmax

    return policy_range


policy_range = _make_policy_range(0)
#: :func:`policy_range` prefetching 16 states ahead (large scattered models; 1.1-1.3x at 1e6 random)
policy_range_far = _make_policy_range(16)


def _make_policy_sweep(far: bool) -> Any:
    @njit(cache=True, parallel=True)
    def policy_sweep(
        indptr,
        indices,
        weights,
        rewards,
        terminal,
        terminal_values,
        policy,
        v,
        v_out,
        n_chunks,
        dmin_out,
        dmax_out,
    ):  # pragma: no cover - jitted
        """:func:`policy_range` (``far``: :func:`policy_range_far`) over ``n_chunks`` chunks in parallel."""
        n_states = rewards.shape[0]
        for c in prange(n_chunks):
            lo = n_states * c // n_chunks
            hi = n_states * (c + 1) // n_chunks
            if far:
                a, b = policy_range_far(
                    indptr, indices, weights, rewards, terminal, terminal_values, policy, v, v_out, lo, hi
                )
            else:
                a, b = policy_range(
                    indptr, indices, weights, rewards, terminal, terminal_values, policy, v, v_out, lo, hi
                )
            dmin_out[c] = a
            dmax_out[c] = b

    return policy_sweep


policy_sweep = _make_policy_sweep(False)
policy_sweep_far = _make_policy_sweep(True)


def policy_sweeps(far: bool) -> tuple[Any, Any]:
    """Return the (serial, parallel) deterministic-policy sweep kernels (``far``: prefetching)."""
    return (policy_range_far, policy_sweep_far) if far else (policy_range, policy_sweep)


@njit(cache=True)
def stochastic_range(
    indptr, indices, weights, rewards, terminal, terminal_values, pi, v, v_out, lo, hi
):  # pragma: no cover - jitted
    """Jacobi sweep of a stochastic policy ``pi`` [S, A] on [lo, hi); (min, max) of change."""
    n_actions = rewards.shape[1]
    dmin = np.inf
    dmax = -np.inf
    for s in range(lo, hi):
        if terminal[s]:
            v_out[s] = terminal_values[s]
            continue
        tot = 0.0
        for a in range(n_actions):
            p = pi[s, a]
            if p == 0.0:
                continue
            row = s * n_actions + a
            acc = rewards[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v[np.uint32(indices[k])]
            tot += p * acc
        v_out[s] = tot
        d = tot - v[s]
        dmin = min(dmin, d)
        dmax = max(dmax, d)
    return dmin, dmax


@njit(cache=True, parallel=True)
def stochastic_policy_sweep(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    pi,
    v,
    v_out,
    n_chunks,
    dmin_out,
    dmax_out,
):  # pragma: no cover - jitted
    """:func:`stochastic_range` over ``n_chunks`` chunks in parallel."""
    n_states = rewards.shape[0]
    for c in prange(n_chunks):
        lo = n_states * c // n_chunks
        hi = n_states * (c + 1) // n_chunks
        a, b = stochastic_range(
            indptr, indices, weights, rewards, terminal, terminal_values, pi, v, v_out, lo, hi
        )
        dmin_out[c] = a
        dmax_out[c] = b


# ---- soft (log-sum-exp) sweeps ---------------------------------------------------------------


@njit(cache=True)
def uniform_available(available, s, pi_out):  # pragma: no cover - jitted
    """Write into ``pi_out[s]`` the uniform distribution over the available actions of ``s``.

    Terminal states keep this policy (their value is fixed); a state with no available action
    gets the uniform distribution over all actions.
    """
    n_actions = available.shape[1]
    n_av = 0
    for a in range(n_actions):
        if available[s, a]:
            n_av += 1
    for a in range(n_actions):
        if n_av == 0:
            pi_out[s, a] = 1.0 / n_actions
        elif available[s, a]:
            pi_out[s, a] = 1.0 / n_av
        else:
            pi_out[s, a] = 0.0


@njit(cache=True)
def soft_range(
    indptr, indices, weights, rewards, terminal, terminal_values, available, v, v_out, temperature, lo, hi
):  # pragma: no cover - jitted
    """Jacobi sweep ``v_out = t log sum_a exp((R + W v) / t)`` on [lo, hi) (streaming log-sum-exp)."""
    n_actions = rewards.shape[1]
    inv_t = 1.0 / temperature
    dmin = np.inf
    dmax = -np.inf
    for s in range(lo, hi):
        if terminal[s]:
            v_out[s] = terminal_values[s]
            continue
        m = -np.inf
        tot = 0.0
        for a in range(n_actions):
            if not available[s, a]:
                continue
            row = s * n_actions + a
            acc = rewards[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v[np.uint32(indices[k])]
            x = acc * inv_t
            if x > m:
                tot = tot * np.exp(m - x) + 1.0
                m = x
            else:
                tot += np.exp(x - m)
        val = temperature * (m + np.log(tot))
        v_out[s] = val
        d = val - v[s]
        dmin = min(dmin, d)
        dmax = max(dmax, d)
    return dmin, dmax


@njit(cache=True, parallel=True)
def soft_sweep(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    available,
    v,
    v_out,
    temperature,
    n_chunks,
    dmin_out,
    dmax_out,
):  # pragma: no cover - jitted
    """:func:`soft_range` over ``n_chunks`` chunks in parallel."""
    n_states = rewards.shape[0]
    for c in prange(n_chunks):
        lo = n_states * c // n_chunks
        hi = n_states * (c + 1) // n_chunks
        a, b = soft_range(
            indptr,
            indices,
            weights,
            rewards,
            terminal,
            terminal_values,
            available,
            v,
            v_out,
            temperature,
            lo,
            hi,
        )
        dmin_out[c] = a
        dmax_out[c] = b


@njit(cache=True)
def soft_step_range(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    available,
    v_next,
    temperature,
    q_out,
    v_out,
    pi_out,
    lo,
    hi,
):  # pragma: no cover - jitted
    """Soft backup from ``v_next`` on [lo, hi): ``q_out`` [S, A], ``v_out`` [S] and ``pi_out`` [S, A].

    ``pi_out[s] = exp((q - v) / t)`` over available actions (0 elsewhere); at a terminal
    state ``v_out`` is its fixed value, ``q_out`` that value for every action and
    ``pi_out`` uniform over the available actions (over all when none is).
    """
    n_actions = rewards.shape[1]
    inv_t = 1.0 / temperature
    for s in range(lo, hi):
        if terminal[s]:
            for a in range(n_actions):
                q_out[s, a] = terminal_values[s]
            uniform_available(available, s, pi_out)
            v_out[s] = terminal_values[s]
            continue
        m = -np.inf
        for a in range(n_actions):
            if not available[s, a]:
                q_out[s, a] = -np.inf
                continue
            row = s * n_actions + a
            acc = rewards[s, a]
            for k in range(indptr[row], indptr[row + 1]):
                acc += weights[k] * v_next[np.uint32(indices[k])]
            q_out[s, a] = acc
            m = max(m, acc * inv_t)
        # one exp per pair: pi = exp(q / t - m) / sum (the exps dominate this kernel's cost)
        tot = 0.0
        for a in range(n_actions):
            if available[s, a]:
                e = np.exp(q_out[s, a] * inv_t - m)
                pi_out[s, a] = e
                tot += e
            else:
                pi_out[s, a] = 0.0
        v_out[s] = temperature * (m + np.log(tot))
        if tot > 0.0:  # (no available action: pi stays 0, as the model checks forbid anyway)
            inv_tot = 1.0 / tot
            for a in range(n_actions):
                pi_out[s, a] *= inv_tot


@njit(cache=True, parallel=True)
def soft_step(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    available,
    v_next,
    temperature,
    q_out,
    v_out,
    pi_out,
    n_chunks,
):  # pragma: no cover - jitted
    """:func:`soft_step_range` over ``n_chunks`` chunks in parallel."""
    n_states = rewards.shape[0]
    for c in prange(n_chunks):
        lo = n_states * c // n_chunks
        hi = n_states * (c + 1) // n_chunks
        soft_step_range(
            indptr,
            indices,
            weights,
            rewards,
            terminal,
            terminal_values,
            available,
            v_next,
            temperature,
            q_out,
            v_out,
            pi_out,
            lo,
            hi,
        )


# ---- forward (occupancy) propagation -----------------------------------------------------------


@njit(cache=True)
def push_forward(indptr, indices, weights, terminal, pi, x, out):  # pragma: no cover - jitted
    """``out = x @ P_pi`` with ``P_pi(s, s') = sum_a pi[s, a] W(s, a, s')`` (a scatter, sequential).

    Nothing leaves a terminal state.
    """
    n_states, n_actions = pi.shape
    for j in range(n_states):
        out[j] = 0.0
    for s in range(n_states):
        xs = x[s]
        if xs == 0.0 or terminal[s]:
            continue
        for a in range(n_actions):
            p = pi[s, a] * xs
            if p == 0.0:
                continue
            row = s * n_actions + a
            for k in range(indptr[row], indptr[row + 1]):
                out[indices[k]] += p * weights[k]


@njit(cache=True)
def push_forward_det(indptr, indices, weights, terminal, n_actions, policy, x, out):  # pragma: no cover
    """``out = x @ P_pi`` for a deterministic policy [S] (a scatter, sequential; jitted)."""
    n_states = policy.shape[0]
    for j in range(n_states):
        out[j] = 0.0
    for s in range(n_states):
        xs = x[s]
        if xs == 0.0 or terminal[s]:
            continue
        row = s * n_actions + policy[s]
        for k in range(indptr[row], indptr[row + 1]):
            out[indices[k]] += xs * weights[k]


# ---- fused solves for small models (the whole iteration in one call) ------------------------------
# For models below the parallel threshold a Python-level loop costs a dispatch (argument unboxing,
# tuple boxing) per sweep, ~10 us, which is most of a sweep on a few hundred states. These kernels
# run the sweeps and the stopping test of hmdp.solvers._common (the two-sided MacQueen bound with
# c_lo = rho_lo / (1 - rho_lo), c_hi = rho_hi / (1 - rho_hi)) in one compiled call. They return
# (sweeps, dmin, dmax) of the last sweep with its result in ``v``; the caller recomputes the bound
# from (dmin, dmax) with the same formula, so the fused and the looped solvers agree exactly.


@njit(cache=True)
def _macqueen_half_width(dmin, dmax, c_lo, c_hi):  # pragma: no cover - jitted
    """``(hi - lo) / 2`` of :func:`hmdp.solvers._common.macqueen`."""
    lo = dmin * (c_hi if dmin < 0 else c_lo)
    hi = dmax * (c_hi if dmax > 0 else c_lo)
    return (hi - lo) / 2


def _make_vi_solve(far: bool) -> Any:
    @njit(cache=True)
    def vi_solve(
        indptr, indices, weights, rmask, terminal, terminal_values, v, tmp, c_lo, c_hi, tol, max_iter
    ):  # pragma: no cover - jitted
        """Jacobi value iteration with :func:`sweep_range` until the MacQueen half-width is ``<= tol``.

        ``tol <= 0`` runs exactly ``max_iter`` sweeps. ``tmp`` is a scratch buffer [S]; the last
        iterate ends in ``v``. Returns ``(sweeps, dmin, dmax)`` of the last sweep.
        """
        n_states = v.shape[0]
        cur = v
        nxt = tmp
        dmin = 0.0
        dmax = 0.0
        it = 0
        while it < max_iter:
            it += 1
            if far:  # a closure constant: numba prunes the other branch (and its callee)
                dmin, dmax = sweep_range_far(
                    indptr, indices, weights, rmask, terminal, terminal_values, cur, nxt, 0, n_states
                )
            else:
                dmin, dmax = sweep_range(
                    indptr, indices, weights, rmask, terminal, terminal_values, cur, nxt, 0, n_states
                )
            cur, nxt = nxt, cur
            if tol > 0:
                if not np.isfinite(dmin):
                    break
                if _macqueen_half_width(dmin, dmax, c_lo, c_hi) <= tol:
                    break
        if it % 2 == 1:
            for s in range(n_states):  # (a loop: ``v[:] = tmp`` compiles numba's broadcast checks)
                v[s] = tmp[s]
        return it, dmin, dmax

    return vi_solve


vi_solve = _make_vi_solve(False)
#: :func:`vi_solve` with :func:`sweep_range_far` (large scattered models)
vi_solve_far = _make_vi_solve(True)


@njit(cache=True)
def soft_solve(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    available,
    v,
    tmp,
    temperature,
    c_lo,
    c_hi,
    tol,
    max_iter,
):  # pragma: no cover - jitted
    """Soft value iteration with :func:`soft_range`, stopped like :func:`vi_solve`."""
    n_states = v.shape[0]
    cur = v
    nxt = tmp
    dmin = 0.0
    dmax = 0.0
    it = 0
    while it < max_iter:
        it += 1
        dmin, dmax = soft_range(
            indptr,
            indices,
            weights,
            rewards,
            terminal,
            terminal_values,
            available,
            cur,
            nxt,
            temperature,
            0,
            n_states,
        )
        cur, nxt = nxt, cur
        if not np.isfinite(dmin):
            break
        if tol > 0 and _macqueen_half_width(dmin, dmax, c_lo, c_hi) <= tol:
            break
    if it % 2 == 1:
        for s in range(n_states):  # (a loop: ``v[:] = tmp`` compiles numba's broadcast checks)
            v[s] = tmp[s]
    return it, dmin, dmax


@njit(cache=True)
def dense_policy_matrix(indptr, indices, weights, terminal, probs, out):  # pragma: no cover - jitted
    """``out[s, s'] = sum_a probs[s, a] W(s, a, s')`` as a dense (S, S) array; terminal rows 0."""
    n_states, n_actions = probs.shape
    for s in range(n_states):
        for j in range(n_states):
            out[s, j] = 0.0
        if terminal[s]:
            continue
        for a in range(n_actions):
            p = probs[s, a]
            if p == 0.0:
                continue
            row = s * n_actions + a
            for k in range(indptr[row], indptr[row + 1]):
                out[s, indices[k]] += p * weights[k]


@njit(cache=True)
def policy_system_csr(indptr, indices, weights, terminal, probs, perm, inv):  # pragma: no cover - jitted
    """CSR arrays ``(indptr, indices, data)`` of ``I - P_pi`` with states renumbered by ``perm``.

    ``P_pi = sum_a probs[s, a] W(s, a, .)``; row ``i`` of the result is state ``perm[i]``
    and column ``inv[j]`` is state ``j`` (``inv`` is the inverse permutation), so the result
    is ``M[perm][:, perm]``. Terminal rows are identity rows. Duplicate columns (two actions
    reaching one state) are summed through a dense accumulator with a per-row marker;
    columns are left unsorted (the caller sorts them, in C).
    """
    n_states, n_actions = probs.shape
    cap = indptr[indptr.shape[0] - 1] + n_states
    ptr = np.empty(n_states + 1, dtype=np.int64)
    cols = np.empty(cap, dtype=np.int32)
    vals = np.empty(cap, dtype=np.float64)
    acc = zeros_f64(n_states)
    mark = minus_ones_i64(n_states)
    nnz = 0
    for i in range(n_states):
        s = perm[i]
        ptr[i] = nnz
        start = nnz
        mark[i] = i
        acc[i] = 1.0
        cols[nnz] = i
        nnz += 1
        if not terminal[s]:
            for a in range(n_actions):
                p = probs[s, a]
                if p == 0.0:
                    continue
                row = s * n_actions + a
                for k in range(indptr[row], indptr[row + 1]):
                    j = inv[indices[k]]
                    if mark[j] != i:
                        mark[j] = i
                        acc[j] = 0.0
                        cols[nnz] = j
                        nnz += 1
                    acc[j] -= p * weights[k]
        for t in range(start, nnz):
            vals[t] = acc[cols[t]]
    ptr[n_states] = nnz
    return ptr, cols[:nnz], vals[:nnz]
