"""Baselines of the seed paper (section 4.1 and the section 5 ablations), on CHIRL's own code path.

Every baseline is a :class:`chirl.CHIRL` learner with another reward model and/or other
leaf problems, so all of them share the demonstrations, the MaxEnt step (soft value
iteration, ``mu_R = nu_D (I - P_pi)^-1`` by :func:`hmdp.solvers.occupancy`, the gradient
``mu_R - mu_D``), the regularisers, Adam, the history, checkpoints and evaluation:

==================  =====================================================  ===========================
learner             reward model                                           leaf problems (chirl.tasks)
==================  =====================================================  ===========================
``CHIRL``           :class:`~chirl.ModularReward` (one module per context  ``"abstract"``: subtask
                    variable, composed along the path, eq. 4)              abstract states
``CHIRLNoAbs``      the same network                                       ``"full"``: subtask models on
                                                                           full states (section 5.2)
``HIRL``            :class:`IndependentReward`: one MLP per context, input ``"abstract"``
                    features + context one-hot, no sharing (section 5.1)
``DeepMaxEntIRL``   :class:`MonolithicReward`: one MLP on features +       ``"flat"``: the flat MDP per
                    context one-hot (Wulfmeier et al. 2015)                context
``MaxEntIRL``       :class:`LinearReward`: linear on features + context    ``"flat"``
                    one-hot (Ziebart et al. 2008)
==================  =====================================================  ===========================

The paper: "we appended context labels as part of the input data to MaxEnt, DeepIRL and
HIRL"; HIRL is "a variant of original HIRL ... we add the context label as extra features";
like CHIRL it "learns context-dependent rewards, but learns one for each context almost
independently without data sharing". The leaf problems are chosen by the caller (see
:mod:`chirl.tasks`); the table gives the pairing the command line and the benchmarks use.

Regularisation: ``l1 |theta_kappa| + l2/2 |theta_kappa|^2`` per context in the epoch, where
``theta_kappa`` is the parameter set that context's reward depends on: all parameters for the
linear and monolithic models (shared by every context), only the context's own network for
:class:`IndependentReward`.
"""

from __future__ import annotations

import itertools
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from chirl._demos import Demonstrations
from chirl._errors import CHIRLTypeError, ConfigError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._learner import (
    CHIRL,
    Evaluator,
    _read_checkpoint,
    build_model,
    check_checkpoint_class,
    check_seed,
    checkpoint_hierarchy,
)
from chirl._problems import LeafProblem
from chirl._reward import (
    BatchedMLP,
    ModularReward,
    RewardModel,
    _context_batch,
    _feature_batch,
    _place,
    _seeded,
)

__all__ = [
    "METHODS",
    "CHIRLNoAbs",
    "DeepMaxEntIRL",
    "HIRL",
    "IndependentReward",
    "LinearReward",
    "MaxEntIRL",
    "MonolithicReward",
    "make_learner",
]


class _ContextInput(RewardModel):
    """Shared plumbing: the input ``[phi, one_hot(context)]`` of shape ``(B, n, d + K)``."""

    hierarchy: ContextHierarchy
    in_features: int

    def _setup(self, hierarchy: ContextHierarchy, in_features: int) -> None:
        if not isinstance(hierarchy, ContextHierarchy):
            raise CHIRLTypeError(f"hierarchy must be a ContextHierarchy; got {type(hierarchy).__name__}")
        if isinstance(in_features, bool) or not isinstance(in_features, int) or in_features < 1:
            raise ConfigError(f"in_features must be a positive int; got {in_features!r}")
        self.hierarchy = hierarchy
        self.in_features = int(in_features)
        self.n_contexts = hierarchy.n_contexts

    def forward(self, features: torch.Tensor, contexts: Sequence[Context] | Context) -> torch.Tensor:
        """Rewards of ``B`` contexts: ``(n, d)`` or ``(B, n, d)`` -> ``(B, n)`` (``(n,)`` for one context)."""
        ctxs, single = _context_batch(self.hierarchy, contexts)
        x, idx = self._inputs(_feature_batch(features, len(ctxs), self.in_features), ctxs)
        out = self._score(x, idx).squeeze(-1)
        return out[0] if single else out

    def _score(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        """Return the output ``(B, n, 1)`` on inputs ``x`` ``(B, n, d + K)`` of contexts ``idx`` ``(B,)``."""
        raise NotImplementedError

    def _inputs(self, x: torch.Tensor, ctxs: list[Context]) -> tuple[torch.Tensor, torch.Tensor]:
        idx = torch.as_tensor([self.hierarchy.index(c) for c in ctxs], dtype=torch.long, device=x.device)
        onehot = nn.functional.one_hot(idx, self.n_contexts).to(x.dtype)  # (B, K)
        onehot = onehot[:, None, :].expand(-1, x.shape[1], -1)
        return torch.cat([x, onehot], dim=2), idx

    def extra_repr(self) -> str:
        return f"in_features={self.in_features}, contexts={self.n_contexts}"


class LinearReward(_ContextInput):
    """MaxEnt IRL's reward: ``R_kappa(phi) = w . [phi, one_hot(kappa)] + b`` (Ziebart et al. 2008).

    Parameters
    ----------
    hierarchy : ContextHierarchy
    in_features : int
        Feature dimension ``d``.
    device, dtype, seed
        As for :class:`~chirl.ModularReward`.
    """

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        in_features: int,
        *,
        device: str | torch.device | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self._setup(hierarchy, in_features)
        with _seeded(seed):
            self.linear = nn.Linear(self.in_features + self.n_contexts, 1)
        _place(self, device, dtype)

    def _score(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return self.linear(x)


def _mlp(sizes: Sequence[int], activation: str) -> nn.Sequential:
    acts = {
        "relu": nn.ReLU,
        "elu": nn.ELU,
        "tanh": nn.Tanh,
        "softplus": nn.Softplus,
        "leaky_relu": nn.LeakyReLU,
    }
    if activation not in acts:
        raise ConfigError(f"unknown activation {activation!r}; known: {', '.join(acts)}")
    layers: list[nn.Module] = []
    for i, (a, b) in enumerate(itertools.pairwise(sizes)):
        layers.append(nn.Linear(a, b))
        if i < len(sizes) - 2:
            layers.append(acts[activation]())
    return nn.Sequential(*layers)


class MonolithicReward(_ContextInput):
    """DeepMaxEntIRL's reward: one MLP on ``[phi, one_hot(kappa)]`` (Wulfmeier et al. 2015).

    Parameters
    ----------
    hierarchy : ContextHierarchy
    in_features : int
    hidden : sequence of int
        Hidden widths (default ``(64, 32)``: the depth of CHIRL's default path root -> variable -> leaf).
    activation : str
    device, dtype, seed
        As for :class:`~chirl.ModularReward`.
    """

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        in_features: int,
        *,
        hidden: Sequence[int] = (64, 32),
        activation: str = "relu",
        device: str | torch.device | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self._setup(hierarchy, in_features)
        self.hidden = tuple(int(h) for h in hidden)
        with _seeded(seed):
            self.net = _mlp((self.in_features + self.n_contexts, *self.hidden, 1), activation)
        _place(self, device, dtype)

    def _score(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return self.net(x)


class IndependentReward(_ContextInput):
    """HIRL's reward (the paper's variant): one MLP per context on ``[phi, one_hot(kappa)]``, nothing shared.

    The ``K`` networks are one :class:`~chirl.BatchedMLP` with ``K`` parameter sets (a batch of
    contexts is one ``baddbmm`` per layer); a context's gradient touches only its own set.

    Parameters
    ----------
    hierarchy : ContextHierarchy
    in_features : int
    hidden : sequence of int
        Hidden widths of each context's network (default ``(64, 32)``).
    activation : str
    device, dtype, seed
        As for :class:`~chirl.ModularReward`.
    """

    def __init__(
        self,
        hierarchy: ContextHierarchy,
        in_features: int,
        *,
        hidden: Sequence[int] = (64, 32),
        activation: str = "relu",
        device: str | torch.device | None = None,
        dtype: torch.dtype = torch.float32,
        seed: int | None = None,
    ) -> None:
        super().__init__()
        self._setup(hierarchy, in_features)
        self.hidden = tuple(int(h) for h in hidden)
        with _seeded(seed):
            self.nets = BatchedMLP(
                self.n_contexts,
                (self.in_features + self.n_contexts, *self.hidden, 1),
                activation=activation,
                final=True,
            )
        _place(self, device, dtype)

    def _score(self, x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
        return self.nets(x, idx)

    def penalty(self, contexts: Sequence[Context], l1: float, l2: float) -> torch.Tensor:
        """``sum_kappa l1 |theta_kappa| + l2/2 |theta_kappa|^2`` with ``theta_kappa`` kappa's own network."""
        counts = torch.zeros(self.n_contexts, device=self.device, dtype=self.dtype)
        for c in contexts:
            counts[self.hierarchy.index(c)] += 1.0
        total = torch.zeros((), device=self.device, dtype=self.dtype)
        for p in self.nets.parameters():
            flat = p.reshape(p.shape[0], -1)
            per = l1 * flat.abs().sum(dim=1) + 0.5 * l2 * (flat * flat).sum(dim=1)
            total = total + (counts * per).sum()
        return total


# ---- learners ----------------------------------------------------------------------------------
def _in_features(problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem]) -> int:
    items = list(problems.values()) if isinstance(problems, Mapping) else list(problems)
    dims = {int(p.features.shape[1]) for p in items}
    if len(dims) != 1:
        raise ConfigError(f"leaf problems have different feature dimensions {sorted(dims)}")
    return dims.pop()


def _options(model_options: Mapping[str, Any] | None) -> dict[str, Any]:
    """``model_options`` as a dict (CHIRLTypeError for another kind), checked later by the model's build."""
    if model_options is None:
        return {}
    if not isinstance(model_options, Mapping):
        raise CHIRLTypeError(
            f"model_options must be a mapping of keyword arguments; got {type(model_options).__name__}"
        )
    for key in ("seed", "device"):
        if key in model_options:
            raise ConfigError(f"model_options: {key!r} cannot be given here: use the learner's {key}=")
    return dict(model_options)


class _Baseline(CHIRL):
    """A :class:`~chirl.CHIRL` learner whose reward model is built by :meth:`build_model`."""

    model_class: type[RewardModel]

    def __init__(
        self,
        problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
        demonstrations: Demonstrations,
        reward_model: RewardModel | None = None,
        *,
        hierarchy: ContextHierarchy | None = None,
        seed: int = 0,
        model_options: Mapping[str, Any] | None = None,
        device: str | torch.device | None = None,
        evaluate: Evaluator | None = None,
        **options: Any,
    ) -> None:
        if not isinstance(demonstrations, Demonstrations):
            raise CHIRLTypeError(
                f"demonstrations must be Demonstrations; got {type(demonstrations).__name__}"
            )
        seed = check_seed(seed)
        probs = list(problems.values()) if isinstance(problems, Mapping) else list(problems)
        hier = hierarchy if hierarchy is not None else demonstrations.hierarchy
        if reward_model is None:
            reward_model = self.build_model(
                hier, _in_features(probs), seed=seed, device=device, **_options(model_options)
            )
        super().__init__(
            probs,
            demonstrations,
            reward_model,
            hierarchy=hier,
            seed=seed,
            model_options=model_options,
            device=device,
            evaluate=evaluate,
            **options,
        )

    @classmethod
    def build_model(cls, hierarchy: ContextHierarchy, in_features: int, **options: Any) -> RewardModel:
        """Build this learner's reward model.

        Parameters
        ----------
        hierarchy : ContextHierarchy
        in_features : int
        **options
            ``seed`` and ``device``, and keyword arguments of :attr:`model_class` (checked against its
            constructor).

        Raises
        ------
        ConfigError
            When an option is not an argument of the model class, or it refuses a value.
        """
        seed, device = options.pop("seed", None), options.pop("device", None)
        return build_model(
            cls.model_class, hierarchy, in_features, seed=seed, device=device, model_options=options
        )

    @classmethod
    def resume(
        cls,
        path: str | os.PathLike[str],
        problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
        demonstrations: Demonstrations,
        reward_model: RewardModel | None = None,
        *,
        evaluate: Evaluator | None = None,
        device: str | torch.device | None = None,
    ) -> CHIRL:
        """Rebuild the learner from a checkpoint of :meth:`save` (a fresh model of the saved shape).

        Raises
        ------
        CheckpointError
            As :meth:`chirl.CHIRL.resume`; in particular for a checkpoint another learner class wrote.
        """
        if reward_model is None:
            d = Path(path)
            meta, _ = _read_checkpoint(d)  # checked: a bad or mixed checkpoint is a CheckpointError
            check_checkpoint_class(cls, d, meta)  # before building a model from another class's options
            cfg = meta["config"]
            reward_model = cls.build_model(
                checkpoint_hierarchy(d, meta),
                int(meta["in_features"]),
                seed=check_seed(cfg["seed"]),
                device=device,
                **_options(cfg.get("model_options")),
            )
        return super().resume(path, problems, demonstrations, reward_model, evaluate=evaluate, device=device)


class MaxEntIRL(_Baseline):
    """MaxEnt IRL (Ziebart et al. 2008): a :class:`LinearReward` on features + context one-hot.

    Same parameters as :class:`~chirl.CHIRL` (``model_options`` go to :class:`LinearReward`);
    the paper trains it on the flat MDP (``chirl.tasks`` kind ``"flat"``).
    """

    model_class = LinearReward


class DeepMaxEntIRL(_Baseline):
    """Deep MaxEnt IRL (Wulfmeier et al. 2015): one :class:`MonolithicReward` on features + context one-hot.

    Same parameters as :class:`~chirl.CHIRL` (``model_options`` go to :class:`MonolithicReward`);
    the paper trains it on the flat MDP (``chirl.tasks`` kind ``"flat"``).
    """

    model_class = MonolithicReward


class HIRL(_Baseline):
    """HIRL, the paper's variant: context-labelled, one :class:`IndependentReward` network per context.

    Same parameters as :class:`~chirl.CHIRL` (``model_options`` go to :class:`IndependentReward`);
    trained on CHIRL's leaf problems, it isolates the effect of sharing modules along the context
    DAG (the paper's "data sharing" ablation).
    """

    model_class = IndependentReward


class CHIRLNoAbs(_Baseline):
    """CHIRL without state abstraction (the paper's section 5.2 ablation): same network, full-state leaves.

    Exactly :class:`~chirl.CHIRL` with its :class:`~chirl.ModularReward`; the difference is the leaf
    problems it is given: each subtask's model on full states (``chirl.tasks`` kind ``"full"``,
    :func:`chirl.taskgraph_problems` with ``abstraction=False``).
    """

    model_class = ModularReward


# ---- registry ------------------------------------------------------------------------------------
#: method name -> (learner class, kind of leaf problems it learns on)
METHODS: dict[str, tuple[type[CHIRL], str]] = {
    "chirl": (CHIRL, "abstract"),
    "chirl-noabs": (CHIRLNoAbs, "full"),
    "hirl": (HIRL, "abstract"),
    "deepirl": (DeepMaxEntIRL, "flat"),
    "maxent": (MaxEntIRL, "flat"),
}


def make_learner(
    method: str,
    problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
    demonstrations: Demonstrations,
    **options: Any,
) -> CHIRL:
    """Build the learner of a method name (:data:`METHODS`) on given leaf problems and demonstrations.

    Parameters
    ----------
    method : {"chirl", "chirl-noabs", "hirl", "deepirl", "maxent"}
    problems, demonstrations
        As for :class:`~chirl.CHIRL`; use the leaf-problem kind of :data:`METHODS`.
    **options
        Keyword arguments of :class:`~chirl.CHIRL` (``lr``, ``l1``, ``l2``, ``seed``, ``model_options``, ...).
    """
    entry = METHODS.get(method)
    if entry is None:
        raise ConfigError(f"unknown method {method!r}; methods: {', '.join(METHODS)}")
    cls = entry[0]
    return cls(problems, demonstrations, **options)
