"""Context-hierarchy reward networks (seed paper, section 2.2, eq. 4 and figure 1b).

Each node ``V`` of a :class:`~chirl.ContextHierarchy` owns one module ``f_V`` with
``|V|`` parameter sets, one per value of ``V``; the dummy root owns ``f_0`` (one set,
taking the state features) and each dummy leaf below a path-ending node ``V`` owns
``f_leaf:V`` (one set, emitting the reward). The reward of a context
``V_1 = v_1, ..., V_N = v_N`` is the composition along its path

    R_kappa(phi) = f_leaf:V_N( f_V_N( ... f_V_1( f_0(phi); theta_v_1 ) ...; theta_v_N ) ),

so contexts share every module they have in common: the gradient of a context's
reward touches exactly the modules on its path, and within a node only the
parameter set of its value.

Modules are *batched over values*: a module receives ``x`` of shape ``(B, n, in)`` and
the value index of each of the ``B`` contexts, and applies the ``B`` parameter sets in
one ``torch.baddbmm`` (no Python loop over values). Any module shape can be plugged
in through a :class:`ModuleFactory`.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from typing import Any, Protocol, cast, runtime_checkable

import torch
from torch import nn

from chirl._errors import CHIRLTypeError, ConfigError, ContextError
from chirl._hierarchy import Context, ContextHierarchy

__all__ = ["BatchedMLP", "ModularReward", "ModuleFactory", "RewardModel", "default_device"]


def default_device() -> torch.device:
    """CUDA when available, CPU otherwise."""
    return torch.device("cuda" if torch.cuda.is_available() else "cpu")


@contextlib.contextmanager
def _seeded(seed: int | None) -> Iterator[None]:
    """Build parameters under ``torch.manual_seed(seed)`` without touching the global RNG (no-op for None)."""
    if seed is None:
        yield
        return
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(int(seed))
        yield


def _place(module: nn.Module, device: str | torch.device | None, dtype: torch.dtype) -> None:
    """Move ``module`` to ``device`` (default :func:`default_device`) and ``dtype``."""
    module.to(device=torch.device(device) if device is not None else default_device(), dtype=dtype)


def _context_batch(
    hierarchy: ContextHierarchy, contexts: Sequence[Any] | Context | str
) -> tuple[list[Context], bool]:
    """Resolve the contexts of a forward call; also say whether one context (not a sequence) was given."""
    single = isinstance(contexts, (Context, str))
    items: Sequence[Any] = [contexts] if single else cast(Sequence[Any], contexts)
    ctxs = [hierarchy.context(c) for c in items]
    if not ctxs:
        raise ContextError("forward needs at least one context")
    return ctxs, single


def _feature_batch(features: torch.Tensor, n_contexts: int, in_features: int) -> torch.Tensor:
    """Features ``(n, d)`` (shared by all contexts) or ``(B, n, d)`` as ``(B, n, d)``; B = ``n_contexts``."""
    x = features
    if x.dim() == 2:
        x = x.unsqueeze(0).expand(n_contexts, -1, -1)
    if x.dim() != 3 or x.shape[0] != n_contexts or x.shape[2] != in_features:
        raise ConfigError(
            f"features must have shape (n, {in_features}) or ({n_contexts}, n, {in_features}); "
            f"got {tuple(features.shape)}"
        )
    return x


@dataclass(frozen=True)
class _Step:
    """One module call of :meth:`ModularReward.forward_groups`.

    ``parents``: positions of its inputs among the outputs so far; ``values`` (B,) for a batched
    call on stacked inputs of equal row counts, or None with ``value0`` (1,) for one parameter
    set on inputs concatenated by rows (``rows``: each input's row count, to split the output).
    """

    module: str
    parents: tuple[int, ...]
    values: torch.Tensor | None
    value0: torch.Tensor | None
    rows: tuple[int, ...]


@dataclass(frozen=True)
class _Plan:
    """The calls of one :meth:`ModularReward.forward_groups` signature; per group, each context's output."""

    steps: tuple[_Step, ...]
    finals: tuple[tuple[int, ...], ...]


@runtime_checkable
class ModuleFactory(Protocol):
    """Builds the module of one node of a context hierarchy.

    The returned ``nn.Module`` is called as ``module(x, value)`` with ``x`` of shape
    ``(B, n, in_features)`` and ``value`` a long tensor ``(B,)`` of value indices, and returns
    ``(B, n, out_features)``, each row from its own input row alone (as an MLP does: the
    learner concatenates rows of different leaves into one call, and runs the root module on
    distinct feature rows only). Parameters whose first dimension is ``n_values`` are per-value
    parameter sets (regularised per value); a module may instead define
    ``penalty(counts, l1, l2) -> Tensor`` with ``counts`` ``(n_values,)`` the number of contexts
    using each value.
    """

    def __call__(
        self, name: str, *, n_values: int, in_features: int, out_features: int, final: bool
    ) -> nn.Module:
        """Build the module for node ``name`` (``"root"``, a variable name, or ``"leaf:V"``)."""
        ...


#: the encoder runs on distinct feature rows when at most this fraction of rows is distinct
#: (below, the gather and its scatter-add backward cost more than the rows saved)
DISTINCT_PAYS = 0.8

_ACTIVATIONS: dict[str, Callable[[torch.Tensor], torch.Tensor]] = {
    "relu": torch.relu,
    "elu": nn.functional.elu,
    "tanh": torch.tanh,
    "softplus": nn.functional.softplus,
    "leaky_relu": nn.functional.leaky_relu,
}


class BatchedMLP(nn.Module):
    """An MLP with one parameter set per value, applied to a batch of values at once.

    Parameters
    ----------
    n_values : int
        Number of parameter sets.
    sizes : sequence of int
        Layer widths ``(in, h_1, ..., out)``.
    activation : str
        Nonlinearity after each layer (``relu``, ``elu``, ``tanh``, ``softplus``, ``leaky_relu``).
    final : bool
        When true the last layer is linear (the reward head).
    """

    def __init__(self, n_values: int, sizes: Sequence[int], *, activation: str = "relu", final: bool = False):
        super().__init__()
        if len(sizes) < 2 or any(int(s) < 1 for s in sizes):
            raise ConfigError(f"BatchedMLP needs at least (in, out) positive sizes; got {tuple(sizes)}")
        if activation not in _ACTIVATIONS:
            raise ConfigError(f"unknown activation {activation!r}; known: {', '.join(_ACTIVATIONS)}")
        self.n_values = int(n_values)
        self.sizes = tuple(int(s) for s in sizes)
        self.activation = activation
        self.final = bool(final)
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for fan_in, fan_out in zip(self.sizes[:-1], self.sizes[1:], strict=True):
            bound = 1.0 / math.sqrt(fan_in)  # nn.Linear's default initialisation, per value
            self.weights.append(
                nn.Parameter(torch.empty(self.n_values, fan_in, fan_out).uniform_(-bound, bound))
            )
            self.biases.append(nn.Parameter(torch.empty(self.n_values, fan_out).uniform_(-bound, bound)))

    @property
    def out_features(self) -> int:
        """Width of the output."""
        return self.sizes[-1]

    def forward(self, x: torch.Tensor, value: torch.Tensor) -> torch.Tensor:
        """Apply the parameter set ``value[b]`` to ``x[b]``: ``(B, n, in) -> (B, n, out)``."""
        act = _ACTIVATIONS[self.activation]
        last = len(self.weights) - 1
        for i, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            x = torch.baddbmm(b[value].unsqueeze(1), x, w[value])
            if i < last or not self.final:
                x = act(x)
        return x


class MLPFactory:
    """The default :class:`ModuleFactory`: a :class:`BatchedMLP` per node.

    Parameters
    ----------
    hidden : sequence of int
        Hidden widths inside each module (empty: one layer per module).
    activation : str
        Nonlinearity.
    """

    def __init__(self, hidden: Sequence[int] = (), *, activation: str = "relu") -> None:
        self.hidden = tuple(int(h) for h in hidden)
        self.activation = activation

    def __call__(
        self, name: str, *, n_values: int, in_features: int, out_features: int, final: bool
    ) -> nn.Module:
        """Build the node's module."""
        return BatchedMLP(
            n_values, (in_features, *self.hidden, out_features), activation=self.activation, final=final
        )


class RewardModel(nn.Module):
    """Base class of reward models the learner trains: ``R_kappa(phi)`` for a batch of contexts.

    Subclasses implement :meth:`forward` and may override :meth:`penalty`; the learner
    (:class:`chirl.CHIRL`) and every baseline use only these two, plus :attr:`device` and
    :attr:`dtype`. A monolithic network on features + context one-hot, a linear model or
    :class:`ModularReward` all fit.

    A reward is a function of each state's feature row: the learner evaluates a leaf's
    distinct rows once and gives every state its row's value. A model whose output for a row
    depends on the other rows sets the class attribute ``rowwise = False``.
    """

    rowwise: bool = True

    def forward(self, features: torch.Tensor, contexts: Sequence[Context]) -> torch.Tensor:
        """Rewards of ``B`` contexts on a shared feature matrix: ``(n, d)`` or ``(B, n, d)`` -> ``(B, n)``."""
        raise NotImplementedError

    def forward_groups(self, groups: Sequence[tuple[torch.Tensor, Sequence[Context]]]) -> list[torch.Tensor]:
        """Rewards of several groups of contexts, each on its own feature matrix, in one call.

        ``groups[g] = (features_g, contexts_g)`` as for :meth:`forward`; returns the list of
        ``(B_g, n_g)`` rewards. The default calls :meth:`forward` per group; a model may share
        work between groups (:class:`ModularReward` evaluates each module once for all of them).
        """
        return [self(features, list(contexts)) for features, contexts in groups]

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """``sum_kappa l1 |theta_kappa|_1 + l2/2 |theta_kappa|^2`` over the given contexts.

        The default counts every parameter as part of every context's parameter set.
        """
        n = len(contexts)
        total = torch.zeros((), device=self.device, dtype=self.dtype)
        for p in self.parameters():
            total = total + n * (l1 * p.abs().sum() + 0.5 * l2 * (p * p).sum())
        return total

    @property
    def device(self) -> torch.device:
        """Device of the parameters."""
        for p in self.parameters():
            return p.device
        return torch.device("cpu")

    @property
    def dtype(self) -> torch.dtype:
        """Floating dtype of the parameters."""
        for p in self.parameters():
            return p.dtype
        return torch.get_default_dtype()


class ModularReward(RewardModel):
    """Context-hierarchy reward: one module per node, composed along each context's path (eq. 4).

    Parameters
    ----------
    hierarchy : ContextHierarchy
    in_features : int
        Dimension ``d`` of the state features.
    width : int
        Width of the representation passed between modules.
    factory : ModuleFactory, optional
        Builds each node's module; default :class:`MLPFactory` with ``hidden`` and ``activation``.
    root_hidden : sequence of int
        Hidden widths of the root module ``f_0`` (the feature encoder) under the default factory.
    hidden, activation
        Passed to the default factory for the variable and leaf modules.
    device : str or torch.device, optional
        Default: CUDA when available, else CPU.
    dtype : torch.dtype
        Parameter dtype (float32 default).
    seed : int, optional
        Seeds the parameter initialisation (a local generator: the global RNG is untouched).
    distinct_rows : bool
        Run the root module on the distinct feature rows only (:meth:`_unique_rows`). Off for
        inputs whose rows never repeat, such as one flattened image per row (:mod:`chirl.roads`):
        finding them would sort every batch of images for nothing.
    """

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        in_features: int,
        *,
        width: int = 32,
        factory: ModuleFactory | None = None,
        root_hidden: Sequence[int] = (64,),
        hidden: Sequence[int] = (),
        activation: str = "relu",
        device: str | torch.device | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
        distinct_rows: bool = True,
    ) -> None:
        super().__init__()
        self.distinct_rows = bool(distinct_rows)
        if not isinstance(hierarchy, ContextHierarchy):
            raise CHIRLTypeError(f"hierarchy must be a ContextHierarchy; got {type(hierarchy).__name__}")
        self.hierarchy = hierarchy
        self.in_features = int(in_features)
        self.width = int(width)
        with _seeded(seed):
            root_factory = factory if factory is not None else MLPFactory(root_hidden, activation=activation)
            node_factory = factory if factory is not None else MLPFactory(hidden, activation=activation)
            mods: dict[str, nn.Module] = {
                "root": root_factory(
                    "root", n_values=1, in_features=self.in_features, out_features=self.width, final=False
                )
            }
            for n in hierarchy.nodes:
                mods[n] = node_factory(
                    n,
                    n_values=len(hierarchy.values(n)),
                    in_features=self.width,
                    out_features=self.width,
                    final=False,
                )
            for n in hierarchy.nodes:
                if n in hierarchy.ends:
                    mods[f"leaf:{n}"] = node_factory(
                        f"leaf:{n}", n_values=1, in_features=self.width, out_features=1, final=True
                    )
        self.blocks = nn.ModuleDict(mods)
        self._plans: dict[Any, _Plan] = {}
        self._unique: dict[Any, Any] = {}  # distinct root-input rows per feature tensors (_unique_rows)
        self._counts: dict[Any, dict[str, torch.Tensor]] = {}
        self._weights: dict[Any, torch.Tensor] = {}
        _place(self, device, dtype)

    def path_modules(self, context: Context | str | Sequence[Any]) -> list[str]:
        """Names of the modules a context's reward goes through: ``root``, its variables, its leaf."""
        ctx = self.hierarchy.context(context)
        return ["root", *ctx.path, f"leaf:{ctx.path[-1]}"]

    def forward(self, features: torch.Tensor, contexts: Sequence[Context] | Context) -> torch.Tensor:
        """Rewards ``R_kappa(phi)`` of several contexts on one feature matrix.

        Parameters
        ----------
        features : Tensor, shape (n, d) or (B, n, d)
            State features; a 2-D matrix is shared by all contexts.
        contexts : Context or sequence of B contexts (or labels)

        Returns
        -------
        Tensor, shape (B, n) (or (n,) for a single context)
        """
        ctxs, single = _context_batch(self.hierarchy, contexts)
        out = self.forward_groups([(features, ctxs)])[0]
        return out[0] if single else out

    def forward_groups(self, groups: Sequence[tuple[torch.Tensor, Sequence[Context]]]) -> list[torch.Tensor]:
        """Rewards of several groups of contexts in one pass over the modules.

        ``groups[g] = (features_g, contexts_g)``, features ``(n_g, d)`` shared by the group's
        contexts or ``(B_g, n_g, d)``; returns the ``(B_g, n_g)`` rewards. Each module runs once
        per depth on everything that goes through it: inputs that share a feature matrix and a
        path prefix (module and value) are computed once (the ``Get`` module on the features of
        all four ``Get/Nav(t)`` contexts), rows of one parameter set are concatenated into one
        product, per-value sets of equal row counts are batched into one ``bmm``, and the root
        module (the feature encoder) runs on the distinct feature rows of all groups once
        (:meth:`_unique_rows`: leaves of one task share states, so rows repeat). The same
        composition as eq. 4, in a few dozen operations instead of some ten per context and
        module (a small model's epoch is bound by operation count, not arithmetic).
        """
        resolved = []
        for features, contexts in groups:
            ctxs, _ = _context_batch(self.hierarchy, contexts)
            x = _feature_batch(features, len(ctxs), self.in_features)
            resolved.append((features, x, tuple(ctxs)))
        if not resolved:
            return []
        device = resolved[0][1].device
        key = (
            tuple((ctxs, f.dim(), tuple(x.shape)) for f, x, ctxs in resolved),
            device,
        )
        plan = self._plans.get(key)
        if plan is None:
            plan = self._plan(resolved, device)
            if len(self._plans) > 256:
                self._plans.clear()
            self._plans[key] = plan
        # sources: each shared matrix once, each row of a stacked batch on its own
        outs: list[torch.Tensor] = []
        for f, x, _ in resolved:
            outs.extend([f] if f.dim() == 2 else list(x.unbind(0)))
        for step in plan.steps:
            module = self.blocks[step.module]
            if step.values is None:  # one parameter set: rows concatenated into one product
                parts = [outs[p] for p in step.parents]
                rows = (
                    self._unique_rows(resolved, step, parts)
                    if step.module == "root" and self.distinct_rows
                    else None
                )
                if rows is None:
                    xin = parts[0] if len(parts) == 1 else torch.cat(parts, 0)
                    y = module(xin.unsqueeze(0), step.value0).squeeze(0)
                else:  # the encoder once per distinct feature row, then each row's copy
                    y = module(rows[0].unsqueeze(0), step.value0).squeeze(0).index_select(0, rows[1])
                outs.extend(y.split(step.rows, 0) if len(parts) > 1 else [y])
            else:  # per-value sets, equal row counts: one batched product
                xin = torch.stack([outs[p] for p in step.parents], 0)
                outs.extend(module(xin, step.values).unbind(0))
        results = []
        for finals in plan.finals:
            results.append(torch.stack([outs[i].squeeze(-1) for i in finals], 0))
        return results

    def _unique_rows(
        self,
        resolved: list[tuple[torch.Tensor, torch.Tensor, tuple[Context, ...]]],
        step: _Step,
        parts: list[torch.Tensor],
    ) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Distinct rows of the root's input (``parts`` stacked by rows) and each row's index among them.

        Leaves of one task see the same states through different projections, so their feature
        rows repeat (Taxi 20x20: 3,604 distinct of 6,408); the encoder, the largest module, then
        runs on the distinct rows only. None when an input needs its gradient or too few rows repeat
        to pay for the gather. Kept per feature tensors (by identity and in-place version), so
        the learner's fixed features are sorted once.
        """
        if any(p.requires_grad for p in parts):
            return None
        feats = tuple(f for f, _, _ in resolved)
        key = (tuple(id(f) for f in feats), step.parents)
        versions = tuple(f._version for f in feats)
        hit = self._unique.get(key)
        if hit is not None and hit[1] == versions and all(a is b for a, b in zip(hit[0], feats, strict=True)):
            return hit[2]
        x = parts[0] if len(parts) == 1 else torch.cat(parts, 0)
        uniq, inverse = torch.unique(x, dim=0, return_inverse=True)
        rows = (uniq, inverse) if uniq.shape[0] <= DISTINCT_PAYS * x.shape[0] else None
        if len(self._unique) >= 16:
            self._unique.clear()
        self._unique[key] = (feats, versions, rows)  # holds feats: their ids stay theirs
        return rows

    def _plan(
        self, resolved: list[tuple[torch.Tensor, torch.Tensor, tuple[Context, ...]]], device: torch.device
    ) -> _Plan:
        """Plan the module calls of :meth:`forward_groups`: a trie over (feature source, path prefix)."""
        n_sources = sum(1 if f.dim() == 2 else x.shape[0] for f, x, _ in resolved)
        rows: list[int] = []  # row count of every output, sources first
        for f, x, _ in resolved:
            rows.extend([x.shape[1]] * (1 if f.dim() == 2 else x.shape[0]))
        # trie nodes: (parent, module, value) -> id; ids continue after the sources
        index: dict[tuple[int, str, int], int] = {}
        nodes: list[tuple[int, str, int, int]] = []  # (parent, module, value, depth)
        finals: list[list[int]] = []
        src = 0
        for f, x, ctxs in resolved:
            group_finals = []
            for b, ctx in enumerate(ctxs):
                parent = src if f.dim() == 2 else src + b
                chain = [("root", 0)]
                chain += [(n, self.hierarchy.value_index(n, v)) for n, v in ctx.items()]
                chain.append((f"leaf:{ctx.path[-1]}", 0))
                for depth, (name, v) in enumerate(chain):
                    k = (parent, name, v)
                    node = index.get(k)
                    if node is None:
                        node = n_sources + len(nodes)
                        index[k] = node
                        nodes.append((parent, name, v, depth))
                    parent = node
                group_finals.append(parent)
            finals.append(group_finals)
            src += 1 if f.dim() == 2 else x.shape[0]
        for parent, _, _, _ in nodes:
            rows.append(rows[parent])
        # steps: by depth, then module (first appearance), then row count for batched sets
        calls: dict[tuple[int, str], list[int]] = {}
        for i, (_, name, _, depth) in enumerate(nodes):
            calls.setdefault((depth, name), []).append(n_sources + i)
        steps: list[_Step] = []
        order: list[int] = []  # node ids in the order the steps produce them
        for (_, name), ids in sorted(calls.items(), key=lambda kv: kv[0][0]):  # parents first
            values = {nodes[i - n_sources][2] for i in ids}
            if len(values) == 1:
                parents = tuple(nodes[i - n_sources][0] for i in ids)
                v0 = torch.full((1,), values.pop(), dtype=torch.long, device=device)
                steps.append(_Step(name, parents, None, v0, tuple(rows[p] for p in parents)))
                order.extend(ids)
                continue
            by_rows: dict[int, list[int]] = {}
            for i in ids:
                by_rows.setdefault(rows[i], []).append(i)
            for same in by_rows.values():
                parents = tuple(nodes[i - n_sources][0] for i in same)
                picked = [nodes[i - n_sources][2] for i in same]
                vals = torch.as_tensor(picked, dtype=torch.long, device=device)
                steps.append(_Step(name, parents, vals, None, ()))
                order.extend(same)
        # outputs are appended in step order: renumber the trie's ids to positions in ``outs``
        pos = list(range(n_sources)) + [0] * len(nodes)
        for at, i in enumerate(order):
            pos[i] = n_sources + at
        steps = [_Step(s.module, tuple(pos[p] for p in s.parents), s.values, s.value0, s.rows) for s in steps]
        return _Plan(tuple(steps), tuple(tuple(pos[i] for i in g) for g in finals))

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """Compute ``sum_kappa l1 |theta_kappa|_1 + l2/2 |theta_kappa|^2`` (sets on kappa's path)."""
        ctxs = tuple(self.hierarchy.context(c) for c in contexts)
        counts = self._penalty_counts(ctxs)
        total = torch.zeros((), device=self.device, dtype=self.dtype)
        for name, cnt in counts.items():
            custom = getattr(self.blocks[name], "penalty", None)
            if callable(custom):
                total = total + custom(cnt, l1, l2)
        params = self._default_penalty_params(counts)
        if params:
            # every other parameter in one flat vector, each entry weighted by the number of
            # contexts using it: a handful of operations (and of backward nodes) instead of
            # some eight per parameter tensor, a third of a small model's epoch in torch
            weight = self._penalty_weights(ctxs, counts)
            flat = torch.cat([p.reshape(-1) for p in params])
            total = total + l1 * (weight * flat.abs()).sum() + (0.5 * l2) * (weight * flat * flat).sum()
        return total

    def _default_penalty_params(self, counts: dict[str, torch.Tensor]) -> list[nn.Parameter]:
        """Parameters of the used modules that define no ``penalty`` of their own, in a fixed order."""
        return [
            p
            for name in counts
            if not callable(getattr(self.blocks[name], "penalty", None))
            for p in self.blocks[name].parameters()
        ]

    def _penalty_weights(self, ctxs: tuple[Context, ...], counts: dict[str, torch.Tensor]) -> torch.Tensor:
        """Use count of each entry of :meth:`_default_penalty_params`, flat (cached per context tuple).

        A parameter whose first dimension is its module's ``n_values`` holds one set per value
        (entry weight: the count of that value); any other is shared by every use of the module.
        """
        key = (ctxs, self.device, self.dtype)
        hit = self._weights.get(key)
        if hit is not None:
            return hit
        parts: list[torch.Tensor] = []
        for name, cnt in counts.items():
            module = self.blocks[name]
            if callable(getattr(module, "penalty", None)):
                continue
            for p in module.parameters():
                if p.dim() >= 1 and p.shape[0] == cnt.shape[0]:
                    parts.append(cnt.repeat_interleave(p[0].numel()))
                else:
                    parts.append(cnt.sum().expand(p.numel()))
        weight = torch.cat(parts)
        if len(self._weights) > 256:
            self._weights.clear()
        self._weights[key] = weight
        return weight

    def _penalty_counts(self, ctxs: tuple[Context, ...]) -> dict[str, torch.Tensor]:
        """Count the contexts using each value of each module (cached per context tuple)."""
        key = (ctxs, self.device, self.dtype)
        hit = self._counts.get(key)
        if hit is not None:
            return hit
        counts: dict[str, torch.Tensor] = {}
        for ctx in ctxs:
            uses = [("root", 1, 0)]
            uses += [
                (n, len(self.hierarchy.values(n)), self.hierarchy.value_index(n, v)) for n, v in ctx.items()
            ]
            uses.append((f"leaf:{ctx.path[-1]}", 1, 0))
            for name, n_vals, v in uses:
                cnt = counts.setdefault(name, torch.zeros(n_vals, device=self.device, dtype=self.dtype))
                cnt[v] += 1.0
        if len(self._counts) > 256:
            self._counts.clear()
        self._counts[key] = counts
        return counts

    def extra_repr(self) -> str:
        return f"{self.hierarchy!r}, in_features={self.in_features}, width={self.width}"
