"""Fused finite-horizon kernels: a whole backward (soft VI) or forward (occupancy) recursion per call.

The per-step kernels of :mod:`hmdp.solvers._kernels` (``soft_step``, ``push_forward``) cost a
Python call, argument unboxing and a parallel launch per time step; on the small models of
tabular MaxEnt IRL (a 40 x 40 grid: 6400 state-action pairs, 160 steps) that overhead is most
of the time. These kernels run all ``H`` steps inside one compiled call, serially, with the
same semantics as the per-step kernels:

* :func:`soft_backward_fh`: ``Q_{H-1} = R``, ``Q_t = R + W V_{t+1}``, ``V_t = t log sum_a exp(Q_t / t)``
  over available actions, ``pi_t = exp((Q_t - V_t) / t)``; terminal states held at their value with
  a uniform policy over their available actions (over all when none is), unavailable actions at
  ``Q = -inf``, ``pi = 0``.
* :func:`pull_forward_fh`: ``D_0 = x0``, ``D_{t+1} = D_t P_{pi_t}`` (nothing leaves a terminal state),
  by columns of W (:func:`transpose_weights`), checking the policy on the way.

The exponentials go through :func:`_exp_nonpositive`, a branch-free ``exp`` for arguments
``<= 0`` (Cody-Waite reduction ``x = k ln 2 + r``, ``|r| <= ln 2 / 2``, a degree-13 Taylor
polynomial in Horner form, ``2^k`` assembled from its exponent bits), written as one loop over
a contiguous buffer so LLVM vectorises it (libm's scalar ``exp`` does not); relative error
below 4e-15 on ``[-700, 0]``, and arguments below -700 give ``exp(-700)`` (about 1e-304), used
only for probabilities that the caller sets to 0 or that are below any tolerance.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from hmdp.solvers._kernels import uniform_available

_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01
_LN2_LO = 1.90821492927058770002e-10
_MASKED = -800.0  # stands in for -inf in the exp buffer (clamped to -700 below)


@njit(cache=True, fastmath={"contract"})
def _exp_nonpositive(x, mantissa, exponent_bits, n):  # pragma: no cover - jitted
    """``exp(x[i]) = mantissa[i] * view(exponent_bits[i])`` for ``x[i] <= 0``, i < n (vectorisable loop)."""
    for i in range(n):
        xi = max(x[i], -700.0)
        k = np.floor(xi * _LOG2E + 0.5)
        r = xi - k * _LN2_HI - k * _LN2_LO
        y = 1.0 / 6227020800.0
        y = y * r + 1.0 / 479001600.0
        y = y * r + 1.0 / 39916800.0
        y = y * r + 1.0 / 3628800.0
        y = y * r + 1.0 / 362880.0
        y = y * r + 1.0 / 40320.0
        y = y * r + 1.0 / 5040.0
        y = y * r + 1.0 / 720.0
        y = y * r + 1.0 / 120.0
        y = y * r + 1.0 / 24.0
        y = y * r + 1.0 / 6.0
        y = y * r + 0.5
        y = y * r + 1.0
        y = y * r + 1.0
        mantissa[i] = y
        exponent_bits[i] = (np.int64(k) + 1023) << 52


@njit(cache=True)
def soft_backward_fh(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    available,
    temperature,
    q_out,
    v_out,
    pi_out,
    buf_x,
    buf_m,
    buf_bits,
):  # pragma: no cover - jitted
    """All ``H = v_out.shape[0]`` soft backups, from ``V_H = 0`` down to ``t = 0``.

    ``q_out`` [H, S, A], ``v_out`` [H, S], ``pi_out`` [H, S, A] are written; ``buf_x``, ``buf_m``
    (float64) and ``buf_bits`` (int64) are scratch buffers of ``S * A`` entries. Models without
    terminal states and unavailable actions take a branch-free path.
    """
    n_states, n_actions = rewards.shape
    horizon = v_out.shape[0]
    plain = not terminal.any() and available.all()
    for t in range(horizon - 1, -1, -1):
        v_next = v_out[t + 1] if t < horizon - 1 else v_out[t]
        if plain:
            _gather_plain(
                indptr,
                indices,
                weights,
                rewards,
                temperature,
                t < horizon - 1,
                v_next,
                q_out[t],
                v_out[t],
                buf_x,
            )
        else:
            _gather(
                indptr,
                indices,
                weights,
                rewards,
                terminal,
                terminal_values,
                available,
                temperature,
                t < horizon - 1,
                v_next,
                q_out[t],
                v_out[t],
                buf_x,
            )
        _exp_nonpositive(buf_x, buf_m, buf_bits, n_states * n_actions)
        _normalise(
            terminal, available, temperature, plain, buf_m, buf_bits.view(np.float64), v_out[t], pi_out[t]
        )


@njit(cache=True)
def _gather_plain(
    indptr, indices, weights, rewards, temperature, backup, v_next, q, v, buf_x
):  # pragma: no cover
    """Q = R (+ W v_next when ``backup``), v = max_a Q / t, buf_x = Q / t - v: every pair available."""
    n_states, n_actions = rewards.shape
    inv_t = 1.0 / temperature
    for s in range(n_states):
        base = s * n_actions
        m = -np.inf
        for a in range(n_actions):
            acc = rewards[s, a]
            if backup:
                for k in range(indptr[base + a], indptr[base + a + 1]):
                    acc += weights[k] * v_next[indices[k]]
            q[s, a] = acc
            m = max(m, acc * inv_t)
        for a in range(n_actions):
            buf_x[base + a] = q[s, a] * inv_t - m
        v[s] = m


@njit(cache=True)
def _gather(
    indptr,
    indices,
    weights,
    rewards,
    terminal,
    terminal_values,
    available,
    temperature,
    backup,
    v_next,
    q,
    v,
    buf_x,
):  # pragma: no cover - jitted
    """:func:`_gather_plain` with terminal states (held at their value) and unavailable actions (-inf)."""
    n_states, n_actions = rewards.shape
    inv_t = 1.0 / temperature
    for s in range(n_states):
        base = s * n_actions
        if terminal[s]:
            for a in range(n_actions):
                q[s, a] = terminal_values[s]
                buf_x[base + a] = _MASKED
            v[s] = terminal_values[s]
            continue
        m = -np.inf
        for a in range(n_actions):
            if not available[s, a]:
                q[s, a] = -np.inf
                continue
            acc = rewards[s, a]
            if backup:
                for k in range(indptr[base + a], indptr[base + a + 1]):
                    acc += weights[k] * v_next[indices[k]]
            q[s, a] = acc
            m = max(m, acc * inv_t)
        for a in range(n_actions):
            buf_x[base + a] = q[s, a] * inv_t - m if available[s, a] else _MASKED
        v[s] = m


@njit(cache=True)
def _normalise(terminal, available, temperature, plain, mantissa, pow2, v, pi):  # pragma: no cover - jitted
    """V = t (shift + log sum_a e), pi = e / sum_a e with e = mantissa * pow2; terminal rows uniform."""
    n_states, n_actions = pi.shape
    for s in range(n_states):
        base = s * n_actions
        if plain:
            tot = 0.0
            for a in range(n_actions):
                tot += mantissa[base + a] * pow2[base + a]
            v[s] = temperature * (v[s] + np.log(tot))
            inv = 1.0 / tot
            for a in range(n_actions):
                pi[s, a] = mantissa[base + a] * pow2[base + a] * inv
            continue
        if terminal[s]:
            uniform_available(available, s, pi)
            continue
        tot = 0.0
        for a in range(n_actions):
            if available[s, a]:
                tot += mantissa[base + a] * pow2[base + a]
        v[s] = temperature * (v[s] + np.log(tot))
        inv = 1.0 / tot
        for a in range(n_actions):
            pi[s, a] = mantissa[base + a] * pow2[base + a] * inv if available[s, a] else 0.0


@njit(cache=True)
def transpose_weights(indptr, indices, weights, n_states):  # pragma: no cover - jitted
    """W by columns: ``(col_ptr [S+1] int64, col_rows [nnz] int32, col_weights [nnz])`` (a counting sort)."""
    n_rows = indptr.shape[0] - 1
    nnz = indices.shape[0]
    col_ptr = np.zeros(n_states + 1, dtype=np.int64)
    for k in range(nnz):
        col_ptr[indices[k] + 1] += 1
    for j in range(n_states):
        col_ptr[j + 1] += col_ptr[j]
    fill = col_ptr[:-1].copy()
    col_rows = np.empty(nnz, dtype=np.int32)
    col_weights = np.empty(nnz)
    for row in range(n_rows):
        for k in range(indptr[row], indptr[row + 1]):
            j = indices[k]
            col_rows[fill[j]] = row
            col_weights[fill[j]] = weights[k]
            fill[j] += 1
    return col_ptr, col_rows, col_weights


@njit(cache=True)
def pull_forward_fh(
    col_ptr, col_rows, col_weights, terminal, available, pi, x0, sum_tol, d_out, buf
):  # pragma: no cover - jitted
    """``d_out[0] = x0``, ``d_out[t + 1] = d_out[t] @ P_{pi[t]}`` for ``t < H``, by columns of W.

    Each step first forms ``buf[s * A + a] = d_t(s) pi_t(a|s)`` (0 at terminal states: nothing
    leaves them), then gathers ``d_{t+1}(j) = sum_{(s, a) -> j} W(s, a, j) buf[s * A + a]`` (no
    scattered read-modify-writes). Checks ``pi`` on the way (every non-terminal row: finite,
    non-negative, no mass on an unavailable action, sum 1 within ``sum_tol``: the rule of
    ``check_policy``) and returns the first step that fails, or -1; the caller re-checks that
    step to raise ``check_policy``'s message.
    """
    horizon, n_states, n_actions = pi.shape
    for j in range(n_states):
        d_out[0, j] = x0[j]
    for t in range(horizon):
        p_t = pi[t]
        x = d_out[t]
        y = d_out[t + 1]
        for s in range(n_states):
            base = s * n_actions
            if terminal[s]:
                for a in range(n_actions):
                    buf[base + a] = 0.0
                continue
            tot = 0.0
            xs = x[s]
            for a in range(n_actions):
                p = p_t[s, a]
                if not np.isfinite(p) or p < 0.0 or (p > 0.0 and not available[s, a]):
                    return t
                tot += p
                buf[base + a] = p * xs
            if abs(tot - 1.0) > sum_tol:
                return t
        for j in range(n_states):
            acc = 0.0
            for k in range(col_ptr[j], col_ptr[j + 1]):
                acc += col_weights[k] * buf[col_rows[k]]
            y[j] = acc
    return -1
