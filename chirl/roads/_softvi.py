"""Batched soft value iteration, occupancy and the exact MaxEnt gradient on 8-connected grids.

One MDP per image: the states are the ``H x W`` cells of the cost-map grid (64 x 64 in the driving
pipeline), the 8 moves are :data:`MOVES` (N, NE, E, SE, S, SW, W, NW as ``(d_row, d_col)``), and
``r(s)`` is a state reward received in ``s``. A move between two cells is deterministic. A move that
leaves the grid enters an absorbing exit state of value 0: an episode ends where the vehicle leaves
the view, so every border cell can stop there, through its 3 (edge) or 5 (corner) outward moves.
There are no walls and no off-road states: driving off the road is a matter of the learned reward.
The horizon is infinite with discount ``gamma`` (default 0.95). With temperature 1 (Ziebart 2008)

    Q(s, a) = r(s) + gamma V(s + m_a),   V(exit) = 0,
    V(s) = log sum_a exp Q(s, a),        pi(a | s) = exp(Q(s, a) - V(s)).

Soft value iteration: Jacobi sweeps ``V_{k+1} = T V_k`` from ``V_0 = 0`` (or ``values0``) until
``max_s |V_{k+1}(s) - V_k(s)| < tol`` on every grid. ``T`` is a ``gamma``-contraction in the sup
norm, so the result is within ``gamma / (1 - gamma) * tol`` of the fixed point. The policy returned
is normalised exactly: ``log pi = Q(V_k) - logsumexp_a Q(V_k)``.

The numba kernel (one grid per thread, ``prange`` over the batch) precomputes, once per sweep and
cell, ``E(s) = exp(gamma V(s) - c)`` with the grid's shift ``c = max(0, gamma max_s V(s))``, and the
exit's ``exp(-c)``; then ``V(s) = r(s) + c + log sum_{a} E(s + m_a)``: one ``exp`` and one ``log``
per cell instead of eight exponentials. The shift keeps every term at most 1 (no overflow); where
the sum of a cell falls below 1e-280, so that underflow could cost precision, that cell falls back
to the max-shifted log-sum-exp of its own neighbours. The torch implementation does the same
recursion on tensors (a zero-padded value tensor, 8 shifted views, ``torch.logsumexp``): it runs on
CPU and on CUDA, and the tests check that both agree.

Occupancy. For a start weight ``mu`` (per grid, ``(H, W)``), the discounted state occupancy is

    D = sum_k gamma^k mu P_pi^k,   P_pi(s, s + m_a) = pi(a | s),

mass that leaves the grid dropped; it is computed by the forward sweeps ``D_{k+1} = mu + gamma
D_k P_pi`` (each cell gathers from its 8 neighbours) until ``max |D_{k+1} - D_k| < tol``.

MaxEnt gradient. A demonstration ``s_0 .. s_{L-1}`` (``s_{L-1}`` outside the grid, the exit) has

    nll = -sum_{t<L-1} log pi(a_t | s_t) = -sum_{t<L-1} [r(s_t) + gamma V(s_{t+1}) - V(s_t)]
        = -sum_{t<L-1} r(s_t) + V(s_0) + (1 - gamma) sum_{1<=t<L-1} V(s_t)

with ``V(s_{L-1}) = V(exit) = 0``. Differentiating ``V(s) = log sum_a exp Q(s, a)`` gives
``dV(s)/dr = delta_s + gamma sum_a pi(a | s) dV(s + m_a)/dr``, i.e. ``dV(s)/dr = D_{delta_s}``,
the occupancy started from ``s``. Hence, with ``counts(x)`` the number of visits of the in-grid
cells of the path and ``mu = delta_{s_0} + (1 - gamma) sum_{1<=t<L-1} delta_{s_t}``,

    d nll / d r = D_mu - counts

(exact: one soft value iteration and one occupancy pass per image, the ``mu`` of several paths on
one image summed). This is the state-reward form of ``mu_R - mu_D`` in :mod:`chirl._maxent`.
"""

from __future__ import annotations

import logging
import math
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit, prange

from chirl._checks import rng_of
from chirl._errors import CHIRLTypeError, ConfigError
from hmdp.solvers._openmp import start_numba_threads

__all__ = [
    "MOVES",
    "GridSolution",
    "maxent_gradient",
    "occupancy",
    "path_nll",
    "sample_paths",
    "soft_value_iteration",
]

logger = logging.getLogger(__name__)

#: The 8 moves as ``(d_row, d_col)``: 0 N, 1 NE, 2 E, 3 SE, 4 S, 5 SW, 6 W, 7 NW (row 0 at the top).
MOVES = np.array([(-1, 0), (-1, 1), (0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1)], dtype=np.int64)
MOVES.setflags(write=False)
_MOVE_INDEX = {(int(dr), int(dc)): a for a, (dr, dc) in enumerate(MOVES)}
_TINY = 1e-280  # below this a cell's sum of shifted exponentials may have lost precision to underflow
BACKENDS = ("auto", "numba", "torch")


@dataclass(frozen=True, eq=False)
class GridSolution:
    """Result of :func:`soft_value_iteration` for a batch of ``B`` grids of ``H x W`` cells.

    ``values`` and ``log_policy`` are numpy arrays from the numba backend, torch tensors on the
    input's device from the torch backend; ``converged`` and ``residual`` are numpy arrays.
    """

    values: Any  # [B, H, W] float64: soft values V (the last iterate)
    log_policy: Any  # [B, 8, H, W] float64: log pi(a | s), move a as in MOVES
    iterations: int  # sweeps of the slowest grid
    converged: np.ndarray  # [B] bool: max |V_{k+1} - V_k| < tol reached within max_iter
    residual: np.ndarray  # [B] float64: max |V_{k+1} - V_k| of the last sweep


# ---- numba kernels -----------------------------------------------------------------------------
# exp and log as straight-line arithmetic, so that LLVM vectorises the row loops (numba has no
# vectorised libm here). Both are within 1 ulp on the ranges used (the tests compare with numpy):
# exp: Cody-Waite reduction x = k ln2 + r, |r| <= ln2 / 2, degree-13 Taylor polynomial, 2^k from
# its exponent bits; log: s = 2^k m with m in [1/sqrt2, sqrt2), log m = 2 atanh((m - 1) / (m + 1)).
# No "reassoc" in the fast-math flags: the reductions of the range reduction must stay as written.
_FM = {"nnan", "ninf", "nsz", "contract"}
_LOG2E = 1.4426950408889634
_LN2_HI = 6.93147180369123816490e-01  # fdlibm's split of ln 2 (the high part has trailing zero bits)
_LN2_LO = 1.90821492927058770002e-10
_SHIFTER = 6755399441055744.0  # 1.5 * 2^52: adding it rounds to an integer held in the low bits
_SHIFTER_BITS = int(np.array([_SHIFTER]).view(np.int64)[0])
_TWO52_BITS = 0x4330000000000000  # bits of 2^52: OR-ing a small integer in gives 2^52 + integer
_TWO52 = 4503599627370496.0
_INV_SQRT2_BITS = int(np.array([math.sqrt(0.5)]).view(np.int64)[0])
_EXP_MASK = -(1 << 52)  # 0xFFF0000000000000 as a signed int64: sign and exponent bits
_EXP_FLOOR = -700.0  # exp arguments are clamped here: e^-700 * 8 < _TINY, so only fallback cells see it


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _exp_row(x, out, tf, tb, p):  # pragma: no cover - jitted
    """Write exp(max(x, -700)) of a row into ``out``; ``tf``/``p`` scratch (W,), ``tb`` = tf.view(int64)."""
    n = x.shape[0]
    for j in range(n):
        xx = max(x[j], _EXP_FLOOR)
        t = xx * _LOG2E + _SHIFTER
        tf[j] = t
        k = t - _SHIFTER
        r = xx - k * _LN2_HI - k * _LN2_LO
        q = 1.0 / 6227020800.0
        q = q * r + 1.0 / 479001600.0
        q = q * r + 1.0 / 39916800.0
        q = q * r + 1.0 / 3628800.0
        q = q * r + 1.0 / 362880.0
        q = q * r + 1.0 / 40320.0
        q = q * r + 1.0 / 5040.0
        q = q * r + 1.0 / 720.0
        q = q * r + 1.0 / 120.0
        q = q * r + 1.0 / 24.0
        q = q * r + 1.0 / 6.0
        q = q * r + 0.5
        q = q * r + 1.0
        p[j] = q * r + 1.0
    for j in range(n):
        tb[j] = (tb[j] - _SHIFTER_BITS + 1023) << 52  # 2^k
    for j in range(n):
        out[j] = p[j] * tf[j]


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _log_row(s, sb, kf, kb, mf, mb, out):  # pragma: no cover - jitted
    """Write log(s) of a row of normal positive numbers into ``out``; ``sb``, ``kb``, ``mb`` int64 views."""
    n = s.shape[0]
    for j in range(n):
        # s = 2^k m with m in [1/sqrt2, sqrt2): subtracting the bits of 1/sqrt2 puts k in the top bits
        t = sb[j] - _INV_SQRT2_BITS
        k = t >> 52
        mb[j] = sb[j] - (t & _EXP_MASK)
        kb[j] = (k + 2048) | _TWO52_BITS  # the float 2^52 + k + 2048
    for j in range(n):
        m = mf[j]
        k = kf[j] - (_TWO52 + 2048.0)
        f = (m - 1.0) / (m + 1.0)
        f2 = f * f
        q = 1.0 / 23.0
        q = q * f2 + 1.0 / 21.0
        q = q * f2 + 1.0 / 19.0
        q = q * f2 + 1.0 / 17.0
        q = q * f2 + 1.0 / 15.0
        q = q * f2 + 1.0 / 13.0
        q = q * f2 + 1.0 / 11.0
        q = q * f2 + 1.0 / 9.0
        q = q * f2 + 1.0 / 7.0
        q = q * f2 + 1.0 / 5.0
        q = q * f2 + 1.0 / 3.0
        out[j] = k * _LN2_HI + (k * _LN2_LO + (2.0 * f + 2.0 * f * f2 * q))


@njit(cache=True)
def _fill_exp(v, e, gamma, H, W, x, tf, p):  # pragma: no cover - jitted
    """E = exp(gamma V - c) into the padded ``e`` (border: the exit, exp(-c)); returns the shift c."""
    vmax = 0.0
    for i in range(1, H + 1):
        for j in range(1, W + 1):
            vmax = max(vmax, v[i, j])
    c = gamma * vmax
    ex = math.exp(-c)
    for j in range(W + 2):
        e[0, j] = ex
        e[H + 1, j] = ex
    tb = tf.view(np.int64)
    for i in range(1, H + 1):
        e[i, 0] = ex
        e[i, W + 1] = ex
        for j in range(W):
            x[j] = gamma * v[i, j + 1] - c
        _exp_row(x, e[i, 1 : W + 1], tf, tb, p)
    return c


@njit(cache=True)
def _lse_neighbours(v, i, j, gamma):  # pragma: no cover - jitted
    """Max-shifted log sum_a exp(gamma V(s + m_a)) at padded cell (i, j) (border value 0)."""
    m = -np.inf
    for di in range(-1, 2):
        for dj in range(-1, 2):
            if di != 0 or dj != 0:
                m = max(m, gamma * v[i + di, j + dj])
    acc = 0.0
    for di in range(-1, 2):
        for dj in range(-1, 2):
            if di != 0 or dj != 0:
                acc += math.exp(gamma * v[i + di, j + dj] - m)
    return m + math.log(acc)


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _row_sums(e0, e1, e2, srow):  # pragma: no cover - jitted
    """Sum E over the 8 neighbours of each cell of a row (padded rows above, at, below); return the min."""
    W = srow.shape[0]
    for j in range(W):
        srow[j] = e0[j] + e0[j + 1] + e0[j + 2] + e1[j] + e1[j + 2] + e2[j] + e2[j + 1] + e2[j + 2]
    smin = srow[0]
    for j in range(W):
        smin = min(smin, srow[j])
    if smin <= _TINY:
        for j in range(W):
            srow[j] = max(srow[j], _TINY)  # log stays finite; such cells are redone by the caller
    return smin


@njit(cache=True, fastmath=_FM, error_model="numpy")
def _row_update(r, c, lrow, vold, vnew):  # pragma: no cover - jitted
    """V_new = r + c + log(sum) on a row (``vold``/``vnew`` padded rows); returns max |V_new - V_old|."""
    W = lrow.shape[0]
    res = 0.0
    for j in range(W):
        v = r[j] + c + lrow[j]
        res = max(res, abs(v - vold[j + 1]))
        vnew[j + 1] = v
    return res


@njit(cache=True)
def _sweep(r, vold, vnew, e, gamma, c, H, W, srow, kf, mf, lrow):  # pragma: no cover - jitted
    """One Jacobi sweep V_new = T V_old on one padded grid; returns max |V_new - V_old|."""
    res = 0.0
    sb = srow.view(np.int64)
    kb = kf.view(np.int64)
    mb = mf.view(np.int64)
    for i in range(H):
        smin = _row_sums(e[i], e[i + 1], e[i + 2], srow)
        _log_row(srow, sb, kf, kb, mf, mb, lrow)
        row_res = _row_update(r[i], c, lrow, vold[i + 1], vnew[i + 1])
        if smin <= _TINY:
            # underflow: these cells get the max-shifted log-sum-exp of their old neighbours
            row_res = 0.0
            for j in range(W):
                if srow[j] <= _TINY:
                    vnew[i + 1, j + 1] = r[i, j] + _lse_neighbours(vold, i + 1, j + 1, gamma)
                row_res = max(row_res, abs(vnew[i + 1, j + 1] - vold[i + 1, j + 1]))
        res = max(res, row_res)
    return res


@njit(cache=True, parallel=True)
def _soft_vi_kernel(rewards, gamma, tol, max_iter, values, iterations, residual):  # pragma: no cover
    """Soft VI on each grid of ``rewards`` [B, H, W]; ``values`` [B, H, W] holds V_0 in, V out."""
    B, H, W = rewards.shape
    for b in prange(B):
        buf = np.zeros((2, H + 2, W + 2))  # two padded value grids (border: the exit, value 0)
        e = np.empty((H + 2, W + 2))
        scratch = np.empty((4, W))  # row buffers of the exp and log
        x, tf, p, lrow = scratch[0], scratch[1], scratch[2], scratch[3]
        srow = np.empty(W)
        kf = np.empty(W)
        mf = np.empty(W)
        r = rewards[b]
        for i in range(H):
            for j in range(W):
                buf[0, i + 1, j + 1] = values[b, i, j]
        c = _fill_exp(buf[0], e, gamma, H, W, x, tf, p)
        cur = 0
        res = np.inf
        it = 0
        while it < max_iter:
            res = _sweep(r, buf[cur], buf[1 - cur], e, gamma, c, H, W, srow, kf, mf, lrow)
            cur = 1 - cur
            it += 1
            if res < tol:
                break
            c = _fill_exp(buf[cur], e, gamma, H, W, x, tf, p)
        for i in range(H):
            for j in range(W):
                values[b, i, j] = buf[cur, i + 1, j + 1]
        iterations[b] = it
        residual[b] = res


@njit(cache=True, parallel=True)
def _log_policy_kernel(rewards, values, gamma, moves, out):  # pragma: no cover - jitted
    """Write log pi(a | s) = Q(s, a) - logsumexp_a Q(s, a), Q = r + gamma V(s + m_a), into ``out``."""
    B, H, W = rewards.shape
    for b in prange(B):
        q = np.empty(8)
        for i in range(H):
            for j in range(W):
                m = -np.inf
                for a in range(8):
                    ii = i + moves[a, 0]
                    jj = j + moves[a, 1]
                    nv = 0.0
                    if ii >= 0 and ii < H and jj >= 0 and jj < W:
                        nv = values[b, ii, jj]
                    q[a] = rewards[b, i, j] + gamma * nv
                    if q[a] > m:
                        m = q[a]
                acc = 0.0
                for a in range(8):
                    acc += math.exp(q[a] - m)
                lse = m + math.log(acc)
                for a in range(8):
                    out[b, a, i, j] = q[a] - lse


@njit(cache=True)
def _occupancy_sweep(start, d, dn, pi, gamma, H, W):  # pragma: no cover - jitted
    """One forward sweep dn = start + gamma d P_pi on padded grids; returns max |dn - d|.

    Cell (i, j) gathers from its 8 neighbours: the source of move a is s - m_a, so move N (-1, 0)
    comes from the cell below. Unrolled so that the loop over j vectorises.
    """
    p0, p1, p2, p3, p4, p5, p6, p7 = pi[0], pi[1], pi[2], pi[3], pi[4], pi[5], pi[6], pi[7]
    res = 0.0
    for i in range(1, H + 1):
        for j in range(1, W + 1):
            acc = (
                d[i + 1, j] * p0[i + 1, j]
                + d[i + 1, j - 1] * p1[i + 1, j - 1]
                + d[i, j - 1] * p2[i, j - 1]
                + d[i - 1, j - 1] * p3[i - 1, j - 1]
                + d[i - 1, j] * p4[i - 1, j]
                + d[i - 1, j + 1] * p5[i - 1, j + 1]
                + d[i, j + 1] * p6[i, j + 1]
                + d[i + 1, j + 1] * p7[i + 1, j + 1]
            )
            x = start[i - 1, j - 1] + gamma * acc
            dd = abs(x - d[i, j])
            res = max(res, dd)
            dn[i, j] = x
    return res


@njit(cache=True, parallel=True)
def _occupancy_kernel(log_policy, start, gamma, tol, max_iter, out, iterations, residual):  # pragma: no cover
    """D = sum_k gamma^k start P_pi^k per grid by forward (gathering) sweeps into ``out`` [B, H, W]."""
    B, H, W = start.shape
    for b in prange(B):
        pi = np.zeros((8, H + 2, W + 2))  # pi(a | s) at padded cells; 0 on the border (nothing there)
        for a in range(8):
            for i in range(H):
                for j in range(W):
                    pi[a, i + 1, j + 1] = math.exp(log_policy[b, a, i, j])
        buf = np.zeros((2, H + 2, W + 2))
        for i in range(H):
            for j in range(W):
                buf[0, i + 1, j + 1] = start[b, i, j]
        cur = 0
        res = np.inf
        it = 0
        while it < max_iter:
            res = _occupancy_sweep(start[b], buf[cur], buf[1 - cur], pi, gamma, H, W)
            cur = 1 - cur
            it += 1
            if res < tol:
                break
        for i in range(H):
            for j in range(W):
                out[b, i, j] = buf[cur, i + 1, j + 1]
        iterations[b] = it
        residual[b] = res


# ---- torch implementations ---------------------------------------------------------------------
def _torch() -> Any:
    import torch

    return torch


def _is_tensor(x: Any) -> bool:
    torch = sys.modules.get("torch")
    return torch is not None and isinstance(x, torch.Tensor)


def _check_every(x: Any) -> int:
    # a convergence check is a device-host synchronisation: on CUDA check every 10 sweeps
    return 1 if x.device.type == "cpu" else 10


def _torch_q(r: Any, v: Any, gamma: float, vp: Any, q: Any) -> Any:
    """Q [B, 8, H, W] = r + gamma V(s + m_a) (exit 0), written into ``q``; ``vp`` is a padded scratch."""
    H, W = r.shape[1:]
    vp[:, 1:-1, 1:-1] = v
    for a, (dr, dc) in enumerate(MOVES.tolist()):
        q[:, a].copy_(vp[:, 1 + dr : 1 + dr + H, 1 + dc : 1 + dc + W])
    q.mul_(gamma).add_(r[:, None])
    return q


def _torch_soft_vi(r: Any, gamma: float, tol: float, max_iter: int, v0: Any) -> tuple[Any, Any, int, Any]:
    torch = _torch()
    B, H, W = r.shape
    v = torch.zeros_like(r) if v0 is None else v0.clone()
    vp = torch.zeros((B, H + 2, W + 2), dtype=r.dtype, device=r.device)
    q = torch.empty((B, 8, H, W), dtype=r.dtype, device=r.device)
    every = _check_every(r)
    res = torch.full((B,), math.inf, dtype=r.dtype, device=r.device)
    it = 0
    with torch.no_grad():
        while it < max_iter:
            vn = torch.logsumexp(_torch_q(r, v, gamma, vp, q), dim=1)
            it += 1
            if it % every == 0 or it == max_iter:
                res = (vn - v).abs().amax(dim=(1, 2))
                v = vn
                if bool(((res < tol) | ~torch.isfinite(res)).all()):  # overflowed grids cannot recover
                    break
            else:
                v = vn
        q = _torch_q(r, v, gamma, vp, q)
        log_policy = q - torch.logsumexp(q, dim=1, keepdim=True)
    return v, log_policy, it, res


def _torch_occupancy(
    log_policy: Any, start: Any, gamma: float, tol: float, max_iter: int
) -> tuple[Any, int, Any]:
    torch = _torch()
    B, _, H, W = log_policy.shape
    with torch.no_grad():
        pi = torch.exp(log_policy)
        d = start.clone()
        every = _check_every(pi)
        res = torch.full((B,), math.inf, dtype=pi.dtype, device=pi.device)
        it = 0
        while it < max_iter:
            mp = torch.nn.functional.pad(pi * d[:, None], (1, 1, 1, 1))
            acc = torch.zeros_like(d)
            for a, (dr, dc) in enumerate(MOVES.tolist()):
                acc += mp[:, a, 1 - dr : 1 - dr + H, 1 - dc : 1 - dc + W]
            dn = start + gamma * acc
            it += 1
            if it % every == 0 or it == max_iter:
                res = (dn - d).abs().amax(dim=(1, 2))
                d = dn
                if bool(((res < tol) | ~torch.isfinite(res)).all()):  # diverged grids cannot recover
                    break
            else:
                d = dn
    return d, it, res


# ---- validation --------------------------------------------------------------------------------
def _check_gamma(gamma: Any) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.integer, np.floating)):
        raise CHIRLTypeError(f"gamma must be a float in (0, 1); actual value: {gamma!r}")
    g = float(gamma)
    if not 0.0 < g < 1.0:
        raise ConfigError(
            f"gamma must be in (0, 1) (an infinite horizon needs a discount); actual value: {g}"
        )
    return g


def _check_tol(tol: Any, max_iter: Any) -> tuple[float, int]:
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.integer, np.floating)):
        raise CHIRLTypeError(f"tol must be a positive float; actual value: {tol!r}")
    if not (math.isfinite(float(tol)) and float(tol) > 0):
        raise ConfigError(f"tol must be a positive finite float; actual value: {tol}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)):
        raise CHIRLTypeError(f"max_iter must be an int >= 1; actual value: {max_iter!r}")
    if max_iter < 1:
        raise ConfigError(f"max_iter must be >= 1; actual value: {max_iter}")
    return float(tol), int(max_iter)


def _backend(backend: Any, x: Any) -> str:
    if backend not in BACKENDS:
        raise ConfigError(f"backend must be one of {', '.join(BACKENDS)}; actual value: {backend!r}")
    if backend == "auto":
        return "torch" if _is_tensor(x) and x.device.type == "cuda" else "numba"
    return str(backend)


def _as_numpy(x: Any, name: str) -> np.ndarray:
    if _is_tensor(x):
        x = x.detach().cpu().numpy()
    if not isinstance(x, np.ndarray):
        raise CHIRLTypeError(f"{name} must be a numpy array or a torch tensor; got {type(x).__name__}")
    if x.dtype.kind not in "fiu" or x.dtype == bool:
        raise CHIRLTypeError(f"{name} must hold real numbers; got dtype {x.dtype}")
    return np.ascontiguousarray(x, dtype=np.float64)


def _as_tensor(x: Any, name: str, like: Any = None) -> Any:
    torch = _torch()
    if not _is_tensor(x):
        x = torch.from_numpy(_as_numpy(x, name))
    elif x.dtype.is_complex or x.dtype == torch.bool:
        raise CHIRLTypeError(f"{name} must hold real numbers; got dtype {x.dtype}")
    device = like.device if like is not None else x.device
    return x.detach().to(device=device, dtype=torch.float64).contiguous()


def _finite(x: Any, name: str, *, allow_neg_inf: bool = False) -> None:
    if _is_tensor(x):
        torch = _torch()
        bad = torch.isnan(x) | (x == math.inf) if allow_neg_inf else ~torch.isfinite(x)
        n_bad = int(bad.sum())
    else:
        bad_np = np.isnan(x) | (x == np.inf) if allow_neg_inf else ~np.isfinite(x)
        n_bad = int(bad_np.sum())
    if n_bad:
        raise ConfigError(f"{name} has {n_bad} non-finite entries (NaN or inf)")


def _check_grids(x: Any, name: str, ndim: int) -> None:
    if x.ndim != ndim:
        want = "(B, H, W)" if ndim == 3 else "(B, 8, H, W)"
        raise ConfigError(f"{name} must have shape {want}; got shape {tuple(x.shape)}")
    if ndim == 4 and x.shape[1] != 8:
        raise ConfigError(f"{name} must have 8 moves on axis 1, shape (B, 8, H, W); got {tuple(x.shape)}")
    if min(x.shape) < 1:
        raise ConfigError(f"{name} must not be empty; got shape {tuple(x.shape)}")


def _prepare(x: Any, name: str, ndim: int, backend: str, like: Any = None) -> Any:
    arr = _as_tensor(x, name, like) if backend == "torch" else _as_numpy(x, name)
    _check_grids(arr, name, ndim)
    _finite(arr, name, allow_neg_inf=ndim == 4)
    return arr


def _check_log_policy(lp: np.ndarray, name: str = "log_policy") -> None:
    """Refuse NaN or ``+inf`` entries (as :func:`occupancy`), and cells whose 8 moves are all ``-inf``."""
    _finite(lp, name, allow_neg_inf=True)
    dead = ~np.isfinite(lp).any(axis=1)  # [B, H, W]: every move -inf, pi(. | s) sums to 0
    if dead.any():
        b, i, j = (int(k) for k in np.argwhere(dead)[0])
        raise ConfigError(
            f"{name} has {int(dead.sum())} cell(s) where every move has log-probability -inf (no move "
            f"possible), the first grid {b} cell ({i}, {j}); each cell needs a finite log pi(a | s)"
        )


def _nonfinite_grids(x: Any) -> np.ndarray:
    """[B] bool: the grids of ``x`` ([B, ...], numpy or torch) holding NaN or an infinity."""
    if _is_tensor(x):
        torch = _torch()
        return (~torch.isfinite(x)).flatten(1).any(dim=1).cpu().numpy()
    return ~np.isfinite(x.reshape(x.shape[0], -1)).all(axis=1)


def _grid_list(bad: np.ndarray) -> str:
    idx = np.flatnonzero(bad)
    return ", ".join(map(str, idx[:10].tolist())) + (" ..." if idx.size > 10 else "")


def _overflow_message(rewards: Any, bad: np.ndarray, gamma: float) -> str:
    rmax = float(rewards.abs().max()) if _is_tensor(rewards) else float(np.abs(rewards).max())
    return (
        f"the soft values of {int(bad.sum())} of {bad.size} grids overflowed float64 (grids "
        f"{_grid_list(bad)}; max |reward| {rmax:.3g}, gamma {gamma}): the rewards are too large for the "
        "discount (|r| / (1 - gamma) must stay below ~1.8e308): rescale them"
    )


def _report(
    what: str,
    converged: np.ndarray,
    residual: np.ndarray,
    iterations: int,
    tol: float,
    overflow: str | None = None,
) -> None:
    """Log grids that did not converge; ``overflow``: why some went non-finite (logged instead)."""
    if overflow is not None:
        logger.warning("%s: %s; reported as not converged (residual nan)", what, overflow)
        return
    if not converged.all():
        bad = np.flatnonzero(~converged)
        logger.warning(
            "%s: %d of %d grids did not converge in %d sweeps (max residual %.3g >= tol %.3g; grids %s)",
            what,
            bad.size,
            converged.size,
            iterations,
            float(residual.max()),
            tol,
            ", ".join(map(str, bad[:10].tolist())) + (" ..." if bad.size > 10 else ""),
        )


# ---- public functions --------------------------------------------------------------------------
def soft_value_iteration(
    rewards: Any,
    gamma: float = 0.95,
    *,
    tol: float = 1e-8,
    max_iter: int = 10_000,
    backend: str = "auto",
    values0: Any = None,
) -> GridSolution:
    """Soft values and the soft policy of a batch of 8-connected grid MDPs (module docstring).

    Parameters
    ----------
    rewards : float array or tensor, shape (B, H, W)
        State rewards ``r(s)`` of each grid (finite).
    gamma : float
        Discount in (0, 1).
    tol : float
        Stop once ``max_s |V_{k+1} - V_k| < tol`` on every grid (each grid stops on its own in the
        numba kernel); the values are then within ``gamma / (1 - gamma) * tol`` of the fixed point.
    max_iter : int
        Sweeps at most. Grids still above ``tol`` are reported in ``converged`` and ``residual``
        and logged as a warning.
    backend : {"auto", "numba", "torch"}
        ``"numba"``: the CPU kernel (numpy results; a tensor input is copied to the host).
        ``"torch"``: tensor sweeps on the input's device (CPU for a numpy input; torch results).
        ``"auto"``: torch for a CUDA tensor, numba otherwise.
    values0 : float array or tensor, shape (B, H, W), optional
        Start of the sweeps instead of 0 (e.g. the previous epoch's values): fewer sweeps, the same
        stopping rule.

    Returns
    -------
    GridSolution
        ``values`` [B, H, W], ``log_policy`` [B, 8, H, W], ``iterations``, ``converged`` [B],
        ``residual`` [B].
    """
    g = _check_gamma(gamma)
    tol_f, n_iter = _check_tol(tol, max_iter)
    be = _backend(backend, rewards)
    r = _prepare(rewards, "rewards", 3, be)
    v0 = None
    if values0 is not None:
        v0 = _prepare(values0, "values0", 3, be, like=r)
        if tuple(v0.shape) != tuple(r.shape):
            raise ConfigError(f"values0 has shape {tuple(v0.shape)}; rewards have {tuple(r.shape)}")
    B = r.shape[0]
    if be == "torch":
        v, log_policy, it, res_t = _torch_soft_vi(r, g, tol_f, n_iter, v0)
        residual = res_t.detach().cpu().numpy().astype(np.float64)
        iterations = it
    else:
        start_numba_threads()  # a parallel launch outside hmdp's solvers: keep torch's thread count
        v = np.zeros_like(r) if v0 is None else v0.copy()
        its = np.zeros(B, dtype=np.int64)
        residual = np.zeros(B)
        _soft_vi_kernel(r, g, tol_f, n_iter, v, its, residual)
        log_policy = np.empty((B, 8, *r.shape[1:]))
        _log_policy_kernel(r, v, g, MOVES, log_policy)
        iterations = int(its.max())
    # values beyond float64 (inf, then NaN in the policy): the numba kernel's residual is undefined
    # there (it came out as 0, "converged"), so every backend reports such grids here
    bad = _nonfinite_grids(v) | _nonfinite_grids(log_policy)
    overflow = None
    if bad.any():
        residual = residual.copy()
        residual[bad] = np.nan
        overflow = _overflow_message(r, bad, g)
    converged = residual < tol_f
    _report("soft value iteration", converged, residual, iterations, tol_f, overflow)
    return GridSolution(v, log_policy, iterations, converged, residual)


def occupancy(
    log_policy: Any,
    start: Any,
    gamma: float = 0.95,
    *,
    tol: float = 1e-10,
    max_iter: int = 10_000,
    backend: str = "auto",
) -> Any:
    """Discounted state occupancy ``D = sum_k gamma^k start P_pi^k`` of each grid.

    Parameters
    ----------
    log_policy : float array or tensor, shape (B, 8, H, W)
        ``log pi(a | s)`` (e.g. :attr:`GridSolution.log_policy`); ``-inf`` allowed.
    start : float array or tensor, shape (B, H, W)
        Start weights ``mu`` (nonnegative in the MaxEnt gradient; ``D`` is linear in them).
    gamma : float
        Discount in (0, 1).
    tol, max_iter : float, int
        Forward sweeps until ``max |D_{k+1} - D_k| < tol`` on every grid, at most ``max_iter``
        (non-convergence logged as a warning).
    backend : {"auto", "numba", "torch"}
        As in :func:`soft_value_iteration`, chosen by ``log_policy``.

    Returns
    -------
    float array (numba) or tensor (torch), shape (B, H, W)
        ``D``; mass that leaves the grid is not counted.
    """
    g = _check_gamma(gamma)
    tol_f, n_iter = _check_tol(tol, max_iter)
    be = _backend(backend, log_policy)
    lp = _prepare(log_policy, "log_policy", 4, be)
    st = _prepare(start, "start", 3, be, like=lp)
    if tuple(st.shape) != (lp.shape[0], *lp.shape[2:]):
        raise ConfigError(f"start has shape {tuple(st.shape)}; log_policy {tuple(lp.shape)} needs (B, H, W)")
    if be == "torch":
        d, iterations, res_t = _torch_occupancy(lp, st, g, tol_f, n_iter)
        residual = res_t.detach().cpu().numpy().astype(np.float64)
    else:
        start_numba_threads()
        B = lp.shape[0]
        d = np.empty_like(st)
        its = np.zeros(B, dtype=np.int64)
        residual = np.zeros(B)
        _occupancy_kernel(lp, st, g, tol_f, n_iter, d, its, residual)
        iterations = int(its.max())
    bad = _nonfinite_grids(d)  # diverged: the numba kernel's residual is undefined there (it read 0)
    overflow = None
    if bad.any():
        residual = residual.copy()
        residual[bad] = np.nan
        overflow = (
            f"D of {int(bad.sum())} of {bad.size} grids diverged to non-finite values (grids "
            f"{_grid_list(bad)}): the policy exp(log_policy) must sum to at most 1 over the 8 moves "
            "of each cell (e.g. a GridSolution's log_policy)"
        )
    _report("occupancy", residual < tol_f, residual, iterations, tol_f, overflow)
    return d


def _check_path(p: Any, where: str, H: int, W: int) -> np.ndarray:
    if _is_tensor(p):
        p = p.detach().cpu().numpy()
    if not isinstance(p, np.ndarray):
        p = np.asarray(p)
    if p.dtype.kind not in "iu":
        raise CHIRLTypeError(
            f"{where}: a path must be an integer array (L, 2) of (row, col); got dtype {p.dtype}"
        )
    if p.ndim != 2 or p.shape[1] != 2 or p.shape[0] < 2:
        raise ConfigError(f"{where}: a path must have shape (L, 2) with L >= 2; got shape {p.shape}")
    p = p.astype(np.int64)
    inside = (p[:, 0] >= 0) & (p[:, 0] < H) & (p[:, 1] >= 0) & (p[:, 1] < W)
    out = np.flatnonzero(~inside[:-1])
    if out.size:
        t = int(out[0])
        raise ConfigError(f"{where} step {t}: cell {tuple(p[t].tolist())} is outside the {H} x {W} grid")
    if inside[-1]:
        raise ConfigError(
            f"{where} step {p.shape[0] - 1}: the last cell {tuple(p[-1].tolist())} must be one move "
            f"outside the {H} x {W} grid (the exit)"
        )
    steps = np.abs(np.diff(p, axis=0)).max(axis=1)
    bad = np.flatnonzero(steps != 1)
    if bad.size:
        t = int(bad[0]) + 1
        raise ConfigError(
            f"{where} step {t}: {tuple(p[t - 1].tolist())} -> {tuple(p[t].tolist())} is not one of the "
            "8 moves (consecutive cells must be 8-neighbours)"
        )
    return p


def _paths_per_grid(paths: Any, B: int, H: int, W: int) -> list[list[np.ndarray]]:
    """Validate the paths of each grid: an array (L, 2) is one path, a list or tuple holds several."""
    if isinstance(paths, np.ndarray) or _is_tensor(paths) or not isinstance(paths, Sequence):
        raise CHIRLTypeError(f"paths must be a sequence with one entry per grid; got {type(paths).__name__}")
    if len(paths) != B:
        raise ConfigError(f"paths has {len(paths)} entries; there are {B} grids")
    out = []
    for b, item in enumerate(paths):
        if isinstance(item, (list, tuple)):
            out.append([_check_path(p, f"paths[{b}][{k}]", H, W) for k, p in enumerate(item)])
        else:
            out.append([_check_path(item, f"paths[{b}]", H, W)])
    return out


def _moves_of(p: np.ndarray) -> np.ndarray:
    d = np.diff(p, axis=0)
    return np.array([_MOVE_INDEX[(int(dr), int(dc))] for dr, dc in d], dtype=np.int64)


def path_nll(log_policy: Any, paths: Any) -> Any:
    """Negative log-likelihood ``-sum_t log pi(a_t | s_t)`` of the paths of each grid, exit move included.

    Parameters
    ----------
    log_policy : float array or tensor, shape (B, 8, H, W)
    paths : sequence of length B
        Per grid an int array (L, 2) of (row, col), or a list/tuple of such arrays (their NLLs
        summed). Consecutive cells are 8-neighbours; the last cell is one move outside the grid.

    Returns
    -------
    float array (or tensor on log_policy's device), shape (B,)
        In nats.
    """
    tensor = _is_tensor(log_policy)
    lp = _as_numpy(log_policy, "log_policy")
    _check_grids(lp, "log_policy", 4)
    _check_log_policy(lp)
    B, _, H, W = lp.shape
    per = _paths_per_grid(paths, B, H, W)
    nll = np.zeros(B)
    for b, ps in enumerate(per):
        for p in ps:
            nll[b] -= lp[b, _moves_of(p), p[:-1, 0], p[:-1, 1]].sum()
    if tensor:
        return _torch().from_numpy(nll).to(log_policy.device)
    return nll


def _demo_weights(
    per: list[list[np.ndarray]], B: int, H: int, W: int, gamma: float
) -> tuple[np.ndarray, np.ndarray]:
    counts = np.zeros((B, H, W))
    mu = np.zeros((B, H, W))
    for b, ps in enumerate(per):
        for p in ps:
            cells = p[:-1]
            np.add.at(counts[b], (cells[:, 0], cells[:, 1]), 1.0)
            mu[b, cells[0, 0], cells[0, 1]] += 1.0
            np.add.at(mu[b], (cells[1:, 0], cells[1:, 1]), 1.0 - gamma)
    return counts, mu


def maxent_gradient(
    rewards: Any,
    paths: Any,
    gamma: float = 0.95,
    *,
    tol: float = 1e-8,
    max_iter: int = 10_000,
    occupancy_tol: float = 1e-10,
    backend: str = "auto",
) -> tuple[Any, Any]:
    """NLL of the demonstrations and its exact gradient with respect to the rewards, per grid.

    With ``V(exit) = 0``, ``log pi(a_t | s_t) = r(s_t) + gamma V(s_{t+1}) - V(s_t)``, so a path
    ``s_0 .. s_{L-1}`` (``s_{L-1}`` the exit) has

        nll = -sum_{t<L-1} r(s_t) + V(s_0) + (1 - gamma) sum_{1<=t<L-1} V(s_t).

    From ``V(s) = log sum_a exp(r(s) + gamma V(s + m_a))``, ``dV(s)/dr = delta_s + gamma sum_a
    pi(a | s) dV(s + m_a)/dr``: ``dV(s)/dr = D_{delta_s}``, the discounted occupancy from ``s``
    (:func:`occupancy`). Occupancy is linear in its start, hence

        d nll / d r = D_mu - counts,  mu = delta_{s_0} + (1 - gamma) sum_{1<=t<L-1} delta_{s_t},

    ``counts(x)`` the visits of the path's in-grid cells to ``x``. Several paths on one grid add
    their ``nll``, ``mu`` and ``counts``: one soft value iteration and one occupancy pass per grid.

    Parameters
    ----------
    rewards : float array or tensor, shape (B, H, W)
    paths : sequence of length B
        As in :func:`path_nll` (an (L, 2) int array per grid, or a list of them).
    gamma : float
    tol, max_iter : float, int
        Of the soft value iteration (the occupancy uses ``occupancy_tol`` and ``max_iter``).
    occupancy_tol : float
    backend : {"auto", "numba", "torch"}
        As in :func:`soft_value_iteration`.

    Returns
    -------
    nll : float array or tensor, shape (B,)
    grad : float array or tensor, shape (B, H, W)
        ``d nll / d rewards`` (numpy from numba, tensors on the input's device from torch).
    """
    g = _check_gamma(gamma)
    be = _backend(backend, rewards)
    r = _prepare(rewards, "rewards", 3, be)
    B, H, W = r.shape
    per = _paths_per_grid(paths, B, H, W)
    sol = soft_value_iteration(r, g, tol=tol, max_iter=max_iter, backend=be)
    bad = _nonfinite_grids(sol.values) | _nonfinite_grids(sol.log_policy)
    if bad.any():
        raise ConfigError(f"maxent_gradient: rewards: {_overflow_message(r, bad, g)}")
    counts, mu = _demo_weights(per, B, H, W, g)
    nll = path_nll(sol.log_policy, per)
    d = occupancy(sol.log_policy, mu, g, tol=occupancy_tol, max_iter=max_iter, backend=be)
    if be == "torch":
        return nll, d - _torch().from_numpy(counts).to(d.device)
    return nll, d - counts


def sample_paths(
    log_policy: Any,
    starts: Any,
    n: int,
    *,
    seed: np.random.Generator | int | None,
    max_steps: int = 256,
) -> list[list[np.ndarray]]:
    """Sample ``n`` paths per grid from the soft policy, each until it exits or after ``max_steps`` moves.

    Parameters
    ----------
    log_policy : float array or tensor, shape (B, 8, H, W)
    starts : int array, shape (B, 2)
        Start cell (row, col) of each grid, inside it.
    n : int
        Paths per grid.
    seed : numpy Generator, int or None
        Randomness (the same seed gives the same paths).
    max_steps : int
        Moves at most; a path cut there does not end outside the grid.

    Returns
    -------
    list (B) of list (n) of int64 arrays (L, 2)
        (row, col) per step, ``L <= max_steps + 1``; the last cell is outside the grid when the
        path exited (the path convention of :func:`path_nll`).
    """
    lp = _as_numpy(log_policy, "log_policy")
    _check_grids(lp, "log_policy", 4)
    _check_log_policy(lp)
    B, _, H, W = lp.shape
    st = np.asarray(starts.detach().cpu().numpy() if _is_tensor(starts) else starts)
    if st.dtype.kind not in "iu":
        raise CHIRLTypeError(f"starts must be an int array (B, 2); got dtype {st.dtype}")
    if st.shape != (B, 2):
        raise ConfigError(f"starts must have shape ({B}, 2); got {st.shape}")
    if ((st < 0) | (st >= np.array([H, W]))).any():
        raise ConfigError(f"starts must be cells inside the {H} x {W} grid; got {st.tolist()}")
    for name, val, low in (("n", n, 1), ("max_steps", max_steps, 1)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)):
            raise CHIRLTypeError(f"{name} must be an int; actual value: {val!r}")
        if val < low:
            raise ConfigError(f"{name} must be >= {low}; actual value: {val}")
    rng = rng_of(seed, "seed")
    cdf = np.cumsum(np.exp(lp), axis=1)
    out: list[list[np.ndarray]] = []
    for b in range(B):
        hist = np.empty((max_steps + 1, n, 2), dtype=np.int64)
        hist[0] = st[b]
        length = np.full(n, max_steps + 1, dtype=np.int64)
        pos = np.repeat(st[b][None].astype(np.int64), n, axis=0)
        active = np.ones(n, dtype=bool)
        for t in range(1, max_steps + 1):
            idx = np.flatnonzero(active)
            if idx.size == 0:
                break
            c = cdf[b, :, pos[idx, 0], pos[idx, 1]]  # [k, 8]
            u = rng.random(idx.size) * c[:, -1]
            a = np.minimum((u[:, None] >= c).sum(axis=1), 7)
            pos[idx] += MOVES[a]
            hist[t] = pos
            left = (pos[idx, 0] < 0) | (pos[idx, 0] >= H) | (pos[idx, 1] < 0) | (pos[idx, 1] >= W)
            length[idx[left]] = t + 1
            active[idx[left]] = False
        out.append([hist[: length[k], k].copy() for k in range(n)])
    return out
