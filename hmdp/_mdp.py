"""Finite MDPs in one internal form: state-action rows in CSR.

A :class:`TabularMDP` holds

- ``transitions``: ``T`` as a scipy CSR matrix of shape ``(S*A, S)``, row ``s*A + a``
  (the layout of QuantEcon's ``DiscreteDP`` state-action-pair form);
- ``rewards``: expected immediate reward ``R(s, a)``, shape ``(S, A)``;
- ``terminal``: absorbing states, shape ``(S,)`` (value 0; their rows are empty);
- ``available``: which actions can be taken where, shape ``(S, A)``;
- ``initial``: start distribution, shape ``(S,)``;
- ``gamma``, ``actions`` (names) and ``space`` (a :class:`~hmdp.FactoredSpace`).

Every construction path (``from_step``, ``from_arrays``, ``from_table``,
``from_gymnasium``, ``load``) ends in the same validating constructor. The
solvers see the model through :meth:`TabularMDP.to_smdp`, the weight form
``W = gamma * T`` shared with subtask SMDPs.

A model is an immutable value. The constructor copies what it is given, validates it
once (shapes, index ranges, integer indices, probabilities, finiteness) and keeps the
writable arrays private; every public array is a read-only view of them and
``transitions`` is a fresh CSR matrix over read-only arrays at each access. So nothing
written after validation can reach the cached solver form (``to_smdp``), and the solvers
do not validate again. :meth:`TabularMDP.replace` and :meth:`TabularMDP.copy` give
changed or independent models.
"""

from __future__ import annotations

import contextlib
import json
import os
import zipfile
import zlib
from collections.abc import Callable, Hashable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np
import scipy.sparse as sp

from hmdp._csr import reachable_from
from hmdp._errors import FileFormatError, HMDPError, ModelError, ModelTypeError
from hmdp._smdp import SMDP, as_checked_csr, check_csr_structure, readonly, real_array
from hmdp._space import FactoredSpace, State, check_step_model, progress

__all__ = ["TabularMDP"]

_ROW_TOL = 1e-8
_FORMAT_VERSION = 1

StepFunction = Callable[[State, str], Iterable[tuple[float, Any, float]]]


class TabularMDP:
    """A finite, discounted (or properly terminating) MDP.

    Use the class methods to build one; the constructor takes the internal form
    directly and validates it.

    Parameters
    ----------
    transitions : sparse matrix, shape (S*A, S)
        Transition probabilities, row ``s*A + a``.
    rewards : array, shape (S, A)
        Expected immediate rewards.
    gamma : float
        Discount in [0, 1); 1 only when every non-terminal state can reach a terminal one.
    terminal : bool array, shape (S,), optional
    initial : float array, shape (S,), optional
        Start distribution; uniform over non-terminal states by default.
    available : bool array, shape (S, A), optional
        Action availability; all actions everywhere by default.
    space : FactoredSpace, optional
        Defaults to a single variable ``state`` of size S.
    actions : sequence of str, optional
        Action names; ``a0, a1, ...`` by default.

    Notes
    -----
    Immutable: the arrays given are copied (the caller's stay writable and independent) and
    every array attribute is read-only (``mdp.terminal[1] = False`` raises ``ValueError``;
    assigning an attribute raises ``AttributeError``). Use :meth:`replace` for a changed model.
    Non-finite rewards are refused on available non-terminal pairs (their value is ignored,
    and stored as 0, elsewhere).
    """

    # private, written once in __init__ (or __setstate__) through object.__setattr__
    _T: sp.csr_matrix  # [S*A, S] canonical CSR; its arrays are never written
    _R: np.ndarray  # [S, A] float64
    _term: np.ndarray  # [S] bool
    _avail: np.ndarray  # [S, A] bool
    _init: np.ndarray  # [S] float64
    _gamma: float
    _space: FactoredSpace
    _actions: tuple[str, ...]
    _action_index: dict[str, int]
    _views: dict[str, np.ndarray]  # read-only views of the arrays above
    _smdp: SMDP | None  # the solver form, built on first use

    _FIELDS = ("transitions", "rewards", "gamma", "terminal", "initial", "available", "space", "actions")

    def __init__(
        self,
        transitions: sp.spmatrix | sp.sparray,
        rewards: np.ndarray,
        gamma: float,
        *,
        terminal: np.ndarray | None = None,
        initial: np.ndarray | None = None,
        available: np.ndarray | None = None,
        space: FactoredSpace | None = None,
        actions: Sequence[str] | None = None,
    ) -> None:
        R = real_array(rewards, "rewards", copy=True)
        if R.ndim != 2:
            raise ModelError(f"rewards must have shape (S, A); got shape {R.shape}")
        S, A = R.shape
        if S == 0 or A == 0:
            raise ModelError(f"an MDP needs at least one state and one action; got S={S}, A={A}")
        set_ = object.__setattr__  # the class refuses attribute assignment (immutable)
        set_(self, "_R", R)  # [S, A]; set early so validation messages can describe pairs
        space = space if space is not None else FactoredSpace([("state", S)])
        if not isinstance(space, FactoredSpace):
            raise ModelTypeError(f"space must be a FactoredSpace; got {type(space).__name__}")
        if space.size != S:
            raise ModelError(f"space has {space.size} states but rewards have {S} rows")
        set_(self, "_space", space)
        names = tuple(f"a{i}" for i in range(A)) if actions is None else tuple(actions)
        if len(names) != A:
            raise ModelError(f"{len(names)} action names given for {A} actions")
        if any(not isinstance(n, str) for n in names) or len(set(names)) != A:
            raise ModelError(f"action names must be distinct strings; got {names!r}")
        set_(self, "_actions", names)
        set_(self, "_action_index", {n: i for i, n in enumerate(names)})

        g = _check_gamma(gamma)
        term = _bool_mask(terminal, (S,), "terminal")
        avail = _bool_mask(available, (S, A), "available", default=True)

        T = _as_csr(transitions, "transitions")
        if T.shape != (S * A, S):
            raise ModelError(f"transitions must have shape (S*A, S) = ({S * A}, {S}); got {T.shape}")
        # canonical form: terminal states and unavailable pairs have empty rows, zero reward
        # (whatever those rows held: they are dropped entry by entry, NaN included)
        keep = (avail & ~term[:, None]).reshape(-1)
        entry_kept = np.repeat(keep, np.diff(T.indptr))  # [nnz]
        # fresh arrays: the in-place clean-up below must not touch the caller's matrix
        data = np.where(entry_kept, T.data, 0.0) if not entry_kept.all() else T.data.copy()
        T = sp.csr_matrix((data, T.indices.copy(), T.indptr.copy()), shape=T.shape)
        self._check_probabilities(T, term, avail)
        T.eliminate_zeros()
        T.sum_duplicates()
        T.sort_indices()
        self._check_rewards(R, term, avail)
        R[~keep.reshape(S, A)] = 0.0

        no_action = ~term & ~avail.any(axis=1)
        if no_action.any():
            s = int(np.flatnonzero(no_action)[0])
            raise ModelError(f"{self._describe(s)} is not terminal and has no available action")

        set_(self, "_T", T)  # CSR (S*A, S), canonical; its arrays are private and never written
        set_(self, "_term", term)  # [S]
        set_(self, "_avail", avail)  # [S, A]
        set_(self, "_gamma", g)
        set_(self, "_init", self._check_initial(initial, term))  # [S]
        if g == 1.0:
            self._check_proper()
        self._freeze()

    def _freeze(self) -> None:
        """Make the read-only views of the private arrays (after validation or unpickling)."""
        set_ = object.__setattr__
        T = self._T
        set_(
            self,
            "_views",
            {
                "rewards": readonly(self._R),
                "terminal": readonly(self._term),
                "available": readonly(self._avail),
                "initial": readonly(self._init),
                "data": readonly(T.data),
                "indices": readonly(T.indices),
                "indptr": readonly(T.indptr),
            },
        )
        set_(self, "_smdp", None)

    def __setattr__(self, name: str, value: Any) -> None:
        raise AttributeError(
            f"TabularMDP is immutable: cannot set {name!r}; use mdp.replace({name}=...) for a changed model"
        )

    def __delattr__(self, name: str) -> None:
        raise AttributeError(f"TabularMDP is immutable: cannot delete {name!r}")

    # ---- the model's parts (read-only) -------------------------------------------------------
    @property
    def rewards(self) -> np.ndarray:
        """Expected immediate reward ``R(s, a)``, float64 [S, A], read-only (0 off available pairs)."""
        return self._views["rewards"]

    @property
    def terminal(self) -> np.ndarray:
        """Absorbing states, bool [S], read-only."""
        return self._views["terminal"]

    @property
    def available(self) -> np.ndarray:
        """Which actions can be taken where, bool [S, A], read-only."""
        return self._views["available"]

    @property
    def initial(self) -> np.ndarray:
        """Start distribution, float64 [S], read-only."""
        return self._views["initial"]

    @property
    def gamma(self) -> float:
        """Discount in [0, 1]."""
        return float(self._gamma)

    @property
    def space(self) -> FactoredSpace:
        """The state space."""
        return self._space

    @property
    def actions(self) -> tuple[str, ...]:
        """Action names, in index order."""
        return self._actions

    @property
    def transitions(self) -> sp.csr_matrix:
        """Transition probabilities ``T``, CSR of shape (S*A, S), row ``s*A + a``.

        A new matrix object at each access, over the model's read-only arrays: scipy's
        in-place operations on it fail (or change only that object), never the model.
        """
        v = self._views
        S = self.n_states
        out = sp.csr_matrix((v["data"], v["indices"], v["indptr"]), shape=(S * self.n_actions, S))
        out.has_sorted_indices = True  # canonical by construction: no scipy pass tries to sort it
        out.has_canonical_format = True
        return out

    # ---- basic properties ---------------------------------------------------------------
    @property
    def n_states(self) -> int:
        """Number of states S."""
        return int(self._R.shape[0])

    @property
    def n_actions(self) -> int:
        """Number of actions A."""
        return int(self._R.shape[1])

    def action_index(self, action: str | int) -> int:
        """Index of an action given by name (or index, validated)."""
        if isinstance(action, (int, np.integer)) and not isinstance(action, bool):
            if not 0 <= int(action) < self.n_actions:
                raise ModelError(f"action index {action} out of range [0, {self.n_actions})")
            return int(action)
        try:
            return self._action_index[action]  # type: ignore[index]  # str keys; bad kinds raise below
        except (KeyError, TypeError):
            raise ModelError(f"unknown action {action!r}; actions: {', '.join(self.actions)}") from None

    def state_index(self, state: State | Sequence[Hashable] | int | np.integer) -> int:
        """Index of a state given as a :class:`State`, a tuple of values or an index (validated)."""
        if isinstance(state, (int, np.integer)) and not isinstance(state, bool):
            if not 0 <= int(state) < self.n_states:
                raise ModelError(f"state index {state} out of range [0, {self.n_states})")
            return int(state)
        return self.space.index(state)  # type: ignore[arg-type]  # State or tuple, validated there

    def _csr_views(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``(indptr, indices, data)`` of :attr:`transitions`, read-only, without building a matrix.

        The same arrays (dtypes, read-only flags) that ``transitions`` wraps, for kernels called
        once per subtask and solve, where a scipy matrix's construction and format check would
        cost more than the kernel on a small model.
        """
        v = self._views
        return v["indptr"], v["indices"], v["data"]

    def successors(self, state: int, action: int) -> tuple[np.ndarray, np.ndarray]:
        """Successor indices and probabilities of ``(state, action)`` (empty for terminal states)."""
        row = state * self.n_actions + action
        v = self._views
        lo, hi = v["indptr"][row], v["indptr"][row + 1]
        return v["indices"][lo:hi], v["data"][lo:hi]

    def to_smdp(self) -> SMDP:
        """Return the weight form ``W = gamma * T`` used by every solver kernel (cached)."""
        smdp = self._smdp
        if smdp is None:
            T = self._T
            # the private arrays, not the read-only views: the kernels then see writable arrays
            # only (one numba specialization each); nothing writes them
            smdp = SMDP._wrap(
                indptr=np.ascontiguousarray(T.indptr, dtype=np.int64),
                indices=np.ascontiguousarray(T.indices, dtype=np.int32),
                weights=np.ascontiguousarray(T.data * self._gamma, dtype=np.float64),
                rewards=self._R,
                terminal=self._term,
                terminal_values=np.zeros(self.n_states),
                available=self._avail,
            )
            object.__setattr__(self, "_smdp", smdp)
        return smdp

    def replace(self, **changes: Any) -> TabularMDP:
        """Return a model with some parts replaced, validated as a new model.

        Parameters
        ----------
        **changes
            Any of ``transitions`` (S*A, S), ``rewards`` (S, A) or (S,), ``gamma``,
            ``terminal`` (S,), ``initial`` (S,), ``available`` (S, A), ``space``, ``actions``.

        Returns
        -------
        TabularMDP
            A new model (this one is unchanged); raises as the constructor does.
        """
        fields = dict(
            transitions=self.transitions,
            rewards=self.rewards,
            gamma=self.gamma,
            terminal=self.terminal,
            initial=self.initial,
            available=self.available,
            space=self.space,
            actions=self.actions,
        )
        unknown = set(changes) - set(fields)
        if unknown:
            raise ModelTypeError(
                f"unknown field(s) {', '.join(sorted(unknown))}; fields: {', '.join(fields)}"
            )
        fields.update(changes)
        if "rewards" in changes:
            fields["rewards"] = _expand_rewards(real_array(changes["rewards"], "rewards"), self.n_actions)
        return TabularMDP(**fields)

    def copy(self) -> TabularMDP:
        """Return an independent copy (its arrays copied and validated again)."""
        return self.replace()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        del state["_views"]  # views of the private arrays: rebuilt on load, not pickled as copies
        state["_smdp"] = None  # derived; rebuilt on demand
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._freeze()

    def __repr__(self) -> str:
        return (
            f"TabularMDP(n_states={self.n_states}, n_actions={self.n_actions}, gamma={self.gamma}, "
            f"nnz={self.transitions.nnz}, terminal={int(self.terminal.sum())})"
        )

    # ---- validation helpers --------------------------------------------------------------
    def _describe(self, s: int) -> str:
        if len(self.space.variables) == 1:
            return f"state {s}"
        return f"state {s} {self.space.state(s)!r}"

    def _pair(self, row: int) -> str:
        s, a = divmod(int(row), self.n_actions)
        return f"{self._describe(s)}, action {self.actions[a]!r}"

    def _check_probabilities(self, T: sp.csr_matrix, term: np.ndarray, avail: np.ndarray) -> None:
        data = T.data
        if data.size:
            bad = ~np.isfinite(data) | (data < 0)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                row = int(np.searchsorted(T.indptr, k, side="right") - 1)
                raise ModelError(
                    f"{self._pair(row)}: transition probability to state {int(T.indices[k])} "
                    f"is {float(data[k])!r}"
                )
        keep = (avail & ~term[:, None]).reshape(-1)
        sums = np.asarray(T.sum(axis=1)).ravel()
        off = keep & (np.abs(sums - 1.0) > _ROW_TOL)
        if off.any():
            row = int(np.flatnonzero(off)[0])
            raise ModelError(
                f"{self._pair(row)}: transition probabilities sum to {sums[row]:.10g}, expected 1 "
                f"({int(off.sum())} such state-action pairs)"
            )

    def _check_rewards(self, R: np.ndarray, term: np.ndarray, avail: np.ndarray) -> None:
        keep = avail & ~term[:, None]
        bad = ~np.isfinite(R) & keep
        if bad.any():
            s, a = np.argwhere(bad)[0]
            raise ModelError(f"{self._pair(s * self.n_actions + a)}: reward is {float(R[s, a])!r}")

    def _check_initial(self, initial: Any, term: np.ndarray) -> np.ndarray:
        S = term.shape[0]
        if initial is None:
            if term.all():
                raise ModelError("every state is terminal: no default start distribution")
            d = (~term).astype(np.float64)
            return d / d.sum()
        if isinstance(initial, (int, np.integer, State, tuple)) and not isinstance(initial, bool):
            d = np.zeros(S)
            d[self.state_index(initial)] = 1.0
            return d
        d = real_array(initial, "initial", copy=True)
        if d.shape != (S,):
            raise ModelError(f"initial must have shape (S,) = ({S},); got {d.shape}")
        if not np.all(np.isfinite(d)) or (d < 0).any():
            s = int(np.flatnonzero(~np.isfinite(d) | (d < 0))[0])
            raise ModelError(f"initial probability of {self._describe(s)} is {float(d[s])!r}")
        if abs(d.sum() - 1.0) > 1e-8:
            raise ModelError(f"initial distribution sums to {d.sum():.10g}, expected 1")
        return d

    def _check_proper(self) -> None:
        """Check gamma = 1: every non-terminal state must reach a terminal state under some policy."""
        S, A = self.n_states, self.n_actions
        term = self._term
        if not term.any():
            raise ModelError("gamma = 1 needs terminal states (proper termination); this MDP has none")
        T = self._T.tocoo()
        # reversed graph s' -> s, searched from the terminal states
        reached = reachable_from(
            S, T.col.astype(np.int64), (T.row // A).astype(np.int64), np.flatnonzero(term)
        )
        stuck = ~reached & ~term
        if stuck.any():
            s = int(np.flatnonzero(stuck)[0])
            raise ModelError(
                f"gamma = 1 needs proper termination, but {self._describe(s)} cannot reach a terminal "
                f"state under any policy ({int(stuck.sum())} such states); use gamma < 1"
            )

    # ---- construction paths ----------------------------------------------------------------
    @classmethod
    def from_arrays(
        cls,
        P: np.ndarray | Sequence[sp.spmatrix | sp.sparray | np.ndarray],
        R: np.ndarray,
        gamma: float,
        terminal: np.ndarray | None = None,
        initial: np.ndarray | None = None,
        *,
        available: np.ndarray | None = None,
        space: FactoredSpace | None = None,
        actions: Sequence[str] | None = None,
    ) -> TabularMDP:
        """Build from per-action transition matrices.

        Parameters
        ----------
        P : array, shape (A, S, S), or a list of A (sparse) matrices of shape (S, S)
            ``P[a][s, s']`` is the probability of ``s -> s'`` under action ``a``.
        R : array, shape (S, A), (S,) or (A, S, S)
            Expected reward per pair, a state reward received in ``s`` (the same for every
            action), or a reward per transition (pymdptoolbox's form; its expectation is used).
        gamma, terminal, initial, available, space, actions
            As for :class:`TabularMDP`. Rows of terminal states are ignored, whatever they hold.
        """
        if isinstance(P, np.ndarray) or (not isinstance(P, (list, tuple)) and hasattr(P, "shape")):
            Pd = real_array(P, "P")
            if Pd.ndim != 3 or Pd.shape[1] != Pd.shape[2]:
                raise ModelError(f"dense P must have shape (A, S, S); got {Pd.shape}")
            if Pd.shape[0] == 0:
                raise ModelError(f"P is empty: need at least one action; got dense P of shape {Pd.shape}")
            mats = [sp.csr_matrix(Pd[a]) for a in range(Pd.shape[0])]
        elif isinstance(P, (list, tuple)):
            if not P:
                raise ModelError("P is empty: need at least one action")
            mats = [_as_csr(m, f"P[{a}]") for a, m in enumerate(P)]
        else:
            raise ModelTypeError(
                f"P must be an array (A, S, S) or a list of matrices; got {type(P).__name__}"
            )
        A = len(mats)
        S = mats[0].shape[0]
        for a, m in enumerate(mats):
            if m.shape != (S, S):
                raise ModelError(f"P[{a}] has shape {m.shape}; expected ({S}, {S})")
        # interleave to state-major rows s*A + a
        stacked = sp.vstack(mats, format="csr")  # rows a*S + s
        order = (np.arange(S)[:, None] + S * np.arange(A)[None, :]).reshape(-1)
        T = stacked[order]
        Rarr = real_array(R, "R")
        if Rarr.ndim == 3:
            if Rarr.shape != (A, S, S):
                raise ModelError(f"R of ndim 3 must have shape (A, S, S) = ({A}, {S}, {S}); got {Rarr.shape}")
            Rsa = np.stack(
                [np.asarray(mats[a].multiply(Rarr[a]).sum(axis=1)).ravel() for a in range(A)], axis=1
            )
        else:
            Rsa = _expand_rewards(Rarr, A, S)
        return cls(
            T,
            Rsa,
            gamma,
            terminal=terminal,
            initial=initial,
            available=available,
            space=space,
            actions=actions,
        )

    @classmethod
    def from_table(
        cls,
        space: FactoredSpace,
        actions: Sequence[str],
        *,
        state: np.ndarray,
        action: np.ndarray,
        next_state: np.ndarray,
        probability: np.ndarray,
        reward: np.ndarray,
        gamma: float,
        terminal: np.ndarray | None = None,
        initial: np.ndarray | None = None,
        available: np.ndarray | None = None,
    ) -> TabularMDP:
        """Vectorized construction from a table of transitions (one row per ``(s, a, s')``).

        This is the fast path for domain models with millions of state-action pairs:
        no Python loop over states.

        Parameters
        ----------
        space : FactoredSpace
        actions : sequence of str
        state, action, next_state : int arrays, shape (n,)
            Indices; repeated ``(s, a, s')`` entries are summed. Float arrays are accepted
            only when every entry is a whole number; bools and fractions are refused
            (:class:`~hmdp.ModelTypeError` naming the argument), never truncated.
        probability : float array, shape (n,)
            Each entry finite and >= 0, checked before repeated entries are summed (a
            negative entry is refused even where a duplicate would cancel it).
        reward : float array, shape (n,)
            Reward of each transition; the model keeps its expectation ``sum p * r`` per pair.
        gamma, terminal, initial, available
            As for :class:`TabularMDP`.

        Raises
        ------
        ModelTypeError
            Indices that are not whole numbers; probabilities or rewards that are not real
            numbers (complex, strings, other objects).
        ModelError
            Columns that are not 1-D of one length ``n``, indices out of range, a negative or
            non-finite probability or a non-finite reward (naming its state, action and next
            state), or whatever the constructor refuses.
        """
        S, A = space.size, len(actions)
        s = _index_array(state, "from_table: state")
        a = _index_array(action, "from_table: action")
        s2 = _index_array(next_state, "from_table: next_state")
        p = real_array(probability, "from_table: probability")
        r = real_array(reward, "from_table: reward")
        columns = (("state", s), ("action", a), ("next_state", s2), ("probability", p), ("reward", r))
        for name, arr in columns:
            if arr.ndim != 1:
                raise ModelError(f"from_table: {name} must be 1-D, shape (n,); got shape {arr.shape}")
        n = s.size
        for name, arr in columns[1:]:
            if arr.size != n:
                raise ModelError(f"from_table: {name} has {arr.size} entries, state has {n}")
        for name, arr, hi in (("state", s, S), ("action", a, A), ("next_state", s2, S)):
            bad = (arr < 0) | (arr >= hi)
            if bad.any():
                k = int(np.flatnonzero(bad)[0])
                raise ModelError(f"from_table: {name}[{k}] = {int(arr[k])} out of range [0, {hi})")
        bad_r = ~np.isfinite(r)
        if bad_r.any():
            k = int(np.flatnonzero(bad_r)[0])
            raise ModelError(
                f"from_table: reward of state {int(s[k])} {space.state(int(s[k]))!r}, action "
                f"{actions[int(a[k])]!r} is {float(r[k])!r}"
            )
        # each entry, before csr_matrix sums repeated (s, a, s'): 1.5 and -0.5 must not pass as 1
        bad_p = ~np.isfinite(p) | (p < 0)
        if bad_p.any():
            k = int(np.flatnonzero(bad_p)[0])
            raise ModelError(
                f"from_table: probability of state {int(s[k])} {space.state(int(s[k]))!r}, action "
                f"{actions[int(a[k])]!r} to next state {int(s2[k])} {space.state(int(s2[k]))!r} is "
                f"{float(p[k])!r} (entry {k}); each entry must be finite and >= 0"
            )
        rows = s * A + a
        T = sp.csr_matrix((p, (rows, s2)), shape=(S * A, S))
        Rsa = np.bincount(rows, weights=p * r, minlength=S * A).reshape(S, A)
        return cls(
            T,
            Rsa,
            gamma,
            terminal=terminal,
            initial=initial,
            available=available,
            space=space,
            actions=actions,
        )

    @classmethod
    def from_step(
        cls,
        space: FactoredSpace,
        actions: Sequence[str],
        step: StepFunction,
        gamma: float,
        terminal: Callable[[State], bool] | np.ndarray | None = None,
        initial: np.ndarray | None = None,
        *,
        available: Callable[[State, str], bool] | np.ndarray | None = None,
    ) -> TabularMDP:
        """Build by calling a Python step function on every state and action.

        Parameters
        ----------
        space : FactoredSpace
        actions : sequence of str
        step : callable ``(state, action_name) -> iterable of (probability, next_state, reward)``
            ``next_state`` may be a :class:`State`, a tuple of values or an index. Outcomes with
            the same next state are summed; each probability must be a real number, finite and
            >= 0 on its own (checked before the sum), each reward a finite real number.
        gamma : float
        terminal : callable ``state -> bool`` or bool array (S,), optional
            Absorbing states (value 0; ``step`` is not called there).
        initial : array (S,), optional
        available : callable ``(state, action_name) -> bool`` or bool array (S, A), optional
        """
        if not isinstance(space, FactoredSpace):
            raise ModelTypeError(f"space must be a FactoredSpace; got {type(space).__name__}")
        actions = list(actions)
        S, A = space.size, len(actions)
        check_step_model(space, A)  # MemoryLimitError before any loop or allocation
        term = _predicate_mask(space, terminal, "terminal")
        if callable(available):
            avail = np.zeros((S, A), dtype=bool)
            for i, st in enumerate(space):
                for j, name in enumerate(actions):
                    avail[i, j] = _as_bool(available(st, name), f"available({st!r}, {name!r})")
        else:
            avail = _bool_mask(available, (S, A), "available", default=True)
        rows: list[int] = []
        cols: list[int] = []
        probs: list[float] = []
        rsum = np.zeros(S * A)
        for i, st in enumerate(progress(space, total=S, what="TabularMDP.from_step", work=S * A)):
            if term[i]:
                continue
            for j, name in enumerate(actions):
                if not avail[i, j]:
                    continue
                row = i * A + j
                outcomes = step(st, name)
                try:
                    items = iter(outcomes)
                except TypeError:
                    raise ModelTypeError(
                        f"step({st!r}, {name!r}) must return an iterable of (probability, next_state, "
                        f"reward); got {outcomes!r}"
                    ) from None
                for item in items:
                    try:
                        p, nxt, r = item
                    except (TypeError, ValueError):
                        raise ModelTypeError(
                            f"step({st!r}, {name!r}) must yield (probability, next_state, reward); "
                            f"got {item!r}"
                        ) from None
                    is_index = isinstance(nxt, (int, np.integer)) and not isinstance(nxt, bool)
                    k = nxt if is_index else space.index(nxt)
                    if not 0 <= int(k) < S:
                        raise ModelError(
                            f"step({st!r}, {name!r}): next state index {k} out of range [0, {S})"
                        )
                    if type(p) is float and type(r) is float:  # the common case, unchecked
                        pf, rf = p, r
                    else:
                        pf_, rf_ = _real(p), _real(r)
                        if pf_ is None or rf_ is None:
                            what, bad = ("probability", p) if pf_ is None else ("reward", r)
                            raise ModelTypeError(
                                f"step({st!r}, {name!r}): {what} must be a real number; got {bad!r} "
                                f"({type(bad).__name__})"
                            )
                        pf, rf = pf_, rf_
                    if not np.isfinite(rf):
                        raise ModelError(f"state {i} {st!r}, action {name!r}: reward is {rf!r}")
                    rows.append(row)
                    cols.append(int(k))
                    probs.append(pf)
                    rsum[row] += pf * rf
        p_arr = np.asarray(probs, dtype=np.float64)
        rows_arr = np.asarray(rows, dtype=np.int64)
        cols_arr = np.asarray(cols, dtype=np.int64)
        # each outcome, before csr_matrix sums repeated (s, a, s'): 1.5 and -0.5 must not pass as 1
        bad_p = ~np.isfinite(p_arr) | (p_arr < 0)
        if bad_p.any():
            e = int(np.flatnonzero(bad_p)[0])
            i, j = divmod(int(rows_arr[e]), A)
            raise ModelError(
                f"step({space.state(i)!r}, {actions[j]!r}): probability of next state {int(cols_arr[e])} "
                f"{space.state(int(cols_arr[e]))!r} is {float(p_arr[e])!r}; each outcome's probability "
                f"must be finite and >= 0"
            )
        T = sp.csr_matrix((p_arr, (rows_arr, cols_arr)), shape=(S * A, S))
        return cls(
            T,
            rsum.reshape(S, A),
            gamma,
            terminal=term,
            initial=initial,
            available=avail,
            space=space,
            actions=actions,
        )

    @classmethod
    def from_gymnasium(cls, env: Any, gamma: float) -> TabularMDP:
        """Build from a gymnasium toy-text environment exposing ``env.unwrapped.P``.

        ``P[s][a]`` is a list of ``(probability, next_state, reward, done)``. A state
        entered by a ``done`` transition is terminal (the episode ends there). Taxi gets
        its factored space (row, col, passenger, destination) and action names; grid
        worlds with ``nrow/ncol`` or ``shape`` get (row, col).

        Notes
        -----
        gymnasium's ``fickle_passenger`` Taxi changes the destination inside ``step()``,
        outside ``P``: this model is then not the whole environment (use
        :func:`hmdp.domains.taxi.make` with ``fickle=True`` for a true MDP).
        """
        u = getattr(env, "unwrapped", env)
        P = getattr(u, "P", None)
        if not isinstance(P, dict):
            raise ModelTypeError(
                f"from_gymnasium needs an environment with a transition table env.unwrapped.P; "
                f"{type(u).__name__} has none"
            )
        S = len(P)
        A = len(P[0])
        space, actions = _gym_space_and_actions(u, S, A)
        rows: list[int] = []
        cols: list[int] = []
        probs: list[float] = []
        rsum = np.zeros(S * A)
        done_into = np.zeros(S, dtype=bool)
        notdone_into = np.zeros(S, dtype=bool)
        for s in range(S):
            if len(P[s]) != A:
                raise ModelError(f"env.P[{s}] has {len(P[s])} actions; expected {A}")
            for a in range(A):
                for p, s2, r, done in P[s][a]:
                    rows.append(s * A + a)
                    cols.append(int(s2))
                    probs.append(float(p))
                    rsum[s * A + a] += float(p) * float(r)
                    if p > 0:
                        if done:
                            done_into[int(s2)] = True
                        else:
                            notdone_into[int(s2)] = True
        term = done_into
        src = np.asarray(rows, dtype=np.int64) // A
        cols_arr = np.asarray(cols, dtype=np.int64)
        probs_arr = np.asarray(probs)
        bad_p = ~np.isfinite(probs_arr) | (probs_arr < 0)  # each entry, before duplicates are summed
        if bad_p.any():
            e = int(np.flatnonzero(bad_p)[0])
            s, a = divmod(rows[e], A)
            raise ModelError(
                f"env.P[{s}][{a}]: probability of next state {cols[e]} is {float(probs_arr[e])!r}; "
                f"each entry must be finite and >= 0"
            )
        flags = np.asarray([d for s in range(S) for a in range(A) for (_, _, _, d) in P[s][a]], dtype=bool)
        init = getattr(u, "initial_state_distrib", None)
        initial = None if init is None else np.asarray(init, dtype=np.float64) / np.sum(init)
        # A state entered both by done and by not-done transitions is terminal only on some
        # entries: refuse it, unless the not-done entries come from states the episode can
        # never reach (Taxi: passenger already at its destination, away from a landmark).
        live = (probs_arr > 0) & ~term[src]
        start = np.flatnonzero(initial > 0) if initial is not None else np.flatnonzero(~term)
        reach = reachable_from(S, src[live], cols_arr[live], start)
        mixed = live & ~flags & term[cols_arr] & reach[src]
        if mixed.any():
            k = int(np.flatnonzero(mixed)[0])
            raise ModelError(
                f"state {int(cols_arr[k])} is entered both by done and by not-done transitions "
                f"(e.g. from reachable state {int(src[k])}); a terminal state must end every episode "
                f"that enters it"
            )
        T = sp.csr_matrix((probs_arr, (np.asarray(rows), cols_arr)), shape=(S * A, S))
        return cls(T, rsum.reshape(S, A), gamma, terminal=term, initial=initial, space=space, actions=actions)

    # ---- persistence ------------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> None:
        """Save to a ``.npz`` file (no pickle: arrays plus a JSON header)."""
        meta = {
            "format": "hmdp.TabularMDP",
            "version": _FORMAT_VERSION,
            "gamma": self.gamma,
            "actions": list(self.actions),
            "space": self.space.to_spec(),
        }
        try:
            header = json.dumps(meta)
        except TypeError as exc:
            raise ModelTypeError(f"space values must be JSON-serializable to save: {exc}") from exc
        T = self.transitions
        np.savez_compressed(
            path,
            header=np.array(header),
            indptr=T.indptr,
            indices=T.indices,
            data=T.data,
            rewards=self.rewards,
            terminal=self.terminal,
            initial=self.initial,
            available=self.available,
        )

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> TabularMDP:
        """Load a model written by :meth:`save` (``path`` with or without its ``.npz`` suffix).

        Raises
        ------
        FileFormatError
            The file is not a readable ``.npz`` archive, lacks a member, declares arrays larger
            than it holds, or holds a model that fails validation; the message names the file.
        FileNotFoundError
            No such file.
        """
        if not os.path.exists(path) and os.path.exists(os.fspath(path) + ".npz"):
            path = os.fspath(path) + ".npz"  # np.savez adds the suffix when save() was given none
        with NpzReader(path) as z:
            meta = z.header("hmdp.TabularMDP", _FORMAT_VERSION)
            with z.context("its contents"):
                R = z.array("rewards", kinds="f", ndim=2)
                S, A = R.shape
                indptr, indices, data = (
                    z.array("indptr", kinds="iu"),
                    z.array("indices", kinds="iu"),
                    z.array("data"),
                )
                # checked before scipy sees them: scipy trusts CSR index arrays (out of bounds reads)
                check_csr_structure(indptr, indices, data.shape[0], (S * A, S), "transitions")
                T = sp.csr_matrix((data, indices, indptr), shape=(S * A, S))
                space = FactoredSpace([(n, v) for n, v in meta["space"]])
                return cls(
                    T,
                    R,
                    meta["gamma"],
                    terminal=z.array("terminal"),
                    initial=z.array("initial"),
                    available=z.array("available"),
                    space=space,
                    actions=meta["actions"],
                )


class NpzReader:
    """Read an hmdp ``.npz`` archive defensively: every fault becomes a :class:`FileFormatError`.

    Each member's ``.npy`` header (shape, dtype) is read first and its size compared with the
    archive's before anything is allocated, so a member that claims 1e11 floats is refused,
    not allocated. Arrays are read with ``allow_pickle=False``. Use as a context manager.

    Parameters
    ----------
    path : str or PathLike
        The archive.
    """

    #: deflate cannot expand data by more than about 1032:1
    _MAX_RATIO = 1100

    def __init__(self, path: str | os.PathLike[str]) -> None:
        self.path = os.fspath(path)
        self.name = repr(self.path)
        try:
            self.size = os.path.getsize(self.path)
            self._zip = zipfile.ZipFile(self.path)
        except FileNotFoundError:
            raise
        except (zipfile.BadZipFile, OSError, EOFError, ValueError, NotImplementedError, RuntimeError) as exc:
            raise FileFormatError(
                f"{self.name} is not a valid hmdp file: not a readable .npz archive ({exc})"
            ) from None

    def __enter__(self) -> NpzReader:
        return self

    def __exit__(self, *exc: object) -> None:
        self._zip.close()

    @property
    def files(self) -> list[str]:
        """Member array names (without ``.npy``)."""
        return [n[:-4] for n in self._zip.namelist() if n.endswith(".npy")]

    @contextlib.contextmanager
    def context(self, what: str) -> Iterator[None]:
        """Re-raise hmdp's validation errors and parsing faults inside as :class:`FileFormatError`."""
        try:
            yield
        except FileFormatError:
            raise
        except (HMDPError, KeyError, TypeError, ValueError, IndexError) as exc:
            detail = f"missing entry {exc}" if isinstance(exc, KeyError) else str(exc)
            raise FileFormatError(f"{self.name}: {what} are not a valid hmdp file: {detail}") from None

    def header(self, fmt: str | tuple[str, ...], version: int) -> dict[str, Any]:
        """Parse and check the JSON header: its ``format`` must be ``fmt`` (or one of them)."""
        raw = self.array("header", kinds="U", ndim=0)
        try:
            meta = json.loads(str(raw))
        except (json.JSONDecodeError, UnicodeError) as exc:
            raise FileFormatError(f"{self.name}: its header is not valid JSON ({exc})") from None
        if not isinstance(meta, dict):
            raise FileFormatError(f"{self.name}: its header is not a JSON object")
        fmts = (fmt,) if isinstance(fmt, str) else fmt
        if meta.get("format") not in fmts:
            raise FileFormatError(
                f"{self.name} is not an {' or '.join(fmts)} file: it holds {meta.get('format')!r}, "
                f"not {' or '.join(map(repr, fmts))}"
            )
        v = meta.get("version", 0)
        if isinstance(v, bool) or not isinstance(v, int) or v > version:
            raise FileFormatError(f"{self.name} has format version {v!r}; this hmdp reads <= {version}")
        return meta

    def array(self, name: str, *, kinds: str | None = None, ndim: int | None = None) -> np.ndarray:
        """Read member ``name`` after checking its declared size against the archive.

        Parameters
        ----------
        name : str
            Array name (the member is ``name + ".npy"``).
        kinds : str, optional
            Allowed dtype kinds (numpy's ``dtype.kind`` letters); default: numbers and bools.
        ndim : int, optional
            Required number of dimensions.
        """
        member = name + ".npy"
        try:
            info = self._zip.getinfo(member)
        except KeyError:
            raise FileFormatError(f"{self.name} is not a valid hmdp file: it has no array {name!r}") from None
        if info.compress_size > self.size:
            raise FileFormatError(
                f"{self.name}: member {name!r} claims {info.compress_size} bytes; the file has {self.size}"
            )
        try:
            with self._zip.open(member) as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                elif version == (2, 0):
                    shape, _, dtype = np.lib.format.read_array_header_2_0(f)
                else:
                    raise ValueError(f"unsupported .npy version {version}")
                offset = f.tell()
            n_bytes = int(np.prod(shape, dtype=object)) * dtype.itemsize
            if dtype.hasobject or dtype.kind not in (kinds or "biuf"):
                raise FileFormatError(f"{self.name}: array {name!r} has dtype {dtype}, not one hmdp writes")
            if ndim is not None and len(shape) != ndim:
                raise FileFormatError(
                    f"{self.name}: array {name!r} has shape {shape}; expected {ndim} dimensions"
                )
            available = info.file_size - offset
            deflated = info.compress_type != zipfile.ZIP_STORED
            limit = min(available, info.compress_size * self._MAX_RATIO if deflated else info.compress_size)
            if n_bytes > limit:
                raise FileFormatError(
                    f"{self.name}: array {name!r} claims shape {shape} of {dtype} ({n_bytes} bytes) but its "
                    f"member holds at most {max(limit, 0)} bytes (truncated or corrupt)"
                )
            with self._zip.open(member) as f:
                return np.lib.format.read_array(f, allow_pickle=False)
        except FileFormatError:
            raise
        # (zipfile: NotImplementedError for an unknown compression method, RuntimeError when encrypted)
        except (
            zipfile.BadZipFile,
            EOFError,
            OSError,
            ValueError,
            zlib.error,
            NotImplementedError,
            RuntimeError,
        ) as exc:
            raise FileFormatError(
                f"{self.name}: array {name!r} cannot be read (truncated or corrupt: {exc})"
            ) from None


# ---- module helpers ---------------------------------------------------------------------------
def _check_gamma(gamma: Any) -> float:
    if isinstance(gamma, bool) or not isinstance(gamma, (int, float, np.floating, np.integer)):
        raise ModelTypeError(f"gamma must be a number; got {type(gamma).__name__}")
    g = float(gamma)
    if not (0.0 <= g <= 1.0):
        raise ModelError(f"gamma must lie in [0, 1) (1 only with proper termination); got {g}")
    return g


def _as_csr(m: Any, what: str) -> sp.csr_matrix:
    if sp.issparse(m):
        out = as_checked_csr(m, what)  # index ranges first: scipy reads unchecked indices blindly
    elif isinstance(m, np.ndarray) or isinstance(m, (list, tuple)):
        arr = real_array(m, what)
        if arr.ndim != 2:
            raise ModelError(f"{what} must be 2-D; got shape {arr.shape}")
        out = sp.csr_matrix(arr)
    else:
        raise ModelTypeError(f"{what} must be a (sparse) matrix; got {type(m).__name__}")
    return out


def _index_array(x: Any, what: str) -> np.ndarray:
    """Return ``x`` as int64 indices (its shape kept); refuse bools and floats that are not whole numbers."""
    arr = np.asarray(x)
    if arr.dtype.kind == "b":
        raise ModelTypeError(f"{what} must hold integer indices; got booleans")
    if arr.dtype.kind == "f":
        whole = np.isfinite(arr) & (arr == np.round(arr)) & (np.abs(arr) < 2.0**62)
        if not whole.all():
            k = int(np.flatnonzero(~whole.reshape(-1))[0])
            raise ModelTypeError(
                f"{what} must hold integer indices; entry {k} is {float(arr.reshape(-1)[k])!r}"
            )
    elif arr.dtype.kind not in "iu":
        raise ModelTypeError(f"{what} must hold integer indices; got dtype {arr.dtype}")
    if arr.dtype.kind == "u" and arr.size and int(arr.max()) >= 2**63:
        raise ModelError(f"{what}: index {int(arr.max())} out of range")
    return arr.astype(np.int64)


def _bool_mask(mask: Any, shape: tuple[int, ...], what: str, default: bool = False) -> np.ndarray:
    if mask is None:
        return np.full(shape, default, dtype=bool)
    arr = np.asarray(mask)
    if arr.shape != shape:
        raise ModelError(f"{what} must have shape {shape}; got {arr.shape}")
    if arr.dtype != bool:
        if arr.dtype.kind not in "iu" or not np.isin(arr, (0, 1)).all():
            raise ModelTypeError(f"{what} must be a boolean mask; got dtype {arr.dtype}")
    return arr.astype(bool).copy()


def _real(x: Any) -> float | None:
    """``x`` as a float, or None where it is not a real number (a string, a complex, None, ...)."""
    if type(x) is int:
        return float(x)
    if isinstance(x, (str, bytes)) or np.iscomplexobj(x):  # float() parses strings, drops imaginary parts
        return None
    try:
        return float(x)
    except (TypeError, ValueError):
        return None


def _as_bool(value: Any, where: str) -> bool:
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    raise ModelTypeError(f"{where} must return a bool; got {value!r}")


def _predicate_mask(space: FactoredSpace, pred: Any, what: str) -> np.ndarray:
    if callable(pred):
        return np.fromiter(
            (_as_bool(pred(st), f"{what}({st!r})") for st in space), dtype=bool, count=space.size
        )
    return _bool_mask(pred, (space.size,), what)


def _expand_rewards(R: np.ndarray, A: int, S: int | None = None) -> np.ndarray:
    if R.ndim == 1:
        if S is not None and R.shape[0] != S:
            raise ModelError(f"state reward R must have shape (S,) = ({S},); got {R.shape}")
        return np.repeat(R[:, None], A, axis=1)
    if R.ndim == 2:
        if R.shape[1] != A or (S is not None and R.shape[0] != S):
            raise ModelError(f"R must have shape (S, A) = ({S}, {A}); got {R.shape}")
        return R
    raise ModelError(f"R must have shape (S, A) or (S,); got {R.shape}")


_GYM_ACTIONS = {
    "TaxiEnv": ("south", "north", "east", "west", "pickup", "dropoff"),
    "FrozenLakeEnv": ("left", "down", "right", "up"),
    "CliffWalkingEnv": ("up", "right", "down", "left"),
}


def _gym_space_and_actions(u: Any, S: int, A: int) -> tuple[FactoredSpace, tuple[str, ...]]:
    name = type(u).__name__
    actions = _GYM_ACTIONS.get(name)
    if actions is None or len(actions) != A:
        actions = tuple(f"a{i}" for i in range(A))
    if name == "TaxiEnv" and S == 500:
        space = FactoredSpace(
            [
                ("row", 5),
                ("col", 5),
                ("passenger", ["R", "G", "Y", "B", "taxi"]),
                ("destination", ["R", "G", "Y", "B"]),
            ]
        )
    elif hasattr(u, "nrow") and hasattr(u, "ncol") and u.nrow * u.ncol == S:
        space = FactoredSpace([("row", int(u.nrow)), ("col", int(u.ncol))])
    elif hasattr(u, "shape") and len(u.shape) == 2 and u.shape[0] * u.shape[1] == S:
        space = FactoredSpace([("row", int(u.shape[0])), ("col", int(u.shape[1]))])
    else:
        space = FactoredSpace([("state", S)])
    return space, actions
