"""CSR helpers shared by the models, the task graph, the abstraction check and the solvers.

Plain numpy/scipy on index arrays: the ranges of CSR rows (:func:`row_ranges`) and the states a
set of start states reaches along given edges (:func:`reachable_from`). One home each, so that the
task graph and the abstraction check need not import each other for them.
"""

from __future__ import annotations

import numpy as np
import scipy.sparse as sp

__all__ = ["reachable_from", "row_ranges"]


def row_ranges(starts: np.ndarray, lens: np.ndarray) -> np.ndarray:
    """Concatenation of ``arange(starts[i], starts[i] + lens[i])``, int64.

    Parameters
    ----------
    starts, lens : int arrays, shape (n,)
        First position and length of each range (e.g. ``indptr[rows]`` and the row lengths).

    Returns
    -------
    int64 array, shape (lens.sum(),)
    """
    total = int(lens.sum())
    if total == 0:
        return np.zeros(0, dtype=np.int64)
    nz = lens > 0
    st = starts[nz].astype(np.int64)
    ln = lens[nz].astype(np.int64)
    out = np.ones(total, dtype=np.int64)
    out[0] = st[0]
    ends = np.cumsum(ln)[:-1]
    out[ends] = st[1:] - (st[:-1] + ln[:-1]) + 1
    return np.cumsum(out)


def reachable_from(S: int, src: np.ndarray, dst: np.ndarray, start: np.ndarray) -> np.ndarray:
    """Bool mask (S,) of the states reachable from ``start`` along the edges ``src[i] -> dst[i]``.

    ``start`` states count as reached. One breadth-first search from a virtual source joined to
    every start state: O(S + number of edges).
    """
    from scipy.sparse.csgraph import breadth_first_order  # lazy: ~60 ms of imports (linalg, laplacian)

    rows = np.concatenate([src, np.full(start.size, S)])
    cols = np.concatenate([dst, start])
    G = sp.csr_matrix((np.ones(rows.size), (rows, cols)), shape=(S + 1, S + 1))
    out = np.zeros(S + 1, dtype=bool)
    out[breadth_first_order(G, S, directed=True, return_predecessors=False)] = True
    return out[:S]
