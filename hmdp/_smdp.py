"""The weight form every solver kernel works on.

A (semi-)Markov decision process in *weight form* stores, for each
state-action pair ``(s, a)`` (CSR row ``s * A + a``), the discounted transition
weights

    W(s, a, s') = gamma * T(s, a, s')                for a primitive action,
    W(s, a, s') = E[gamma^N 1{exit state = s'}]       for a macro action (a child subtask
                                                      that runs N primitive steps),

so that a Bellman backup is ``Q(s, a) = R(s, a) + sum_s' W(s, a, s') V(s')`` for
both kinds (Dietterich 2000, eq. 6; Sutton, Precup & Singh 1999). Rows sum to at
most 1. Terminal states hold a fixed value (``terminal_values``; 0 for a flat
MDP, a pseudo-reward inside a subtask) and have empty rows; unavailable pairs
have empty rows too.

An SMDP is an immutable value. Its constructor validates the arrays once (shapes,
integer dtypes, row pointers, successor ranges, finite non-negative weights, row sums
at most 1, finite rewards and terminal values) and the solvers rely on that without
checking again. Its public fields are read-only views; the writable arrays behind them
are private (``_arrays``) and go to the numba kernels, which then compile a single
specialization (numba types a read-only array apart from a writable one).
"""

from __future__ import annotations

import numbers
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import numpy as np
import scipy.sparse as sp

from hmdp._errors import ModelError, ModelTypeError

__all__ = ["SMDP"]

_ROW_TOL = 1e-9
_FIELDS = ("indptr", "indices", "weights", "rewards", "terminal", "terminal_values", "available")


class KernelArrays(NamedTuple):
    """The writable arrays of an SMDP in kernel dtypes (private to hmdp's solvers: never write them)."""

    indptr: np.ndarray  # [S*A + 1] int64
    indices: np.ndarray  # [nnz] int32
    weights: np.ndarray  # [nnz] float64
    rewards: np.ndarray  # [S, A] float64, C-contiguous
    terminal: np.ndarray  # [S] bool
    terminal_values: np.ndarray  # [S] float64, 0 off terminal states
    available: np.ndarray  # [S, A] bool
    total: np.ndarray  # [S, A] float64: row sums of W
    live: np.ndarray  # [S, A] float64: row weight into non-terminal states


def readonly(arr: np.ndarray) -> np.ndarray:
    """Return a read-only view of ``arr`` (``arr`` itself stays as it is)."""
    view = arr.view()
    view.flags.writeable = False
    return view


@dataclass(frozen=True, eq=False)
class SMDP:
    """A tabular (S)MDP in weight form: plain contiguous arrays for the numba kernels.

    Build one with :meth:`hmdp.TabularMDP.to_smdp`, :meth:`SMDP.from_arrays` (any weight
    matrix, canonicalized) or this constructor (the internal form, validated). The
    constructor copies its arrays, so later writes into the caller's arrays cannot reach
    the model; every field is a read-only view. Use :meth:`replace` for a changed model.

    Raises
    ------
    ModelTypeError
        An array of the wrong kind (float successor indices, a non-boolean mask, complex or
        string values).
    ModelError
        A bad value; the message names the state and action.

    Notes
    -----
    Rows may all weigh 1 with no terminal state (``gamma = 1``, nothing ends): the
    finite-horizon solvers (``soft_value_iteration(..., horizon=H)``) take such a model as
    it is. Infinite-horizon solves on it cannot converge, and say so.
    """

    indptr: np.ndarray  # [S*A + 1] int64: CSR row pointers, row s*A + a
    indices: np.ndarray  # [nnz] int32: successor state of each weight
    weights: np.ndarray  # [nnz] float64: W(s, a, s') >= 0; each row sums to <= 1
    rewards: np.ndarray  # [S, A] float64: expected reward of a in s (V(child, s) for a macro)
    terminal: np.ndarray  # [S] bool: states whose value is held fixed
    terminal_values: np.ndarray  # [S] float64: the fixed value of each terminal state (0 elsewhere)
    available: np.ndarray  # [S, A] bool: which actions may be taken where
    _arrays: KernelArrays = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        self._adopt(_kernel_form(*(getattr(self, f) for f in _FIELDS), copy=True))

    def _adopt(self, arrays: KernelArrays) -> None:
        object.__setattr__(self, "_arrays", arrays)
        for name in _FIELDS:
            object.__setattr__(self, name, readonly(getattr(arrays, name)))

    @classmethod
    def _wrap(cls, **arrays: np.ndarray) -> SMDP:
        """Validate and wrap arrays the caller hands over and never writes again (no copy).

        For hmdp's own builders (:meth:`TabularMDP.to_smdp`, unpickling, :meth:`replace`),
        whose arrays are fresh: the constructor's checks, without its copies.
        """
        self = object.__new__(cls)
        self._adopt(_kernel_form(*(arrays[f] for f in _FIELDS), copy=False))
        return self

    @classmethod
    def _wrap_unchecked(cls, **arrays: np.ndarray) -> SMDP:
        """Wrap arrays in kernel dtypes that hmdp's own kernels produced (no copy, checks deferred).

        The hierarchy builds about 15 models per Taxi solve, where the checks would cost a
        quarter of the solve; they run on first use of the row statistics (:meth:`_checked`),
        which every flat solver makes.
        """
        self = object.__new__(cls)
        none: Any = None  # the statistics, filled in by _checked
        a = arrays
        k = KernelArrays(
            a["indptr"],
            a["indices"],
            a["weights"],
            a["rewards"],
            a["terminal"],
            a["terminal_values"],
            a["available"],
            total=none,
            live=none,
        )
        self._adopt(k)
        return self

    def _checked(self) -> KernelArrays:
        """Return the kernel arrays with their row statistics (validating a model wrapped unchecked)."""
        k = self._arrays
        if k.total is None:
            k = _kernel_form(*k[: len(_FIELDS)], copy=False)
            object.__setattr__(self, "_arrays", k)
        return k

    def replace(self, **changes: Any) -> SMDP:
        """Return a model with some fields replaced (``rewards=``, ``terminal_values=``, ...), validated.

        Unchanged fields are shared (they are read-only); changed ones are copied.
        """
        unknown = set(changes) - set(_FIELDS)
        if unknown:
            raise ModelTypeError(
                f"unknown SMDP field(s) {', '.join(sorted(unknown))}; fields: {', '.join(_FIELDS)}"
            )
        args = {f: changes[f] if f in changes else getattr(self._arrays, f) for f in _FIELDS}
        for f in changes:
            args[f] = np.array(args[f], copy=True)
        return SMDP._wrap(**args)

    def copy(self) -> SMDP:
        """Return an independent copy (arrays copied)."""
        return SMDP(*(getattr(self, f) for f in _FIELDS))

    def __reduce__(self) -> tuple[Any, ...]:
        # pickle the writable arrays once; the views and statistics are rebuilt on load
        return (_unpickle, tuple(getattr(self._arrays, f) for f in _FIELDS))

    @property
    def n_states(self) -> int:
        """Number of states S."""
        return int(self.rewards.shape[0])

    @property
    def n_actions(self) -> int:
        """Number of actions A (primitive and macro)."""
        return int(self.rewards.shape[1])

    @property
    def nnz(self) -> int:
        """Number of stored weights."""
        return int(self.indices.shape[0])

    def weight_matrix(self) -> sp.csr_matrix:
        """W as a scipy CSR matrix of shape (S*A, S) (over read-only arrays)."""
        return sp.csr_matrix(
            (self.weights, self.indices, self.indptr), shape=(self.n_states * self.n_actions, self.n_states)
        )

    def row_sums(self) -> np.ndarray:
        """Total weight of each state-action row, shape (S, A) (a copy)."""
        return self._checked().total.copy()

    def max_discount(self) -> float:
        """Largest row sum over available non-terminal pairs: the sweep's contraction factor bound."""
        sums = self._checked().total
        mask = self.available & ~self.terminal[:, None]
        return float(sums[mask].max()) if mask.any() else 0.0

    @classmethod
    def from_arrays(
        cls,
        weights: sp.spmatrix | sp.sparray | np.ndarray,
        rewards: np.ndarray,
        *,
        terminal: np.ndarray | None = None,
        terminal_values: np.ndarray | None = None,
        available: np.ndarray | None = None,
    ) -> SMDP:
        """Build and validate an SMDP from a weight matrix.

        Rows of terminal states and of unavailable pairs are dropped (canonical form).

        Parameters
        ----------
        weights : sparse or dense array, shape (S*A, S)
            Discounted weights, row ``s * A + a``.
        rewards : array, shape (S, A)
            Expected reward of each pair.
        terminal : bool array, shape (S,), optional
        terminal_values : float array, shape (S,), optional
        available : bool array, shape (S, A), optional

        Raises
        ------
        ModelTypeError
            Weights, rewards or terminal values that are not real numbers (complex, strings).
        ModelError
            Bad shapes or values (each stored weight is checked before duplicates are summed).
        """
        R = real_array(rewards, "rewards", copy=True)
        if R.ndim != 2:
            raise ModelError(f"rewards must have shape (S, A); got {R.shape}")
        S, A = R.shape
        W = _checked_csr(weights, (S * A, S))
        term = np.zeros(S, dtype=bool) if terminal is None else _mask(terminal, (S,), "terminal")
        tv = np.zeros(S) if terminal_values is None else real_array(terminal_values, "terminal_values")
        avail = np.ones((S, A), dtype=bool) if available is None else _mask(available, (S, A), "available")
        if tv.shape != (S,):
            raise ModelError(f"terminal_values must have shape ({S},); got {tv.shape}")
        if not np.isfinite(W.data).all() or (W.data < 0).any():
            # checked before canonicalization: 0 * nan stays nan in a dropped row
            raise ModelError("weights must be finite and non-negative")
        # canonical rows: nothing leaves a terminal state or an unavailable pair
        keep = (avail & ~term[:, None]).reshape(-1)
        W = sp.csr_matrix(sp.diags(keep.astype(np.float64)) @ W)
        W.eliminate_zeros()
        W.sort_indices()
        return cls._wrap(
            indptr=np.ascontiguousarray(W.indptr, dtype=np.int64),
            indices=np.ascontiguousarray(W.indices, dtype=np.int32),
            weights=np.array(W.data, dtype=np.float64),
            rewards=R,
            terminal=term,
            terminal_values=np.where(term, tv, 0.0),
            available=avail,
        )


def _unpickle(*arrays: np.ndarray) -> SMDP:
    return SMDP._wrap(**dict(zip(_FIELDS, arrays, strict=True)))


# ---- validation -----------------------------------------------------------------------------------
def _int_array(x: Any, what: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.ndim != 1:
        raise ModelError(f"SMDP {what} must be 1-D; got shape {arr.shape}")
    if arr.dtype.kind not in "iu":
        raise ModelTypeError(f"SMDP {what} must hold integers; got dtype {arr.dtype}")
    return arr


def _mask(x: Any, shape: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.asarray(x)
    if arr.shape != shape:
        raise ModelError(f"SMDP {what} must have shape {shape}; got {arr.shape}")
    if arr.dtype != bool:
        if arr.dtype.kind not in "iu" or not np.isin(arr, (0, 1)).all():
            raise ModelTypeError(f"SMDP {what} must be a boolean mask; got dtype {arr.dtype}")
    return arr.astype(bool)


def _is_real(x: object) -> bool:
    return isinstance(x, (numbers.Real, np.bool_))


def real_array(x: Any, what: str, *, copy: bool = False) -> np.ndarray:
    """Return ``x`` as a float64 array, refusing values that are not real numbers.

    Booleans and integers convert, as everywhere in hmdp. Complex values (numpy would drop
    their imaginary part with only a ``ComplexWarning``), strings (numpy would parse them),
    and object arrays holding anything but real numbers raise :class:`ModelTypeError` naming
    ``what``. The check reads the dtype only; an object array is inspected entry by entry.

    Parameters
    ----------
    x : array_like
        Any shape.
    what : str
        The argument's name, for the message.
    copy : bool, optional
        Always return a fresh array (otherwise ``x`` itself when it is already float64).

    Returns
    -------
    float64 array, the shape of ``x``
    """
    arr = np.asarray(x)
    kind = arr.dtype.kind
    if kind not in "biuf":
        if kind != "O":
            raise ModelTypeError(f"{what} must hold real numbers; got dtype {arr.dtype}")
        for k, v in enumerate(arr.reshape(-1)):  # object arrays only: no numeric dtype to read
            if not _is_real(v):
                at = k if arr.ndim <= 1 else tuple(int(i) for i in np.unravel_index(k, arr.shape))
                raise ModelTypeError(
                    f"{what} must hold real numbers; entry {at} is {v!r} ({type(v).__name__})"
                )
    return np.array(arr, dtype=np.float64, copy=copy or None)


def check_csr_structure(
    indptr: np.ndarray, indices: np.ndarray, n_data: int, shape: tuple[int, int], what: str
) -> int:
    """Check compressed-row index arrays against ``shape``; return the number of stored entries.

    Row pointers: ``n_rows + 1`` integers from 0, never decreasing, ending within both
    ``indices`` and the ``n_data`` values; column indices (of the stored entries): integers
    in ``[0, n_cols)``. scipy and the kernels read out of bounds (a segfault) on arrays that
    break these rules, so every way in runs this check first. Raises :class:`ModelError`
    (:class:`ModelTypeError` for non-integer arrays) naming ``what``.
    """
    n_rows, n_cols = shape
    indptr, indices = np.asarray(indptr), np.asarray(indices)
    if indptr.dtype.kind not in "iu" or indices.dtype.kind not in "iu":
        raise ModelTypeError(
            f"{what}: indptr and indices must hold integers; got {indptr.dtype} and {indices.dtype}"
        )
    if indptr.ndim != 1 or indptr.shape[0] != n_rows + 1 or indices.ndim != 1:
        raise ModelError(
            f"{what}: indptr must be 1-D with n_rows + 1 = {n_rows + 1} entries and indices 1-D; got "
            f"shapes {indptr.shape} and {indices.shape}"
        )
    nnz = int(indptr[-1])
    if int(indptr[0]) != 0 or (np.diff(indptr) < 0).any() or nnz > min(indices.shape[0], n_data):
        raise ModelError(
            f"{what}: indptr must start at 0, never decrease and end within the {indices.shape[0]} "
            f"indices and {n_data} values; got indptr[0] = {int(indptr[0])}, indptr[-1] = {nnz}"
        )
    if nnz:
        col = indices[:nnz]
        if int(col.min()) < 0 or int(col.max()) >= n_cols:
            k = int(np.flatnonzero((col < 0) | (col >= n_cols))[0])
            row = int(np.searchsorted(indptr, k, side="right") - 1)
            raise ModelError(f"{what}: row {row} has column index {int(col[k])}, out of range [0, {n_cols})")
    return nnz


def as_checked_csr(m: Any, what: str) -> sp.csr_matrix:
    """Convert a scipy sparse matrix to float64 CSR, its index arrays checked before scipy reads them.

    CSR, CSC, BSR and COO arrays are checked as they are (their attributes can be set to
    anything after construction); other formats (LIL, DOK, DIA) keep their entries in
    structures scipy checks on every write, and are converted to COO and checked.
    """
    fmt = getattr(m, "format", None)
    if fmt not in ("csr", "csc", "bsr", "coo"):
        m = m.tocoo()
        fmt = "coo"
    data = np.asarray(m.data)
    if data.dtype.kind not in "fiub":
        raise ModelTypeError(f"{what} must hold real numbers; got dtype {data.dtype}")
    R, C = m.shape
    if fmt == "coo":
        row, col = np.asarray(m.row), np.asarray(m.col)
        if row.dtype.kind not in "iu" or col.dtype.kind not in "iu":
            raise ModelTypeError(f"{what}: row and col must hold integers; got {row.dtype} and {col.dtype}")
        if not (row.ndim == col.ndim == data.ndim == 1 and row.shape == col.shape == data.shape):
            raise ModelError(
                f"{what}: row {row.shape}, col {col.shape} and data {data.shape} must be equal 1-D shapes"
            )
        for name, idx, hi in (("row", row, R), ("column", col, C)):
            if idx.size and (int(idx.min()) < 0 or int(idx.max()) >= hi):
                k = int(np.flatnonzero((idx < 0) | (idx >= hi))[0])
                raise ModelError(f"{what}: entry {k} has {name} index {int(idx[k])}, out of range [0, {hi})")
        if data.size and not (np.isfinite(data).all() and data.min() >= 0):
            # scipy's COO -> CSR sums duplicate coordinates, which can cancel a negative entry:
            # keep every entry (rows sorted, duplicates apart) so the callers' checks see it
            order = np.argsort(row, kind="stable")
            indptr = np.zeros(R + 1, dtype=np.int64)
            np.cumsum(np.bincount(row, minlength=R), out=indptr[1:])
            return sp.csr_matrix((data[order].astype(np.float64), col[order], indptr), shape=(R, C))
    elif fmt == "bsr":
        bR, bC = m.blocksize
        if data.ndim != 3 or data.shape[1:] != (bR, bC):
            raise ModelError(f"{what}: BSR data must have shape (n, {bR}, {bC}); got {data.shape}")
        check_csr_structure(m.indptr, m.indices, data.shape[0], (R // bR, C // bC), what)
    else:
        shape = (R, C) if fmt == "csr" else (C, R)
        check_csr_structure(m.indptr, m.indices, data.shape[0], shape, what)
    return sp.csr_matrix(m, dtype=np.float64)


def _checked_csr(weights: Any, shape: tuple[int, int]) -> sp.csr_matrix:
    """Convert a weight matrix to CSR of ``shape``, its index arrays checked before any use."""
    if sp.issparse(weights):
        if weights.shape != shape:
            raise ModelError(f"weights must have shape (S*A, S) = {shape}; got {weights.shape}")
        return as_checked_csr(weights, "weights")
    arr = real_array(weights, "weights")
    if arr.shape != shape:
        raise ModelError(f"weights must have shape (S*A, S) = {shape}; got {arr.shape}")
    return sp.csr_matrix(arr)


def _kernel_form(
    indptr: Any,
    indices: Any,
    weights: Any,
    rewards: Any,
    terminal: Any,
    terminal_values: Any,
    available: Any,
    *,
    copy: bool,
) -> KernelArrays:
    """Validate the internal form and return it in kernel dtypes (copies with ``copy``)."""
    from hmdp.solvers import _kernels  # lazy: hmdp.solvers imports this module

    R = np.array(real_array(rewards, "SMDP rewards"), order="C", copy=copy or None)
    if R.ndim != 2:
        raise ModelError(f"SMDP rewards must have shape (S, A); got {R.shape}")
    S, A = R.shape  # S = 0 is a valid (empty) value; the solvers refuse it
    ptr = _int_array(indptr, "indptr")
    idx = _int_array(indices, "indices")
    w = np.asarray(weights)
    if w.dtype.kind not in "fiu" or w.ndim != 1:
        raise ModelTypeError(f"SMDP weights must be a 1-D float array; got {w.dtype} of shape {w.shape}")
    if idx.shape != w.shape:
        raise ModelError(f"SMDP indices {idx.shape} and weights {w.shape} must be equal 1-D shapes")
    if ptr.shape != (S * A + 1,):
        raise ModelError(f"SMDP indptr must have S*A + 1 = {S * A + 1} entries; got {ptr.shape}")
    if int(ptr[0]) != 0 or int(ptr[-1]) != idx.shape[0] or (np.diff(ptr) < 0).any():
        raise ModelError("SMDP indptr must start at 0, never decrease and end at nnz")
    term = _mask(terminal, (S,), "terminal")
    avail = _mask(available, (S, A), "available")
    tv = np.asarray(terminal_values)
    if tv.shape != (S,) or tv.dtype.kind not in "fiu":
        raise ModelError(f"SMDP terminal_values must be a float array of shape ({S},); got {tv.shape}")
    # the casts below are value-preserving only for indices in range: check before casting
    if idx.size and (int(idx.min()) < 0 or int(idx.max()) >= S):
        k = int(np.flatnonzero((idx < 0) | (idx >= S))[0])
        row = int(np.searchsorted(ptr, k, side="right") - 1)
        s, a = divmod(row, A)
        raise ModelError(
            f"state {s}, action {a}: weight {float(w[k])!r} to successor {int(idx[k])} "
            f"(weights must be finite and >= 0, successors in [0, {S}))"
        )
    out = KernelArrays(
        indptr=np.array(ptr, dtype=np.int64, copy=copy or None),
        indices=np.array(idx, dtype=np.int32, copy=copy or None),
        weights=np.array(w, dtype=np.float64, copy=copy or None),
        rewards=R,
        terminal=np.array(term, dtype=np.bool_, copy=copy or None),
        terminal_values=np.ascontiguousarray(np.where(term, tv, 0.0), dtype=np.float64),
        available=np.array(avail, dtype=np.bool_, order="C", copy=copy or None),
        total=np.empty((S, A)),
        live=np.empty((S, A)),
    )
    # the kernel writes one entry per row: hand it flat views of the (S, A) outputs
    bad = _kernels.row_mass(
        out.indptr, out.indices, out.weights, out.terminal, out.total.reshape(-1), out.live.reshape(-1)
    )
    if bad >= 0:
        row = int(np.searchsorted(out.indptr, bad, side="right") - 1)
        s, a = divmod(row, A)
        raise ModelError(
            f"state {s}, action {a}: weight {float(out.weights[bad])!r} to successor {int(out.indices[bad])} "
            f"(weights must be finite and >= 0, successors in [0, {S}))"
        )
    active = avail & ~term[:, None]
    over = active & (out.total > 1.0 + _ROW_TOL)
    if over.any():
        s, a = np.argwhere(over)[0]
        raise ModelError(f"state {s}, action {a}: weights sum to {out.total[s, a]:.10g} > 1")
    bad_r = active & ~np.isfinite(R)
    if bad_r.any():
        s, a = np.argwhere(bad_r)[0]
        raise ModelError(f"state {s}, action {a}: reward is {float(R[s, a])!r}")
    if not np.isfinite(tv[term]).all():
        s = int(np.flatnonzero(term & ~np.isfinite(tv))[0])
        raise ModelError(f"terminal state {s}: terminal value is {float(tv[s])!r}")
    stuck = ~term & ~avail.any(axis=1)
    if stuck.any():
        s = int(np.flatnonzero(stuck)[0])
        raise ModelError(f"state {s} is not terminal and has no available action")
    return out
