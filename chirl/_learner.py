"""The CHIRL learner (seed paper, Algorithm 1): MaxEnt IRL over a set of leaf problems.

Each epoch, for each context kappa (all of them, or a sample as in Algorithm 1):

1. ``R_kappa = f(phi_kappa; theta)`` with the reward network (contexts sharing a leaf's
   feature matrix are evaluated in one batch);
2. soft value iteration on the leaf model, ``mu_R = nu_D (I - P_pi)^-1`` by
   :func:`hmdp.solvers.occupancy`, the NLL and its gradient ``mu_R - mu_D``
   (:func:`chirl._maxent.maxent_step`, numpy);
3. one backward pass of ``sum_kappa <R_kappa, mu_R - mu_D> + sum_kappa l1 |theta_kappa| +
   l2/2 |theta_kappa|^2``, i.e. ``R.backward(mu_R - mu_D)`` plus ``l1 sign(theta) + l2 theta``,
   and an Adam step.

The learner only sees leaf problems and a :class:`~chirl.RewardModel`, so every
baseline runs on this code path: swap the reward model (linear, monolithic MLP on
features + context one-hot, one independent network per context) or the leaf
problems (the flat MDP per context, full-state subtask models).
"""

from __future__ import annotations

import contextlib
import hashlib
import inspect
import io
import json
import logging
import math
import numbers
import os
import pickle
import time
import warnings
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from chirl._checks import SEED_MAX, check_seed
from chirl._demos import Demonstrations
from chirl._errors import CheckpointError, CHIRLError, CHIRLTypeError, ConfigError, DemonstrationError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._maxent import DemoStatistics, MaxEntStep, maxent_step
from chirl._problems import LeafProblem, problems_by_context
from chirl._reward import DISTINCT_PAYS, ModularReward, RewardModel
from hmdp.solvers import SolverCache

__all__ = ["CHIRL", "EpochRecord", "SEED_MAX", "TrainingResult", "check_seed"]

logger = logging.getLogger(__name__)

_META = "chirl.CHIRL/2"  # meta.json records the epoch and SHA-256 of state.pt; state.pt its epoch
_META_V1 = "chirl.CHIRL/1"  # older checkpoints: no consistency record, read unchecked (with a warning)
_STATE, _META_FILE = "state.pt", "meta.json"


@dataclass(frozen=True)
class EpochRecord:
    """What one epoch did."""

    epoch: int  # 1-based epoch number
    loss: float  # NLL + regulariser, at the rewards before this epoch's update
    nll: float  # sum over the epoch's contexts of -log p(D_kappa | R_kappa)
    penalty: float  # sum_kappa l1 |theta_kappa| + l2/2 |theta_kappa|^2
    seconds: float  # wall time of the epoch (evaluation excluded)
    contexts: tuple[str, ...]  # labels of the contexts updated
    converged: bool  # every soft value iteration met its tolerance
    evd: float | None = None  # EVD when a true reward is known and evaluated this epoch
    extra: dict[str, float] = field(default_factory=dict)  # other evaluation outputs


@dataclass(frozen=True)
class TrainingResult:
    """Result of :meth:`CHIRL.fit`."""

    history: tuple[EpochRecord, ...]  # [epochs] every epoch so far, resumed ones included
    epochs: int  # epochs done in total
    seconds_per_epoch: float  # mean epoch time (evaluation excluded)
    final_nll: float  # NLL at the last evaluated rewards
    rewards: dict[str, np.ndarray]  # label -> [S_kappa] learned leaf reward after the last epoch

    @property
    def losses(self) -> np.ndarray:
        """Loss per epoch, shape (epochs,)."""
        return np.array([r.loss for r in self.history])

    @property
    def evds(self) -> np.ndarray:
        """EVD per epoch (NaN where not evaluated), shape (epochs,)."""
        return np.array([np.nan if r.evd is None else r.evd for r in self.history])


Evaluator = Callable[["CHIRL"], float | Mapping[str, float]]


def _mapping(options: Mapping[str, Any] | None, what: str) -> dict[str, Any]:
    """``options`` as a dict of keyword arguments (CHIRLTypeError for another kind)."""
    if options is None:
        return {}
    if not isinstance(options, Mapping) or not all(isinstance(k, str) for k in options):
        raise CHIRLTypeError(f"{what} must be a mapping of keyword arguments (str keys); got {options!r}")
    return dict(options)


def _keywords(fn: Callable[..., Any]) -> set[str] | None:
    """Names ``fn`` takes as keyword arguments (None when it takes any: ``**kwargs``)."""
    try:
        params = inspect.signature(fn).parameters.values()
    except (TypeError, ValueError):  # no signature to read: let the call decide
        return None
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params):
        return None
    kinds = (inspect.Parameter.POSITIONAL_OR_KEYWORD, inspect.Parameter.KEYWORD_ONLY)
    return {p.name for p in params if p.kind in kinds}


def check_options(
    options: Mapping[str, Any] | None, fn: Callable[..., Any], what: str, reserved: Mapping[str, str]
) -> dict[str, Any]:
    """Return ``options`` as a dict after checking its keys against ``fn``'s keyword arguments.

    Parameters
    ----------
    options : mapping, optional
        Keyword arguments meant for ``fn``.
    fn : callable
        Their target (a class or function); its signature is read with :mod:`inspect`.
    what : str
        The argument's name in the messages (``"model_options"``).
    reserved : mapping name -> reason
        Keywords of ``fn`` the caller sets itself.

    Raises
    ------
    CHIRLTypeError
        When ``options`` is not a mapping with string keys.
    ConfigError
        When a key is reserved or not a keyword argument of ``fn``; the message lists the known ones.
    """
    opts = _mapping(options, what)
    target = getattr(fn, "__qualname__", repr(fn))
    known = _keywords(fn)
    for key in opts:
        if key in reserved:
            raise ConfigError(f"{what}: {key!r} cannot be given here: {reserved[key]}")
        if known is not None and key not in known:
            names = ", ".join(sorted(known - set(reserved) - {"self"}))
            raise ConfigError(f"{what}: {key!r} is not an argument of {target}; arguments: {names}")
    return opts


#: arguments of the reward model's constructor that the learner passes itself
MODEL_RESERVED: dict[str, str] = {
    "hierarchy": "the learner passes its hierarchy",
    "in_features": "the learner passes the leaves' feature dimension",
    "seed": "use the learner's seed=",
    "device": "use the learner's device=",
}


def build_model(
    model_class: Callable[..., RewardModel],
    hierarchy: ContextHierarchy,
    in_features: int,
    *,
    seed: int,
    device: str | torch.device | None,
    model_options: Mapping[str, Any] | None,
) -> RewardModel:
    """Build a learner's reward model, ``model_options`` checked against the class's constructor.

    Raises
    ------
    ConfigError
        When a key of ``model_options`` is not an argument of ``model_class`` (or is one the learner
        sets), or the constructor refuses a value; the message names the class.
    """
    opts = check_options(model_options, model_class, "model_options", MODEL_RESERVED)
    name = getattr(model_class, "__name__", repr(model_class))
    try:
        return model_class(hierarchy, in_features, seed=seed, device=device, **opts)
    except (TypeError, ValueError, RuntimeError) as exc:
        if isinstance(exc, (CHIRLError, getattr(torch, "OutOfMemoryError", CHIRLError))):
            raise  # already ours, or out of memory: no bad option
        raise ConfigError(
            f"cannot build the reward model {name} from model_options {opts!r} (device {device!r}): "
            f"{type(exc).__name__}: {exc}"
        ) from exc


#: arguments of hmdp.solvers.soft_value_iteration that the learner sets itself
_SOLVER_RESERVED: dict[str, str] = {
    "model": "the learner solves each context's leaf model",
    "rewards": "the learner passes the learned rewards",
    "values0": "warm starts are the learner's warm_start=",
    "cache": "the solver's memory between epochs is the learner's (warm_start=)",
    "horizon": "the MaxEnt step is infinite-horizon (its occupancy solves (I - P_pi)^-1)",
}


def _check_solver_options(options: Mapping[str, Any] | None) -> dict[str, Any]:
    """``solver_options`` checked at construction: keys of soft value iteration, cheap values checked."""
    from hmdp.solvers import max_threads, soft_value_iteration

    opts = check_options(options, soft_value_iteration, "solver_options", _SOLVER_RESERVED)

    def real(v: Any) -> bool:
        return isinstance(v, (numbers.Real, np.floating, np.integer)) and not isinstance(v, (bool, np.bool_))

    def integer(v: Any) -> bool:
        return isinstance(v, numbers.Integral) and not isinstance(v, (bool, np.bool_))

    for key, val in opts.items():
        if key == "tol":
            ok, want = real(val) and math.isfinite(float(val)) and float(val) >= 0, "a finite number >= 0"
        elif key == "max_iter":
            ok, want = integer(val) and int(val) >= 1, "an int >= 1"
        elif key == "temperature":
            ok, want = real(val) and math.isfinite(float(val)) and float(val) > 0, "a finite number > 0"
        elif key == "method":
            choices = ("value-iteration", "policy-iteration", "auto")
            ok, want = val in choices, "one of " + ", ".join(map(repr, choices))
        elif key == "strict":
            ok, want = isinstance(val, (bool, np.bool_)), "True or False"
        elif key == "n_threads":
            top = max_threads()
            ok, want = val is None or (integer(val) and 1 <= int(val) <= top), f"None or an int in [1, {top}]"
        elif key == "callback":
            ok, want = val is None or callable(val), "None or a callable (iteration, bound)"
        else:  # an option this check does not know: soft_value_iteration checks it
            continue
        if not ok:
            raise ConfigError(f"solver_options: {key!r} must be {want}; got {val!r}")
    return opts


def _adam(params: Iterable[torch.nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam, fused into one kernel over all parameters where torch supports it.

    The same update rule (to rounding) as the per-tensor loop, which is the fallback: on a
    small reward network the loop's dozen operations per parameter tensor cost more than
    the arithmetic (0.6 against 0.1 ms a step on Taxi 5x5's modular network).
    """
    ps = list(params)
    try:
        return torch.optim.Adam(ps, lr=lr, fused=True)
    except (RuntimeError, ValueError, TypeError):  # a device or dtype the fused kernel lacks
        return torch.optim.Adam(ps, lr=lr)


class CHIRL:
    """Context-hierarchy IRL over leaf problems (seed paper, Algorithm 1).

    Parameters
    ----------
    problems : iterable of LeafProblem (or a mapping keyed by context)
        One leaf problem per context to learn.
    demonstrations : Demonstrations
        Context-labelled segments on those leaf models.
    reward_model : RewardModel, optional
        Default: :class:`~chirl.ModularReward` on the hierarchy with ``model_options``.
    hierarchy : ContextHierarchy, optional
        Default: the demonstrations' hierarchy.
    lr, l1, l2 : float
        Adam learning rate and regulariser weights (paper: 1e-2, 1e-3, 0.8).
    contexts_per_epoch : int, optional
        Contexts sampled per epoch (Algorithm 1 samples one); ``None``: all with demonstrations.
    scale : {"sum", "mean"}
        ``"sum"``: gradient ``mu_R - mu_D`` on raw counts (the paper); ``"mean"``: divided by the
        number of trajectories.
    seed : int
        Seeds the reward network initialisation and context sampling.
    solver_options : mapping, optional
        Keyword arguments of :func:`hmdp.solvers.soft_value_iteration` (``tol`` default 1e-8).
    evaluate : callable, optional
        ``evaluate(learner) -> float`` or a mapping with an ``"evd"`` entry, called every
        ``eval_every`` epochs; default: the sum of per-context leaf EVDs when every problem has
        a ``true_reward`` (see :func:`chirl.metrics.evd`), else nothing.
    eval_every : int
        Evaluation period in epochs (0: never).
    model_options : mapping, optional
        Keyword arguments of the default :class:`~chirl.ModularReward` (``width``, ``hidden``, ...).
    device : str or torch.device, optional
        Device of the default reward model (CUDA when available); a given model is moved there.
    torch_threads : int, optional
        torch intra-op threads during an epoch (restored afterwards); ``-1`` (default): 1 when every
        leaf has fewer than 10,000 states (thread start-up dominates such small networks), else
        torch's own setting; ``None``: leave torch alone.
    warm_start : bool
        Start each context's soft value iteration from its previous epoch's values (when
        :func:`hmdp.solvers.soft_value_iteration` takes ``values0``); same fixed point to ``tol``.
    """

    def __init__(
        self,
        problems: Iterable[LeafProblem] | Mapping[Context, LeafProblem],
        demonstrations: Demonstrations,
        reward_model: RewardModel | None = None,
        *,
        hierarchy: ContextHierarchy | None = None,
        lr: float = 1e-2,
        l1: float = 1e-3,
        l2: float = 0.8,
        contexts_per_epoch: int | None = None,
        scale: str = "sum",
        seed: int = 0,
        solver_options: Mapping[str, Any] | None = None,
        evaluate: Evaluator | None = None,
        eval_every: int = 1,
        model_options: Mapping[str, Any] | None = None,
        device: str | torch.device | None = None,
        torch_threads: int | None = -1,
        warm_start: bool = True,
    ) -> None:
        if not isinstance(demonstrations, Demonstrations):
            raise CHIRLTypeError(
                f"demonstrations must be Demonstrations; got {type(demonstrations).__name__}"
            )
        seed = check_seed(seed)
        solver_options = _check_solver_options(solver_options)
        self.hierarchy = hierarchy if hierarchy is not None else demonstrations.hierarchy
        self.problems = problems_by_context(self.hierarchy, problems)
        if not self.problems:
            raise ConfigError("CHIRL needs at least one leaf problem")
        self.demonstrations = demonstrations
        if scale not in ("sum", "mean"):
            raise ConfigError(f"scale must be 'sum' or 'mean'; got {scale!r}")
        if contexts_per_epoch is not None and (
            not isinstance(contexts_per_epoch, int)
            or isinstance(contexts_per_epoch, bool)
            or contexts_per_epoch < 1
        ):
            raise ConfigError(f"contexts_per_epoch must be None or an int >= 1; got {contexts_per_epoch!r}")
        for name, val in (("lr", lr), ("l1", l1), ("l2", l2)):
            if not (isinstance(val, (int, float)) and math.isfinite(val) and val >= 0):
                raise ConfigError(f"{name} must be a finite number >= 0; got {val!r}")
        eval_every = _count("eval_every", eval_every)
        self.config: dict[str, Any] = dict(
            lr=float(lr),
            l1=float(l1),
            l2=float(l2),
            contexts_per_epoch=contexts_per_epoch,
            scale=scale,
            seed=seed,
            solver_options=solver_options,
            eval_every=int(eval_every),
            model_options=_mapping(model_options, "model_options"),
            warm_start=bool(warm_start),
        )
        dims = {p.features.shape[1] for p in self.problems.values()}
        if len(dims) != 1:
            raise ConfigError(f"leaf problems have different feature dimensions {sorted(dims)}")
        self.in_features = dims.pop()
        if reward_model is None:
            reward_model = build_model(
                ModularReward,
                self.hierarchy,
                self.in_features,
                seed=seed,
                device=device,
                model_options=self.config["model_options"],
            )
            self._default_model = True
        else:
            self._default_model = False
            if device is not None:
                reward_model.to(device)
        if not isinstance(reward_model, torch.nn.Module):
            raise CHIRLTypeError(f"reward_model must be a torch nn.Module; got {type(reward_model).__name__}")
        self.model = reward_model
        self.optimizer = _adam(self.model.parameters(), float(lr))
        self._rng = np.random.default_rng(seed)
        self._evaluate = evaluate
        # demonstration statistics per context (validated against the leaf models)
        demo_ctx = set(demonstrations.contexts)
        missing = [c.label for c in demo_ctx if c not in self.problems]
        if missing:
            raise DemonstrationError(
                f"demonstrations of context(s) {', '.join(sorted(missing))} have no leaf problem"
            )
        demonstrations.validate(self.problems)  # every step possible under its leaf model
        factor = 1.0 / max(demonstrations.n_trajectories, 1) if scale == "mean" else 1.0
        self.stats: dict[Context, DemoStatistics] = {}
        for ctx, prob in self.problems.items():
            st = demonstrations.statistics(prob)
            self.stats[ctx] = st.scaled(factor) if factor != 1.0 else st
        self.trained_contexts: tuple[Context, ...] = tuple(
            c for c in self.hierarchy.contexts if c in self.problems and self.stats[c].n_pairs > 0
        )
        if not self.trained_contexts:
            raise DemonstrationError("no context has a demonstrated pair: nothing to learn")
        if torch_threads == -1:
            small = max(p.n_states for p in self.problems.values()) < 10_000
            torch_threads = 1 if small else None
        self.torch_threads = torch_threads
        self._features: dict[tuple[int, ...], torch.Tensor] = {}
        # per shared feature matrix: its distinct rows and each state's row (_distinct_rows)
        self._distinct: dict[int, tuple[torch.Tensor, torch.Tensor] | None] = {}
        self.history: list[EpochRecord] = []
        self.epoch = 0
        self.last_steps: dict[Context, MaxEntStep] = {}
        self._warm: dict[Context, np.ndarray] = {}  # last soft values per context (warm starts)
        # per context: the solver's memory between epochs (Newton switch, last factorization)
        self._caches: dict[Context, SolverCache] = {}

    # ---- the reward network's view ---------------------------------------------------------
    def _feature_tensor(self, group: Sequence[Context]) -> torch.Tensor:
        """Features of a group of same-shaped leaves: (n, d) when shared, else stacked (B, n, d)."""
        arrays = [self.problems[c].features for c in group]
        key = tuple(id(a) for a in arrays)
        shared = all(a is arrays[0] for a in arrays)
        if shared:
            key = key[:1]
        t = self._features.get(key)
        if t is None or t.device != self.model_device or t.dtype != self.model_dtype:
            data = arrays[0] if shared else np.stack(arrays)
            t = torch.as_tensor(data, dtype=self.model_dtype, device=self.model_device)
            self._features[key] = t
        return t

    @property
    def model_device(self) -> torch.device:
        """Device of the reward network."""
        return getattr(self.model, "device", torch.device("cpu"))

    @property
    def model_dtype(self) -> torch.dtype:
        """Dtype of the reward network."""
        return getattr(self.model, "dtype", torch.float32)

    def _groups(self, contexts: Sequence[Context]) -> list[list[Context]]:
        """Contexts whose leaves have the same feature shape: one network call each."""
        groups: dict[tuple[int, ...], list[Context]] = {}
        for c in contexts:
            groups.setdefault(self.problems[c].features.shape, []).append(c)
        return list(groups.values())

    def reward_tensors(self, contexts: Sequence[Context] | None = None) -> dict[Context, torch.Tensor]:
        """Rewards ``R_kappa`` as tensors attached to the graph, shape (S_kappa,) each."""
        ctxs = list(contexts) if contexts is not None else list(self.problems)
        out: dict[Context, torch.Tensor] = {}
        groups = self._groups(ctxs)
        for group, r in zip(groups, self._forward(groups), strict=True):
            for b, c in enumerate(group):
                out[c] = r[b]
        return out

    def _distinct_rows(self, group: Sequence[Context]) -> tuple[torch.Tensor, torch.Tensor] | None:
        """Distinct rows ``(u, d)`` of a group's shared feature matrix and each state's row ``(n,)``.

        None unless the group shares one matrix (n, d) and its rows repeat enough to pay.
        States of a leaf often share features (JctNav's partial observations: 93 distinct rows
        of 1,024), and a reward is a function of the feature row, so the model runs on the
        distinct rows and each state takes its row's value (the gradient sums over the states
        sharing a row). Computed once per feature matrix (the leaves' features are fixed).
        """
        arrays = [self.problems[c].features for c in group]
        if any(a is not arrays[0] for a in arrays) or not getattr(self.model, "rowwise", True):
            return None
        key = id(arrays[0])
        place = (self.model_device, self.model_dtype)
        hit = self._distinct.get(key)
        if key not in self._distinct or (hit is not None and (hit[0].device, hit[0].dtype) != place):
            rows, inverse = np.unique(arrays[0], axis=0, return_inverse=True)
            hit = None
            if rows.shape[0] <= DISTINCT_PAYS * arrays[0].shape[0]:
                hit = (
                    torch.as_tensor(rows, dtype=self.model_dtype, device=self.model_device),
                    torch.as_tensor(inverse.reshape(-1), dtype=torch.long, device=self.model_device),
                )
            self._distinct[key] = hit
        return hit

    def _forward(self, groups: list[list[Context]]) -> list[torch.Tensor]:
        """Rewards ``(B, S)`` of each group, in one call where the model shares work across groups."""
        batch, expand = [], []
        for g in groups:
            distinct = self._distinct_rows(g)
            batch.append((self._feature_tensor(g) if distinct is None else distinct[0], g))
            expand.append(None if distinct is None else distinct[1])
        many = getattr(self.model, "forward_groups", None)
        out = list(many(batch)) if callable(many) else [self.model(f, g) for f, g in batch]
        return [r if e is None else r.index_select(1, e) for r, e in zip(out, expand, strict=True)]

    def rewards(self, contexts: Sequence[Context | str] | None = None) -> dict[Context, np.ndarray]:
        """Learned leaf rewards (numpy float64), shape (S_kappa,) each."""
        ctxs = [self.hierarchy.context(c) for c in contexts] if contexts is not None else list(self.problems)
        with torch.no_grad():
            ten = self.reward_tensors(ctxs)
        return {c: t.detach().cpu().numpy().astype(np.float64) for c, t in ten.items()}

    # ---- training --------------------------------------------------------------------------
    def _epoch_contexts(self) -> list[Context]:
        k = self.config["contexts_per_epoch"]
        ctxs = list(self.trained_contexts)
        if k is None or k >= len(ctxs):
            return ctxs
        pick = self._rng.choice(len(ctxs), size=int(k), replace=False)
        return [ctxs[i] for i in sorted(pick)]

    def step(self) -> EpochRecord:
        """Run one epoch: rewards, soft VI, occupancy, one backward pass, one Adam step."""
        with _torch_threads(self.torch_threads):
            return self._step()

    def _step(self) -> EpochRecord:
        t0 = time.perf_counter()
        self.model.train()
        ctxs = self._epoch_contexts()
        self.optimizer.zero_grad(set_to_none=True)
        nll = 0.0
        converged = True
        surrogate = torch.zeros((), device=self.model_device, dtype=self.model_dtype)
        opts = {"tol": 1e-8, **self.config["solver_options"]}
        groups = self._groups(ctxs)
        for group, r in zip(groups, self._forward(groups), strict=True):  # r: (B, S)
            r_np = r.detach().cpu().numpy().astype(np.float64)
            grads = np.empty_like(r_np)
            for b, c in enumerate(group):
                warm, cache = None, None
                if self.config["warm_start"]:
                    warm, cache = self._warm.get(c), self._caches.setdefault(c, SolverCache())
                res = maxent_step(
                    self.problems[c].model, r_np[b], self.stats[c], values0=warm, cache=cache, **opts
                )
                self._warm[c] = res.values
                self.last_steps[c] = res
                grads[b] = res.gradient
                nll += res.nll
                converged &= res.converged
            g = torch.as_tensor(_drop_negligible(grads, r.dtype), dtype=r.dtype, device=r.device)
            surrogate = surrogate + (r * g).sum()
        penalty = self.model.penalty(ctxs, self.config["l1"], self.config["l2"])
        (surrogate + penalty).backward()
        self.optimizer.step()
        self.epoch += 1
        seconds = time.perf_counter() - t0
        pen = float(penalty.detach().cpu())
        rec = EpochRecord(
            epoch=self.epoch,
            loss=nll + pen,
            nll=nll,
            penalty=pen,
            seconds=seconds,
            contexts=tuple(c.label for c in ctxs),
            converged=converged,
        )
        every = self.config["eval_every"]
        if every and self.epoch % every == 0:
            rec = self._evaluated(rec)
        self.history.append(rec)
        return rec

    def _evaluated(self, rec: EpochRecord) -> EpochRecord:
        fn = self._evaluate
        if fn is None:
            if not all(p.true_reward is not None for p in self.problems.values()):
                return rec
            fn = _sum_leaf_evd
        out = fn(self)
        if isinstance(out, Mapping):
            extra = {k: float(v) for k, v in out.items() if k != "evd"}
            evd = out.get("evd")
            return EpochRecord(**{**asdict(rec), "evd": None if evd is None else float(evd), "extra": extra})
        return EpochRecord(**{**asdict(rec), "evd": float(out)})

    def fit(
        self,
        epochs: int = 500,
        *,
        progress: bool = True,
        checkpoint: str | os.PathLike[str] | None = None,
        checkpoint_every: int = 50,
    ) -> TrainingResult:
        """Train until ``epochs`` epochs are done in total (a resumed learner continues).

        Parameters
        ----------
        epochs : int
            Total epoch count to reach (paper: 500).
        progress : bool
            Show a tqdm bar.
        checkpoint : path, optional
            Directory to write checkpoints to (every ``checkpoint_every`` epochs and at the end).
        checkpoint_every : int
            Checkpoint period in epochs (0: only at the end).

        Raises
        ------
        ConfigError
            When ``epochs`` or ``checkpoint_every`` is negative (a :class:`ValueError`).
        CHIRLTypeError
            When either is not an integer (a :class:`TypeError`).
        CheckpointError
            When ``checkpoint`` names an existing file (not a directory), before any epoch runs.
        """
        from tqdm.auto import tqdm

        epochs = _count("epochs", epochs)
        checkpoint_every = _count("checkpoint_every", checkpoint_every)
        if checkpoint is not None:
            _checkpoint_dir(checkpoint, type(self).__name__)  # a bad path fails before any epoch
        todo = max(epochs - self.epoch, 0)
        bar = tqdm(total=todo, desc="CHIRL", unit="epoch", disable=not progress, leave=False)
        try:
            for _ in range(todo):
                rec = self.step()
                post = {"nll": f"{rec.nll:.4g}"}
                if rec.evd is not None:
                    post["evd"] = f"{rec.evd:.4g}"
                bar.set_postfix(post, refresh=False)
                bar.update(1)
                if checkpoint is not None and checkpoint_every and self.epoch % checkpoint_every == 0:
                    self.save(checkpoint)
        finally:
            bar.close()
        if checkpoint is not None:
            self.save(checkpoint)
        logger.info(
            "CHIRL: %d epochs, final NLL %.6g",
            self.epoch,
            self.history[-1].nll if self.history else float("nan"),
        )
        return self.result()

    def fit_unlabelled(self, trajectories: Any, **options: Any) -> Any:
        """EM on trajectories without context labels (:func:`chirl._em.fit_unlabelled`).

        The E-step infers each step's context (:func:`chirl.infer_contexts`) and gives expected
        counts as weighted demonstrations, which replace this learner's; the M-step runs CHIRL
        epochs on them. Options: ``graph`` (a task graph: call stacks as contexts), ``iterations``,
        ``epochs`` (per M-step), ``labelled`` (leading trajectories whose labels are used),
        ``init`` (``"uniform"`` or ``"current"``), ``true_labels``, ``min_weight``.

        Returns
        -------
        chirl._em.EMResult
            One record per E-step: marginal log-likelihood, the penalised objective EM does not
            decrease, label accuracy when ``true_labels`` are given.
        """
        from chirl._em import fit_unlabelled

        return fit_unlabelled(self, trajectories, **options)

    def result(self) -> TrainingResult:
        """Return the history and learned rewards so far."""
        secs = [r.seconds for r in self.history]
        return TrainingResult(
            history=tuple(self.history),
            epochs=self.epoch,
            seconds_per_epoch=float(np.mean(secs)) if secs else float("nan"),
            final_nll=self.history[-1].nll if self.history else float("nan"),
            rewards={c.label: r for c, r in self.rewards().items()},
        )

    def nll(self, demonstrations: Demonstrations | None = None) -> dict[Context, float]:
        """NLL of demonstrations under the current rewards, per context.

        Parameters
        ----------
        demonstrations : Demonstrations, optional
            Default: the training demonstrations (scaled as in training, ``scale``), one entry per
            trained context. Given, e.g. held-out demonstrations: their summed NLL
            ``-sum log pi(a | s)`` (unscaled) for every context with a leaf problem and at least one
            demonstrated pair.

        Returns
        -------
        dict Context -> float

        Raises
        ------
        DemonstrationError
            When given demonstrations hold a context without a leaf problem here, or do not fit
            their leaf models (:meth:`~chirl.Demonstrations.validate`).
        """
        opts = {"tol": 1e-8, **self.config["solver_options"]}
        if demonstrations is None:
            stats = {c: self.stats[c] for c in self.trained_contexts}
        else:
            if not isinstance(demonstrations, Demonstrations):
                raise CHIRLTypeError(
                    f"demonstrations must be Demonstrations; got {type(demonstrations).__name__}"
                )
            missing = sorted(c.label for c in set(demonstrations.contexts) if c not in self.problems)
            if missing:
                raise DemonstrationError(
                    f"demonstrations of context(s) {', '.join(missing)} have no leaf problem"
                )
            demonstrations.validate(self.problems)
            every = {c: demonstrations.statistics(p) for c, p in self.problems.items()}
            stats = {c: st for c, st in every.items() if st.n_pairs > 0}
        rs = self.rewards(list(stats))
        return {c: maxent_step(self.problems[c].model, rs[c], stats[c], **opts).nll for c in rs}

    # ---- checkpoints -----------------------------------------------------------------------
    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write a checkpoint directory: ``state.pt`` and ``meta.json``.

        ``state.pt`` holds the reward model's and optimizer's state dicts, each context's warm-start
        values and its :class:`hmdp.solvers.SolverCache` state (so a resumed run continues exactly),
        and the epoch. ``meta.json`` holds the configuration, the history, the epoch and the SHA-256
        of ``state.pt``, so :meth:`resume` can tell that the two files belong together.

        Each file is written whole to a temporary name, synced, and renamed into place, ``state.pt``
        first and ``meta.json`` last: a save killed part way leaves either the previous checkpoint
        or a pair that :meth:`resume` refuses (:class:`~chirl.CheckpointError`), never a pair that
        loads with the weights of one epoch and the metadata of another.

        ``meta.json`` also records the learner's class, its reward model's class and the
        :meth:`~chirl.Demonstrations.digest` of its demonstrations, which :meth:`resume` checks.

        Raises
        ------
        CheckpointError
            When ``path`` is an existing file or the directory cannot be created.
        """
        d = _checkpoint_dir(path, type(self).__name__)
        warm = {c.label: torch.from_numpy(np.ascontiguousarray(v)) for c, v in self._warm.items()}
        solver = {
            c.label: {k: torch.from_numpy(np.ascontiguousarray(a)) for k, a in cache.state_dict().items()}
            for c, cache in self._caches.items()
        }
        buf = io.BytesIO()
        torch.save(
            {
                "model": self.model.state_dict(),
                "optimizer": self.optimizer.state_dict(),
                "warm": warm,
                "solver": solver,
                "epoch": self.epoch,
            },
            buf,
        )
        data = buf.getvalue()
        meta = {
            "format": _META,
            "learner": _class_name(type(self)),
            "model": _class_name(type(self.model)),
            "demonstrations": self.demonstrations.digest(),
            "epoch": self.epoch,
            "state": {"file": _STATE, "sha256": hashlib.sha256(data).hexdigest(), "bytes": len(data)},
            "config": self.config,
            "default_model": self._default_model,
            "in_features": self.in_features,
            "hierarchy": self.hierarchy.to_dict(),
            "rng": _jsonable(self._rng.bit_generator.state),
            "history": [asdict(r) for r in self.history],
        }
        state_tmp, meta_tmp = d / f"{_STATE}.tmp", d / f"{_META_FILE}.tmp"
        _write_synced(state_tmp, data)
        _write_synced(meta_tmp, json.dumps(meta, indent=1).encode())
        os.replace(state_tmp, d / _STATE)
        os.replace(meta_tmp, d / _META_FILE)
        _sync_directory(d)
        return d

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
        """Rebuild a learner from a checkpoint written by :meth:`save` (tensors loaded with ``weights_only``).

        The problems and demonstrations must be the ones the checkpoint was trained on; a custom
        reward model must be passed again (freshly built: its state is loaded). Call ``resume`` on
        the class that wrote the checkpoint (``HIRL.resume`` for a :class:`~chirl.baselines.HIRL`
        checkpoint).

        Raises
        ------
        CheckpointError
            When a file is missing or unreadable, or ``state.pt`` and ``meta.json`` disagree (epoch,
            SHA-256 of ``state.pt``, length of the history): a save was interrupted, or files of two
            checkpoints were mixed. Also when the checkpoint was written by another learner class or
            with another reward model class, when the demonstrations are not the ones it was trained
            on (their :meth:`~chirl.Demonstrations.digest`), or when its reward model state does not
            fit the model. The message names the directory and what disagrees.

        Warns
        -----
        UserWarning
            For a checkpoint written before the digest of its demonstrations was recorded: they
            cannot be checked.
        """
        if not isinstance(demonstrations, Demonstrations):
            raise CHIRLTypeError(
                f"demonstrations must be Demonstrations; got {type(demonstrations).__name__}"
            )
        d = Path(path)
        meta, state = _read_checkpoint(d)
        check_checkpoint_class(cls, d, meta)
        _check_demonstrations(d, meta, demonstrations)
        hierarchy = checkpoint_hierarchy(d, meta)
        if hierarchy != demonstrations.hierarchy:
            raise CheckpointError(
                f"checkpoint {os.fspath(d)!r}: its hierarchy differs from the demonstrations' hierarchy"
            )
        if reward_model is None and not meta["default_model"]:
            model = meta.get("model")
            raise ConfigError(
                f"checkpoint {os.fspath(d)!r} has a custom reward model: pass reward_model="
                + (f" (a freshly built {model})" if isinstance(model, str) else "")
            )
        cfg = meta["config"]
        learner = cls(
            problems,
            demonstrations,
            reward_model,
            hierarchy=hierarchy,
            lr=cfg["lr"],
            l1=cfg["l1"],
            l2=cfg["l2"],
            contexts_per_epoch=cfg["contexts_per_epoch"],
            scale=cfg["scale"],
            seed=cfg["seed"],
            solver_options=cfg["solver_options"],
            evaluate=evaluate,
            eval_every=cfg["eval_every"],
            model_options=cfg["model_options"],
            device=device,
            warm_start=cfg.get("warm_start", True),
        )
        _load_states(d, meta, state, learner)
        learner._warm = {
            hierarchy.context(k): v.numpy().astype(np.float64) for k, v in state.get("warm", {}).items()
        }
        for k, st in state.get("solver", {}).items():
            learner._caches[hierarchy.context(k)] = cache = SolverCache()
            cache.load_state_dict({name: t.numpy() for name, t in st.items()})
        learner._rng.bit_generator.state = meta["rng"]
        learner.epoch = int(meta["epoch"])
        learner.history = [
            EpochRecord(**{**r, "contexts": tuple(r["contexts"]), "extra": dict(r.get("extra", {}))})
            for r in meta["history"]
        ]
        return learner


def _class_name(cls: type) -> str:
    """``module.QualName`` of a class, as checkpoints record it."""
    return f"{cls.__module__}.{cls.__qualname__}"


def check_checkpoint_class(cls: type, d: Path, meta: Mapping[str, Any]) -> None:
    """Refuse (CheckpointError) a checkpoint whose ``meta.json`` names another learner class than ``cls``.

    Checkpoints written before the class was recorded pass (their model state is checked on loading).
    """
    rec = meta.get("learner")
    if rec is None:
        return
    if not isinstance(rec, str):
        raise CheckpointError(
            f"checkpoint {os.fspath(d)!r}: {_META_FILE} learner must be a class name; got {rec!r}"
        )
    if rec != _class_name(cls):
        short = rec.rsplit(".", 1)[-1]
        raise CheckpointError(
            f"checkpoint {os.fspath(d)!r} was written by {rec}, not {_class_name(cls)}: resume it with "
            f"{short}.resume, not {cls.__name__}.resume"
        )


def _check_demonstrations(d: Path, meta: Mapping[str, Any], demonstrations: Demonstrations) -> None:
    """Refuse demonstrations whose digest differs from the one the checkpoint recorded (warn if none)."""
    where = f"checkpoint {os.fspath(d)!r}"
    want = meta.get("demonstrations")
    if want is None:
        warnings.warn(
            f"{where} records no digest of its demonstrations (written by an earlier chirl): resuming "
            "without checking that these are the demonstrations it was trained on",
            UserWarning,
            stacklevel=3,
        )
        return
    got = demonstrations.digest()
    if want != got:
        raise CheckpointError(
            f"{where} was trained on other demonstrations (digest {str(want)[:16]}..., these "
            f"{got[:16]}...: {demonstrations!r}); pass the demonstrations it was trained on (a run's "
            "--out directory keeps them: Demonstrations.load(DIR / 'demonstrations.npz'))"
        )


def _load_states(d: Path, meta: Mapping[str, Any], state: Mapping[str, Any], learner: CHIRL) -> None:
    """Load the reward model's and optimizer's states of a checkpoint into ``learner`` (CheckpointError)."""
    where = f"checkpoint {os.fspath(d)!r}"
    rec, got = meta.get("model"), _class_name(type(learner.model))
    if rec is not None and rec != got:
        raise CheckpointError(
            f"{where} holds the state of a {rec} reward model; got a {got} (pass a freshly built "
            f"{str(rec).rsplit('.', 1)[-1]} as reward_model=)"
        )
    hint = (
        ""
        if "learner" in meta
        else " (this checkpoint does not record its learner class: was it written by another learner, "
        "e.g. HIRL or MaxEntIRL? resume it with that class's resume)"
    )
    try:
        learner.model.load_state_dict(state["model"])  # copies onto the model's device
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise CheckpointError(
            f"{where}: its reward model state does not fit the {type(learner.model).__name__} of "
            f"{type(learner).__name__}: {first}{hint}"
        ) from exc
    try:
        learner.optimizer.load_state_dict(state["optimizer"])  # casts onto the parameters' devices
    except (RuntimeError, KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(
            f"{where}: its optimizer state does not fit the reward model: {exc}{hint}"
        ) from exc


def _checkpoint_dir(path: str | os.PathLike[str], learner: str) -> Path:
    """Return a checkpoint directory, created if missing; CheckpointError when ``path`` cannot be one."""
    d = Path(path)
    if d.exists() and not d.is_dir():
        raise CheckpointError(
            f"checkpoint {os.fspath(d)!r} is an existing file, not a directory: checkpoint to a new "
            f"directory or an earlier checkpoint's directory (it is overwritten), and resume from one "
            f"with {learner}.resume(directory, problems, demonstrations)"
        )
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {os.fspath(d)!r}: cannot create the directory: {exc}") from exc
    return d


def checkpoint_hierarchy(d: Path, meta: Mapping[str, Any]) -> ContextHierarchy:
    """Return the context hierarchy recorded in a checkpoint's ``meta.json`` (CheckpointError if bad)."""
    try:
        return ContextHierarchy.from_dict(meta["hierarchy"])
    except (KeyError, TypeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {os.fspath(d)!r}: bad hierarchy in {_META_FILE}: {exc}") from exc


def _count(name: str, value: Any) -> int:
    """``value`` as an int >= 0 (an epoch count or period), else a CHIRL error naming ``name``."""
    if isinstance(value, bool) or not isinstance(value, numbers.Integral):
        raise CHIRLTypeError(f"{name} must be an int >= 0; got {value!r} ({type(value).__name__})")
    if value < 0:
        raise ConfigError(f"{name} must be an int >= 0; got {value!r}")
    return int(value)


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def _sync_directory(d: Path) -> None:
    """Make the renames into ``d`` durable (POSIX); a no-op where directories cannot be opened."""
    try:
        fd = os.open(d, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _read_checkpoint(d: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """``(meta, state)`` of a checkpoint directory, checked to belong together.

    ``state`` is loaded onto the CPU with ``weights_only=True``.
    """
    where = f"checkpoint {os.fspath(d)!r}"
    try:
        meta = json.loads((d / _META_FILE).read_bytes())
    except FileNotFoundError:
        raise CheckpointError(f"{where}: no {_META_FILE} (not a CHIRL checkpoint directory)") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise CheckpointError(f"{where}: cannot read {_META_FILE}: {exc}") from exc
    fmt = meta.get("format") if isinstance(meta, dict) else None
    if fmt not in (_META, _META_V1):
        raise CheckpointError(f"{where} is not a CHIRL checkpoint ({_META_FILE} format {fmt!r})")
    for key in ("epoch", "history", "config", "hierarchy", "rng", "default_model"):
        if key not in meta:
            raise CheckpointError(f"{where}: {_META_FILE} has no {key!r} entry")
    epoch = meta["epoch"]
    if isinstance(epoch, bool) or not isinstance(epoch, int) or epoch < 0:
        raise CheckpointError(f"{where}: {_META_FILE} epoch must be an int >= 0; got {epoch!r}")
    if not isinstance(meta["history"], list) or len(meta["history"]) != epoch:
        n = len(meta["history"]) if isinstance(meta["history"], list) else meta["history"]
        raise CheckpointError(
            f"{where}: {_META_FILE} is at epoch {epoch} but holds a history of {n!r} epochs"
        )
    try:
        data = (d / _STATE).read_bytes()
    except FileNotFoundError:
        raise CheckpointError(f"{where}: no {_STATE} beside {_META_FILE}") from None
    except OSError as exc:
        raise CheckpointError(f"{where}: cannot read {_STATE}: {exc}") from exc
    state: Any = None
    load_error: Exception | None = None
    try:
        state = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except (pickle.UnpicklingError, RuntimeError, EOFError, ValueError, KeyError, AttributeError) as exc:
        load_error = exc
    if fmt == _META_V1:
        logger.warning("%s: an old checkpoint without a consistency record; read unchecked", where)
    else:
        if isinstance(state, dict) and state.get("epoch") != epoch:
            raise CheckpointError(
                f"{where} is inconsistent: {_STATE} holds epoch {state.get('epoch')!r} but {_META_FILE} "
                f"epoch {epoch} (a save interrupted between its two files, or files of two checkpoints)"
            )
        rec = meta.get("state")
        want = rec.get("sha256") if isinstance(rec, dict) else None
        got = hashlib.sha256(data).hexdigest()
        if want != got:
            raise CheckpointError(
                f"{where} is inconsistent: {_STATE} has SHA-256 {got[:16]}..., {_META_FILE} (epoch "
                f"{epoch}) recorded {str(want)[:16]}... (a save interrupted between its two files, or "
                "files of two checkpoints)"
            )
    if load_error is not None:
        raise CheckpointError(f"{where}: cannot load {_STATE}: {load_error}") from load_error
    if not isinstance(state, dict) or "model" not in state or "optimizer" not in state:
        raise CheckpointError(f"{where}: {_STATE} does not hold a model and an optimizer state")
    return meta, state


def _drop_negligible(grads: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """Zero, in place, the entries of ``grads`` (B, S) that cannot matter in ``dtype``.

    That is, those below ``max(eps**2 * max|grads|, tiny)`` (``eps`` and ``tiny``, the smallest
    normal number, of ``dtype``). Occupancy differences of states the policy almost never
    reaches go down to 1e-70 and less; cast to float32 and pushed back through the network
    they become subnormal numbers, which x86 floating-point units handle in microcode, and the
    backward pass's matrix products ran several times slower (CHIRL's epoch on Taxi 20x20:
    7 to 9 %). The dropped terms sum to at most ``S eps**2`` of the largest one, below the
    rounding error bound ``S eps`` of the reduction they enter: the gradient is the same to
    ``dtype``'s precision (bit for bit in the Taxi runs checked).
    """
    if grads.size == 0:
        return grads
    info = torch.finfo(dtype)  # a reward model's output is floating point
    mag = np.abs(grads)
    cut = max(float(mag.max()) * info.eps * info.eps, info.tiny)
    grads[mag < cut] = 0.0
    return grads


@contextlib.contextmanager
def _torch_threads(n: int | None) -> Iterator[None]:
    if n is None or n == torch.get_num_threads():
        yield
        return
    old = torch.get_num_threads()
    torch.set_num_threads(int(n))
    try:
        yield
    finally:
        torch.set_num_threads(old)


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {k: _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.integer):
        return int(x)
    return x


def _sum_leaf_evd(learner: CHIRL) -> dict[str, float]:
    from chirl.metrics import leaf_evd

    rs = learner.rewards(learner.trained_contexts)
    total = 0.0
    norm = 0.0
    for c, r in rs.items():
        p = learner.problems[c]
        e = leaf_evd(p, r)
        total += e.raw
        norm += e.normalized
    return {"evd": total, "evd_normalized": norm}
