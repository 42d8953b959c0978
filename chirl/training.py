"""One training run: build the task, draw the demonstrations, learn, plan, score (``chirl train``).

:func:`train` is what ``chirl train`` runs and what every ``chirl bench`` / ``chirl tune`` cell
calls. :data:`METHODS` lists the methods: the learners of :data:`chirl.baselines.METHODS` and
the null rows, methods that learn nothing and are scored through exactly the same pipeline:

``random``
    the uniform policy over primitive actions on the flat task;
``constant-flat``
    a constant reward planned the flat learners' way (the ``flat`` leaf problems);
``constant-hierarchical``
    constant leaf rewards planned through the task graph, CHIRL's way (the ``abstract`` leaves).

A ``constant-*`` row tries each of :data:`chirl.tasks.CONSTANTS` (-1, 0, +1) and reports the one
with the lowest EVD (the most the task alone can give it), with its value under ``constant``.

:data:`EM_METHODS` are CHIRL learned from the same trajectories *without their context labels*
(:meth:`chirl.CHIRL.fit_unlabelled`, docs/unlabelled.md); the hidden labels only score the
inferred ones (``label_accuracy``):

``chirl-em``
    EM from uniform leaf rewards, no label used (``train(unlabelled=True)``);
``chirl-em-semi``
    semi-supervised EM: the labels of the first ``labelled`` trajectories are used (default: as
    many as the task has contexts; GoalNav and JctNav draw the contexts in turn, so one each).

Their ``epochs`` are the M-steps' CHIRL epochs in all, split as evenly as possible over the
``em_iterations`` M-steps (and the supervised start's M-step for ``chirl-em-semi``); the E-steps
are not epochs. So ``epochs`` means the same number of gradient steps for every learner.
"""

from __future__ import annotations

import csv
import json
import logging
import math
import os
import time
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from chirl._checks import check_seed
from chirl._errors import CHIRLTypeError, ConfigError
from chirl.baselines import METHODS as LEARNERS
from chirl.baselines import make_learner
from chirl.tasks import CONSTANTS, OPTIONS, TaskCache

__all__ = [
    "DEFAULT_EM_ITERATIONS",
    "DOMAIN_OPTIONS",
    "EM_METHODS",
    "KINDS",
    "METHODS",
    "NULL_METHODS",
    "train",
]

logger = logging.getLogger(__name__)

#: options each domain's task accepts (the rest are refused with a clear message)
DOMAIN_OPTIONS: dict[str, tuple[str, ...]] = OPTIONS

#: the null rows and the leaf-problem kind each is planned on (None: no planning)
NULL_METHODS: dict[str, str | None] = {
    "random": None,
    "constant-flat": "flat",
    "constant-hierarchical": "abstract",
}


#: CHIRL by EM on trajectories without labels (module docstring) and its leaf-problem kind
EM_METHODS: dict[str, str] = {"chirl-em": "abstract", "chirl-em-semi": "abstract"}

#: EM iterations (M-steps) of an EM method when ``em_iterations`` is not given
DEFAULT_EM_ITERATIONS = 10

#: the leaf-problem kind of every method (None: the random policy, planned on nothing)
KINDS: dict[str, str | None] = {
    **{m: kind for m, (_, kind) in LEARNERS.items()},
    **EM_METHODS,
    **NULL_METHODS,
}

METHODS: tuple[str, ...] = tuple(KINDS)
"""Every method of ``chirl train`` / ``chirl bench``: the learners, the EM methods, then the null rows."""

_DEFAULT_TASKS = TaskCache()  # the command line's own: one process, one run


def _clean(x: Any) -> Any:
    """JSON-safe: NaN and infinities become None."""
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    return x


def train(
    domain: str,
    *,
    method: str = "chirl",
    trajectories: int = 64,
    epochs: int = 500,
    seed: int = 0,
    lr: float | None = None,
    l1: float | None = None,
    l2: float | None = None,
    episodes: int = 200,
    heldout: int = 0,
    eval_every: int = 0,
    out: str | os.PathLike[str] | None = None,
    progress: bool = False,
    device: str | None = None,
    domain_options: Mapping[str, Any] | None = None,
    learner_options: Mapping[str, Any] | None = None,
    tasks: TaskCache | None = None,
    unlabelled: bool = False,
    labelled: int | None = None,
    em_iterations: int | None = None,
) -> dict[str, Any]:
    """One ``chirl train`` run; returns the JSON object the command prints.

    Parameters
    ----------
    domain : {"taxi", "goalnav", "jctnav"}
    method : str
        One of :data:`METHODS` (a learner or a null row).
    trajectories : int
        Number of expert trajectories (episodes from the task's start distribution).
    epochs : int
        Training epochs.
    seed : int
        Seeds the expert trajectories, the network initialisation and the evaluation episodes; an
        int in ``[0, 2**64 - 1]`` (:func:`chirl._checks.check_seed`).
    lr, l1, l2 : float, optional
        Default: the paper's values for the domain (appendix table). ``lr`` must be > 0, ``l1`` and
        ``l2`` >= 0, for every method (a null row, which trains nothing, checks them too).
    episodes : int
        Episodes executed for the success rate.
    heldout : int
        Held-out expert trajectories (drawn from a seed stream of their own, so the training
        trajectories do not change) whose NLL under the learned reward is reported as
        ``heldout_nll``, per demonstrated pair; 0: none. ``chirl tune`` selects on it.
    eval_every : int
        Record the flat-task EVD in the history every ``eval_every`` epochs (0: only at the end).
    out : path, optional
        Directory for history, result, demonstrations and checkpoint.
    progress : bool
        tqdm progress bar on stderr.
    device : str, optional
        Torch device of the reward network (default CUDA when available).
    domain_options : mapping, optional
        Task options (:data:`DOMAIN_OPTIONS`).
    learner_options : mapping, optional
        Further keyword arguments of the learner (``model_options``, ``contexts_per_epoch``, ...).
    tasks : TaskCache, optional
        Where built tasks are kept between calls (default: one cache for the process).
    unlabelled : bool
        Learn without the context labels, by EM (CHIRL only: ``method`` ``"chirl"`` becomes
        ``"chirl-em"``, or ``"chirl-em-semi"`` with ``labelled``); the ``chirl-em*`` methods imply it.
    labelled : int, optional
        EM only: leading trajectories whose labels are used (``chirl-em-semi``; default: the
        task's number of contexts, at most ``trajectories``).
    em_iterations : int, optional
        EM only: M-steps (default :data:`DEFAULT_EM_ITERATIONS`, at most ``epochs``); ``epochs``
        is split over them (module docstring).

    Returns
    -------
    dict
        ``evd``, ``evd_random``, ``evd_fraction``, ``evd_normalized``, ``success_rate``,
        ``mean_return``, ``seconds_per_epoch``, ``epochs``, ``final_nll``, ``heldout_nll`` (NaN when
        ``heldout`` is 0 or for a null row), the run's settings and sizes. EM methods add
        ``label_accuracy`` (per step, most probable label against the hidden true one, at the
        final rewards), ``label_accuracy_unlabelled`` (the same over the trajectories whose labels
        were not used), ``label_accuracy_renamed`` (over those, after the best one-to-one renaming),
        per E-step lists ``em_loglik`` (marginal log-likelihood), ``em_objective`` (the penalised
        objective EM does not decrease; None at a uniform start) and ``em_label_accuracy``, and
        ``em_iterations``, ``labelled``, ``e_step_seconds`` (median).
    """
    method, labelled, em_iterations = _em_options(method, unlabelled, labelled, em_iterations)
    kinds = KINDS
    if method not in kinds:
        raise ConfigError(f"unknown method {method!r}; methods: {', '.join(METHODS)}")
    for name, val, lo in (
        ("trajectories", trajectories, 1),
        ("epochs", epochs, 0),
        ("episodes", episodes, 0),
        ("heldout", heldout, 0),
    ):
        if isinstance(val, bool) or not isinstance(val, int) or val < lo:
            raise ConfigError(f"{name} must be an int >= {lo}; got {val!r}")
    seed = check_seed(seed)
    _check_rates(lr, l1, l2)  # whatever the method: a null row refuses what a learner would
    if domain not in DOMAIN_OPTIONS:
        raise ConfigError(f"unknown domain {domain!r}; domains: {', '.join(DOMAIN_OPTIONS)}")
    t_build = time.perf_counter()
    task = (tasks if tasks is not None else _DEFAULT_TASKS).get(domain, **dict(domain_options or {}))
    _check_out(out)
    _check_device(device)
    if method in NULL_METHODS:
        return _null_row(task, domain, method, trajectories, seed, episodes, domain_options, t_build)
    kind = kinds[method]
    assert kind is not None  # every learner has a kind
    hp = dict(task.hyperparameters)
    config = {
        "lr": float(hp["lr"] if lr is None else lr),
        "l1": float(hp["l1"] if l1 is None else l1),
        "l2": float(hp["l2"] if l2 is None else l2),
    }
    trajs = task.expert_trajectories(int(trajectories), int(seed))
    problems = task.problems(kind)
    if method in EM_METHODS:
        demos = _uniform_posterior(task, trajs, kind).demonstrations()  # replaced by every E-step
    else:
        demos = task.demonstrations(trajs, kind)
    build_seconds = time.perf_counter() - t_build

    def history_evd(learner: Any) -> dict[str, float]:
        ev = task.evaluate(learner.rewards(), kind, episodes=0)
        return {"evd": ev.evd, "evd_fraction": ev.evd_fraction}

    learner = make_learner(
        "chirl" if method in EM_METHODS else method,
        problems,
        demos,
        seed=int(seed),
        eval_every=int(eval_every),
        evaluate=history_evd if eval_every else None,
        device=device,
        **config,
        **dict(learner_options or {}),
    )
    ckpt = Path(out) / "checkpoint" if out is not None else None
    t0 = time.perf_counter()
    em_keys: dict[str, Any] = {}
    if method in EM_METHODS:
        assert em_iterations is not None  # set by _em_options (labelled None: the task's default)
        em_keys = _fit_em(task, learner, trajs, kind, int(epochs), labelled, em_iterations, progress)
        demos = learner.demonstrations
        res = learner.result()
    else:
        res = learner.fit(
            int(epochs), progress=progress, checkpoint=ckpt, checkpoint_every=max(int(epochs) // 5, 1)
        )
    train_seconds = time.perf_counter() - t0
    t1 = time.perf_counter()
    ev = task.evaluate(learner.rewards(), kind, episodes=int(episodes), rng=int(seed))
    eval_seconds = time.perf_counter() - t1
    heldout_nll, heldout_pairs = _heldout_nll(task, learner, kind, int(heldout), int(seed))
    result: dict[str, Any] = {
        **_head(domain, method, kind, trajectories, seed, ev, episodes),
        "seconds_per_epoch": float(res.seconds_per_epoch) if res.epochs else float("nan"),
        "epochs": int(res.epochs),
        "final_nll": float(learner.history[-1].nll) if learner.history else float("nan"),
        "first_nll": float(learner.history[0].nll) if learner.history else float("nan"),
        "heldout_nll": heldout_nll,
        "heldout_pairs": heldout_pairs,
        "n_pairs": int(demos.n_pairs()),
        "n_segments": len(demos),
        "expert_success": float(trajs.reached.mean()),
        "contexts": task.hierarchy.n_contexts,
        "leaf_states": {p.context.label: int(p.n_states) for p in problems},
        "parameters": int(sum(p.numel() for p in learner.model.parameters())),
        "build_seconds": build_seconds,
        "train_seconds": train_seconds,
        "eval_seconds": eval_seconds,
        **config,
        "domain_options": dict(domain_options or {}),
        "device": str(learner.model_device),
        **em_keys,
    }
    if out is not None:
        _write_outputs(Path(out), learner, demos, result)
    return _clean(result)


def _check_rates(lr: Any, l1: Any, l2: Any) -> None:
    """Refuse a learning rate that is not a finite number > 0, or regulariser weights not finite and >= 0."""
    for name, val, positive in (("lr", lr, True), ("l1", l1, False), ("l2", l2, False)):
        if val is None:
            continue
        if isinstance(val, bool) or not isinstance(val, (int, float, np.integer, np.floating)):
            raise CHIRLTypeError(f"{name} must be a number; got {val!r} ({type(val).__name__})")
        if not math.isfinite(float(val)) or float(val) < 0 or (positive and float(val) == 0):
            want = "a finite number > 0" if positive else "a finite number >= 0"
            raise ConfigError(f"{name} must be {want}; got {val!r}")


def _em_options(
    method: str, unlabelled: bool, labelled: int | None, em_iterations: int | None
) -> tuple[str, int | None, int | None]:
    """Resolve the EM method and check its options: (method, labelled or None, iterations or None).

    ``labelled`` stays None for ``chirl-em-semi`` without one (the task's default is read later).
    """
    if not isinstance(unlabelled, bool):
        raise ConfigError(f"unlabelled must be True or False; got {unlabelled!r}")
    if unlabelled and method not in EM_METHODS:
        if method != "chirl":
            raise ConfigError(
                f"--unlabelled learns by EM with CHIRL only (method chirl, {', '.join(EM_METHODS)}); "
                f"got method {method!r}"
            )
        method = "chirl-em-semi" if labelled else "chirl-em"
    if method not in EM_METHODS:
        if labelled is not None or em_iterations is not None:
            given = [
                n for n, v in (("labelled", labelled), ("em_iterations", em_iterations)) if v is not None
            ]
            what = "is an option" if len(given) == 1 else "are options"
            raise ConfigError(
                f"{' and '.join(given)} {what} of EM (--unlabelled, methods {', '.join(EM_METHODS)}); "
                f"got method {method!r}"
            )
        return method, None, None
    for name, val, lo in (("labelled", labelled, 0), ("em_iterations", em_iterations, 1)):
        if val is not None and (isinstance(val, bool) or not isinstance(val, int) or val < lo):
            raise ConfigError(f"{name} must be an int >= {lo}; got {val!r}")
    if method == "chirl-em" and labelled:
        raise ConfigError(f"chirl-em uses no labels; got labelled={labelled} (use chirl-em-semi)")
    if method == "chirl-em-semi" and labelled == 0:
        raise ConfigError("chirl-em-semi needs labelled >= 1 (chirl-em uses no labels)")
    iters = DEFAULT_EM_ITERATIONS if em_iterations is None else em_iterations
    return method, (0 if method == "chirl-em" else labelled), iters


def _uniform_posterior(task: Any, trajs: Any, kind: str) -> Any:
    """Return the E-step at a zero leaf reward (the task graph's call stacks where it has one)."""
    from chirl._infer import infer_contexts, uniform_log_policies

    problems = task.problems(kind)
    graph = getattr(task, "graph", None)
    if graph is None:
        return infer_contexts(
            task.hierarchy_of(kind), trajs, uniform_log_policies(problems), problems=problems
        )
    return infer_contexts(
        graph, trajs, uniform_log_policies(problems), problems=problems, hierarchy=task.hierarchy_of(kind)
    )


def _fit_em(
    task: Any,
    learner: Any,
    trajs: Any,
    kind: str,
    epochs: int,
    labelled: int | None,
    em_iterations: int,
    progress: bool,
) -> dict[str, Any]:
    """Run EM (:func:`chirl._em.fit_unlabelled`) with ``epochs`` M-step epochs in all; return its keys."""
    import numpy as np

    from chirl._em import fit_unlabelled, split_epochs

    n = len(trajs)
    if labelled is None:  # chirl-em-semi's default: one labelled trajectory per context
        labelled = min(task.hierarchy_of(kind).n_contexts, n)
    if labelled > n:
        raise ConfigError(f"labelled={labelled} but only {n} trajectories")
    semi = 1 if labelled else 0
    iters = min(em_iterations, max(epochs - semi, 0))  # every M-step trains at least one epoch
    schedule = split_epochs(epochs, iters + semi) if iters + semi else []
    em = fit_unlabelled(
        learner,
        trajs,
        graph=getattr(task, "graph", None),
        iterations=iters,
        epochs=schedule,
        labelled=labelled,
        true_labels=trajs.labels,
        progress=progress,
    )
    post = em.posterior
    rest = list(range(labelled, n))
    _, hits = post.confusion(trajs.labels, rest)  # rows and columns share the label order
    return {
        "label_accuracy": float(post.accuracy(trajs.labels)),
        "label_accuracy_unlabelled": (float(np.trace(hits) / hits.sum()) if hits.sum() else math.nan),
        "label_accuracy_renamed": float(post.renamed_accuracy(trajs.labels, rest)),
        "em_loglik": [float(r.log_likelihood) for r in em.history],
        "em_loglik_first": float(em.history[0].log_likelihood),  # numbers a sweep's table keeps
        "em_loglik_last": float(em.history[-1].log_likelihood),
        "em_objective": [float(r.objective) for r in em.history],
        "em_label_accuracy": [float(r.label_accuracy) for r in em.history],
        "em_iterations": int(iters),
        "em_epochs": [int(e) for e in schedule],
        "labelled": int(labelled),
        "e_step_seconds": float(np.median([r.e_seconds for r in em.history])),
    }


#: mixed into the seed of held-out trajectories so they never repeat the training ones
_HELDOUT_STREAM = 0x48454C44  # "HELD"


def _heldout_nll(task: Any, learner: Any, kind: str, n: int, seed: int) -> tuple[float, int]:
    """Return the NLL per pair of ``n`` fresh expert trajectories under the learned reward, and the pairs."""
    if n == 0:
        return math.nan, 0
    trajs = task.expert_trajectories(n, np.random.default_rng([seed, _HELDOUT_STREAM]))
    demos = task.demonstrations(trajs, kind)
    pairs = int(demos.n_pairs())
    total = float(sum(learner.nll(demos).values()))
    return (total / pairs if pairs else math.nan), pairs


def _head(
    domain: str, method: str, kind: str | None, trajectories: int, seed: int, ev: Any, episodes: int
) -> dict[str, Any]:
    """Return the keys every run's result starts with: the run's identity and its evaluation."""
    return {
        "domain": domain,
        "method": method,
        "kind": kind,
        "trajectories": int(trajectories),
        "seed": int(seed),
        **ev.as_dict(),
        "episodes": int(episodes),
    }


def _check_out(out: str | os.PathLike[str] | None) -> None:
    """Refuse an ``out`` directory that cannot be written, before any work is done."""
    if out is None:
        return
    path = Path(out)
    try:
        path.mkdir(parents=True, exist_ok=True)
        probe = path / ".chirl-write-test"
        probe.write_text("")
        probe.unlink()
    except OSError as exc:
        raise ConfigError(f"--out {str(path)!r} is not a writable directory: {exc.strerror or exc}") from None


def _check_device(device: str | None) -> None:
    """Refuse a torch device that does not parse or is not on this machine."""
    if device is None:
        return
    import torch

    try:
        dev = torch.device(device)
    except (RuntimeError, TypeError, ValueError):
        raise ConfigError(f"--device {device!r} is not a torch device (try 'cpu' or 'cuda')") from None
    if dev.type == "cuda":
        count = torch.cuda.device_count() if torch.cuda.is_available() else 0
        if count == 0:
            raise ConfigError(f"--device {device!r}: CUDA is not available on this machine")
        if dev.index is not None and dev.index >= count:
            raise ConfigError(f"--device {device!r}: this machine has {count} CUDA device(s)")
    elif dev.type != "cpu":
        try:
            torch.empty(0, device=dev)
        except (RuntimeError, AssertionError) as exc:
            raise ConfigError(f"--device {device!r} is not usable here: {exc}") from None


def _null_row(
    task: Any,
    domain: str,
    method: str,
    trajectories: int,
    seed: int,
    episodes: int,
    domain_options: Mapping[str, Any] | None,
    t_build: float,
) -> dict[str, Any]:
    """Score a null row through the learners' pipeline: no demonstrations, no epochs."""
    kind = NULL_METHODS[method]
    build_seconds = time.perf_counter() - t_build
    t1 = time.perf_counter()
    constant: float | None = None
    if kind is None:
        ev = task.evaluate_random(episodes=int(episodes), rng=int(seed))
    else:
        trials = [(task.evaluate(task.constant_rewards(kind, c), kind, episodes=0), c) for c in CONSTANTS]
        constant = min(trials, key=lambda t: t[0].evd)[1]
        ev = task.evaluate(task.constant_rewards(kind, constant), kind, episodes=int(episodes), rng=int(seed))
    result: dict[str, Any] = {
        **_head(domain, method, kind, trajectories, seed, ev, episodes),
        "seconds_per_epoch": 0.0,
        "epochs": 0,
        "final_nll": math.nan,
        "first_nll": math.nan,
        "heldout_nll": math.nan,
        "heldout_pairs": 0,
        "constant": constant,
        "n_pairs": 0,
        "n_segments": 0,
        "expert_success": math.nan,
        "contexts": task.hierarchy_of(kind or "flat").n_contexts,
        "leaf_states": {p.context.label: int(p.n_states) for p in task.problems(kind)} if kind else {},
        "parameters": 0,
        "build_seconds": build_seconds,
        "train_seconds": 0.0,
        "eval_seconds": time.perf_counter() - t1,
        "domain_options": dict(domain_options or {}),
        "device": "none",
    }
    return _clean(result)


def _write_outputs(out: Path, learner: Any, demos: Any, result: Mapping[str, Any]) -> None:
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for r in learner.history:
        row = {
            "epoch": r.epoch,
            "loss": r.loss,
            "nll": r.nll,
            "penalty": r.penalty,
            "seconds": r.seconds,
            "converged": r.converged,
            "evd": "" if r.evd is None else r.evd,
        }
        row.update({k: v for k, v in r.extra.items()})
        rows.append(row)
    fields: list[str] = []
    for row in rows:
        fields.extend(k for k in row if k not in fields)
    with open(out / "history.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=fields or ["epoch"])
        w.writeheader()
        w.writerows(rows)
    (out / "history.json").write_text(json.dumps(_clean(rows), indent=1))
    (out / "result.json").write_text(json.dumps(_clean(dict(result)), indent=1))
    demos.save(out / "demonstrations.npz")
