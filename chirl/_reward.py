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
from typing import Any, Protocol, cast, runtime_checkable

import torch
from torch import nn

from chirl._errors import ContextError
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
        raise ValueError(
            f"features must have shape (n, {in_features}) or ({n_contexts}, n, {in_features}); "
            f"got {tuple(features.shape)}"
        )
    return x


@runtime_checkable
class ModuleFactory(Protocol):
    """Builds the module of one node of a context hierarchy.

    The returned ``nn.Module`` is called as ``module(x, value)`` with ``x`` of shape
    ``(B, n, in_features)`` and ``value`` a long tensor ``(B,)`` of value indices, and returns
    ``(B, n, out_features)``. Parameters whose first dimension is ``n_values`` are per-value
    parameter sets (regularised per value); a module may instead define
    ``penalty(counts, l1, l2) -> Tensor`` with ``counts`` ``(n_values,)`` the number of contexts
    using each value.
    """

    def __call__(
        self, name: str, *, n_values: int, in_features: int, out_features: int, final: bool
    ) -> nn.Module:
        """Build the module for node ``name`` (``"root"``, a variable name, or ``"leaf:V"``)."""
        ...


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
            raise ValueError(f"BatchedMLP needs at least (in, out) positive sizes; got {tuple(sizes)}")
        if activation not in _ACTIVATIONS:
            raise ValueError(f"unknown activation {activation!r}; known: {', '.join(_ACTIVATIONS)}")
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
    """

    def forward(self, features: torch.Tensor, contexts: Sequence[Context]) -> torch.Tensor:
        """Rewards of ``B`` contexts on a shared feature matrix: ``(n, d)`` or ``(B, n, d)`` -> ``(B, n)``."""
        raise NotImplementedError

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
    ) -> None:
        super().__init__()
        if not isinstance(hierarchy, ContextHierarchy):
            raise TypeError(f"hierarchy must be a ContextHierarchy; got {type(hierarchy).__name__}")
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
        self._plans: dict[Any, list[tuple[tuple[str, ...], list[torch.Tensor]]]] = {}
        self._plan_rows: dict[Any, list[tuple[torch.Tensor, None]]] = {}
        self._counts: dict[Any, dict[str, torch.Tensor]] = {}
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
        x = _feature_batch(features, len(ctxs), self.in_features)
        plan = self._forward_plan(tuple(ctxs), x.device)
        # the root module has one parameter set: on a feature matrix shared by the batch its
        # output is the same for every context, so it is computed once and broadcast
        zero1 = torch.zeros(1, dtype=torch.long, device=x.device)
        h = self.blocks["root"](x[:1], zero1).expand(x.shape[0], -1, -1) if features.dim() == 2 else None
        if len(plan) == 1:  # one path: no gather / scatter
            _, values = plan[0]
            return self._path(plan[0][0], x, values, h).squeeze(-1)[0 if single else slice(None)]
        out = torch.empty(x.shape[0], x.shape[1], device=x.device, dtype=x.dtype)
        for (path, values), (idx, _) in zip(plan, self._plan_rows[(tuple(ctxs), x.device)], strict=True):
            out[idx] = self._path(path, x[idx], values, None if h is None else h[idx]).squeeze(-1)
        return out[0] if single else out

    def _path(
        self, path: tuple[str, ...], x: torch.Tensor, values: list[torch.Tensor], h: torch.Tensor | None
    ) -> torch.Tensor:
        """One path's modules on features ``x`` (B, n, d); ``h``: the root's output, when known."""
        zero = values[-1]  # zeros (B,) for the root and the leaf
        if h is None:
            h = self.blocks["root"](x, zero)
        for node, v in zip(path, values[:-1], strict=True):
            h = self.blocks[node](h, v)
        return self.blocks[f"leaf:{path[-1]}"](h, zero)

    def _forward_plan(
        self, ctxs: tuple[Context, ...], device: torch.device
    ) -> list[tuple[tuple[str, ...], list[torch.Tensor]]]:
        """Per distinct path: value-index tensors of its contexts (cached per context tuple)."""
        key = (ctxs, device)
        hit = self._plans.get(key)
        if hit is not None:
            return hit
        groups: dict[tuple[str, ...], list[int]] = {}
        for i, c in enumerate(ctxs):
            groups.setdefault(c.path, []).append(i)
        plan, rows_out = [], []
        for path, rows in groups.items():
            vals = [
                torch.as_tensor(
                    [self.hierarchy.value_index(node, ctxs[r].values[d]) for r in rows],
                    dtype=torch.long,
                    device=device,
                )
                for d, node in enumerate(path)
            ]
            vals.append(torch.zeros(len(rows), dtype=torch.long, device=device))
            plan.append((path, vals))
            rows_out.append((torch.as_tensor(rows, device=device), None))
        if len(self._plans) > 256:
            self._plans.clear()
            self._plan_rows.clear()
        self._plans[key] = plan
        self._plan_rows[key] = rows_out
        return plan

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """Compute ``sum_kappa l1 |theta_kappa|_1 + l2/2 |theta_kappa|^2`` (sets on kappa's path)."""
        counts = self._penalty_counts(tuple(self.hierarchy.context(c) for c in contexts))
        total = torch.zeros((), device=self.device, dtype=self.dtype)
        for name, cnt in counts.items():
            module = self.blocks[name]
            custom = getattr(module, "penalty", None)
            if callable(custom):
                total = total + custom(cnt, l1, l2)
                continue
            for p in module.parameters():
                if p.dim() >= 1 and p.shape[0] == cnt.shape[0]:
                    flat = p.reshape(p.shape[0], -1)
                    per = l1 * flat.abs().sum(dim=1) + 0.5 * l2 * (flat * flat).sum(dim=1)
                    total = total + (cnt * per).sum()
                else:
                    total = total + cnt.sum() * (l1 * p.abs().sum() + 0.5 * l2 * (p * p).sum())
        return total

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
