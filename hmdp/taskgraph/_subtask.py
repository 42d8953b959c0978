"""Subtask definitions: normal subtasks <T_i, A_i, R_i> and parameterized ones <T_j, A_j, C_j, R_j>.

A subtask is a *definition*: a name, its children (primitive action names or other
subtasks, the macro actions), a termination predicate, an optional pseudo-reward and
an optional state abstraction (the variables it keeps). Nothing is evaluated until a
:class:`~hmdp.taskgraph.TaskGraph` binds the definitions to a model.

Predicates come in two kinds:

- per state (the default): ``terminates(state) -> bool`` with ``state`` a
  :class:`~hmdp.State` (attribute access by variable name);
- vectorized (``vectorized=True``): ``terminates(cols) -> bool ndarray (n,)`` where
  ``cols`` is a :class:`Columns` holding every state at once (``cols.row`` is an array
  of values), so a graph over a million states evaluates in numpy time.

Parameterized subtasks take the parameter value as a second argument
(``terminates(state, value)``); ``pseudo_reward`` follows the same conventions and
returns a float (or a float array).
"""

from __future__ import annotations

from collections.abc import Callable, Hashable, Sequence
from typing import Any, TypeAlias

import numpy as np

from hmdp._errors import TaskGraphError
from hmdp._space import FactoredSpace

__all__ = ["Child", "Columns", "ParameterizedSubtask", "Predicate", "PseudoReward", "Subtask"]

#: a termination predicate: ``(state) -> bool``, ``(state, value) -> bool`` or the vectorized forms
Predicate: TypeAlias = Callable[..., Any]
#: a pseudo-reward: ``(state) -> float``, ``(state, value) -> float`` or the vectorized forms
PseudoReward: TypeAlias = Callable[..., Any]
#: a child: a primitive action name (or a subtask name), a Subtask or a ParameterizedSubtask
Child: TypeAlias = "str | Subtask | ParameterizedSubtask"


class Columns:
    """Decoded state columns handed to vectorized predicates.

    ``cols.<variable>`` (or ``cols["variable"]``) is an array with the *value* of that
    variable in every state (integers for ``range`` domains, the domain's values
    otherwise, e.g. strings); ``cols.code(name)`` gives the integer codes, which are
    faster to compare; ``cols.index`` the full state indices; ``len(cols)`` their number.
    """

    __slots__ = ("_cache", "_space", "index")

    def __init__(self, space: FactoredSpace, indices: np.ndarray | None = None) -> None:
        self._space = space
        self.index: np.ndarray = (
            np.arange(space.size, dtype=np.int64) if indices is None else np.asarray(indices, dtype=np.int64)
        )
        self._cache: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return int(self.index.shape[0])

    @property
    def space(self) -> FactoredSpace:
        """The full state space."""
        return self._space

    def code(self, name: str) -> np.ndarray:
        """Integer codes of variable ``name``, shape (n,)."""
        key = "#" + name
        hit = self._cache.get(key)
        if hit is None:
            p = self._space.position(name)
            hit = (self.index // self._space.radix[p]) % self._space.shape[p]
            self._cache[key] = hit
        return hit

    def __getitem__(self, name: str) -> np.ndarray:
        hit = self._cache.get(name)
        if hit is None:
            var = self._space.variable(name)
            codes = self.code(name)
            if var.values == tuple(range(var.size)):
                hit = codes
            else:
                hit = np.asarray(var.values)[codes]
            self._cache[name] = hit
        return hit

    def __getattr__(self, name: str) -> np.ndarray:
        if name.startswith("_"):
            raise AttributeError(name)
        try:
            return self[name]
        except Exception as exc:  # SpaceError -> AttributeError for attribute access
            raise AttributeError(str(exc)) from None


def _check_name(name: Any, what: str) -> str:
    if not isinstance(name, str) or not name or any(c in name for c in "()/,"):
        raise TaskGraphError(
            f"{what} name must be a non-empty string without '(', ')', '/', ','; got {name!r}"
        )
    return name


def _check_children(name: str, children: Any) -> tuple[Any, ...]:
    if isinstance(children, (str, Subtask, ParameterizedSubtask)) or not isinstance(children, Sequence):
        raise TaskGraphError(
            f"subtask {name!r}: children must be a list of action names and subtasks; got {children!r}"
        )
    kids = tuple(children)
    if not kids:
        raise TaskGraphError(f"subtask {name!r}: empty children (a subtask needs at least one child)")
    for k in kids:
        if not isinstance(k, (str, Subtask, ParameterizedSubtask)):
            raise TaskGraphError(
                f"subtask {name!r}: a child must be an action name, a Subtask or a ParameterizedSubtask; "
                f"got {type(k).__name__} {k!r}"
            )
    return kids


def _check_abstraction(name: str, abstraction: Any) -> tuple[str, ...] | None:
    if abstraction is None:
        return None
    if isinstance(abstraction, str):
        raise TaskGraphError(
            f"subtask {name!r}: abstraction must be a list of variable names (or None), not a plain "
            f"string; got {abstraction!r}: pass [{abstraction!r}] to keep that one variable"
        )
    if not isinstance(abstraction, Sequence):
        raise TaskGraphError(
            f"subtask {name!r}: abstraction must be a list of variable names (or None); got {abstraction!r}"
        )
    names = tuple(abstraction)
    for n in names:
        if not isinstance(n, str):
            raise TaskGraphError(f"subtask {name!r}: abstraction names must be strings; got {n!r}")
    return names


def _check_behaviour(
    name: str,
    terminates: Predicate,
    pseudo_reward: PseudoReward | None,
    abstraction: Any,
    vectorized: Any,
) -> tuple[Predicate, PseudoReward | None, tuple[str, ...] | None, bool]:
    """Validate what a (parameterized) subtask does: its predicates, abstraction and vectorized flag."""
    if not callable(terminates):
        raise TaskGraphError(f"subtask {name!r}: terminates must be callable; got {terminates!r}")
    if pseudo_reward is not None and not callable(pseudo_reward):
        raise TaskGraphError(f"subtask {name!r}: pseudo_reward must be callable; got {pseudo_reward!r}")
    return terminates, pseudo_reward, _check_abstraction(name, abstraction), bool(vectorized)


def _check_flag(name: str, what: str, value: Any) -> bool:
    if not isinstance(value, (bool, np.bool_)):
        raise TaskGraphError(f"subtask {name!r}: {what} must be a bool; got {value!r}")
    return bool(value)


class Subtask:
    """A MAXQ subtask ``<T_i, A_i, R_i>``.

    Parameters
    ----------
    name : str
        Unique name in its graph.
    children : sequence
        Primitive action names (``str``), :class:`Subtask` objects, :class:`ParameterizedSubtask`
        objects (meaning every binding) or names of other subtasks of the graph.
    terminates : callable
        ``terminates(state) -> bool`` (or, with ``vectorized``, ``terminates(cols) -> bool array``).
        The subtask also ends at the MDP's terminal states.
    abstraction : sequence of str, optional
        The variables the subtask keeps (max-node irrelevance); all of them when omitted.
    pseudo_reward : callable, optional
        ``pseudo_reward(state) -> float`` (vectorized: ``(cols) -> float array``), paid on
        reaching a terminal state of this subtask. It shapes this subtask's own policy only.
    vectorized : bool
        Whether ``terminates`` and ``pseudo_reward`` take :class:`Columns`.
    must_terminate : bool
        When true (the default) :class:`~hmdp.taskgraph.TaskGraph` refuses the subtask if
        it may run (called on the way from ``mdp.initial``) in a state that cannot reach its
        terminal set under any policy of its primitives: there the solve would return the
        value of never returning. ``False`` accepts such a subtask (one that may run for ever
        from some states); its terminal set must still be non-empty (the predicate holds at
        some state, or the MDP has terminal states).
    """

    def __init__(
        self,
        name: str,
        children: Sequence[Child],
        terminates: Predicate,
        *,
        abstraction: Sequence[str] | None = None,
        pseudo_reward: PseudoReward | None = None,
        vectorized: bool = False,
        must_terminate: bool = True,
    ) -> None:
        self.name = _check_name(name, "subtask")
        self.children: tuple[Any, ...] = _check_children(name, children)
        self.terminates, self.pseudo_reward, self.abstraction, self.vectorized = _check_behaviour(
            name, terminates, pseudo_reward, abstraction, vectorized
        )
        self.must_terminate: bool = _check_flag(name, "must_terminate", must_terminate)
        # set by ParameterizedSubtask.bind
        self.family: str = name
        self.parameter: tuple[str, Hashable] | None = None
        self._value: Any = _UNBOUND

    def _call_terminates(self, arg: Any) -> Any:
        return self.terminates(arg) if self._value is _UNBOUND else self.terminates(arg, self._value)

    def _call_pseudo(self, arg: Any) -> Any:
        f = self.pseudo_reward
        if f is None:
            return 0.0
        return f(arg) if self._value is _UNBOUND else f(arg, self._value)

    def __repr__(self) -> str:
        kids = ", ".join(k if isinstance(k, str) else k.name for k in self.children)
        return f"Subtask({self.name!r}, children=[{kids}])"


class _Unbound:
    def __repr__(self) -> str:
        return "<unbound>"

    def __reduce__(self) -> str:
        return "_UNBOUND"  # unpickles as the module's singleton


_UNBOUND = _Unbound()


class ParameterizedSubtask:
    """A parameterized MAXQ subtask ``<T_j, A_j, C_j, R_j>``: one parameter with a finite value set.

    As a child it stands for all its bindings (``Nav(R)``, ``Nav(G)``, ...);
    :meth:`bind` gives one binding as a :class:`Subtask`.

    Parameters
    ----------
    name : str
        Family name; bindings are named ``f"{name}({value})"``.
    parameter : (str, sequence)
        Parameter name and its values.
    children, terminates, abstraction, pseudo_reward, vectorized, must_terminate
        As for :class:`Subtask`; ``terminates`` and ``pseudo_reward`` take the parameter
        value as a second argument.
    """

    def __init__(
        self,
        name: str,
        parameter: tuple[str, Sequence[Hashable]],
        children: Sequence[Child],
        terminates: Predicate,
        *,
        abstraction: Sequence[str] | None = None,
        pseudo_reward: PseudoReward | None = None,
        vectorized: bool = False,
        must_terminate: bool = True,
    ) -> None:
        self.name = _check_name(name, "subtask")
        if not isinstance(parameter, tuple) or len(parameter) != 2 or not isinstance(parameter[0], str):
            raise TaskGraphError(
                f"subtask {name!r}: parameter must be a (name, values) pair; got {parameter!r}"
            )
        pname, values = parameter
        if isinstance(values, (str, bytes)) or not isinstance(values, Sequence) or len(values) == 0:
            raise TaskGraphError(f"subtask {name!r}: parameter {pname!r} needs a non-empty list of values")
        vals = tuple(values)
        try:
            if len(set(vals)) != len(vals):
                raise TaskGraphError(f"subtask {name!r}: parameter {pname!r} has duplicate values {vals!r}")
        except TypeError:
            raise TaskGraphError(
                f"subtask {name!r}: parameter values must be hashable; got {vals!r}"
            ) from None
        # each binding is named f"{name}({value})": a value must keep that name parseable and unique
        shown = [str(v) for v in vals]
        for v, text in zip(vals, shown, strict=True):
            if not text or any(c in text for c in "()/,"):
                raise TaskGraphError(
                    f"subtask {name!r}: parameter value {v!r} would name its binding {name}({text}); "
                    "values must print as non-empty text without '(', ')', '/', ','"
                )
        if len(set(shown)) != len(shown):
            raise TaskGraphError(
                f"subtask {name!r}: parameter values {vals!r} print alike, so their bindings would "
                "share a name"
            )
        self.parameter: tuple[str, tuple[Hashable, ...]] = (pname, vals)
        self.children: tuple[Any, ...] = _check_children(name, children)
        self.terminates, self.pseudo_reward, self.abstraction, self.vectorized = _check_behaviour(
            name, terminates, pseudo_reward, abstraction, vectorized
        )
        self.must_terminate: bool = _check_flag(name, "must_terminate", must_terminate)
        self._bindings: dict[Hashable, Subtask] = {}

    @property
    def values(self) -> tuple[Hashable, ...]:
        """The parameter's values."""
        return self.parameter[1]

    def bind(self, value: Hashable) -> Subtask:
        """Return the binding for one parameter value, a :class:`Subtask` named ``f"{name}({value})"``.

        The same object is returned for the same value, so bindings can be shared.
        """
        try:
            known = value in self._bindings or value in self.parameter[1]
        except TypeError:
            known = False
        if not known:
            shown = ", ".join(map(repr, self.parameter[1]))
            raise TaskGraphError(
                f"subtask {self.name!r}: unknown value {value!r} for parameter {self.parameter[0]!r}; "
                f"values: {shown}"
            )
        hit = self._bindings.get(value)
        if hit is None:
            hit = Subtask(
                self.name,
                self.children,
                self.terminates,
                abstraction=self.abstraction,
                pseudo_reward=self.pseudo_reward,
                vectorized=self.vectorized,
                must_terminate=self.must_terminate,
            )
            hit.name = f"{self.name}({value})"
            hit.family = self.name
            hit.parameter = (self.parameter[0], value)
            hit._value = value
            self._bindings[value] = hit
        return hit

    def bindings(self) -> tuple[Subtask, ...]:
        """Every binding, in the order of the parameter's values."""
        return tuple(self.bind(v) for v in self.parameter[1])

    def __repr__(self) -> str:
        return (
            f"ParameterizedSubtask({self.name!r}, parameter=({self.parameter[0]!r}, {list(self.values)!r}))"
        )
