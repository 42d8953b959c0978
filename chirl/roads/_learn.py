r"""Training and scoring the driving reward networks: MaxEnt IRL with the exact gradient, NLL and MHD.

Objective (chirl's convention, :mod:`chirl._learner` and :mod:`chirl.baselines`): the sum over the
training scenes ``i`` of the demonstration's NLL under the soft-optimal policy of the learned
reward map, plus ``sum_kappa l1 |theta_kappa|_1 + l2/2 |theta_kappa|^2`` once for each context
``kappa`` trained, ``theta_kappa`` the parameters that context's reward depends on:

    J(theta) = sum_i nll_i(R_theta(image_i, kappa_i)) + sum_kappa pen_kappa(theta).

Each minibatch step ``b`` (``B`` images) descends the unbiased estimate of ``J / N`` (``N``
training scenes)

    J_b / N = (1/B) sum_{i in b} nll_i + pen(theta) / N,

its data gradient exact: for each image, one soft value iteration and one occupancy pass on the
detached float64 reward map give ``d nll_i / d R_i = D_mu - counts``
(:func:`chirl.roads._softvi.maxent_gradient`), and ``R.backward(gradient=grad / B)`` carries it
into the network. Then an Adam step. An epoch is one pass over the training scenes in a seeded
random order; images are read from the data set's memmap one batch at a time, so memory does
not grow with the number of scenes.

Scores (``evaluate``), per scene of the chosen split, in eval mode (batch norm's running
statistics):

- NLL: ``-sum_t log pi(a_t | s_t)`` of the demonstrated path, exit move included, in nats;
- MHD: the mean over ``samples`` paths sampled from the soft policy from the ego cell of
  :func:`chirl.metrics.mhd` between the demonstration's in-grid cells and the sample's in-grid
  cells, in metres (cells times ``metres_per_cell``). The samples of scene ``i`` are drawn with the
  seed :func:`sample_seed` ``(seed, i)``, so a scene's score does not depend on batching.

``*_full`` average over all scenes of the split, ``*_junction`` over those with ``junction`` true
(manoeuvre TL, TR or ST). The ``constant`` row plans on a zero reward map; the ``random`` row is
the uniform policy over the 8 moves (NLL exactly ``(L - 1) log 8``).
"""

from __future__ import annotations

import ctypes
import functools
import logging
import math
import os
import pickle
import resource
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch

from chirl._checks import check_seed
from chirl._errors import RoadsError
from chirl._hierarchy import ContextHierarchy
from chirl.metrics import mhd
from chirl.roads._nets import DEFAULT_WIDTHS, METHODS, RoadsReward, build_reward

__all__ = [
    "NULL_METHODS",
    "TRAIN_METHODS",
    "Fit",
    "RoadsResult",
    "SceneScores",
    "evaluate",
    "fit",
    "load_kernels",
    "load_model",
    "peak_rss_mb",
    "sample_seed",
    "save_model",
    "score_scenes",
    "train",
]

logger = logging.getLogger(__name__)

#: the rows that train nothing: a zero reward map, and the uniform policy
NULL_METHODS: tuple[str, ...] = ("constant", "random")

#: every method :func:`train` accepts
TRAIN_METHODS: tuple[str, ...] = (*METHODS, "random")

Random = Literal["random"]

_MODEL_FORMAT = "chirl-roads-model"


def peak_rss_mb() -> float:
    """Peak resident set size of this process so far, in MiB (``getrusage``'s high-water mark)."""
    kb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return float(kb) / (1024.0 * 1024.0) if sys.platform == "darwin" else float(kb) / 1024.0


def sample_seed(seed: int, scene: int) -> int:
    """Seed of the policy samples of one scene: a function of ``(seed, scene)`` only."""
    return int(np.random.SeedSequence([int(seed), int(scene)]).generate_state(1)[0])


_KERNELS_LOADED = False


def load_kernels() -> None:
    """Load the soft-VI kernels and start numba's threading layer once per process.

    Keeps the kernels' loading (or first compile) out of the first epoch's time, and caps
    malloc's arenas before the first parallel launch. The launch keeps torch's OpenMP thread
    count (the soft VI starts numba's layer through hmdp's ``start_numba_threads``: without it,
    ``torch.set_num_threads(1)`` was lost and a training run went on with two threads, ten
    times slower on a loaded two-core machine, and rewards 2e-7 apart from a one-thread run).
    """
    global _KERNELS_LOADED
    if _KERNELS_LOADED:
        return
    _limit_arenas()
    from chirl.roads._softvi import maxent_gradient

    maxent_gradient(np.zeros((1, 4, 4)), [np.array([[1, 1], [0, 1], [-1, 1]], dtype=np.int64)])
    _KERNELS_LOADED = True


#: glibc's ``mallopt`` parameter for the number of malloc arenas
_M_ARENA_MAX = -8


def _limit_arenas(n: int = 2) -> None:
    """Cap glibc's malloc arenas at ``n`` (``mallopt(M_ARENA_MAX)``, as ``MALLOC_ARENA_MAX=n``).

    Each thread that allocates (torch's intra-op pool, numba's workers) otherwise gets an arena of
    its own, which ``malloc_trim`` does not shrink as well as the main one: with two threads a CHIRL
    run's peak resident memory grew with the number of training scenes (1.03 GB at 256, 1.64 GB at
    800; measured), and with the cap it stays flat (0.95 and 1.07 GB, the difference the image
    memmap's pages). Set before the first parallel launch. No-op where the C library is not glibc.
    """
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL("libc.so.6").mallopt(_M_ARENA_MAX, int(n))
    except (OSError, AttributeError):  # not glibc (musl): nothing to set
        return


@functools.lru_cache(maxsize=1)
def _malloc_trim() -> Callable[[int], int] | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        return ctypes.CDLL("libc.so.6").malloc_trim  # type: ignore[no-any-return]  # a C function
    except (OSError, AttributeError):  # not glibc (musl): nothing to trim this way
        return None


def _trim_heap() -> None:
    """Hand the C heap's free pages back to the system after a step (glibc ``malloc_trim``).

    glibc raises its mmap threshold after the first large buffer is freed, so the activation
    buffers of later steps come from the heap and stay there when freed: the resident memory of
    a 300-scene run grew from 907 MB to 1,464 MB over 60 batches of 16 and kept growing (measured,
    RssAnon), with no object alive. Trimming after each step keeps it at 513 MB; a call takes
    microseconds. No-op where the C library is not glibc.
    """
    trim = _malloc_trim()
    if trim is not None:
        trim(0)


def _images_tensor(images: np.ndarray, device: torch.device) -> torch.Tensor:
    """``(B, S, S, 3)`` uint8 -> ``(B, 3, S, S)`` float32 in [0, 1]."""
    x = torch.from_numpy(np.ascontiguousarray(images)).to(device)
    return x.permute(0, 3, 1, 2).to(torch.float32).div_(255.0)


def _check_settings(
    method: str, epochs: int, lr: float, l1: float, l2: float, gamma: float, batch: int, seed: Any
) -> None:
    """Refuse bad settings before anything runs (the seed: :func:`chirl._checks.check_seed`)."""
    check_seed(seed)  # before training: scoring's SeedSequence refuses what torch.manual_seed took
    if method not in TRAIN_METHODS:
        raise RoadsError(f"unknown method {method!r}; methods: {', '.join(TRAIN_METHODS)}")
    if int(epochs) < 0:
        raise RoadsError(f"epochs must be >= 0; got {epochs!r}")
    if not (float(lr) > 0 and math.isfinite(lr)):
        raise RoadsError(f"lr must be a positive number; got {lr!r}")
    for name, v in (("l1", l1), ("l2", l2)):
        if not (float(v) >= 0 and math.isfinite(v)):
            raise RoadsError(f"{name} must be a non-negative number; got {v!r}")
    if not 0.0 < float(gamma) < 1.0:
        raise RoadsError(f"gamma must lie in (0, 1); got {gamma!r}")
    if int(batch) < 1:
        raise RoadsError(f"batch_size must be >= 1; got {batch!r}")


def _scene_subset(indices: np.ndarray, scenes: int | None) -> np.ndarray:
    if scenes is None:
        return np.asarray(indices, dtype=np.int64)
    if int(scenes) < 1:
        raise RoadsError(f"scenes must be >= 1; got {scenes!r}")
    return np.asarray(indices, dtype=np.int64)[np.asarray(indices) < int(scenes)]


def _load(dataset: Any) -> Any:
    if isinstance(dataset, (str, os.PathLike)):
        from chirl.roads._dataset import RoadsDataset

        return RoadsDataset.load(dataset)
    return dataset


# ---- training --------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class Fit:
    """A trained model and its training record (what :func:`fit` returns)."""

    model: RoadsReward  # the trained network, in eval mode
    train_nll: tuple[float, ...]  # [epochs] mean training NLL per scene in each epoch (nats; train mode)
    epoch_seconds: tuple[float, ...]  # [epochs] wall time of each epoch
    n_train: int  # training scenes


def fit(
    dataset: Any,
    method: str,
    *,
    epochs: int,
    seed: int,
    lr: float = 1e-3,
    l1: float = 1e-3,
    l2: float = 0.8,
    gamma: float = 0.95,
    batch_size: int = 16,
    indices: Sequence[int] | np.ndarray | None = None,
    widths: Sequence[int] = DEFAULT_WIDTHS,
    device: str | torch.device | None = None,
    precise_bn: bool = True,
    progress: bool = True,
) -> Fit:
    """Train the reward network of ``method`` on the training scenes (module docstring).

    Parameters
    ----------
    dataset : RoadsDataset or path
        The data (:class:`chirl.roads._dataset.RoadsDataset`, or its directory).
    method : str
        ``chirl``, ``hirl``, ``deepirl`` or ``constant`` (nothing to train: 0 epochs).
    epochs : int
        Passes over the training scenes.
    seed : int
        Seeds the initialisation and the order of the scenes in each epoch: an int in
        ``[0, 2**64 - 1]`` (:func:`chirl._checks.check_seed`), checked before anything runs.
    lr, l1, l2 : float
        Adam's step size; the regularisation weights (the paper's CARLA values by default).
    gamma : float
        Discount of the grid MDP.
    batch_size : int
        Images per step.
    indices : int array, optional
        The training scenes; default ``dataset.indices("train")``.
    widths : tuple of int
        Channel widths of the blocks.
    device : str or torch.device, optional
        Torch device of the network (default CPU).
    precise_bn : bool
        After the last epoch, set the batch norms' running statistics to their average over the
        training scenes (one forward pass; see ``_recalibrate_batch_norm``), which eval mode uses.
    progress : bool
        tqdm bars over epochs and batches (stderr).

    Returns
    -------
    Fit
    """
    if method == "random":
        raise RoadsError('the random row is a policy, not a reward network: evaluate("random", ...)')
    _check_settings(method, epochs, lr, l1, l2, gamma, batch_size, seed)
    from chirl.roads._softvi import maxent_gradient

    load_kernels()
    ds = _load(dataset)
    train_idx = np.asarray(ds.indices("train") if indices is None else indices, dtype=np.int64)
    if train_idx.size == 0:
        raise RoadsError(f"{ds.directory}: no training scenes")
    hierarchy: ContextHierarchy = ds.hierarchy
    dev = torch.device(device) if device is not None else torch.device("cpu")
    model = build_reward(method, hierarchy, image_size=int(ds.image_size), widths=widths, seed=int(seed))
    model.to(dev)
    if method in NULL_METHODS:
        return Fit(model=model.eval(), train_nll=(), epoch_seconds=(), n_train=int(train_idx.size))
    contexts = [hierarchy.context(ds.context(int(i))) for i in train_idx]
    trained = sorted(set(contexts), key=hierarchy.index)  # each context's penalty counts once
    n = int(train_idx.size)
    opt = torch.optim.Adam(model.parameters(), lr=float(lr))
    gen = torch.Generator().manual_seed(int(seed))
    history: list[float] = []
    seconds: list[float] = []
    from tqdm.auto import tqdm

    bar = tqdm(
        range(int(epochs)), desc=f"roads {method}", unit="epoch", disable=not progress, file=sys.stderr
    )
    for epoch in bar:
        t0 = time.perf_counter()
        model.train()
        order = train_idx[torch.randperm(n, generator=gen).numpy()]
        total = 0.0
        batches = range(0, n, int(batch_size))
        for start in tqdm(batches, desc="batches", leave=False, disable=not progress, file=sys.stderr):
            idx = order[start : start + int(batch_size)]
            x = _images_tensor(ds.images(idx), dev)
            rewards = model(x, _contexts(hierarchy, ds, idx))
            r64 = rewards.detach().to(torch.float64)
            nll, grad = maxent_gradient(r64 if r64.is_cuda else r64.numpy(), ds.paths(idx), gamma)
            g = torch.as_tensor(grad, dtype=rewards.dtype, device=rewards.device) / len(idx)
            opt.zero_grad(set_to_none=True)
            loss = (rewards * g).sum() + model.penalty(trained, float(l1), float(l2)) / n
            loss.backward()
            opt.step()
            total += float(torch.as_tensor(nll).sum())
            del x, rewards, r64, g, loss
            _trim_heap()
        history.append(total / n)
        seconds.append(time.perf_counter() - t0)
        bar.set_postfix(nll=f"{history[-1]:.2f}", refresh=False)
        logger.info("roads %s epoch %d: train NLL %.4f, %.2f s", method, epoch + 1, history[-1], seconds[-1])
    if epochs and precise_bn:
        _recalibrate_batch_norm(model, ds, train_idx, int(batch_size), dev)
    return Fit(model=model.eval(), train_nll=tuple(history), epoch_seconds=tuple(seconds), n_train=n)


def _recalibrate_batch_norm(
    model: RoadsReward, ds: Any, indices: np.ndarray, batch_size: int, device: torch.device
) -> None:
    """Set every batch norm's running statistics to their average over the training scenes.

    Running averages (momentum 0.1) of a few epochs still remember the first steps' weights, and
    a per-value module of a rare value updates them on few batches; eval mode would then
    normalise with statistics of other weights. One forward pass without gradients over the
    training scenes in the final weights, with a cumulative average (``momentum=None``), replaces
    them (the "precise BN" of Wu & Johnson 2021). The weights are unchanged.
    """
    norms = [m for m in model.modules() if isinstance(m, torch.nn.modules.batchnorm._BatchNorm)]
    if not norms:
        return
    saved = [m.momentum for m in norms]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None
    model.train()
    with torch.no_grad():
        for start in range(0, indices.size, batch_size):
            idx = indices[start : start + batch_size]
            model(_images_tensor(ds.images(idx), device), _contexts(ds.hierarchy, ds, idx))
            _trim_heap()  # as after a training step: else the freed activations pile up in the heap
    for m, mom in zip(norms, saved, strict=True):
        m.momentum = mom
    model.eval()


def _contexts(hierarchy: ContextHierarchy, ds: Any, idx: np.ndarray) -> list[Any]:
    return [hierarchy.context(ds.context(int(i))) for i in idx]


# ---- scoring ---------------------------------------------------------------------------------------
@dataclass(frozen=True)
class SceneScores:
    """Per-scene scores of one model on a set of scenes (what :func:`score_scenes` returns)."""

    scenes: np.ndarray  # [n] int64 scene indices
    nll: np.ndarray  # [n] float64 demonstration NLL (nats)
    mhd: np.ndarray  # [n] float64 MHD (metres), mean over the samples
    junction: np.ndarray  # [n] bool: the scene's manoeuvre is TL, TR or ST


def _in_grid(path: np.ndarray, grid: int) -> np.ndarray:
    p = np.asarray(path)
    keep = (p[:, 0] >= 0) & (p[:, 0] < grid) & (p[:, 1] >= 0) & (p[:, 1] < grid)
    return p[keep]


def _uniform_log_policy(b: int, grid: int) -> np.ndarray:
    return np.full((b, 8, grid, grid), -math.log(8.0))


def score_scenes(
    model: RoadsReward | Random,
    dataset: Any,
    indices: Sequence[int] | np.ndarray,
    *,
    gamma: float = 0.95,
    samples: int = 8,
    seed: int = 0,
    batch_size: int = 16,
    max_steps: int = 256,
) -> SceneScores:
    """NLL and MHD of each scene (module docstring).

    Parameters
    ----------
    model : RoadsReward or "random"
        The reward network (run in eval mode, without gradients), or the uniform policy.
    dataset : RoadsDataset or path
    indices : int array (n,)
        The scenes scored.
    gamma : float
        Discount of the grid MDP.
    samples : int
        Policy paths per scene for the MHD.
    seed : int
        Seeds the samples (scene ``i``: :func:`sample_seed` ``(seed, i)``); an int in ``[0, 2**64 - 1]``.
    batch_size : int
        Images per forward pass.
    max_steps : int
        Moves per sampled path at most.

    Returns
    -------
    SceneScores
    """
    from chirl.roads._softvi import path_nll, sample_paths, soft_value_iteration

    seed = check_seed(seed)
    load_kernels()
    ds = _load(dataset)
    if int(samples) < 1:
        raise RoadsError(f"samples must be >= 1; got {samples!r}")
    idx_all = np.asarray(indices, dtype=np.int64)
    grid = int(ds.grid)
    mpc = float(ds.metres_per_cell)
    nlls = np.empty(idx_all.size)
    mhds = np.empty(idx_all.size)
    if isinstance(model, RoadsReward):
        model.eval()
    for start in range(0, idx_all.size, int(batch_size)):
        idx = idx_all[start : start + int(batch_size)]
        paths = ds.paths(idx)
        if isinstance(model, RoadsReward):
            dev = next((p.device for p in model.parameters()), torch.device("cpu"))
            with torch.no_grad():
                r = model(_images_tensor(ds.images(idx), dev), _contexts(ds.hierarchy, ds, idx))
            log_policy = soft_value_iteration(r.to(torch.float64).cpu().numpy(), gamma).log_policy
        elif model == "random":
            log_policy = _uniform_log_policy(idx.size, grid)
        else:
            raise RoadsError(f"model must be a RoadsReward or 'random'; got {model!r}")
        lp = np.asarray(log_policy)
        nlls[start : start + idx.size] = np.asarray(path_nll(lp, paths))
        for k, (scene, demo) in enumerate(zip(idx, paths, strict=True)):
            drawn = sample_paths(
                lp[k : k + 1],
                np.asarray(demo[:1], dtype=np.int64),
                int(samples),
                seed=sample_seed(seed, int(scene)),
                max_steps=int(max_steps),
            )[0]
            d = _in_grid(demo, grid)
            mhds[start + k] = mpc * float(np.mean([mhd(d, _in_grid(s, grid)) for s in drawn]))
        _trim_heap()
    junction = np.array([bool(ds.scenes[int(i)].junction) for i in idx_all], dtype=bool)
    return SceneScores(scenes=idx_all, nll=nlls, mhd=mhds, junction=junction)


def _mean(x: np.ndarray) -> float:
    return float(np.mean(x)) if x.size else math.nan


def evaluate(
    model: RoadsReward | Random,
    dataset: Any,
    split: str | None = "test",
    *,
    indices: Sequence[int] | np.ndarray | None = None,
    gamma: float = 0.95,
    samples: int = 8,
    seed: int = 0,
    batch_size: int = 16,
) -> dict[str, float]:
    """Table 1's scores of a model on one split.

    Parameters
    ----------
    model : RoadsReward or "random"
    dataset : RoadsDataset or path
    split : {"test", "train", None}
        The scenes scored (None: all); ignored when ``indices`` is given.
    indices : int array, optional
        The scenes scored.
    gamma, samples, seed, batch_size
        As in :func:`score_scenes`.

    Returns
    -------
    dict
        ``nll_full``, ``mhd_full`` (all scenes), ``nll_junction``, ``mhd_junction`` (junction scenes;
        NaN when there are none), ``n_full``, ``n_junction``.
    """
    ds = _load(dataset)
    idx = np.asarray(ds.indices(split) if indices is None else indices, dtype=np.int64)
    if idx.size == 0:
        raise RoadsError(f"{ds.directory}: no scenes to score (split {split!r})")
    s = score_scenes(model, ds, idx, gamma=gamma, samples=samples, seed=seed, batch_size=batch_size)
    j = s.junction
    return {
        "nll_full": _mean(s.nll),
        "mhd_full": _mean(s.mhd),
        "nll_junction": _mean(s.nll[j]),
        "mhd_junction": _mean(s.mhd[j]),
        "n_full": float(idx.size),
        "n_junction": float(j.sum()),
    }


# ---- the whole run ---------------------------------------------------------------------------------
@dataclass(frozen=True)
class RoadsResult:
    """One training run and its test scores (what :func:`train` returns; ``chirl roads train --json``)."""

    method: str  # chirl, hirl, deepirl, constant or random
    metrics: dict[str, float]  # evaluate()'s scores on the test split
    seconds_per_epoch: float  # mean wall time of an epoch's steps (NaN for null rows; no BN pass, no scoring)
    epochs: int  # epochs trained (0 for the null rows)
    peak_rss_mb: float  # peak resident memory of the process at the end of the run (MiB)
    seed: int  # the run's seed
    n_train: int  # training scenes
    n_test: int  # scored scenes
    train_nll: tuple[float, ...] = ()  # [epochs] mean training NLL per scene in each epoch
    model_path: str | None = None  # the saved model (save_model), when an out directory was given
    settings: dict[str, Any] = field(default_factory=dict)  # lr, l1, l2, gamma, batch_size, widths, ...

    def to_dict(self) -> dict[str, Any]:
        """Return a flat JSON-ready mapping: the metrics at the top level beside the run's numbers."""
        out = asdict(self)
        metrics = out.pop("metrics")
        out["train_nll"] = list(self.train_nll)
        return {**metrics, **out}


def train(
    dataset: Any,
    method: str,
    *,
    epochs: int,
    seed: int,
    lr: float = 1e-3,
    l1: float = 1e-3,
    l2: float = 0.8,
    gamma: float = 0.95,
    batch_size: int = 16,
    scenes: int | None = None,
    widths: Sequence[int] = DEFAULT_WIDTHS,
    samples: int = 8,
    out: str | os.PathLike[str] | None = None,
    device: str | torch.device | None = None,
    progress: bool = True,
) -> RoadsResult:
    """Train ``method`` on the training split and score it on the test split.

    Parameters
    ----------
    dataset : RoadsDataset or path
    method : str
        ``chirl``, ``hirl``, ``deepirl``, or a null row (``constant``, ``random``: 0 epochs).
    epochs, seed, lr, l1, l2, gamma, batch_size, widths, device, progress
        As in :func:`fit`.
    scenes : int, optional
        Use only the scenes with index below this (both splits).
    samples : int
        Policy samples per test scene for the MHD (seeded by ``seed``).
    out : path, optional
        Directory to save the model to (``MODEL.pt``, :func:`save_model`) for learners.

    Returns
    -------
    RoadsResult
    """
    _check_settings(method, epochs, lr, l1, l2, gamma, batch_size, seed)
    ds = _load(dataset)
    train_idx = _scene_subset(ds.indices("train"), scenes)
    test_idx = _scene_subset(ds.indices("test"), scenes)
    if test_idx.size == 0:
        raise RoadsError(f"{ds.directory}: no test scenes" + (f" among the first {scenes}" if scenes else ""))
    settings = {
        "lr": float(lr),
        "l1": float(l1),
        "l2": float(l2),
        "gamma": float(gamma),
        "batch_size": int(batch_size),
        "widths": [int(w) for w in widths],
        "samples": int(samples),
        "scenes": None if scenes is None else int(scenes),
        "torch_threads": torch.get_num_threads(),
    }
    model_path: str | None = None
    if method == "random":
        scored: RoadsReward | Random = "random"
        f = Fit(
            model=build_reward("constant", ds.hierarchy, image_size=int(ds.image_size)),
            train_nll=(),
            epoch_seconds=(),
            n_train=int(train_idx.size),
        )
    else:
        f = fit(
            ds,
            method,
            epochs=epochs,
            seed=seed,
            lr=lr,
            l1=l1,
            l2=l2,
            gamma=gamma,
            batch_size=batch_size,
            indices=train_idx,
            widths=widths,
            device=device,
            progress=progress,
        )
        scored = f.model
        if out is not None and method not in NULL_METHODS:
            model_path = os.fspath(Path(out) / f"{method}-seed{int(seed)}.pt")
            save_model(f.model, model_path)
    metrics = evaluate(
        scored, ds, indices=test_idx, gamma=gamma, samples=samples, seed=seed, batch_size=batch_size
    )
    trained = len(f.epoch_seconds)
    return RoadsResult(
        method=method,
        metrics=metrics,
        seconds_per_epoch=float(np.mean(f.epoch_seconds)) if trained else math.nan,
        epochs=trained,
        peak_rss_mb=peak_rss_mb(),
        seed=int(seed),
        n_train=int(train_idx.size),
        n_test=int(test_idx.size),
        train_nll=f.train_nll,
        model_path=model_path,
        settings=settings,
    )


# ---- saving ----------------------------------------------------------------------------------------
def save_model(model: RoadsReward, path: str | os.PathLike[str]) -> Path:
    """Write the model's ``state_dict`` with its configuration and hierarchy (loadable with weights_only).

    Parameters
    ----------
    model : RoadsReward
    path : path
        The file written (parent directories created).

    Returns
    -------
    Path
    """
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    payload = {
        "format": _MODEL_FORMAT,
        "version": 1,
        "config": model.config(),
        "hierarchy": model.hierarchy.to_json(),
        "state_dict": model.state_dict(),
    }
    tmp = p.with_name(p.name + ".tmp")
    torch.save(payload, tmp)
    os.replace(tmp, p)  # a reader never sees half a file
    return p


def load_model(path: str | os.PathLike[str], *, device: str | torch.device | None = None) -> RoadsReward:
    """Read a model written by :func:`save_model` (``torch.load(weights_only=True)``), in eval mode.

    Parameters
    ----------
    path : path
    device : str or torch.device, optional
        Where to put it (default CPU).

    Returns
    -------
    RoadsReward
    """
    p = Path(path)
    try:
        payload = torch.load(p, map_location=device or "cpu", weights_only=True)
    except (OSError, RuntimeError, EOFError, ValueError, pickle.UnpicklingError) as exc:
        raise RoadsError(f"{p}: cannot read a roads model: {exc}") from None
    if not isinstance(payload, dict) or payload.get("format") != _MODEL_FORMAT:
        raise RoadsError(f"{p}: not a chirl roads model (format {_MODEL_FORMAT!r} expected)")
    try:
        import json

        cfg = dict(payload["config"])
        hierarchy = ContextHierarchy.from_dict(json.loads(payload["hierarchy"]))
        model = build_reward(
            str(cfg["method"]), hierarchy, image_size=int(cfg["image_size"]), widths=tuple(cfg["widths"])
        )
        model.load_state_dict(payload["state_dict"], strict=True)
    except (KeyError, TypeError, RuntimeError) as exc:
        raise RoadsError(f"{p}: inconsistent roads model: {exc}") from None
    return model.to(device or "cpu").eval()
