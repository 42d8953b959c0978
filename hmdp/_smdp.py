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
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from hmdp._errors import ModelError

__all__ = ["SMDP"]


@dataclass(frozen=True, eq=False)
class SMDP:
    """A tabular (S)MDP in weight form: plain contiguous arrays for the numba kernels.

    Build one with :meth:`hmdp.TabularMDP.to_smdp` or :meth:`SMDP.from_arrays`.
    """

    indptr: np.ndarray  # [S*A + 1] int64: CSR row pointers, row s*A + a
    indices: np.ndarray  # [nnz] int32: successor state of each weight
    weights: np.ndarray  # [nnz] float64: W(s, a, s') >= 0; each row sums to <= 1
    rewards: np.ndarray  # [S, A] float64: expected reward of a in s (V(child, s) for a macro)
    terminal: np.ndarray  # [S] bool: states whose value is held fixed
    terminal_values: np.ndarray  # [S] float64: the fixed value of each terminal state (0 elsewhere)
    available: np.ndarray  # [S, A] bool: which actions may be taken where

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
        """W as a scipy CSR matrix of shape (S*A, S)."""
        return sp.csr_matrix(
            (self.weights, self.indices, self.indptr), shape=(self.n_states * self.n_actions, self.n_states)
        )

    def row_sums(self) -> np.ndarray:
        """Total weight of each state-action row, shape (S, A)."""
        # (np.add.reduceat fails when trailing rows are empty: their start equals nnz)
        n_rows = self.n_states * self.n_actions
        rows = np.repeat(np.arange(n_rows), np.diff(self.indptr))
        out = np.bincount(rows, weights=self.weights, minlength=n_rows)
        return out.reshape(self.n_states, self.n_actions)

    def max_discount(self) -> float:
        """Largest row sum over available non-terminal pairs: the sweep's contraction factor bound."""
        sums = self.row_sums()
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

        Parameters
        ----------
        weights : sparse or dense array, shape (S*A, S)
            Discounted weights, row ``s * A + a``.
        rewards : array, shape (S, A)
            Expected reward of each pair.
        terminal : bool array, shape (S,), optional
        terminal_values : float array, shape (S,), optional
        available : bool array, shape (S, A), optional
        """
        R = np.ascontiguousarray(rewards, dtype=np.float64)
        if R.ndim != 2:
            raise ModelError(f"rewards must have shape (S, A); got {R.shape}")
        S, A = R.shape
        W = sp.csr_matrix(weights, dtype=np.float64)
        if W.shape != (S * A, S):
            raise ModelError(f"weights must have shape (S*A, S) = ({S * A}, {S}); got {W.shape}")
        term = np.zeros(S, dtype=bool) if terminal is None else np.asarray(terminal, dtype=bool).copy()
        tv = np.zeros(S) if terminal_values is None else np.asarray(terminal_values, dtype=np.float64).copy()
        avail = np.ones((S, A), dtype=bool) if available is None else np.asarray(available, dtype=bool).copy()
        if term.shape != (S,) or tv.shape != (S,) or avail.shape != (S, A):
            raise ModelError("terminal / terminal_values must have shape (S,) and available (S, A)")
        if not np.all(np.isfinite(W.data)) or (W.data < 0).any():
            raise ModelError("weights must be finite and non-negative")
        if not np.all(np.isfinite(R)):
            s, a = np.argwhere(~np.isfinite(R))[0]
            raise ModelError(f"reward of state {s}, action {a} is {R[s, a]}")
        if not np.all(np.isfinite(tv)):
            raise ModelError("terminal_values must be finite")
        # canonical rows: nothing leaves a terminal state or an unavailable pair
        keep = (avail & ~term[:, None]).reshape(-1)
        W = sp.diags(keep.astype(np.float64)) @ W
        W = sp.csr_matrix(W)
        W.eliminate_zeros()
        W.sort_indices()
        smdp = cls(
            indptr=np.ascontiguousarray(W.indptr, dtype=np.int64),
            indices=np.ascontiguousarray(W.indices, dtype=np.int32),
            weights=np.ascontiguousarray(W.data, dtype=np.float64),
            rewards=R,
            terminal=term,
            terminal_values=np.where(term, tv, 0.0),
            available=avail,
        )
        sums = smdp.row_sums()
        if (sums > 1.0 + 1e-9).any():
            s, a = np.argwhere(sums > 1.0 + 1e-9)[0]
            raise ModelError(f"weights of state {s}, action {a} sum to {sums[s, a]:.6g} > 1")
        nonterm = ~term
        if (nonterm & ~avail.any(axis=1)).any():
            s = int(np.flatnonzero(nonterm & ~avail.any(axis=1))[0])
            raise ModelError(f"state {s} is not terminal and has no available action")
        return smdp
