"""EM over inferred contexts: CHIRL from unlabelled demonstrations (:meth:`chirl.CHIRL.fit_unlabelled`).

The latent variables are the contexts of the steps (:mod:`chirl._infer`: one context per
episode, or the MAXQ call stack of every step). For rewards ``theta`` the marginal
log-likelihood of the trajectories is ``l(theta) = sum_i log sum_z p(a_i, z | s_i; theta)``;
CHIRL's loss adds its regulariser, so EM ascends ``J(theta) = c l(theta) - Omega(theta)``
(``c = 1`` for ``scale="sum"``, ``1 / n`` for ``scale="mean"``; ``Omega`` the l1 and l2 terms).

- **E-step** at ``theta_k``: :func:`chirl.infer_contexts` with the soft policies of the current
  leaf rewards, whose expected decision counts are weighted demonstrations
  (:meth:`chirl.ContextPosterior.demonstrations`); ``l(theta_k)`` comes with it.
- **M-step**: ``epochs`` CHIRL epochs on those weighted demonstrations, i.e. gradient steps on
  ``c Q(theta | theta_k) - Omega(theta)`` with ``Q`` the expected complete-data log-likelihood
  (the weighted NLL, exact gradient :mod:`chirl._maxent`). A finite number of Adam steps need
  not improve it, so the M-step keeps the best iterate it visited, ``theta_k`` itself included
  (every epoch's loss is measured at its starting rewards, and the final rewards are measured
  once more). That makes it a generalised EM step: ``Q`` does not decrease, and so neither does
  ``J`` (Dempster, Laird and Rubin 1977; Neal and Hinton 1998), up to the soft value iteration's
  tolerance and the pair weights dropped below ``min_weight``. With ``l1 = l2 = 0`` the marginal
  log-likelihood itself does not decrease.

Initialisation: ``init="uniform"``, the first E-step with a zero reward on every leaf (so the
trace starts at a point that is no ``theta``; ``J`` is recorded from the first learned rewards
on, and the guarantee holds from there), or ``init="current"``, the learner's current rewards;
``labelled=K`` first trains the M-step on the first ``K`` trajectories with their labels (the
E-step clamped to them) and keeps them clamped through EM (semi-supervised EM). Contexts that
share one model (GoalNav, JctNav) are exchangeable without labels: EM can only find them up to a
renaming, and from a uniform start every context sees the same weights; ``labelled=K`` names them
(docs/unlabelled.md).

Cost of one EM iteration: one E-step (a soft value iteration per context, as one epoch's solves,
and the forward-backward pass of :mod:`chirl._infer`) plus ``epochs`` CHIRL epochs and one
evaluation of the loss.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import torch

from chirl._demos import Demonstrations
from chirl._errors import ConfigError
from chirl._infer import ContextPosterior, infer_contexts, uniform_log_policies

__all__ = ["EMRecord", "EMResult", "fit_unlabelled", "split_epochs"]


@dataclass(frozen=True)
class EMRecord:
    """One E-step (and the M-step after it)."""

    iteration: int  # 0-based: the E-step at the rewards after `iteration` M-steps
    log_likelihood: float  # l: sum_i log p(a_i | s_i) at the E-step's rewards
    penalty: float  # Omega at those rewards (NaN for the uniform start)
    objective: float  # J = c l - Omega, what EM does not decrease (NaN for the uniform start)
    label_accuracy: float  # fraction of steps whose most probable label is the true one (NaN: unknown)
    m_epochs: int  # CHIRL epochs of the M-step after this E-step (0 after the last)
    m_loss: tuple[float, float]  # M-step loss c(-Q) + Omega at its start and at the iterate kept
    seconds: float  # wall time of the E-step and its M-step
    e_seconds: float = math.nan  # wall time of the E-step alone (policies and forward-backward)


@dataclass(frozen=True, eq=False)
class EMResult:
    """Result of :func:`fit_unlabelled`."""

    history: tuple[EMRecord, ...]  # [iterations + 1] one record per E-step
    posterior: ContextPosterior  # the last E-step's posterior
    demonstrations: Demonstrations  # its weighted demonstrations

    @property
    def log_likelihoods(self) -> np.ndarray:
        """Marginal log-likelihood per E-step, shape (iterations + 1,)."""
        return np.array([r.log_likelihood for r in self.history])

    @property
    def objectives(self) -> np.ndarray:
        """``J = c l - Omega`` per E-step (NaN at a uniform start), shape (iterations + 1,)."""
        return np.array([r.objective for r in self.history])


def _trajectory_labels(trajectories: Any) -> list[Any] | None:
    """Per-step labels carried by the trajectories (ExpertTrajectories.labels or a third item)."""
    labs = getattr(trajectories, "labels", None)
    if labs is not None:
        return list(labs)
    items = list(trajectories)
    if items and all(isinstance(x, (tuple, list)) and len(x) >= 3 for x in items):
        return [list(x[2]) for x in items]
    return None


def set_demonstrations(learner: Any, demonstrations: Demonstrations) -> None:
    """Replace a learner's demonstrations (and their statistics) in place, as its constructor sets them."""
    factor = 1.0 / max(demonstrations.n_trajectories, 1) if learner.config["scale"] == "mean" else 1.0
    stats = {}
    for ctx, prob in learner.problems.items():
        st = demonstrations.statistics(prob)
        stats[ctx] = st.scaled(factor) if factor != 1.0 else st
    learner.demonstrations = demonstrations
    learner.stats = stats
    learner.trained_contexts = tuple(
        c for c in learner.hierarchy.contexts if c in learner.problems and stats[c].n_pairs > 0
    )


def _penalty(learner: Any) -> float:
    with torch.no_grad():
        pen = learner.model.penalty(
            list(learner.trained_contexts), learner.config["l1"], learner.config["l2"]
        )
    return float(pen.detach().cpu())


def _loss(learner: Any) -> float:
    """Return the M-step objective at the current rewards: the (scaled) weighted NLL plus the penalty."""
    return float(sum(learner.nll().values())) + _penalty(learner)


def _m_step(learner: Any, epochs: int) -> tuple[float, float]:
    """Run ``epochs`` epochs and keep the best iterate visited; return (loss at start, loss kept)."""
    best_loss, best_state = math.inf, None
    start = math.nan
    for e in range(epochs):
        before = {k: v.detach().clone() for k, v in learner.model.state_dict().items()}
        rec = learner.step()  # rec.loss is measured at `before`
        if e == 0:
            start = rec.loss
        if rec.loss < best_loss:
            best_loss, best_state = rec.loss, before
    final = _loss(learner)
    if epochs == 0:
        return final, final
    if final <= best_loss or best_state is None:
        return start, final
    learner.model.load_state_dict(best_state)
    learner._warm.clear()  # warm starts of the discarded rewards: harmless, but stale
    return start, best_loss


def _schedule(epochs: Any, steps: int) -> list[int]:
    """Return the epochs of each of ``steps`` M-steps from an int (each) or a sequence (in order)."""
    if isinstance(epochs, (int, np.integer)) and not isinstance(epochs, bool):
        vals = [int(epochs)] * steps
    elif isinstance(epochs, Sequence) and not isinstance(epochs, str):
        vals = list(epochs)
        if len(vals) != steps:
            raise ConfigError(f"epochs: {len(vals)} entries for {steps} M-steps; got {list(epochs)!r}")
    else:
        raise ConfigError(f"epochs must be an int >= 0 or a sequence of them; got {epochs!r}")
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0:
            raise ConfigError(f"epochs must be an int >= 0 or a sequence of them; got {epochs!r}")
    return [int(v) for v in vals]


def split_epochs(total: int, steps: int) -> list[int]:
    """Split ``total`` epochs over ``steps`` M-steps as evenly as possible (the earlier ones get the rest).

    Parameters
    ----------
    total : int
        Epochs in all, >= 0.
    steps : int
        M-steps, >= 1.

    Returns
    -------
    list of int
        ``steps`` entries summing to ``total``.
    """
    if isinstance(steps, bool) or not isinstance(steps, (int, np.integer)) or steps < 1:
        raise ConfigError(f"steps must be an int >= 1; got {steps!r}")
    if isinstance(total, bool) or not isinstance(total, (int, np.integer)) or total < 0:
        raise ConfigError(f"total epochs must be an int >= 0; got {total!r}")
    q, r = divmod(int(total), int(steps))
    return [q + (1 if i < r else 0) for i in range(int(steps))]


def fit_unlabelled(
    learner: Any,
    trajectories: Any,
    *,
    graph: Any = None,
    iterations: int = 10,
    epochs: int | Sequence[int] = 50,
    labelled: int = 0,
    init: str = "uniform",
    true_labels: Sequence[Sequence[str]] | None = None,
    min_weight: float = 1e-12,
    progress: bool = False,
) -> EMResult:
    """EM on unlabelled trajectories (module docstring); the learner ends at the last M-step's rewards.

    Parameters
    ----------
    learner : CHIRL
        Its leaf problems, reward model and settings; its demonstrations are replaced by the
        E-step's weighted ones (``contexts_per_epoch`` must be None: an epoch covers every context).
    trajectories : sequence of (states (T+1,), actions (T,)[, labels (T,)]) or ExpertTrajectories
        Flat states and primitive actions; labels are read only for the first ``labelled``.
    graph : hmdp.taskgraph.TaskGraph, optional
        The task graph whose call stacks are the latent contexts; None: contexts are fixed for an
        episode (the learner's hierarchy).
    iterations : int
        M-steps (there are ``iterations + 1`` E-steps, the last one scoring the final rewards).
    epochs : int or sequence of int
        CHIRL epochs per M-step; a sequence gives each M-step's own, in order: the supervised
        start's first when ``labelled > 0`` (``iterations + 1`` entries then, ``iterations``
        otherwise). :func:`chirl.training.train` splits its total epochs this way.
    labelled : int
        Number of leading trajectories whose labels are used (semi-supervised).
    init : {"uniform", "current"}
        First E-step from zero leaf rewards or from the learner's current rewards (ignored when
        ``labelled > 0``: the first M-step then trains on the labelled trajectories).
    true_labels : sequence of label sequences, optional
        Hidden true labels of every trajectory, for the ``label_accuracy`` of each record.
    min_weight : float
        Pair weights below it are dropped from the weighted demonstrations.
    progress : bool
        Log one line per iteration at INFO level.

    Returns
    -------
    EMResult
    """
    import logging

    log = logging.getLogger(__name__)
    for name, val, lo in (("iterations", iterations, 0), ("labelled", labelled, 0)):
        if isinstance(val, bool) or not isinstance(val, (int, np.integer)) or val < lo:
            raise ConfigError(f"{name} must be an int >= {lo}; got {val!r}")
    schedule = _schedule(epochs, int(iterations) + (1 if labelled else 0))
    if init not in ("uniform", "current"):
        raise ConfigError(f"init must be 'uniform' or 'current'; got {init!r}")
    if learner.config["contexts_per_epoch"] is not None:
        raise ConfigError("fit_unlabelled needs contexts_per_epoch=None (each epoch covers every context)")
    items = (
        list(zip(trajectories.states, trajectories.actions, strict=True))
        if hasattr(trajectories, "states")
        else list(trajectories)
    )
    n = len(items)
    if labelled > n:
        raise ConfigError(f"labelled={labelled} but only {n} trajectories")
    clamp: list[Any] = [None] * n
    if labelled:
        labs = _trajectory_labels(trajectories)
        if labs is None:
            raise ConfigError("labelled > 0 needs trajectories with labels (states, actions, labels)")
        clamp[:labelled] = labs[:labelled]
    first = graph if graph is not None else learner.hierarchy
    scale = 1.0 / max(n, 1) if learner.config["scale"] == "mean" else 1.0

    def e_step(policy: Any, subset: int | None = None) -> ContextPosterior:
        k = n if subset is None else subset
        return infer_contexts(
            first,
            items[:k],
            policy,
            problems=learner.problems,
            labels=clamp[:k],
            **({"hierarchy": learner.hierarchy} if graph is not None else {}),
        )

    policy: Any = learner
    uniform = False
    if labelled:
        sup = e_step(learner, labelled).demonstrations(min_weight=min_weight)
        set_demonstrations(learner, sup)
        _m_step(learner, schedule.pop(0))
    elif init == "uniform":
        policy, uniform = uniform_log_policies(learner.problems), True
    history: list[EMRecord] = []
    post = None
    demos = None
    for it in range(iterations + 1):
        t0 = time.perf_counter()
        post = e_step(policy)
        t_e = time.perf_counter() - t0
        ll = post.total_log_likelihood
        pen = math.nan if uniform else _penalty(learner)
        acc = post.accuracy(true_labels) if true_labels is not None else math.nan
        demos = post.demonstrations(min_weight=min_weight)
        m_loss = (math.nan, math.nan)
        m_epochs = 0
        if it < iterations:
            set_demonstrations(learner, demos)
            m_epochs = schedule[it]
            m_loss = _m_step(learner, m_epochs)
        history.append(
            EMRecord(
                iteration=it,
                log_likelihood=ll,
                penalty=pen,
                objective=scale * ll - pen,
                label_accuracy=acc,
                m_epochs=m_epochs,
                m_loss=m_loss,
                seconds=time.perf_counter() - t0,
                e_seconds=t_e,
            )
        )
        if progress:
            log.info("EM %d: log-likelihood %.6g, label accuracy %.4g", it, ll, acc)
        policy, uniform = learner, False
    assert post is not None and demos is not None  # iterations + 1 >= 1 E-steps ran
    return EMResult(history=tuple(history), posterior=post, demonstrations=demos)
