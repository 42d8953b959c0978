"""Factored finite state spaces with a mixed-radix index.

A :class:`FactoredSpace` is an ordered list of named variables, each with a
finite domain given either as a size ``n`` (values ``0 .. n-1``) or as an
explicit list of values. A state is one value per variable; its index is the
mixed-radix number of its value *codes* (position of the value in its domain),
last variable fastest::

    index = ((c_0 * n_1 + c_1) * n_2 + c_2) * ... + c_{k-1}

For Taxi, ``((row * 5 + col) * 5 + passenger) * 4 + destination``, which is
gymnasium's own encoding.

Size guards
-----------
Everything that allocates in proportion to a space (its variables' value tables,
:meth:`FactoredSpace.decode`, :meth:`hmdp.TabularMDP.from_step`, the domain builders in
:mod:`hmdp.domains`, the ``hmdp`` command line) first estimates the bytes it will need and
calls :func:`check_allocation`, which raises :class:`MemoryLimitError` naming the size and
the estimate when the estimate exceeds the budget, before any allocation or long loop.

The budget is ``MEMORY_SAFETY`` (0.8) times the available memory: ``MemAvailable`` of
``/proc/meminfo``, else ``psutil.virtual_memory().available`` where psutil is installed,
else :data:`DEFAULT_AVAILABLE_MEMORY` (8 GiB). The environment variable
``HMDP_MEMORY_LIMIT`` overrides it: a byte count with an optional ``K``, ``M``, ``G`` or
``T`` suffix (powers of 1024; ``HMDP_MEMORY_LIMIT=64G``) is the budget itself, with no
safety factor; ``off`` (or ``none``) turns the guards off. Every function that checks also
takes the budget as a keyword, ``memory_limit=``, with the same meaning.
Estimates below 64 MiB are never checked (no read of ``/proc/meminfo``).

Model estimates (bytes; ``S`` states, ``A`` actions, ``nnz`` stored transitions,
``i = 4`` for int32 CSR indices where they fit, else 8):

- a resident :class:`~hmdp.TabularMDP` (:func:`model_bytes`):
  ``nnz (8 + i) + (S A + 1) i + S A (8 + 1) + S (8 + 1)``: the CSR transitions (data,
  indices, row pointers), the rewards, the availability mask, ``initial`` and ``terminal``;
- a vectorized build through ``TabularMDP.from_table`` from a table of ``n`` entries
  (:func:`table_build_bytes`): ``200 n + 32 S A + 64 S``, the peak measured on Taxi
  (170-220 bytes an entry: five 8-byte columns, their concatenation, the COO to CSR
  conversion and the validated copy);
- a flat solve (:func:`solve_bytes`): ``model_bytes(S, A, nnz) + 16 S A + 48 S``;
- a Python build through ``TabularMDP.from_step`` (:func:`check_step_model`): at least one
  transition per pair, ``S A (8 + 1 + 112) + 9 S + model_bytes(S, A, S A)``: the reward
  sums, the availability mask, and 112 bytes a transition held in Python lists (three list
  slots, two ints and a float) before the CSR is built.
"""

from __future__ import annotations

import math
import os
import sys
from collections.abc import Hashable, Iterable, Iterator, Sequence
from typing import Any

import numpy as np

from hmdp._errors import ModelError, ModelTypeError, SpaceError

__all__ = [
    "DEFAULT_AVAILABLE_MEMORY",
    "MEMORY_LIMIT_ENV",
    "MEMORY_SAFETY",
    "FactoredSpace",
    "MemoryLimitError",
    "State",
    "Variable",
    "available_memory",
    "check_allocation",
    "check_step_model",
    "format_bytes",
    "memory_budget",
    "model_bytes",
    "progress",
    "solve_bytes",
    "table_build_bytes",
]


# ---- size guards ------------------------------------------------------------------------------
class MemoryLimitError(ModelError, MemoryError):
    """A space, model or domain would need more memory than the budget allows.

    Raised by :func:`check_allocation` before anything is allocated; the message names the
    size, the estimate and the budget. A :class:`~hmdp.ModelError` (hence ``ValueError``)
    and a ``MemoryError``, so callers catching either still do.
    """


#: environment variable overriding the memory budget of the size guards (module docstring)
MEMORY_LIMIT_ENV = "HMDP_MEMORY_LIMIT"
#: available memory assumed where neither /proc/meminfo nor psutil tells: 8 GiB
DEFAULT_AVAILABLE_MEMORY = 8 * 2**30
#: an estimate may use at most this fraction of the available memory
MEMORY_SAFETY = 0.8
_MEMINFO = "/proc/meminfo"
#: estimates below this are not checked (no read of /proc/meminfo): 64 MiB
_CHECK_FLOOR = 64 * 2**20
_SUFFIX = {"": 1, "B": 1, "K": 2**10, "M": 2**20, "G": 2**30, "T": 2**40, "P": 2**50}
#: peak bytes per (s, a, s') table entry of a vectorized build (module docstring)
TABLE_ENTRY_BYTES = 200
#: bytes of one transition held in from_step's Python lists (3 list slots, 2 ints, a float)
STEP_ENTRY_BYTES = 112
#: bytes per value of a Variable's value tuple and code table (measured 122 for ints)
VALUE_BYTES = 130
#: from_step shows a progress bar from this many (state, action) pairs on
PROGRESS_PAIRS = 200_000


def format_bytes(n: float) -> str:
    """Format a byte count with a binary unit: ``format_bytes(1.5 * 2**30) == '1.50 GiB'``."""
    if not math.isfinite(n):
        return f"{n} B"
    for unit in ("B", "KiB", "MiB", "GiB", "TiB", "PiB"):
        if abs(n) < 1024 or unit == "PiB":
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.2f} {unit}"
        n /= 1024
    raise AssertionError("unreachable")  # pragma: no cover


def _parse_limit(value: object, where: str) -> int | None:
    """Parse a budget override: bytes (int), ``"64G"``-style text, or ``"off"`` / None for none."""
    if value is None:
        return None
    if isinstance(value, (int, np.integer)) and not isinstance(value, bool):
        if value <= 0:
            raise ModelError(f"{where} must be a positive byte count or 'off'; got {value!r}")
        return int(value)
    if isinstance(value, str):
        text = value.strip().upper().removesuffix("IB").removesuffix("B")
        if text in ("OFF", "NONE"):
            return None
        unit = text[-1:] if text[-1:] in _SUFFIX else ""
        try:
            number = float(text[: len(text) - len(unit)])
        except ValueError:
            number = math.nan
        if number > 0 and math.isfinite(number):
            return int(number * _SUFFIX[unit])
    raise ModelError(
        f"{where} must be a byte count with an optional K, M, G or T suffix (e.g. 64G), or 'off'; "
        f"got {value!r}"
    )


def _read_available() -> tuple[int, str]:
    """Available memory in bytes and where it was read."""
    try:
        with open(_MEMINFO, encoding="ascii") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024, "MemAvailable"
    except (OSError, ValueError, IndexError):
        pass
    try:
        import psutil  # type: ignore[import-untyped]  # optional; no stubs needed
    except ImportError:
        return DEFAULT_AVAILABLE_MEMORY, "default (no /proc/meminfo, no psutil)"
    return int(psutil.virtual_memory().available), "psutil"


def available_memory() -> int:
    """Return the available memory in bytes (``MemAvailable``, else psutil, else 8 GiB)."""
    return _read_available()[0]


_UNSET: Any = object()


def memory_budget(memory_limit: object = _UNSET) -> tuple[int | None, str]:
    """Return the byte budget of the size guards, and a phrase saying where it comes from.

    Parameters
    ----------
    memory_limit : int, str or None, optional
        An explicit budget (bytes, ``"64G"``, or ``"off"`` / None for no limit); when omitted,
        ``HMDP_MEMORY_LIMIT``, else :data:`MEMORY_SAFETY` times :func:`available_memory`.

    Returns
    -------
    (int or None, str)
        The budget in bytes (None: unlimited) and its source, for messages.
    """
    if memory_limit is not _UNSET:
        return _parse_limit(memory_limit, "memory_limit"), "memory_limit"
    env = os.environ.get(MEMORY_LIMIT_ENV)
    if env is not None and env.strip():
        return _parse_limit(env, MEMORY_LIMIT_ENV), f"{MEMORY_LIMIT_ENV}={env.strip()}"
    avail, source = _read_available()
    return int(avail * MEMORY_SAFETY), (
        f"{MEMORY_SAFETY:.0%} of the {format_bytes(avail)} available ({source})"
    )


def check_allocation(nbytes: float, *, what: str, size: str = "", memory_limit: object = _UNSET) -> None:
    """Refuse an allocation of about ``nbytes`` bytes that the memory budget does not allow.

    Parameters
    ----------
    nbytes : float
        Estimated peak bytes (the formulas of the module docstring).
    what : str
        What would be built, for the message (``"taxi.make(size=3000, terminals=4)"``).
    size : str, optional
        The size that drives the estimate (``"36,000,000,000 states x 6 actions"``).
    memory_limit : int, str or None, optional
        Budget override (:func:`memory_budget`).

    Raises
    ------
    MemoryLimitError
        If ``nbytes`` exceeds the budget; names ``what``, ``size``, the estimate, the budget
        and how to override it.
    """
    if nbytes < _CHECK_FLOOR:
        return
    budget, source = memory_budget(memory_limit)
    if budget is None or nbytes <= budget:
        return
    on = f" ({size})" if size else ""
    raise MemoryLimitError(
        f"{what}{on} needs about {format_bytes(nbytes)} of memory; the budget is "
        f"{format_bytes(budget)}, {source}. Use a smaller size, or raise the budget with "
        f"{MEMORY_LIMIT_ENV}=<bytes, e.g. 64G> (or 'off') at your own risk"
    )


def model_bytes(n_states: int, n_actions: int, nnz: int) -> int:
    """Bytes of a resident :class:`~hmdp.TabularMDP` (module docstring).

    ``nnz (8 + i) + (S A + 1) i + S A (8 + 1) + S (8 + 1)``, ``i = 4`` where int32 CSR
    indices fit (``S A`` and ``nnz`` below 2**31), else 8.
    """
    S, A, nnz = int(n_states), int(n_actions), int(nnz)
    i = 4 if max(S * A, nnz) < 2**31 else 8
    return nnz * (8 + i) + (S * A + 1) * i + S * A * 9 + S * 9


def solve_bytes(n_states: int, n_actions: int, nnz: int) -> int:
    """Working bytes of a flat solve of a resident model (value iteration; the ``hmdp`` CLI's check).

    ``model_bytes(S, A, nnz) + 16 S A + 48 S``: the solver's own form of the model, the
    Q table and its policy, and six state vectors.
    """
    S, A = int(n_states), int(n_actions)
    return model_bytes(S, A, nnz) + 16 * S * A + 48 * S


def table_build_bytes(n_states: int, n_actions: int, entries: int) -> int:
    """Peak bytes of a vectorized build through ``TabularMDP.from_table`` from ``entries`` rows.

    ``200 entries + 32 S A + 64 S`` (module docstring; measured on Taxi).
    """
    return TABLE_ENTRY_BYTES * int(entries) + 32 * int(n_states) * int(n_actions) + 64 * int(n_states)


def check_step_model(space: FactoredSpace, n_actions: int, *, memory_limit: object = _UNSET) -> None:
    """Refuse a ``TabularMDP.from_step`` build whose estimate exceeds the memory budget.

    Called by :meth:`hmdp.TabularMDP.from_step` before its loops. The estimate
    (module docstring) assumes one transition per pair, the least a model can have:
    ``S A (8 + 1 + 112) + 9 S + model_bytes(S, A, S A)``.

    Parameters
    ----------
    space : FactoredSpace
    n_actions : int
    memory_limit : int, str or None, optional
        Budget override (:func:`memory_budget`).

    Raises
    ------
    MemoryLimitError
    """
    S, A = int(space.size), int(n_actions)
    pairs = S * A
    est = pairs * (9 + STEP_ENTRY_BYTES) + 9 * S + model_bytes(S, A, pairs)
    check_allocation(
        est,
        what="TabularMDP.from_step",
        size=f"{S:,} states x {A} actions, a Python step call per pair",
        memory_limit=memory_limit,
    )


def progress(
    iterable: Iterable[Any], *, total: int, what: str, unit: str = " states", work: int | None = None
) -> Iterable[Any]:
    """Wrap a long loop of a model build in a tqdm bar on stderr.

    Parameters
    ----------
    iterable : iterable
        The loop (``space`` itself for a loop over states).
    total : int
        Its length.
    what : str
        The bar's label.
    unit : str
    work : int, optional
        The size of the loop's work (e.g. state-action pairs); no bar below
        :data:`PROGRESS_PAIRS` (default ``total``).

    Returns
    -------
    iterable
        ``iterable`` itself for a short loop; otherwise a tqdm bar over it that appears after
        one second, only on a terminal, and is erased at the end.
    """
    if (total if work is None else work) < PROGRESS_PAIRS:
        return iterable
    from tqdm import tqdm

    return tqdm(
        iterable,
        total=total,
        desc=f"hmdp: {what}",
        unit=unit,
        file=sys.stderr,
        delay=1.0,
        leave=False,
        disable=None,  # no bar where stderr is not a terminal
    )


class Variable:
    """One named variable of a :class:`FactoredSpace`.

    Parameters
    ----------
    name : str
        Variable name; must be a valid Python identifier (states expose it as an attribute).
    domain : int or sequence of hashable
        Either the number of values (values are ``0 .. n-1``) or the values themselves.

    Raises
    ------
    MemoryLimitError
        If a size ``n`` needs more than the memory budget for its value table
        (about 130 bytes a value; module docstring, Size guards).
    """

    __slots__ = ("_codes", "name", "values")

    def __init__(self, name: str, domain: int | Sequence[Hashable]) -> None:
        if not isinstance(name, str) or not name.isidentifier():
            raise SpaceError(f"variable name must be a Python identifier; got {name!r}")
        if isinstance(domain, (int, np.integer)) and not isinstance(domain, bool):
            if domain < 1:
                raise SpaceError(f"variable {name!r}: size must be >= 1; got {domain}")
            check_allocation(
                VALUE_BYTES * int(domain),
                what=f"Variable({name!r}, {int(domain)})",
                size=f"{int(domain):,} values, about {VALUE_BYTES} bytes each in its value table",
            )
            values: tuple[Hashable, ...] = tuple(range(int(domain)))
        elif isinstance(domain, (str, bytes)) or not isinstance(domain, Iterable):
            raise ModelTypeError(
                f"variable {name!r}: domain must be a size (int) or a sequence of values; "
                f"got {type(domain).__name__}"
            )
        else:
            values = tuple(domain)
            if not values:
                raise SpaceError(f"variable {name!r}: empty domain")
        codes: dict[Hashable, int] = {}
        for i, v in enumerate(values):
            try:
                if v in codes:
                    raise SpaceError(f"variable {name!r}: duplicate value {v!r}")
            except TypeError as exc:
                raise ModelTypeError(f"variable {name!r}: value {v!r} is not hashable") from exc
            codes[v] = i
        self.name = name
        self.values = values
        self._codes = codes

    @property
    def size(self) -> int:
        """Number of values."""
        return len(self.values)

    def code(self, value: Hashable) -> int:
        """Position of ``value`` in the domain; raises :class:`SpaceError` if unknown."""
        try:
            c = self._codes[value]
        except (KeyError, TypeError):
            c = None
        if c is not None and (
            not isinstance(value, (bool, np.bool_)) or isinstance(self.values[c], (bool, np.bool_))
        ):
            return c
        # numpy integers and the like hash equal to their Python value; bools do too, so
        # refuse them explicitly where the domain is integer-valued.
        shown = ", ".join(repr(v) for v in self.values[:8]) + (", ..." if self.size > 8 else "")
        raise SpaceError(f"variable {self.name!r}: unknown value {value!r}; known: {shown}")

    def __getstate__(self) -> tuple[str, tuple[Hashable, ...]]:
        return (self.name, self.values)

    def __setstate__(self, state: tuple[str, tuple[Hashable, ...]]) -> None:
        name, values = state
        self.name = name
        self.values = values
        self._codes = {v: i for i, v in enumerate(values)}

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Variable) and (self.name, self.values) == (other.name, other.values)

    def __hash__(self) -> int:
        return hash((self.name, self.values))

    def __repr__(self) -> str:
        if self.values == tuple(range(self.size)):
            return f"Variable({self.name!r}, {self.size})"
        return f"Variable({self.name!r}, {list(self.values)!r})"


class State:
    """A point of a :class:`FactoredSpace`: one value per variable.

    Values are read as attributes (``s.row``), by position (``s[0]``) or by
    unpacking. States are immutable and hashable; two states are equal when
    they belong to equal spaces and hold equal values.
    """

    __slots__ = ("_space", "_values")

    def __init__(self, space: FactoredSpace, values: tuple[Hashable, ...]) -> None:
        object.__setattr__(self, "_space", space)
        object.__setattr__(self, "_values", values)

    @property
    def space(self) -> FactoredSpace:
        """The space this state belongs to."""
        return self._space

    @property
    def index(self) -> int:
        """Mixed-radix index of this state in its space."""
        return self._space.index(self)

    def __getattr__(self, name: str) -> Any:
        space = object.__getattribute__(self, "_space")
        pos = space._position.get(name)
        if pos is None:
            raise AttributeError(f"state has no variable {name!r}; variables: {', '.join(space.names)}")
        return object.__getattribute__(self, "_values")[pos]

    def __setattr__(self, name: str, value: object) -> None:
        raise AttributeError("State is immutable; use state.replace(name=value)")

    def replace(self, **changes: Hashable) -> State:
        """Return a copy with some variables changed (values are validated)."""
        values = list(self._values)
        for name, value in changes.items():
            pos = self._space._position.get(name)
            if pos is None:
                raise SpaceError(f"unknown variable {name!r}; variables: {', '.join(self._space.names)}")
            self._space.variables[pos].code(value)
            values[pos] = value
        return State(self._space, tuple(values))

    def as_dict(self) -> dict[str, Hashable]:
        """Variable name -> value."""
        return dict(zip(self._space.names, self._values, strict=True))

    def __getitem__(self, i: int) -> Hashable:
        return self._values[i]

    def __iter__(self) -> Iterator[Hashable]:
        return iter(self._values)

    def __len__(self) -> int:
        return len(self._values)

    def __eq__(self, other: object) -> bool:
        if isinstance(other, State):
            return self._values == other._values and self._space == other._space
        return NotImplemented

    def __hash__(self) -> int:
        return hash(self._values)

    def __reduce__(self) -> tuple[Any, ...]:
        return (State, (self._space, self._values))

    def __repr__(self) -> str:
        inner = ", ".join(f"{n}={v!r}" for n, v in zip(self._space.names, self._values, strict=True))
        return f"State({inner})"


#: Names no variable may take: the attributes of :class:`State` itself (its properties,
#: methods, slots and the special names of ``dir(State)``), which Python finds before
#: ``State.__getattr__`` reads a variable, so ``state.index`` could never mean a variable
#: ``index``. Derived from the class, so a new State attribute is reserved at once.
RESERVED_NAMES: frozenset[str] = frozenset(dir(State)) | frozenset(State.__slots__)


def _check_variable_name(name: str) -> None:
    """Refuse a variable name that a :class:`State` attribute would shadow (:data:`RESERVED_NAMES`)."""
    if name not in RESERVED_NAMES:
        return
    public = ", ".join(sorted(n for n in RESERVED_NAMES if not n.startswith("_")))
    private = ", ".join(sorted(n for n in RESERVED_NAMES if n.startswith("_") and not n.startswith("__")))
    raise SpaceError(
        f"variable name {name!r} is reserved: State has an attribute {name!r} of its own, so "
        f"state.{name} would not read the variable; reserved names: {public}, {private} and the "
        f"special (dunder) names of dir(State); rename the variable"
    )


class FactoredSpace:
    """A finite state space factored into named variables.

    Parameters
    ----------
    variables : sequence of (name, domain)
        ``domain`` is a size ``n`` (values ``0 .. n-1``) or a sequence of values. A name
        must be a Python identifier and not one of :class:`State`'s own attributes
        (``index``, ``space``, ``replace``, ``as_dict``, its private and special names):
        states expose each variable as an attribute.

    Raises
    ------
    SpaceError
        No variables, duplicate names, a reserved name (the message lists them), or a bad
        domain.

    Examples
    --------
    >>> space = FactoredSpace([("row", 5), ("col", 5), ("passenger", ["R", "G", "Y", "B", "taxi"]),
    ...                        ("destination", ["R", "G", "Y", "B"])])
    >>> space.size
    500
    >>> s = space.state(17)
    >>> (s.row, s.col, s.passenger, s.destination)
    (0, 0, 'taxi', 'G')
    >>> space.index(s)
    17
    """

    def __init__(self, variables: Sequence[tuple[str, int | Sequence[Hashable]]]) -> None:
        if isinstance(variables, (str, bytes)) or not isinstance(variables, Iterable):
            raise ModelTypeError(
                f"variables must be a sequence of (name, domain) pairs; got {type(variables).__name__}"
            )
        parsed: list[Variable] = []
        for item in variables:
            if isinstance(item, Variable):
                parsed.append(item)
                continue
            if not isinstance(item, tuple) or len(item) != 2:
                raise ModelTypeError(f"each variable must be a (name, domain) pair; got {item!r}")
            parsed.append(Variable(item[0], item[1]))
        if not parsed:
            raise SpaceError("a FactoredSpace needs at least one variable")
        names = [v.name for v in parsed]
        for name in names:
            _check_variable_name(name)
        dupes = sorted({n for n in names if names.count(n) > 1})
        if dupes:
            raise SpaceError(f"duplicate variable names: {', '.join(dupes)}")
        self.variables: tuple[Variable, ...] = tuple(parsed)
        self._init_derived()

    def _init_derived(self) -> None:
        self._position = {v.name: i for i, v in enumerate(self.variables)}
        self.shape: tuple[int, ...] = tuple(v.size for v in self.variables)
        size = 1
        for n in self.shape:
            size *= n
        if size >= 2**63:
            raise SpaceError(
                f"a FactoredSpace of shape {self.shape} has {size:,} states; indices must fit int64 "
                f"(below 2**63)"
            )
        self.size: int = size
        # radix[i] = product of the sizes of the variables after i (last variable fastest)
        radix = np.ones(len(self.shape), dtype=np.int64)
        for i in range(len(self.shape) - 2, -1, -1):
            radix[i] = radix[i + 1] * self.shape[i + 1]
        self.radix: np.ndarray = radix  # [k]

    def __getstate__(self) -> tuple[Variable, ...]:
        return self.variables

    def __setstate__(self, state: tuple[Variable, ...]) -> None:
        self.variables = state
        self._init_derived()

    # ---- introspection -------------------------------------------------------------------
    @property
    def names(self) -> tuple[str, ...]:
        """Variable names, in index order."""
        return tuple(v.name for v in self.variables)

    def variable(self, name: str) -> Variable:
        """Return the :class:`Variable` called ``name``."""
        pos = self._position.get(name)
        if pos is None:
            raise SpaceError(f"unknown variable {name!r}; variables: {', '.join(self.names)}")
        return self.variables[pos]

    def position(self, name: str) -> int:
        """Column of variable ``name`` in :meth:`decode` output."""
        self.variable(name)
        return self._position[name]

    def code(self, name: str, value: Hashable) -> int:
        """Code (position in its domain) of ``value`` for variable ``name``."""
        return self.variable(name).code(value)

    def __len__(self) -> int:
        return self.size

    def __eq__(self, other: object) -> bool:
        return isinstance(other, FactoredSpace) and self.variables == other.variables

    def __hash__(self) -> int:
        return hash(self.variables)

    def __repr__(self) -> str:
        return f"FactoredSpace({list(self.variables)!r})"

    def to_spec(self) -> list[tuple[str, list[Hashable]]]:
        """JSON-friendly description: ``[(name, values), ...]`` (inverse of the constructor)."""
        return [(v.name, list(v.values)) for v in self.variables]

    # ---- scalar conversions --------------------------------------------------------------
    def state(self, index: int | np.integer) -> State:
        """Return the :class:`State` with mixed-radix index ``index``."""
        if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
            raise ModelTypeError(f"state index must be an integer; got {type(index).__name__}")
        i = int(index)
        if not 0 <= i < self.size:
            raise SpaceError(f"state index {i} out of range [0, {self.size})")
        values = []
        for var, r in zip(self.variables, self.radix, strict=True):
            c, i = divmod(i, int(r))
            values.append(var.values[c])
        return State(self, tuple(values))

    def make(self, *args: Hashable, **kwargs: Hashable) -> State:
        """Build a validated state from values, positionally or by name.

        ``space.make(2, 3, "taxi", "R")`` or ``space.make(row=2, col=3, passenger="taxi", destination="R")``.
        """
        if args and kwargs:
            raise ModelTypeError("give state values either positionally or by name, not both")
        if kwargs:
            missing = [n for n in self.names if n not in kwargs]
            extra = [n for n in kwargs if n not in self._position]
            if extra:
                raise SpaceError(
                    f"unknown variable(s) {', '.join(extra)}; variables: {', '.join(self.names)}"
                )
            if missing:
                raise SpaceError(f"missing value(s) for {', '.join(missing)}")
            args = tuple(kwargs[n] for n in self.names)
        return State(self, tuple(self._validated_values(args)))

    def _validated_values(self, values: Sequence[Hashable]) -> list[Hashable]:
        if len(values) != len(self.variables):
            raise SpaceError(
                f"a state of this space has {len(self.variables)} values ({', '.join(self.names)}); "
                f"got {len(values)}: {tuple(values)!r}"
            )
        out = []
        for var, v in zip(self.variables, values, strict=True):
            var.code(v)
            out.append(v)
        return out

    def codes(self, state: State | Sequence[Hashable]) -> tuple[int, ...]:
        """Value codes of a state (or a plain tuple of values)."""
        if isinstance(state, State):
            if state.space is not self and state.space != self:
                raise SpaceError(f"{state!r} belongs to another space")
            values: Sequence[Hashable] = state._values
        elif isinstance(state, (tuple, list)):
            values = state
        else:
            raise ModelTypeError(f"expected a State or a tuple of values; got {type(state).__name__}")
        if len(values) != len(self.variables):
            raise SpaceError(
                f"a state of this space has {len(self.variables)} values ({', '.join(self.names)}); "
                f"got {len(values)}: {tuple(values)!r}"
            )
        return tuple(var.code(v) for var, v in zip(self.variables, values, strict=True))

    def index(self, state: State | Sequence[Hashable]) -> int:
        """Mixed-radix index of a state, given as a :class:`State` or a plain tuple of values."""
        idx = 0
        for c, r in zip(self.codes(state), self.radix, strict=True):
            idx += c * int(r)
        return idx

    def __iter__(self) -> Iterator[State]:
        return (self.state(i) for i in range(self.size))

    def states(self) -> Iterator[State]:
        """All states in index order."""
        return iter(self)

    # ---- vectorized conversions ----------------------------------------------------------
    def encode(self, columns: np.ndarray) -> np.ndarray:
        """Compute the indices of states given by value codes.

        Parameters
        ----------
        columns : int array, shape (n, k) or (k,)
            Value codes, one column per variable in order.

        Returns
        -------
        int64 array, shape (n,) (or a scalar array for a single state)
        """
        cols = np.asarray(columns)
        if cols.dtype.kind not in "iu":
            raise ModelTypeError(f"encode expects integer codes; got dtype {cols.dtype}")
        if cols.shape[-1:] != (len(self.shape),):
            raise SpaceError(f"encode expects codes of shape (n, {len(self.shape)}); got {cols.shape}")
        shape = np.asarray(self.shape)
        bad = (cols < 0) | (cols >= shape)
        if bad.any():
            row, col = np.argwhere(bad.reshape(-1, len(self.shape)))[0]
            flat = cols.reshape(-1, len(self.shape))
            raise SpaceError(
                f"code {int(flat[row, col])} out of range [0, {self.shape[col]}) for variable "
                f"{self.names[col]!r} (row {int(row)})"
            )
        return (cols.astype(np.int64) * self.radix).sum(axis=-1)

    def decode(self, indices: np.ndarray | Sequence[int] | None = None) -> np.ndarray:
        """Value codes of states given by index.

        Parameters
        ----------
        indices : int array, shape (n,), optional
            State indices; all states in order when omitted.

        Returns
        -------
        int64 array, shape (n, k)

        Raises
        ------
        MemoryLimitError
            If the ``n (8 + 16 k)`` bytes of its peak exceed the memory budget (module docstring).
        """
        n = self.size if indices is None else int(np.size(indices))
        k = len(self.shape)
        check_allocation(
            n * (8 + 16 * k),
            what="FactoredSpace.decode",
            size=f"{n:,} states x {k} variables, {8 + 16 * k} bytes a state at the peak",
        )
        idx = np.arange(self.size, dtype=np.int64) if indices is None else np.asarray(indices)
        if idx.dtype.kind not in "iu":
            raise ModelTypeError(f"decode expects integer indices; got dtype {idx.dtype}")
        idx = idx.astype(np.int64)
        if idx.size and (idx.min() < 0 or idx.max() >= self.size):
            bad = idx[(idx < 0) | (idx >= self.size)][0]
            raise SpaceError(f"state index {int(bad)} out of range [0, {self.size})")
        shape = np.asarray(self.shape, dtype=np.int64)
        return (idx[..., None] // self.radix) % shape

    def columns(self, indices: np.ndarray | None = None) -> dict[str, np.ndarray]:
        """Return decoded codes as a dict ``name -> int64 array (n,)``; all states by default."""
        codes = self.decode(indices)
        return {n: codes[..., i] for i, n in enumerate(self.names)}
