"""Shared plumbing of the flat solvers: model preparation, argument checks, error bounds.

Stopping rule (all iterative solvers; proof sketch)
---------------------------------------------------
Write ``N`` for the non-terminal states, ``rho(s, a) = sum_{s' in N} W(s, a, s')`` for
the weight a pair keeps inside ``N`` and ``rho_lo <= rho(s, a) <= rho_hi`` over the
available non-terminal pairs. After a Jacobi sweep ``V' = T V`` let ``d = V' - V``
(0 at terminal states) and ``m = min_N d``, ``M = max_N d``. For every policy ``P``
built from available pairs, ``P^k 1_N >= rho_lo^k`` and ``<= rho_hi^k`` on ``N``, so
``c_lo = rho_lo / (1 - rho_lo) <= sum_{k>=1} P^k 1_N <= c_hi = rho_hi / (1 - rho_hi)``.

- Lower side: with ``pi'`` greedy for ``V``, ``V* >= V^{pi'} = V' + sum_{k>=1} P'^k d``.
- Upper side: ``V* - V' = T V* - T V <= P*(V* - V)``, hence
  ``V* - V' <= (I - P*)^{-1} P* d = sum_{k>=1} P*^k d``.

Both sums lie between ``m`` and ``M`` times ``sum_k P^k 1_N``, so on ``N``

    lo = m * (c_hi if m < 0 else c_lo)  <=  V* - V'  <=  hi = M * (c_hi if M > 0 else c_lo),

a two-sided form of MacQueen's (1966) bounds (Puterman 1994, section 6.6.3) that
stays correct when rows sum to less than gamma (terminal states, macro actions).
The solvers return ``V' + (lo + hi) / 2`` on ``N`` (a constant shift) with the
guarantee ``||values - V*||_inf <= (hi - lo) / 2``, and stop once that is ``<= tol``.
On a model whose rows all keep exactly gamma (no terminal states) the bound only
needs the *span* of ``d`` to shrink, which it does much faster than ``||d||_inf``.

Nothing above depends on how ``V`` was reached: the bounds hold after one sweep from any
start, so warm starts (``values0=``) keep the guarantee and only change the sweep count.

The same argument holds for the soft (log-sum-exp) operator, which is convex in
``Q`` with gradient the soft policy: ``P_{pi'} (V* - V) <= T V* - T V <= P_{pi*} (V* - V)``,
and for a fixed policy (there ``V' - V^pi`` is exactly ``sum_k P^k d``).

Gauss-Seidel sweeps use the sup-norm contraction bound instead:
``||V' - V*||_inf <= rho_hi / (1 - rho_hi) ||V' - V||_inf``.

Rounding. The argument above is exact arithmetic on the computed ``d``; a float64 sweep
computes ``T V`` only to within ``delta``, so the bounds widen by it: ``d`` lies in
``[m - delta, M + delta]`` and ``V'`` is within ``delta`` of ``T V``, hence the bound
grows by about ``delta / (1 - rho_hi)``, the *floor* below which no ``tol`` can be
certified. A backup is a sum of ``k + 1`` rounded terms (the reward and ``k`` products
``W(s, a, s') V(s')``, each weight itself a rounded ``gamma * T``), so by the standard
dot-product bound (Higham 2002, section 3.1) ``delta <= gamma_{k+2} (max |r| + max |V|)``
plus ``2 u max |V|`` for the difference ``d`` and the final shift, with ``u = 2^-53``,
``gamma_n = n u / (1 - n u)`` and ``k`` the longest row (:func:`rounding_error`; the soft
backup adds its log-sum-exp's rounding). The solvers add it once the exact-arithmetic bound
meets ``tol`` (one pass over ``V``), and stop without convergence, saying so, when the
floor is half of ``tol`` or more: at gamma = 0.999 with ``|V|`` near 1,000 it is about 1e-8.

Undiscounted rows (``rho_hi = 1``, gamma = 1 with proper termination): no
contraction modulus exists. The solvers then stop when ``||d||_inf * n' <= tol``,
where ``n' = max_s sum_{k>=1} P'^k 1_N`` is the greedy (or current) policy's
expected number of further non-terminal steps, from a sparse solve. This
certifies the lower side: ``V^{pi'} >= V' - tol``, so the returned policy is within
``tol`` of the returned values and ``values <= V* + tol``. The upper side
``values >= V* - tol`` holds when the optimal policy's expected number of steps is
at most ``n'`` (in particular once the greedy policy is optimal); it is not
certified in general. The rounding term enters as ``(||d||_inf + delta) * n' + delta``.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import warnings
import weakref
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import numba
import numpy as np
import scipy.sparse as sp

from hmdp._csr import reachable_from
from hmdp._errors import (
    ConvergenceError,
    ConvergenceWarning,
    ModelError,
    ModelTypeError,
    ValueOverflowWarning,
)
from hmdp._mdp import TabularMDP
from hmdp._smdp import SMDP
from hmdp.solvers import _kernels as K
from hmdp.solvers._openmp import start_numba_threads
from hmdp.solvers._prefetch import scattered

logger = logging.getLogger("hmdp.solvers")

#: rows keeping at least this much weight are treated as undiscounted (gamma = 1)
UNDISCOUNTED = 1.0 - 1e-12
_ROW_TOL = 1e-9
#: below this many states, or on one thread, kernels run serially (no parallel launch)
PARALLEL_MIN_STATES = 20_000
#: exact policy solves (evaluation, occupancy) up to this many states may use a dense LU
#: (``numpy.linalg.solve``, ~0.1 ms at 100 states) instead of scipy's sparse SuperLU, whose
#: fixed cost is ~0.3 ms and which fills in on random models with many successors
DENSE_MAX_STATES = 1024
#: ... but only when the model is small or its rows are dense: a dense LU of 1024 states costs
#: ~40 ms on one thread and, through threaded BLAS, ~300 ms while another process holds a core,
#: against ~1.5 ms for SuperLU on a grid-world's policy matrix (JctNav, 8,000 non-zeros)
DENSE_ALWAYS_STATES = 128
DENSE_MIN_FILL = 1.0 / 16


@dataclass(frozen=True, eq=False)
class Prepared:
    """An SMDP's arrays in kernel dtypes, validated, with row statistics."""

    indptr: np.ndarray  # [S*A + 1] int64
    indices: np.ndarray  # [nnz] int32
    weights: np.ndarray  # [nnz] float64
    rewards: np.ndarray  # [S, A] float64
    terminal: np.ndarray  # [S] bool
    terminal_values: np.ndarray  # [S] float64
    available: np.ndarray  # [S, A] bool
    rmask: np.ndarray  # [S, A] float64: rewards, -inf at unavailable and terminal pairs
    total: np.ndarray  # [S, A] row sums of W
    live: np.ndarray  # [S, A] row weight into non-terminal states
    rho_lo: float  # min live over available non-terminal pairs
    rho_hi: float  # max live over available non-terminal pairs
    lazy: dict[str, Any] = field(default_factory=dict)  # derived data computed on demand (gs_order)

    @property
    def n_states(self) -> int:
        """Number of states."""
        return int(self.rewards.shape[0])

    @property
    def n_actions(self) -> int:
        """Number of actions."""
        return int(self.rewards.shape[1])

    @property
    def n_chunks(self) -> int:
        """Number of state chunks the parallel kernels use (independent of the thread count)."""
        return max(1, min(256, self.n_states // 1024))

    @property
    def scattered(self) -> bool:
        """Whether the hard sweeps prefetch (:func:`hmdp.solvers._prefetch.scattered`; decided once)."""
        got = self.lazy.get("scattered")
        if got is None:
            got = self.lazy["scattered"] = scattered(self.indptr, self.indices, self.n_actions)
        return bool(got)

    @property
    def hard_args(self) -> tuple[np.ndarray, ...]:
        """The arrays the hard (max) kernels take first: indptr, indices, weights, rmask, terminal, tv."""
        return (self.indptr, self.indices, self.weights, self.rmask, self.terminal, self.terminal_values)

    @property
    def active(self) -> np.ndarray:
        """Available non-terminal pairs, [S, A] bool."""
        return self.available & ~self.terminal[:, None]

    def gs_order(self) -> np.ndarray:
        """States by breadth-first distance to the terminal states (reverse transitions), [S] int64.

        Terminal states first, then the states one step away, and so on (index order within
        a level); states that cannot reach a terminal state come last. Gauss-Seidel in this
        order carries the terminal values back along shortest paths within one sweep.
        """
        hit = self.lazy.get("gs_order")
        if hit is not None:
            return hit
        S, A = self.n_states, self.n_actions
        W = self.weight_matrix().tocoo()
        keep = self.active.reshape(-1)[W.row] & (W.data > 0)
        # reversed state graph: an edge s' -> s for every weight W(s, a, s') > 0
        G = sp.csr_matrix(
            (np.ones(int(keep.sum())), (W.col[keep], W.row[keep] // A)), shape=(S, S), dtype=np.float64
        )
        seeds = np.flatnonzero(self.terminal).astype(np.int64)
        dist = K.bfs_levels(G.indptr.astype(np.int64), G.indices.astype(np.int64), seeds, S)
        out = np.ascontiguousarray(np.argsort(dist, kind="stable").astype(np.int64))
        self.lazy["gs_order"] = out
        return out

    def lower_bound(self) -> float:
        """Return a lower bound of V*: ``min(0, r_min) / (1 - rho_hi) + min(0, tv_min)``.

        Every trajectory collects at least ``min(0, r_min)`` per (discounted) step and one
        terminal value at most once.
        """
        act = self.active
        r_min = min(0.0, float(self.rmask[act].min())) if act.any() else 0.0
        tv_min = min(0.0, float(self.terminal_values.min()))
        return r_min / (1.0 - self.rho_hi) + tv_min

    def weight_matrix(self) -> sp.csr_matrix:
        """W as CSR, shape (S*A, S)."""
        S, A = self.n_states, self.n_actions
        return sp.csr_matrix((self.weights, self.indices, self.indptr), shape=(S * A, S))


#: validated kernel arrays per SMDP object (weak keys: an entry goes with its model; Prepared
#: must not refer back to the SMDP object itself, or the entry would never be freed)
_CACHE: weakref.WeakKeyDictionary[Any, Prepared] = weakref.WeakKeyDictionary()


def prepare(model: Any) -> Prepared:
    """Validate a :class:`TabularMDP` or :class:`SMDP` once and cache its kernel arrays."""
    if isinstance(model, TabularMDP):
        smdp = model.to_smdp()
    elif isinstance(model, SMDP):
        smdp = model
    else:
        raise ModelTypeError(f"model must be a TabularMDP or an SMDP; got {type(model).__name__}")
    hit = _CACHE.get(smdp)
    if hit is not None:
        return hit
    prep = _prepare(smdp)
    _CACHE[smdp] = prep
    return prep


def _prepare(smdp: SMDP) -> Prepared:
    # An SMDP is validated when it is built (hmdp._smdp; the hierarchy's own models on this first
    # use) and its arrays cannot change after, so nothing is checked again here: this only derives
    # the kernels' row statistics. The
    # writable arrays behind its read-only fields go to the kernels (one numba specialization).
    k = smdp._checked()
    R, term, avail = k.rewards, k.terminal, k.available
    if R.shape[0] == 0 or R.shape[1] == 0:
        raise ModelError(f"SMDP rewards must have shape (S, A) with S, A >= 1; got {R.shape}")
    total, live = k.total, k.live
    active = avail & ~term[:, None]
    if active.any():
        lv = live[active]
        rho_lo, rho_hi = float(lv.min()), float(min(lv.max(), 1.0))
    else:
        rho_lo = rho_hi = 0.0
    return Prepared(
        indptr=k.indptr,
        indices=k.indices,
        weights=k.weights,
        rewards=R,
        terminal=term,
        terminal_values=k.terminal_values,
        available=avail,
        rmask=np.where(active, R, -np.inf),
        total=total,
        live=live,
        rho_lo=rho_lo,
        rho_hi=rho_hi,
    )


def use_parallel(prep: Prepared) -> bool:
    """Whether the parallel wrappers pay off: enough states and more than one numba thread."""
    if prep.n_states < PARALLEL_MIN_STATES:
        return False
    start_numba_threads()
    return numba.get_num_threads() > 1


def chunked(prep: Prepared, serial: Any, par: Any, *args: Any) -> tuple[float, float]:
    """Run a range kernel over all states, serially or over chunks in parallel; (min, max) of its change.

    ``serial(*args, lo, hi)`` returns ``(min, max)``; ``par(*args, n_chunks, min_out, max_out)``
    writes them per chunk. Both compute every state the same way, so results agree exactly.
    """
    if use_parallel(prep):
        nc = prep.n_chunks
        lo, hi = np.empty(nc), np.empty(nc)
        par(*args, nc, lo, hi)
        return float(lo.min()), float(hi.max())
    a, b = serial(*args, 0, prep.n_states)
    return float(a), float(b)


def chunked_map(prep: Prepared, serial: Any, par: Any, *args: Any) -> None:
    """Like :func:`chunked` for kernels without a reduction."""
    if use_parallel(prep):
        par(*args, prep.n_chunks)
    else:
        serial(*args, 0, prep.n_states)


# ---- arguments ----------------------------------------------------------------------------------
def check_tol(tol: Any, max_iter: Any) -> tuple[float, int]:
    """Validate ``tol >= 0`` (finite) and ``max_iter >= 1``."""
    if isinstance(tol, bool) or not isinstance(tol, (int, float, np.integer, np.floating)):
        raise ModelTypeError(f"tol must be a number; got {type(tol).__name__}")
    if not (np.isfinite(tol) and tol >= 0):
        raise ModelError(f"tol must be finite and >= 0; got {tol!r}")
    if isinstance(max_iter, bool) or not isinstance(max_iter, (int, np.integer)):
        raise ModelTypeError(f"max_iter must be an int; got {type(max_iter).__name__}")
    if max_iter < 1:
        raise ModelError(f"max_iter must be >= 1; got {max_iter}")
    return float(tol), int(max_iter)


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> str:
    """Validate a string option."""
    if value not in choices:
        raise ModelError(f"{name} must be one of {', '.join(map(repr, choices))}; got {value!r}")
    return str(value)


def max_threads() -> int:
    """Return the most threads the solvers' kernels can run on in this process.

    Returns
    -------
    int
        numba's thread pool size (``NUMBA_NUM_THREADS``, fixed when numba starts: the
        number of CPUs unless that variable is set); the upper limit of ``n_threads``.
    """
    return int(numba.config.NUMBA_NUM_THREADS)  # type: ignore[attr-defined]  # set at import


@contextlib.contextmanager
def threads(n_threads: int | None) -> Iterator[None]:
    """Run the enclosed kernels on ``n_threads`` numba threads (all by default).

    The context manager behind every solver's ``n_threads`` argument; use it directly to limit
    a whole block of solves (a benchmark cell beside others on one machine). The previous
    setting is restored on exit.

    Parameters
    ----------
    n_threads : int or None
        Threads in [1, :func:`max_threads`]; None leaves the current setting.

    Raises
    ------
    ModelTypeError
        ``n_threads`` is not an int or None.
    ModelError
        ``n_threads`` outside [1, :func:`max_threads`].
    """
    if n_threads is None:
        yield
        return
    if isinstance(n_threads, bool) or not isinstance(n_threads, (int, np.integer)):
        raise ModelTypeError(f"n_threads must be an int or None; got {type(n_threads).__name__}")
    limit = max_threads()
    if not 1 <= n_threads <= limit:
        raise ModelError(f"n_threads must lie in [1, {limit}] on this machine; got {n_threads}")
    start_numba_threads()
    old = numba.get_num_threads()
    if old == n_threads:  # set_num_threads takes numba's launch lock: ~10 us, a small leaf's solve
        yield
        return
    numba.set_num_threads(int(n_threads))
    try:
        yield
    finally:
        numba.set_num_threads(old)


def check_vector(x: Any, n: int, name: str) -> np.ndarray:
    """Return ``x`` as a finite float vector of shape (n,) (a copy)."""
    arr = np.array(x, dtype=np.float64)
    if arr.shape != (n,):
        raise ModelError(f"{name} must have shape ({n},); got {arr.shape}")
    bad = ~np.isfinite(arr)
    if bad.any():
        s = int(np.flatnonzero(bad)[0])
        raise ModelError(f"{name}[{s}] is {float(arr[s])!r}; entries must be finite")
    return arr


def not_converged(
    what: str, iterations: int, bound: float, tol: float, strict: bool, floor: float = 0.0
) -> None:
    """Warn, or raise with ``strict``, that ``what`` stopped at its iteration limit.

    ``2 * floor >= tol``: it stopped because float64 rounding keeps the bound above ``tol`` (:func:`settle`).
    """
    if 2.0 * floor >= tol > 0:
        msg = (
            f"{what} stopped after {iterations} iterations: tol={tol:g} is below what float64 can "
            f"guarantee on this model, about {floor:.3g} (one sweep's rounding, which grows with "
            f"max |V| and the longest row, over 1 - gamma); error bound {bound:.3g}, the closest "
            f"float64 gets; use tol >= {2 * floor:.2g}"
        )
    else:
        msg = (
            f"{what} stopped after {iterations} iterations without meeting tol={tol:g} "
            f"(error bound {bound:.3g}); raise max_iter or tol"
        )
    if strict:
        raise ConvergenceError(msg)
    warnings.warn(msg, ConvergenceWarning, stacklevel=3)


def overflowed(
    what: str, values: np.ndarray, strict: bool, stacklevel: int = 3, saturated: bool = False
) -> bool:
    """Report values that left the float64 range; return whether they did.

    The one policy of every solver: a solve whose values are not all finite reports
    ``converged=False`` (where its result has the flag) and warns with
    :class:`~hmdp.ValueOverflowWarning`, or raises :class:`~hmdp.ConvergenceError` with
    ``strict``. It never reports convergence on inf or nan. (Rewards are finite by
    construction, so only their scale over ``1 - gamma`` can overflow.) ``saturated``: the
    solve stopped because ``max |V| + max |r|`` overflows (an infinite rounding floor,
    :func:`settle`): Gauss-Seidel's iterates can settle just under the largest float64, where
    the sums they stand for left the range; the largest entry is reported.
    """
    finite = np.abs(values) < _FLOAT_MAX  # the largest float64 itself: a sum that rounded down to it
    if finite.all() and not saturated:
        return False
    if finite.all():
        k = int(np.argmax(np.abs(values).reshape(-1)))
    else:
        k = int(np.flatnonzero(~finite.reshape(-1))[0])
    idx = np.unravel_index(k, values.shape)
    where = ", ".join(str(int(i)) for i in idx)
    msg = (
        f"{what}: values overflowed float64 (entry [{where}] is {float(values[idx])!r}); the rewards are "
        f"too large for the discount (|r| / (1 - gamma) must stay below ~1.8e308): rescale them"
    )
    if strict:
        raise ConvergenceError(msg)
    warnings.warn(msg, ValueOverflowWarning, stacklevel=stacklevel)
    return True


# ---- policies ------------------------------------------------------------------------------------
def check_policy(prep: Prepared, policy: Any) -> tuple[np.ndarray | None, np.ndarray]:
    """Validate a policy; returns ``(deterministic [S] int64 or None, probabilities [S, A])``.

    Terminal states are not checked (nothing is taken there); their rows are set to
    the first available action (uniform when the policy is stochastic).
    """
    S, A = prep.n_states, prep.n_actions
    arr = np.asarray(policy)
    nonterm = ~prep.terminal
    if arr.ndim == 1:
        if arr.shape != (S,):
            raise ModelError(f"a deterministic policy must have shape ({S},); got {arr.shape}")
        if arr.dtype.kind not in "iu":
            raise ModelTypeError(
                f"a deterministic policy must hold integer action indices; got dtype {arr.dtype}"
            )
        det = arr.astype(np.int64)
        out = nonterm & ((det < 0) | (det >= A))
        if out.any():
            s = int(np.flatnonzero(out)[0])
            raise ModelError(f"policy[{s}] = {int(det[s])} is not an action index in [0, {A})")
        det = np.where(nonterm, det, 0)
        bad = nonterm & ~prep.available[np.arange(S), det]
        if bad.any():
            s = int(np.flatnonzero(bad)[0])
            raise ModelError(f"policy takes action {int(det[s])} in state {s}, where it is not available")
        probs = np.zeros((S, A))
        probs[np.arange(S), det] = 1.0
        return np.ascontiguousarray(det), probs
    if arr.ndim == 2:
        if arr.shape != (S, A):
            raise ModelError(f"a stochastic policy must have shape ({S}, {A}); got {arr.shape}")
        if arr.dtype.kind not in "fiu" or arr.dtype == bool:
            raise ModelTypeError(f"a stochastic policy must hold probabilities; got dtype {arr.dtype}")
        probs = np.array(arr, dtype=np.float64)
        bad = nonterm[:, None] & (~np.isfinite(probs) | (probs < 0))
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ModelError(f"policy probability of action {a} in state {s} is {float(probs[s, a])!r}")
        sums = probs.sum(axis=1)
        off = nonterm & (np.abs(sums - 1.0) > 1e-8)
        if off.any():
            s = int(np.flatnonzero(off)[0])
            raise ModelError(f"policy probabilities in state {s} sum to {sums[s]:.10g}, expected 1")
        mass = nonterm[:, None] & ~prep.available & (probs > 0)
        if mass.any():
            s, a = np.argwhere(mass)[0]
            raise ModelError(
                f"policy puts probability {probs[s, a]:.6g} on action {a} in state {s}, "
                f"where it is not available"
            )
        probs[prep.terminal] = 1.0 / A
        return None, np.ascontiguousarray(probs)
    raise ModelError(
        f"policy must have shape ({S},) (actions) or ({S}, {A}) (probabilities); got {arr.shape}"
    )


def policy_matrix(prep: Prepared, probs: np.ndarray) -> sp.csr_matrix:
    """``P_pi(s, s') = sum_a pi(a|s) W(s, a, s')`` as CSR (S, S); terminal rows empty."""
    S, A = prep.n_states, prep.n_actions
    pi = np.where(prep.terminal[:, None], 0.0, probs).reshape(-1)
    Pi = sp.csr_matrix((pi, (np.repeat(np.arange(S), A), np.arange(S * A))), shape=(S, S * A))
    P = sp.csr_matrix(Pi @ prep.weight_matrix())
    P.sum_duplicates()
    return P


def dense_policy_matrix(prep: Prepared, probs: np.ndarray) -> np.ndarray:
    """``P_pi`` as a dense (S, S) array (terminal rows 0); for ``S <= DENSE_MAX_STATES``."""
    S = prep.n_states
    out = np.empty((S, S))
    K.dense_policy_matrix(prep.indptr, prep.indices, prep.weights, prep.terminal, probs, out)
    return out


def use_dense(prep: Prepared) -> bool:
    """Whether exact policy solves on this model use a dense LU (see ``DENSE_MIN_FILL``)."""
    S = prep.n_states
    if S <= DENSE_ALWAYS_STATES:
        return True
    # nnz(W) bounds nnz(P_pi) from above; a model this dense fills a sparse LU in anyway
    return S <= DENSE_MAX_STATES and prep.indices.size >= DENSE_MIN_FILL * S * S


#: sparse LU counts as cheap for a model whose reverse Cuthill-McKee envelope is at most this many
#: times its non-zeros (grids: 5 to 30; random graphs: ~S / 40, i.e. 250 at 10^4 states, where one
#: SuperLU factorization took 41 s against 0.24 s for a whole value-iteration solve)
CHEAP_LU_ENVELOPE = 50
#: ... and always below this many states (a dense-ish LU still costs milliseconds)
CHEAP_LU_STATES = 2000


def cheap_lu(prep: Prepared) -> bool:
    """Whether exact sparse solves on this model's policies are cheap (cached per model).

    Decided from the sparsity pattern alone, before any factorization: the envelope
    (profile) of ``P + P^T`` in reverse Cuthill-McKee order bounds the fill of a banded LU,
    and the minimum-degree LU that :func:`policy_solve` runs fills in no more than that.
    """
    got = prep.lazy.get("cheap_lu")
    if got is not None:
        return bool(got)
    S, A = prep.n_states, prep.n_actions
    if S <= CHEAP_LU_STATES:
        ok = True
    else:
        from scipy.sparse.csgraph import reverse_cuthill_mckee  # lazy (import time)

        rows = np.repeat(np.arange(S, dtype=np.int64), np.diff(prep.indptr).reshape(S, A).sum(axis=1))
        pat = sp.csr_matrix((np.ones(rows.size), (rows, prep.indices)), shape=(S, S))
        sym = (pat + pat.T + sp.identity(S, format="csr")).tocsr()
        order = reverse_cuthill_mckee(sym, symmetric_mode=True)
        rank = np.empty(S, dtype=np.int64)
        rank[order] = np.arange(S)
        coo = sym.tocoo()
        r, c = rank[coo.row], rank[coo.col]
        first = np.arange(S)
        np.minimum.at(first, r, c)  # leftmost column of each row in the new order
        envelope = float((np.arange(S) - first).sum()) + S
        ok = envelope <= CHEAP_LU_ENVELOPE * sym.nnz
    prep.lazy["cheap_lu"] = ok
    return ok


@functools.cache
def _lapack() -> Any:
    """Return scipy's LAPACK wrappers, imported on first use.

    Lazy for import time; a function-level import costs some microseconds per call, as much as a
    small leaf's solve.
    """
    from scipy.linalg import lapack

    return lapack


@dataclass(frozen=True, eq=False)
class PolicyFactor:
    """An LU factorization of ``I - P_pi`` for one policy of one model (:func:`policy_factor`).

    ``solve(rhs)`` solves ``(I - P_pi) x = rhs``, ``solve(rhs, transpose=True)`` the
    transposed system. Dense (LAPACK getrf, as ``scipy.linalg.lu_factor``) or sparse (SuperLU
    in the model's cached fill-reducing order); ``probs`` is the policy it was built from.
    """

    prep: Prepared  # the model it factors
    probs: np.ndarray  # [S, A], a copy (callers reuse their policy buffers)
    lu: Any  # SuperLU, or the (lu, piv) pair of LAPACK getrf
    perm: np.ndarray | None  # [S] new-to-old order of the sparse factor (None: dense)
    what: str

    def solve(self, rhs: np.ndarray, *, transpose: bool = False) -> np.ndarray:
        b = np.ascontiguousarray(rhs, dtype=np.float64)
        if self.perm is None:
            lapack = _lapack()
            # LAPACK's getrs directly: scipy.linalg.lu_solve's argument handling costs 5 to 7 us a
            # call, as much as the solve itself on a leaf of 25 states (the same numbers result)
            x, _ = lapack.dgetrs(self.lu[0], self.lu[1], b, trans=1 if transpose else 0)
        else:
            # the factor is of M^T (see policy_factor): trans="N" solves M^T y = b
            y = self.lu.solve(b[self.perm], trans="N" if transpose else "T")
            x = np.empty_like(y)
            x[self.perm] = y
        if not np.isfinite(x).all():
            if not np.isfinite(b).all():
                raise ModelError(f"{self.what}: the right-hand side is not finite")
            # the factor was checked finite and non-singular when it was built: a finite
            # right-hand side can only give inf / nan here by overflowing
            overflowed(self.what, x, strict=False, stacklevel=4)
        return x


def policy_factor(prep: Prepared, probs: np.ndarray, *, what: str) -> PolicyFactor:
    """Factor ``I - P_pi`` for a checked stochastic policy ``probs`` [S, A] of ``prep``.

    Dense LU for small or dense models (:func:`use_dense`), else SuperLU on ``I - P_pi``
    assembled in CSR by a numba kernel (minimum-degree ordering on ``A^T + A``, which suits
    the near-symmetric sparsity of grid models: 1.3 ms against COLAMD's 6 ms at 1024 states).
    A :class:`~hmdp.solvers.SolverCache` keeps factors between solves. Raises
    :class:`ModelError` naming ``what`` when the system is singular.
    """
    if use_dense(prep):
        M = -dense_policy_matrix(prep, probs)
        M.flat[:: prep.n_states + 1] += 1.0
        # as scipy.linalg.lu_factor, without its per-call overhead; info > 0: an exactly zero pivot
        lu, piv, info = _lapack().dgetrf(M)
        if info != 0 or not np.isfinite(lu).all():
            raise ModelError(f"{what} is singular")
        return PolicyFactor(prep=prep, probs=probs.copy(), lu=(lu, piv), perm=None, what=what)
    import scipy.sparse.linalg as spla  # lazy: the small-model path never needs it

    S = prep.n_states
    order = prep.lazy.get("lu_order")
    perm, inv = order if order is not None else (np.arange(S), np.arange(S))
    ptr, cols, vals = K.policy_system_csr(
        prep.indptr, prep.indices, prep.weights, prep.terminal, probs, perm, inv
    )
    # the CSR arrays of M read as CSC are M^T: factor M^T and solve M x = b with trans="T"
    mt = sp.csc_matrix((vals, cols, ptr), shape=(S, S))
    mt.sort_indices()
    try:
        # Every policy of a model has the pattern of the model's rows (over its available
        # actions), so the fill-reducing order is found once (minimum degree on A^T + A:
        # 1.3 ms against COLAMD's 6 ms at JctNav's 1024 states, but 4 ms of ordering alone
        # on Taxi's Get) and later factorizations run in that order, at 0.3 ms.
        lu = spla.splu(mt, permc_spec="NATURAL" if order is not None else "MMD_AT_PLUS_A")
    except RuntimeError:  # SuperLU: "Factor is exactly singular"
        raise ModelError(f"{what} is singular") from None
    if order is None:  # this factor applies SuperLU's own order; later ones are assembled in it
        new_to_old = np.argsort(lu.perm_c)
        prep.lazy["lu_order"] = (new_to_old, np.argsort(new_to_old))
    return PolicyFactor(prep=prep, probs=probs.copy(), lu=lu, perm=perm, what=what)


def policy_solve(
    prep: Prepared,
    probs: np.ndarray,
    rhs: np.ndarray,
    *,
    transpose: bool,
    what: str,
    keep: Callable[[PolicyFactor], None] | None = None,
) -> np.ndarray:
    """Solve ``(I - P_pi) x = rhs`` (``transpose``: ``(I - P_pi)^T x = rhs``) exactly.

    One :func:`policy_factor` and its solve; ``keep`` receives the factor (a cache's
    :meth:`~hmdp.solvers.SolverCache.keep`). Raises :class:`ModelError` naming ``what``
    when the system is singular.

    Parameters
    ----------
    prep : Prepared
    probs : float array, shape (S, A)
        A checked stochastic policy (rows at terminal states are ignored).
    rhs : float array, shape (S,)
    """
    factor = policy_factor(prep, probs, what=what)
    if keep is not None:
        keep(factor)
    return factor.solve(rhs, transpose=transpose)


#: refinement on a kept factor (:func:`refine_transposed`): at most this many steps, each of
#: which must shrink the residual at least this much (else a fresh factorization is cheaper)
REFINE_STEPS = 8
REFINE_RATE = 0.25
#: ... until the guaranteed 1-norm error is this small relative to the solution (a direct
#: LU solve's own error is about ``cond * eps``, ~1e-13 at gamma = 0.99)
REFINE_RTOL = 1e-12


def refine_transposed(
    factor: PolicyFactor, probs: np.ndarray, rhs: np.ndarray, rho: float
) -> np.ndarray | None:
    """Solve ``(I - P_pi)^T x = rhs`` by iterative refinement on a factor of a nearby policy.

    ``factor`` holds ``I - P_pi_old``; each step adds ``F^{-T} r`` for the residual
    ``r = rhs - (I - P_pi)^T x`` (one sparse product, one triangular solve), which contracts
    by about ``||P_pi - P_pi_old||``. Stops once ``||x - x*||_1 <= ||r||_1 / (1 - rho)``
    (``rho < 1`` the policy's largest row sum, so ``||(I - P_pi)^{-1}||_inf <= 1 / (1 - rho)``)
    is at most ``REFINE_RTOL`` times ``max(||x||_1, ||rhs||_1)``. Returns ``None`` (factor
    afresh) when the policies are too far apart: a step shrinks ``||r||_1`` less than
    ``REFINE_RATE``-fold, or ``REFINE_STEPS`` steps do not reach the bound.

    Parameters
    ----------
    factor : PolicyFactor
    probs : float array, shape (S, A)
        The checked stochastic policy of the system to solve.
    rhs : float array, shape (S,)
    rho : float
        ``max_s sum_a pi(a|s) sum_s' W(s, a, s')`` of ``probs``; must be below 1.
    """
    prep = factor.prep
    b = np.ascontiguousarray(rhs, dtype=np.float64)
    scale = 1.0 / (1.0 - rho)
    b_norm = float(np.abs(b).sum())
    x = factor.solve(b, transpose=True)
    px = np.empty_like(x)
    prev = np.inf
    for _ in range(REFINE_STEPS):
        K.push_forward(prep.indptr, prep.indices, prep.weights, prep.terminal, probs, x, px)
        r = b - x + px  # rhs - (I - P_pi)^T x, with (P_pi^T x) = x @ P_pi
        err = float(np.abs(r).sum())
        if err * scale <= REFINE_RTOL * max(float(np.abs(x).sum()), b_norm):
            return x
        if not err <= REFINE_RATE * prev:
            return None
        prev = err
        x = x + factor.solve(r, transpose=True)
    return None


def policy_rho(prep: Prepared, probs: np.ndarray) -> tuple[float, float]:
    """(min, max) over non-terminal states of the policy's weight kept in non-terminal states."""
    nonterm = ~prep.terminal
    if not nonterm.any():
        return 0.0, 0.0
    kept = np.einsum("sa,sa->s", np.where(prep.active, prep.live, 0.0), probs)[nonterm]
    return float(kept.min()), float(min(kept.max(), 1.0))


def check_proper(P: sp.csr_matrix, terminal: np.ndarray, what: str) -> None:
    """Raise if some state of the chain ``P`` can never leak mass (an improper policy at gamma = 1)."""
    S = P.shape[0]
    leak = (np.asarray(P.sum(axis=1)).ravel() < UNDISCOUNTED) | terminal
    coo = P.tocoo()
    # states that reach a leaking state: search the reversed edges s' -> s from the leaks
    reached = reachable_from(S, coo.col.astype(np.int64), coo.row.astype(np.int64), np.flatnonzero(leak))
    if not reached.all():
        s = int(np.flatnonzero(~reached)[0])
        raise ModelError(
            f"{what} never terminates from state {s} ({int((~reached).sum())} such states): with "
            f"undiscounted rows (gamma = 1) its values are undefined"
        )


def future_steps(prep: Prepared, probs: np.ndarray) -> float | None:
    """``max_s sum_{k>=1} P^k 1_N`` for a policy (expected further non-terminal steps); None if improper."""
    import scipy.sparse.linalg as spla  # lazy (import time of the small-model path)

    P = policy_matrix(prep, probs)
    S = prep.n_states
    live = ~prep.terminal
    rhs = P @ live.astype(np.float64)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            y = spla.spsolve(sp.csc_matrix(sp.eye(S) - P), rhs)
    except (RuntimeError, Warning, ValueError):  # singular: some state never leaves N
        return None
    y = np.atleast_1d(np.asarray(y, dtype=np.float64))
    if not np.isfinite(y).all() or (y < -1e-9).any():
        return None
    return float(y.max()) if y.size else 0.0


_FLOAT_MAX = float(np.finfo(np.float64).max)


# ---- the two-sided bound -------------------------------------------------------------------------
#: float64's unit roundoff, 2^-53
UNIT_ROUNDOFF = float(np.finfo(np.float64).eps) / 2


def macqueen(
    dmin: float, dmax: float, rho_lo: float, rho_hi: float, delta: float = 0.0
) -> tuple[float, float]:
    """``(lo, hi)`` with ``lo <= V* - V' <= hi`` on non-terminal states (module docstring).

    ``delta``: a bound on the rounding of the sweep that computed ``V'`` and ``d``; the true
    ``d`` then lies within ``delta`` of ``[dmin, dmax]`` and ``V'`` within ``delta`` of ``T V``.
    """
    if not np.isfinite(dmin):  # no non-terminal state
        return 0.0, 0.0
    c_hi = rho_hi / (1.0 - rho_hi)
    c_lo = rho_lo / (1.0 - rho_lo)
    m, M = dmin - delta, dmax + delta
    lo = m * (c_hi if m < 0 else c_lo) - delta
    hi = M * (c_hi if M > 0 else c_lo) + delta
    return lo, hi


def _rounding_stats(prep: Prepared) -> tuple[float, float, float]:
    """``(gamma_{k+2}, max |r| over active pairs, a priori bound on |V*|)`` of a model (cached)."""
    stats = prep.lazy.get("rounding")
    if stats is None:
        rows = np.diff(prep.indptr)
        n = (int(rows.max()) if rows.size else 0) + 2
        act = prep.active
        r_abs = float(np.abs(prep.rewards[act]).max()) if act.any() else 0.0
        omega = float(prep.total[act].max()) if act.any() else 0.0
        tv_abs = float(np.abs(prep.terminal_values).max()) if prep.n_states else 0.0
        v_abs = r_abs / (1.0 - omega) + tv_abs if omega < UNDISCOUNTED else np.inf
        stats = prep.lazy["rounding"] = (n * UNIT_ROUNDOFF / (1.0 - n * UNIT_ROUNDOFF), r_abs, v_abs)
    return stats


def _delta(prep: Prepared, v_abs: float, temperature: float, r_abs: float | None) -> float:
    coef, r_model, _ = _rounding_stats(prep)
    r_abs = r_model if r_abs is None else r_abs
    delta = coef * (r_abs + v_abs) + 2.0 * UNIT_ROUNDOFF * v_abs
    if temperature > 0:  # log-sum-exp over the actions: each exp and the sum, then the log
        delta += temperature * UNIT_ROUNDOFF * (2.0 * prep.n_actions + 4.0) + UNIT_ROUNDOFF * v_abs
    return float(delta)


def rounding_error(
    prep: Prepared, v: np.ndarray, d_abs: float = 0.0, temperature: float = 0.0, r_abs: float | None = None
) -> float:
    """Bound on the float64 rounding of one sweep that returned ``v`` (module docstring).

    Parameters
    ----------
    prep : Prepared
        The model (its longest row and largest reward are computed once).
    v : float array, shape (S,)
        The sweep's result ``V'``; the swept ``V`` is within ``d_abs`` of it.
    d_abs : float
        ``max |V' - V|`` of the sweep.
    temperature : float
        The soft backup's temperature (0: the hard max).
    r_abs : float, optional
        ``max |r|`` over the active pairs of the rewards swept, where they are not the model's.
    """
    v_abs = max(abs(float(v.max())), abs(float(v.min()))) if v.size else 0.0
    if not np.isfinite(v_abs):
        return np.inf
    return _delta(prep, v_abs + d_abs, temperature, r_abs)


def rho_slack(prep: Prepared, rho: float) -> float:
    """How far the true row sums of ``gamma * T`` may lie outside the computed ``[rho_lo, rho_hi]``.

    Each weight is a rounded product and each row sum a rounded sum of at most ``k`` of them, so the
    sums are exact to ``gamma_{k+2} rho``. The two-sided bound's coefficient ``rho / (1 - rho)``
    moves by that over ``(1 - rho)^2``: at gamma 0.999 with ``|d|`` near 1 (a model that converges
    by its span, far from ``V*``) that is 4e-10, more than the sweep's own rounding.
    """
    return _rounding_stats(prep)[0] * rho


def floor_estimate(prep: Prepared, temperature: float = 0.0, r_abs: float | None = None) -> float:
    """Return the rounding floor at ``|V| = max |r| / (1 - max row weight) + max |tv|``.

    Not a bound (iterates can exceed it from a far start; ``V*`` is often smaller): the point at
    which the solvers start computing the rounded bound, so that a ``tol`` under the floor stops
    when the floor is reached instead of after ``max_iter`` sweeps.
    """
    _, r_model, v_abs = _rounding_stats(prep)
    if r_abs is not None and r_model > 0:
        v_abs *= r_abs / r_model
    if temperature > 0:
        v_abs += temperature * np.log(prep.n_actions) / max(1e-300, 1.0 - prep.rho_hi)
    if not np.isfinite(v_abs) or prep.rho_hi >= UNDISCOUNTED:
        return 0.0  # no estimate: the rounded bound is computed once the exact one meets tol
    est = _delta(prep, v_abs, temperature, r_abs) / (1.0 - prep.rho_hi)
    return est if np.isfinite(est) else 0.0


@dataclass(frozen=True)
class SweepBound:
    """The stopping rule's bound after one sweep (module docstring)."""

    shift: float  # added to V' off terminal states: the midpoint of [lo, hi]
    bound: float  # ``(hi - lo) / 2``: guaranteed ``||V' + shift - V*||_inf`` off terminal states
    raw: float  # ``max(|lo|, |hi|)``: the same for ``V'`` itself
    floor: float  # the part of ``bound`` that rounding contributes, ``delta / (1 - rho_hi)``
    exact: float  # ``bound`` in exact arithmetic (``delta = 0``)


def sweep_bound(
    prep: Prepared,
    dmin: float,
    dmax: float,
    v: np.ndarray | None = None,
    temperature: float = 0.0,
    r_abs: float | None = None,
    rho: tuple[float, float] | None = None,
) -> SweepBound:
    """Return the two-sided bound of a sweep with ``d`` in ``[dmin, dmax]``; rounded with ``v``.

    Without ``v`` the bound is that of exact arithmetic (a cheap per-sweep test); the
    solvers stop only on the rounded one. ``rho``: ``(rho_lo, rho_hi)`` of a fixed policy's
    rows instead of the model's (policy evaluation).
    """
    if not np.isfinite(dmin):
        return SweepBound(0.0, 0.0, 0.0, 0.0, 0.0)
    rho_lo, rho_hi = (prep.rho_lo, prep.rho_hi) if rho is None else rho
    lo, hi = macqueen(dmin, dmax, rho_lo, rho_hi)
    exact = (hi - lo) / 2
    if v is None:
        return SweepBound(0.5 * lo + 0.5 * hi, exact, max(abs(lo), abs(hi)), 0.0, exact)
    # the returned values keep the exact-arithmetic midpoint (rounding does not move them); the
    # rounded interval around it gives the bound
    shift = 0.5 * lo + 0.5 * hi
    delta = rounding_error(prep, v, max(abs(dmin), abs(dmax)), temperature, r_abs)
    eps = rho_slack(prep, rho_hi)  # the row sums rho_lo / rho_hi are themselves rounded
    lo, hi = macqueen(dmin, dmax, rho_lo - eps, rho_hi + eps, delta)
    bound = max(hi - shift, shift - lo)
    return SweepBound(shift, bound, max(abs(lo), abs(hi)), delta / (1.0 - rho_hi), exact)


def certificate(res: float, steps: float, delta: float) -> SweepBound:
    """Return the gamma = 1 certificate ``(||d|| + delta) * n' + delta`` (module docstring), no shift.

    ``res = ||d||_inf`` of the sweep, ``steps = n'`` the policy's expected further steps (inf
    where it is improper), ``delta`` the sweep's rounding (0: the exact-arithmetic part).
    """
    b = (res + delta) * steps + delta
    return SweepBound(0.0, b, b, delta * (steps + 1.0), res * steps)


class StopRule:
    """The stopping rule across the sweeps of one solve (module docstring).

    Each sweep's exact-arithmetic bound is cheap; the rounded one takes a pass over ``V``, so it
    is computed only once the exact bound is under ``target``: first ``max(tol, floor estimate)``
    (:func:`floor_estimate`), then, after each rounded test that neither meets ``tol`` nor stalls
    (:func:`settle`), the level the exact part must reach, ``tol - 1.1 floor`` (or the floor,
    where that is half of ``tol`` or more). A compiled solve that runs its sweeps to ``target`` in one
    call (:func:`compiled_to_bound`) and a per-sweep loop therefore test the same sweeps and stop
    at the same one.
    """

    def __init__(
        self, prep: Prepared, tol: float, temperature: float = 0.0, r_abs: float | None = None
    ) -> None:
        self.prep, self.tol, self.temperature, self.r_abs = prep, tol, temperature, r_abs
        self.target = max(tol, floor_estimate(prep, temperature, r_abs)) if tol > 0 else tol

    def rounded(self, dmin: float, dmax: float, v: np.ndarray) -> SweepBound:
        """Return the rounded bound of a sweep that returned ``v``."""
        return sweep_bound(self.prep, dmin, dmax, v, self.temperature, self.r_abs)

    def decide(self, exact: SweepBound, rounded: Callable[[], SweepBound]) -> tuple[SweepBound, str]:
        """Return the bound (rounded if tested) and ``"met"``, ``"floor"`` or ``""`` (go on)."""
        if not (self.tol > 0 and exact.bound <= self.target):
            return exact, ""
        b, status = settle(rounded(), self.tol)
        if not status:  # 10% of the floor to spare: it grows a little with |V| as the sweeps go on
            self.target = min(self.target, self.tol - 1.1 * b.floor if 2 * b.floor < self.tol else b.floor)
        return b, status

    def check(self, dmin: float, dmax: float, v: np.ndarray) -> tuple[SweepBound, str]:
        """Apply the rule after a sweep with ``d`` in ``[dmin, dmax]`` that returned ``v``."""
        return self.decide(sweep_bound(self.prep, dmin, dmax), lambda: self.rounded(dmin, dmax, v))


def compiled_to_bound(
    run: Callable[[float, int], tuple[Any, Any, Any]], rule: StopRule, v: np.ndarray, max_iter: int
) -> tuple[int, float, float, SweepBound | None, str]:
    """Drive a compiled solve (its sweeps and the exact-arithmetic test in one call) by ``rule``.

    ``run(target, n)`` sweeps ``v`` until the exact bound is under ``target`` or ``n`` sweeps are
    done and returns ``(sweeps, dmin, dmax)``; it is called again, to the rule's lowered target,
    while the rounded test neither meets ``tol`` nor stalls. Returns ``(sweeps, dmin, dmax, bound,
    status)``; ``bound`` None where none was computed (``tol = 0``, no non-terminal state).
    """
    it = 0
    while True:
        n, dmin, dmax = run(rule.target, max_iter - it)
        it, dmin, dmax = it + int(n), float(dmin), float(dmax)
        if not rule.tol > 0 or not np.isfinite(dmin):
            return it, dmin, dmax, None, ""
        b, status = rule.check(dmin, dmax, v)
        if status or it >= max_iter:
            return it, dmin, dmax, b, status


def settle(b: SweepBound, tol: float) -> tuple[SweepBound, str]:
    """Return ``"met"`` if the rounded bound meets ``tol``, ``"floor"`` if rounding keeps it above.

    The rounded bound is at least the floor, and it meets ``tol`` once the exact part is under
    ``tol - floor``. Where the floor is half of ``tol`` or more, the exact part may stall above
    that (at the sweeps' own rounding): once it is under the floor, more sweeps would at most
    halve the bound, so the solve stops there with ``"floor"``.
    """
    if b.bound <= tol:
        return b, "met"
    # an infinite floor: |V| + max |r| overflows, values at the end of float64's range
    stalled = not np.isfinite(b.floor) or (2.0 * b.floor >= tol and b.exact <= b.floor)
    return b, ("floor" if stalled else "")
