"""Context hierarchies: a DAG of context variables whose root-to-leaf paths are the contexts.

Seed paper, section 2.2 (figure 1a): each internal node of the DAG is a context
variable with a finite value set; a dummy root sits above the nodes without
parents and dummy leaves below the nodes that may end a path. A *context* is a
path ``(V_1, ..., V_N)`` from the root to a leaf with one value per variable on
it, ``V_1 = v_1, ..., V_N = v_N``; its reward is the composition of the node
modules along the path (eq. 4, :class:`chirl.ModularReward`).

Labels. A context prints as its components joined by ``/``: ``name(value)`` for
a variable with several values, ``name`` for a single-valued one; Taxi's contexts
are ``Get``, ``Put``, ``Get/Nav(R)``, ..., ``Put/Nav(B)``, which are the call stacks
of its task graph below the root. :meth:`ContextHierarchy.context` accepts a
:class:`Context`, such a string, a sequence of components (a call stack such as
``("Get", "Nav(R)")``), a sequence of ``(variable, value)`` pairs or an index.
"""

from __future__ import annotations

import itertools
import json
import re
from collections.abc import Hashable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

from chirl._errors import ContextError

__all__ = ["Context", "ContextHierarchy"]

_COMPONENT = re.compile(r"^(?P<name>[^()=/]+)(?:\((?P<paren>.*)\)|=(?P<eq>.*))$")


@dataclass(frozen=True)
class Context:
    """One context: a root-to-leaf path of the hierarchy with a value for each variable on it."""

    path: tuple[str, ...]  # [N] variable (node) names, root first, dummy root and leaf excluded
    values: tuple[Hashable, ...]  # [N] the value of each variable on the path
    label: str  # "Get/Nav(R)": components joined by "/"

    def __str__(self) -> str:
        return self.label

    def __len__(self) -> int:
        return len(self.path)

    def items(self) -> tuple[tuple[str, Hashable], ...]:
        """Return the ``(variable, value)`` pairs along the path."""
        return tuple(zip(self.path, self.values, strict=True))


class ContextHierarchy:
    """A DAG of context variables with a dummy root and dummy leaves (seed paper, section 2.2).

    Parameters
    ----------
    variables : mapping or sequence of (name, values)
        Each context variable and its finite value set (a sequence of distinct hashable values,
        or a size ``n`` for values ``0 .. n-1``). Order is kept: it is the order of the nodes.
    edges : sequence of (parent, child), optional
        Dependencies between variables. Variables without a parent hang below the dummy root.
    ends : iterable of str, optional
        Variables that may end a context path (have an edge to a dummy leaf). Variables without
        children always may. Default: only those. :meth:`from_taskgraph` marks every subtask family,
        since every subtask has its own leaf MDP (Taxi's ``Get`` is a context, and so is ``Get/Nav(R)``).
    allowed : iterable of context labels, optional
        Keep only these contexts (labels in any form :meth:`context` reads; each must be a
        root-to-leaf path with a value per variable). Default: every path with every combination of
        values. :meth:`from_taskgraph` passes the graph's call paths, so a subtask called with only
        some bindings of a family yields only those contexts. A list equal to the full set is the
        same as the default.

    Raises
    ------
    ContextError
        On an empty or duplicated value set, an edge naming an unknown variable, a self loop, a cycle,
        an ``allowed`` label that is not a path of the DAG, or an empty ``allowed``.

    Examples
    --------
    >>> h = ContextHierarchy({"rule": ["RS", "LS"], "intention": ["ST", "TL", "TR"]}, [("rule", "intention")])
    >>> [c.label for c in h.contexts][:2]
    ['rule(RS)/intention(ST)', 'rule(RS)/intention(TL)']
    """

    def __init__(
        self,
        variables: Mapping[str, Sequence[Hashable] | int] | Sequence[tuple[str, Sequence[Hashable] | int]],
        edges: Iterable[tuple[str, str]] = (),
        *,
        ends: Iterable[str] | None = None,
        allowed: Iterable[Context | str | Sequence[Any]] | None = None,
    ) -> None:
        items = list(variables.items()) if isinstance(variables, Mapping) else list(variables)
        if not items:
            raise ContextError("a context hierarchy needs at least one variable")
        self._values: dict[str, tuple[Hashable, ...]] = {}
        for entry in items:
            if not (isinstance(entry, tuple) and len(entry) == 2):
                raise ContextError(f"variables must be (name, values) pairs; got {entry!r}")
            name, dom = entry
            if not isinstance(name, str) or not name or any(ch in name for ch in "/().=:"):
                raise ContextError(f"variable name must be a non-empty string without '/().=:'; got {name!r}")
            if name in self._values:
                raise ContextError(f"variable {name!r} is defined twice")
            if isinstance(dom, int) and not isinstance(dom, bool):
                vals: tuple[Hashable, ...] = tuple(range(dom))
            elif isinstance(dom, (str, bytes)) or not isinstance(dom, Iterable):
                raise ContextError(f"variable {name!r}: values must be a sequence or a size; got {dom!r}")
            else:
                vals = tuple(dom)
            if not vals:
                raise ContextError(f"variable {name!r} has no values")
            try:
                if len(set(vals)) != len(vals):
                    dup = next(v for v in vals if vals.count(v) > 1)
                    raise ContextError(f"variable {name!r}: duplicate value {dup!r}")
            except TypeError as exc:
                raise ContextError(f"variable {name!r}: values must be hashable; got {vals!r}") from exc
            texts = [str(v) for v in vals]
            if len(set(texts)) != len(texts):
                raise ContextError(f"variable {name!r}: values {vals!r} do not print distinctly")
            self._values[name] = vals
        self._children: dict[str, list[str]] = {n: [] for n in self._values}
        self._parents: dict[str, list[str]] = {n: [] for n in self._values}
        self._edges: list[tuple[str, str]] = []
        for edge in edges:
            if not (isinstance(edge, tuple) and len(edge) == 2):
                raise ContextError(f"edges must be (parent, child) pairs; got {edge!r}")
            u, v = edge
            for end in (u, v):
                if end not in self._values:
                    raise ContextError(
                        f"edge ({u!r}, {v!r}) names unknown variable {end!r}; "
                        f"known: {', '.join(self._values)}"
                    )
            if u == v:
                raise ContextError(f"edge ({u!r}, {v!r}) is a self loop")
            if v in self._children[u]:
                continue
            self._children[u].append(v)
            self._parents[v].append(u)
            self._edges.append((u, v))
        self._order = self._topological_order()
        end_set = {n for n in self._values if not self._children[n]}
        if ends is not None:
            for n in ends:
                if n not in self._values:
                    raise ContextError(f"ends names unknown variable {n!r}; known: {', '.join(self._values)}")
                end_set.add(n)
        self._ends = end_set
        self._set_contexts(tuple(self._enumerate()))
        self._allowed: frozenset[Context] | None = None
        if allowed is not None:
            if isinstance(allowed, (str, Context)):
                raise ContextError(f"allowed must be an iterable of context labels; got {allowed!r}")
            keep = frozenset(self.context(label) for label in allowed)
            if not keep:
                raise ContextError("allowed is empty: a context hierarchy needs at least one context")
            if len(keep) < len(self._contexts):
                self._allowed = keep
                self._set_contexts(tuple(c for c in self._contexts if c in keep))

    def _set_contexts(self, contexts: tuple[Context, ...]) -> None:
        self._contexts = contexts
        self._index = {c: i for i, c in enumerate(self._contexts)}
        self._by_label = {c.label: c for c in self._contexts}

    # ---- construction from a task graph ---------------------------------------------------
    @classmethod
    def from_taskgraph(cls, graph: Any, *, include_root: bool = False) -> ContextHierarchy:
        """One variable per subtask family of a MAXQ task graph, one context per call path.

        A parameterized family (Taxi's ``Nav``) gets one value per binding (``R, G, Y, B``); a normal
        subtask gets a single value, its own name. Edges go from parent to child family. The contexts
        are exactly the graph's call paths below the root (all of them, root included, with
        ``include_root``): every subtask has a leaf MDP of its own, and a family's binding appears
        under a parent only where that parent calls it (``allowed``), not every combination of values.

        Parameters
        ----------
        graph : hmdp.taskgraph.TaskGraph
            The task graph; its ``subtasks`` (bound, children before parents) and ``root`` are read.
        include_root : bool
            Make the root subtask a context variable too.

        Returns
        -------
        ContextHierarchy
            Taxi: variables Get, Put, Nav (4 values), edges Get -> Nav, Put -> Nav, 10 contexts.

        Raises
        ------
        ContextError
            When a subtask has no name, the graph has no subtask below its root, a call path is
            recursive, or a call path is not a root-to-leaf path of the family DAG (a family called
            both from the root and from below it).
        """
        subtasks = list(getattr(graph, "subtasks", ()))
        if not subtasks:
            raise ContextError(f"from_taskgraph: {type(graph).__name__} has no subtasks")
        root = getattr(graph, "root", None)
        root_task = root if root is not None else subtasks[-1]
        root_name = _subtask_name(root_task)
        families: dict[str, list[Hashable]] = {}
        edges: list[tuple[str, str]] = []
        by_name = {_subtask_name(t): t for t in subtasks}
        by_name.setdefault(root_name, root_task)
        for task in subtasks:
            name = _subtask_name(task)
            if name == root_name and not include_root:
                continue
            fam, value = subtask_family(task)
            vals = families.setdefault(fam, [])
            if value not in vals:
                vals.append(value)
        for task in subtasks:
            name = _subtask_name(task)
            if name == root_name and not include_root:
                continue
            fam, _ = subtask_family(task)
            for cname in _subtask_children(task, by_name):
                cfam, _ = subtask_family(by_name[cname])
                if (fam, cfam) not in edges:
                    edges.append((fam, cfam))
        if not families:
            raise ContextError("from_taskgraph: the task graph has no subtask below its root")
        paths = _call_paths(root_name, by_name)
        if not include_root:
            paths = [p[1:] for p in paths if len(p) > 1]
        allowed = [tuple(subtask_family(by_name[n]) for n in p) for p in paths]
        hierarchy = cls(list(families.items()), edges, ends=list(families))
        try:
            return cls(list(families.items()), edges, ends=list(families), allowed=allowed)
        except ContextError as exc:
            raise ContextError(
                f"from_taskgraph: a call path is not a path of the subtask families' DAG "
                f"(roots: {', '.join(hierarchy.roots)}): {exc}"
            ) from None

    # ---- structure ------------------------------------------------------------------------
    @property
    def variables(self) -> dict[str, tuple[Hashable, ...]]:
        """Each variable's value set, in node order."""
        return dict(self._values)

    @property
    def nodes(self) -> tuple[str, ...]:
        """Variable names in a topological order (parents before children)."""
        return self._order

    @property
    def edges(self) -> tuple[tuple[str, str], ...]:
        """The (parent, child) dependencies."""
        return tuple(self._edges)

    @property
    def ends(self) -> frozenset[str]:
        """Variables that may end a path (have an edge to a dummy leaf)."""
        return frozenset(self._ends)

    @property
    def roots(self) -> tuple[str, ...]:
        """Variables hanging below the dummy root (no parents)."""
        return tuple(n for n in self._order if not self._parents[n])

    @property
    def contexts(self) -> tuple[Context, ...]:
        """Every context, in a fixed order (paths depth first, values last-variable fastest)."""
        return self._contexts

    @property
    def n_contexts(self) -> int:
        """Number of contexts."""
        return len(self._contexts)

    def values(self, variable: str) -> tuple[Hashable, ...]:
        """Value set of one variable."""
        self._check_variable(variable)
        return self._values[variable]

    def value_index(self, variable: str, value: Hashable) -> int:
        """Position of ``value`` in the value set of ``variable``."""
        vals = self.values(variable)
        for i, v in enumerate(vals):
            if v == value and type(v) is type(value):
                return i
        for i, v in enumerate(vals):
            if v == value or str(v) == str(value):
                return i
        raise ContextError(
            f"unknown value {value!r} of variable {variable!r}; values: {', '.join(map(str, vals))}"
        )

    def parents(self, variable: str) -> tuple[str, ...]:
        """Parents of a variable."""
        self._check_variable(variable)
        return tuple(self._parents[variable])

    def children(self, variable: str) -> tuple[str, ...]:
        """Children of a variable."""
        self._check_variable(variable)
        return tuple(self._children[variable])

    def paths(self) -> tuple[tuple[str, ...], ...]:
        """Return the distinct root-to-leaf paths (variable sequences)."""
        seen: list[tuple[str, ...]] = []
        for c in self._contexts:
            if c.path not in seen:
                seen.append(c.path)
        return tuple(seen)

    # ---- contexts and labels --------------------------------------------------------------
    def __len__(self) -> int:
        return len(self._contexts)

    def __iter__(self) -> Iterator[Context]:
        return iter(self._contexts)

    def __contains__(self, label: object) -> bool:
        try:
            self.context(label)  # type: ignore[arg-type]  # any label kind is tried
        except ContextError:
            return False
        return True

    def index(self, label: Context | str | Sequence[Any] | int) -> int:
        """Position of a context in :attr:`contexts`."""
        return self._index[self.context(label)]

    def context(self, label: Context | str | Sequence[Any] | int) -> Context:
        """Return the context a label names.

        Parameters
        ----------
        label : Context, str, sequence or int
            A :class:`Context`; a string ``"Get/Nav(R)"`` (``name(value)``, ``name=value`` or a
            single-valued ``name`` per component); a sequence of such components (a call stack below
            the root); a sequence of ``(variable, value)`` pairs; or an index into :attr:`contexts`.

        Raises
        ------
        ContextError
            When a component names an unknown variable or value, or the variables do not form a
            root-to-leaf path of the hierarchy.
        """
        if isinstance(label, Context):
            if label in self._index:
                return label
            return self._from_items(label.items(), label.label)
        if isinstance(label, int) and not isinstance(label, bool):
            if not 0 <= label < len(self._contexts):
                raise ContextError(f"context index {label} out of range [0, {len(self._contexts)})")
            return self._contexts[label]
        if isinstance(label, str):
            hit = self._by_label.get(label)
            if hit is not None:
                return hit
            parts: list[Any] = label.split("/") if label else []
        elif isinstance(label, Sequence):
            parts = list(label)
        else:
            raise ContextError(f"a context label must be a Context, str, sequence or int; got {label!r}")
        items = [self._parse_component(p, label) for p in parts]
        return self._from_items(items, label)

    def label(self, items: Sequence[tuple[str, Hashable]]) -> str:
        """Label of a sequence of ``(variable, value)`` pairs (not validated as a path)."""
        return "/".join(self._component(n, v) for n, v in items)

    # ---- serialisation --------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        """Describe the hierarchy for JSON (values must be str, int, float or bool)."""
        for n, vals in self._values.items():
            for v in vals:
                if not isinstance(v, (str, int, float, bool)):
                    raise ContextError(f"variable {n!r}: value {v!r} is not JSON-serialisable")
        out: dict[str, Any] = {
            "variables": [[n, list(vals)] for n, vals in self._values.items()],
            "edges": [list(e) for e in self._edges],
            "ends": sorted(self._ends),
        }
        if self._allowed is not None:
            out["contexts"] = [c.label for c in self._contexts]
        return out

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> ContextHierarchy:
        """Inverse of :meth:`to_dict`."""
        try:
            variables = [(str(n), list(vals)) for n, vals in data["variables"]]
            edges = [(str(u), str(v)) for u, v in data.get("edges", [])]
            ends = [str(n) for n in data.get("ends", [])]
            contexts = data.get("contexts")
            allowed = None if contexts is None else [str(c) for c in contexts]
        except (KeyError, TypeError, ValueError, AttributeError) as exc:
            raise ContextError(f"not a context hierarchy description: {exc}") from exc
        return cls(variables, edges, ends=ends, allowed=allowed)

    def to_json(self) -> str:
        """:meth:`to_dict` as a JSON string."""
        return json.dumps(self.to_dict())

    def to_networkx(self) -> Any:
        """Export the DAG as a ``networkx.DiGraph`` with ``"<root>"`` and ``"<leaf:V>"`` dummy nodes."""
        import networkx as nx

        g = nx.DiGraph()
        g.add_node("<root>", kind="root")
        for n, vals in self._values.items():
            g.add_node(n, kind="variable", values=list(vals))
        for n in self.roots:
            g.add_edge("<root>", n)
        g.add_edges_from(self._edges)
        for n in self._order:
            if n in self._ends:
                g.add_node(f"<leaf:{n}>", kind="leaf")
                g.add_edge(n, f"<leaf:{n}>")
        return g

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, ContextHierarchy):
            return NotImplemented
        return (
            self._values == other._values
            and set(self._edges) == set(other._edges)
            and self._ends == other._ends
            and self._allowed == other._allowed
        )

    def __hash__(self) -> int:
        return hash(
            (tuple(self._values.items()), frozenset(self._edges), frozenset(self._ends), self._allowed)
        )

    def __repr__(self) -> str:
        vs = ", ".join(f"{n}[{len(v)}]" for n, v in self._values.items())
        return f"ContextHierarchy({vs}; {len(self._edges)} edges, {len(self._contexts)} contexts)"

    def __getstate__(self) -> dict[str, Any]:
        allowed = None if self._allowed is None else [c.items() for c in self._contexts]
        return {
            "variables": list(self._values.items()),
            "edges": self._edges,
            "ends": sorted(self._ends),
            "allowed": allowed,
        }

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__init__(  # type: ignore[misc]  # rebuild
            state["variables"], state["edges"], ends=state["ends"], allowed=state.get("allowed")
        )

    # ---- internals ------------------------------------------------------------------------
    def _check_variable(self, variable: str) -> None:
        if variable not in self._values:
            raise ContextError(f"unknown context variable {variable!r}; known: {', '.join(self._values)}")

    def _topological_order(self) -> tuple[str, ...]:
        indeg = {n: len(p) for n, p in self._parents.items()}
        ready = [n for n in self._values if indeg[n] == 0]
        order: list[str] = []
        while ready:
            n = ready.pop(0)
            order.append(n)
            for c in self._children[n]:
                indeg[c] -= 1
                if indeg[c] == 0:
                    ready.append(c)
        if len(order) != len(self._values):
            left = [n for n in self._values if n not in order]
            cycle = self._find_cycle(left)
            raise ContextError(f"context variables form a cycle: {' -> '.join(cycle)}")
        return tuple(order)

    def _find_cycle(self, nodes: list[str]) -> list[str]:
        node = nodes[0]
        seen: list[str] = []
        while node not in seen:
            seen.append(node)
            node = next(p for p in self._parents[node] if p in nodes)
        cyc = [*seen[seen.index(node) :], node]
        return cyc[::-1]

    def _enumerate(self) -> Iterator[Context]:
        def walk(node: str, prefix: tuple[str, ...]) -> Iterator[tuple[str, ...]]:
            path = (*prefix, node)
            if node in self._ends:
                yield path
            for c in self._children[node]:
                yield from walk(c, path)

        for r in self.roots:
            for path in walk(r, ()):
                for vals in itertools.product(*(self._values[n] for n in path)):
                    yield Context(path, tuple(vals), self.label(list(zip(path, vals, strict=True))))

    def _component(self, name: str, value: Hashable) -> str:
        if len(self._values.get(name, ())) == 1 and str(value) == name:
            return name
        return f"{name}({value})"

    def _parse_component(self, part: Any, label: Any) -> tuple[str, Hashable]:
        if isinstance(part, tuple) and len(part) == 2 and isinstance(part[0], str):
            name, value = part
            self._check_in_label(name, label)
            return name, self._values[name][self.value_index(name, value)]
        if not isinstance(part, str):
            raise ContextError(f"context label {label!r}: component {part!r} is neither a string nor a pair")
        if part in self._values:
            vals = self._values[part]
            if len(vals) != 1:
                raise ContextError(
                    f"context label {label!r}: variable {part!r} has {len(vals)} values; "
                    f"write {part}(value) with one of {', '.join(map(str, vals))}"
                )
            return part, vals[0]
        m = _COMPONENT.match(part)
        if m is None:
            raise ContextError(
                f"context label {label!r}: component {part!r} names no variable; "
                f"known: {', '.join(self._values)}"
            )
        name = m.group("name")
        text = m.group("paren") if m.group("paren") is not None else m.group("eq")
        self._check_in_label(name, label)
        for v in self._values[name]:
            if str(v) == text:
                return name, v
        raise ContextError(
            f"context label {label!r}: unknown value {text!r} of variable {name!r}; "
            f"values: {', '.join(map(str, self._values[name]))}"
        )

    def _check_in_label(self, name: str, label: Any) -> None:
        if name not in self._values:
            raise ContextError(
                f"context label {label!r}: unknown variable {name!r}; known: {', '.join(self._values)}"
            )

    def _from_items(self, items: Sequence[tuple[str, Hashable]], label: Any) -> Context:
        if not items:
            raise ContextError(f"context label {label!r} is empty; a context names at least one variable")
        path = tuple(n for n, _ in items)
        vals = tuple(v for _, v in items)
        if path[0] not in self.roots:
            raise ContextError(
                f"context label {label!r} is not a root-to-leaf path: {path[0]!r} is not below the root "
                f"(roots: {', '.join(self.roots)})"
            )
        for u, v in itertools.pairwise(path):
            if v not in self._children[u]:
                raise ContextError(f"context label {label!r} is not a root-to-leaf path: no edge {u} -> {v}")
        if path[-1] not in self._ends:
            raise ContextError(
                f"context label {label!r} is not a root-to-leaf path: {path[-1]!r} does not end a path "
                f"(children: {', '.join(self._children[path[-1]])})"
            )
        ctx = Context(path, vals, self.label(items))
        if ctx not in self._index:  # equal values of another type (1 vs 1.0): canonicalise
            vals = tuple(self._values[n][self.value_index(n, v)] for n, v in items)
            ctx = Context(path, vals, self.label(list(zip(path, vals, strict=True))))
        if ctx not in self._index:  # a path of the DAG whose values this hierarchy leaves out
            raise ContextError(
                f"context label {label!r} ({ctx.label}) is not one of this hierarchy's contexts: "
                f"{', '.join(c.label for c in self._contexts)}"
            )
        return ctx


def _subtask_name(task: Any) -> str:
    name = getattr(task, "name", task)
    if not isinstance(name, str):
        raise ContextError(f"from_taskgraph: subtask {task!r} has no string name")
    return name


def _subtask_children(task: Any, by_name: Mapping[str, Any]) -> list[str]:
    """Names of a subtask's children that are subtasks (primitive actions left out), in order."""
    out = []
    for child in getattr(task, "children", ()):
        cname = child if isinstance(child, str) else _subtask_name(child)
        if cname in by_name and cname not in out:
            out.append(cname)
    return out


def _call_paths(root: str, by_name: Mapping[str, Any]) -> list[tuple[str, ...]]:
    """Every call path from ``root`` (subtask names, root first), depth first in children order."""
    out: list[tuple[str, ...]] = []

    def walk(path: tuple[str, ...]) -> None:
        out.append(path)
        for c in _subtask_children(by_name[path[-1]], by_name):
            if c in path:
                raise ContextError(f"from_taskgraph: recursive call path {' -> '.join((*path, c))}")
            walk((*path, c))

    walk((root,))
    return out


def subtask_family(task: Any) -> tuple[str, Hashable]:
    """Return the family and value of a bound subtask.

    ``Nav(R)`` -> ``("Nav", "R")``, ``Get`` -> ``("Get", "Get")``.

    Reads the bound subtask's ``family`` and ``parameter`` (``("target", "R")``) when it has them,
    and otherwise parses the name ``Family(value)``.
    """
    name = _subtask_name(task)
    fam = getattr(task, "family", None)
    param = getattr(task, "parameter", None)
    if isinstance(fam, str) and fam:
        if isinstance(param, tuple) and len(param) == 2:
            return fam, param[1]
        if param is None and fam == name:
            return name, name
    m = re.match(r"^(?P<fam>[^()]+)\((?P<val>.*)\)$", name)
    if m:
        return m.group("fam"), m.group("val")
    return name, name
