"""Context-labelled demonstrations, split into single-context segments on leaf models.

The seed paper (section 2.2) labels each element of a trajectory with its context,
``(kappa_t, s_t, a_t)``, and splits trajectories so that each piece has one
context. On a task graph the labels are the executor's call stacks: the frame of a
subtask ``X`` called at step ``t0`` and returning at ``t1`` becomes one segment of the
context of ``X``'s stack path, in ``X``'s leaf model (abstract states). Inside the
frame a primitive step is a pair ``(s_t, a_t)``; a call of a child ``Y`` from ``s_t`` that
returns at ``s_u`` is one macro pair ``(s_t, Y)`` whose next state is ``s_u`` (the paper's
Taxi appendix: "we just record the starting position and termination position").

A :class:`Demonstrations` holds the segments in leaf terms and yields each
context's ``mu_D`` / ``nu_D`` (:meth:`Demonstrations.statistics`).

A segment may carry per-pair *weights* (``Segment.weights``; None: every pair counts 1). The
statistics are then weighted sums, ``counts(s, a) = sum_t w_t 1{s_t = s, a_t = a}``: the expected
counts of demonstrations whose contexts were inferred (:func:`chirl.infer_contexts`, the E-step
of :meth:`chirl.CHIRL.fit_unlabelled`), on which the MaxEnt NLL and its exact gradient are the
weighted ones (:mod:`chirl._maxent`). Weights are saved with the demonstrations; files written
before weights existed load as unweighted.

Stacks cannot tell two consecutive calls of the same child apart: consecutive steps
whose stacks agree down to a frame are taken as one call of that frame.

The ``imitation`` library's trajectories (``imitation.data.types.Trajectory``: ``obs``
(T+1, ...), ``acts`` (T, ...), ``infos`` (T,) dicts or None, ``terminal``) cross in both
directions: :meth:`Demonstrations.to_imitation` writes each segment as one trajectory on
its leaf model with its context in ``infos``, and :meth:`Demonstrations.from_imitation`
reads those back, or reads flat trajectories with a context label per step (as
:meth:`Demonstrations.from_arrays`). ``imitation`` is imported only inside
:meth:`~Demonstrations.to_imitation`, and only when it is installed.
"""

from __future__ import annotations

import hashlib
import json
import os
import pickle
import zipfile
import zlib
from collections.abc import Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from chirl._errors import CHIRLTypeError, ContextError, DemonstrationError
from chirl._hierarchy import Context, ContextHierarchy
from chirl._maxent import DemoStatistics, demo_statistics
from chirl._problems import LeafProblem, problems_by_context

__all__ = ["Demonstrations", "ImitationTrajectory", "Segment"]

_FORMAT = "chirl.Demonstrations/1"

# the arrays of a demonstrations file: name -> (dimensions, dtype kinds numpy may read it as)
_ARRAYS: dict[str, tuple[int, str]] = {
    "format": (0, "U"),
    "hierarchy": (0, "U"),
    "labels": (1, "U"),
    "n_trajectories": (0, "iu"),
    "seg_context": (1, "iu"),
    "seg_trajectory": (1, "iu"),
    "seg_length": (1, "iu"),
    "states": (1, "iu"),
    "steps": (1, "iu"),
    "actions": (1, "iu"),
}
# optional arrays: name -> (dimensions, dtype kinds); a file without them is read as before
_OPTIONAL: dict[str, tuple[int, str]] = {"weights": (1, "f")}

# keys of the per-step info dicts that Demonstrations.to_imitation writes
_INFO_CONTEXT, _INFO_TRAJ, _INFO_STEP, _INFO_NEXT = (
    "context",
    "chirl_trajectory",
    "chirl_step",
    "chirl_next_step",
)


@dataclass(frozen=True, eq=False)
class Segment:
    """One single-context piece of a demonstration, in its leaf model's indices."""

    context: Context  # the context of every pair in the segment
    states: np.ndarray  # [n+1] int64 leaf states; states[-1] is where the segment ended (returned)
    actions: np.ndarray  # [n] int64 leaf actions (primitive or macro)
    trajectory: int  # index of the source trajectory
    steps: np.ndarray  # [n+1] int64 primitive step of the source trajectory at each state
    weights: np.ndarray | None = None  # [n] float64 weight of each pair (None: every pair weighs 1)

    def __len__(self) -> int:
        return int(self.actions.shape[0])

    @property
    def weight(self) -> float:
        """Sum of the pairs' weights (the number of pairs when unweighted)."""
        return float(len(self)) if self.weights is None else float(self.weights.sum())


def _state_index(x: Any) -> int:
    if isinstance(x, (int, np.integer)) and not isinstance(x, bool):
        return int(x)
    idx = getattr(x, "index", None)
    if isinstance(idx, (int, np.integer)):
        return int(idx)
    raise CHIRLTypeError(f"a state must be an int index or an hmdp State; got {x!r}")


@dataclass(frozen=True, eq=False)
class ImitationTrajectory:
    """Stand-in for ``imitation.data.types.Trajectory`` when ``imitation`` is not installed.

    The same fields, in the same order, with the same checks, so code written against imitation's
    trajectories reads it unchanged; :meth:`Demonstrations.to_imitation` returns imitation's own
    class when it can import it.
    """

    obs: np.ndarray  # [T+1] int64 states (leaf state indices for Demonstrations.to_imitation)
    acts: np.ndarray  # [T] int64 actions (leaf action indices)
    infos: np.ndarray | None  # [T] object: one dict per step, or None
    terminal: bool  # the trajectory ends in a terminal state (not cut short)

    def __post_init__(self) -> None:
        if len(self.obs) != len(self.acts) + 1:
            raise DemonstrationError(
                f"expected one more observation than actions; got {len(self.obs)} observations and "
                f"{len(self.acts)} actions"
            )
        if self.infos is not None and len(self.infos) != len(self.acts):
            raise DemonstrationError(
                f"infos, if present, must hold one entry per action; got {len(self.infos)} infos and "
                f"{len(self.acts)} actions"
            )
        if len(self.acts) == 0:
            raise DemonstrationError("a trajectory needs at least one action")

    def __len__(self) -> int:
        return len(self.acts)


class Demonstrations:
    """Context-labelled demonstrations as single-context segments on leaf models.

    Build with :meth:`from_segments` (leaf-level arrays), :meth:`from_arrays` (flat trajectories
    with a context label per step), :meth:`from_stacks` / :meth:`from_episodes` (flat
    trajectories with the executor's call stacks), or :meth:`load`.

    Building with leaf problems checks every step against its leaf model (indices, terminal
    states, available actions, and that the step is possible under the leaf model's dynamics, with
    the exemptions of :meth:`validate`) and, from call stacks, that each call returns to a caller
    that goes on only where its subtask has terminated. :meth:`validate`, which
    :class:`~chirl.CHIRL` runs, repeats these checks on demonstrations built otherwise (directly
    from segments, or loaded).

    Parameters
    ----------
    hierarchy : ContextHierarchy
    segments : sequence of Segment
    n_trajectories : int, optional
        Number of source trajectories (default: one more than the largest index seen).
    """

    def __init__(
        self, hierarchy: ContextHierarchy, segments: Sequence[Segment], *, n_trajectories: int | None = None
    ) -> None:
        self.hierarchy = hierarchy
        self.segments: tuple[Segment, ...] = tuple(segments)
        for seg in self.segments:
            if len(seg) == 0:
                raise DemonstrationError(
                    f"trajectory {seg.trajectory}, step {int(seg.steps[0])}: empty segment of context "
                    f"{seg.context.label!r} (no state-action pair)"
                )
            if seg.weights is not None:
                _check_weights(seg.weights, len(seg), seg.trajectory, int(seg.steps[0]), seg.context.label)
        seen = max((s.trajectory for s in self.segments), default=-1) + 1
        self.n_trajectories = int(n_trajectories) if n_trajectories is not None else seen

    # ---- access ---------------------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.segments)

    def __iter__(self) -> Iterator[Segment]:
        return iter(self.segments)

    @property
    def contexts(self) -> tuple[Context, ...]:
        """Contexts that have at least one segment, in hierarchy order."""
        have = {s.context for s in self.segments}
        return tuple(c for c in self.hierarchy.contexts if c in have)

    def by_context(self) -> dict[Context, list[Segment]]:
        """Segments grouped by context (every hierarchy context present, possibly empty)."""
        out: dict[Context, list[Segment]] = {c: [] for c in self.hierarchy.contexts}
        for s in self.segments:
            out[s.context].append(s)
        return out

    def n_pairs(self, context: Context | str | None = None) -> int:
        """Count the state-action pairs (of one context, or all)."""
        if context is None:
            return sum(len(s) for s in self.segments)
        ctx = self.hierarchy.context(context)
        return sum(len(s) for s in self.segments if s.context == ctx)

    def total_weight(self, context: Context | str | None = None) -> float:
        """Sum the pair weights (of one context, or all); equals :meth:`n_pairs` when unweighted."""
        if context is None:
            return float(sum(s.weight for s in self.segments))
        ctx = self.hierarchy.context(context)
        return float(sum(s.weight for s in self.segments if s.context == ctx))

    @property
    def weighted(self) -> bool:
        """Whether any segment carries pair weights."""
        return any(s.weights is not None for s in self.segments)

    def subset(self, trajectories: Iterable[int]) -> Demonstrations:
        """Select the segments of some source trajectories (renumbered from 0 in the given order).

        Parameters
        ----------
        trajectories : iterable of int
            Distinct indices in ``[0, n_trajectories)``.

        Raises
        ------
        CHIRLTypeError
            When an index is not an int.
        DemonstrationError
            When an index is out of range or repeats.
        """
        order: dict[int, int] = {}
        for i, t in enumerate(trajectories):
            if isinstance(t, bool) or not isinstance(t, (int, np.integer)):
                raise CHIRLTypeError(f"subset: trajectory indices must be ints; got {t!r} at position {i}")
            if not 0 <= int(t) < self.n_trajectories:
                raise DemonstrationError(
                    f"subset: trajectory {int(t)} (position {i}) is out of range [0, {self.n_trajectories})"
                )
            if int(t) in order:
                raise DemonstrationError(
                    f"subset: trajectory {int(t)} is given twice (positions {order[int(t)]}, {i})"
                )
            order[int(t)] = i
        segs = [
            Segment(s.context, s.states, s.actions, order[s.trajectory], s.steps, s.weights)
            for s in self.segments
            if s.trajectory in order
        ]
        segs.sort(key=lambda s: s.trajectory)
        return Demonstrations(self.hierarchy, segs, n_trajectories=len(order))

    def statistics(self, problem: LeafProblem) -> DemoStatistics:
        """``mu_D``, ``nu_D`` and pair counts of the problem's context on its leaf model.

        Raises
        ------
        DemonstrationError
            When a segment does not fit the leaf model (state or action out of range, a pair at a
            terminal state or with an unavailable action). Steps of probability 0 under the model
            are refused at construction (with leaf problems) and by :meth:`validate`.
        """
        ctx = self.hierarchy.context(problem.context)
        segs = [s for s in self.segments if s.context == ctx]
        _check_segments(segs, problem)
        weights = [s.weights for s in segs] if any(s.weights is not None for s in segs) else None
        return demo_statistics(problem.model, [s.states for s in segs], [s.actions for s in segs], weights)

    def validate(self, problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem]) -> None:
        """Check every segment against its context's leaf problem, its dynamics included.

        Beyond what :meth:`statistics` checks (indices in range, no pair at a terminal state,
        available actions), every step must be possible under the leaf model:
        ``W(s_t, a_t, s_{t+1}) > 0``, i.e. a primitive action's next state has probability > 0 and a
        macro action ends at an exit its child reaches. Two kinds of pair are exempt from this one
        check: the last pair of a segment that ends at a non-terminal leaf state, when it calls a
        child subtask (an episode truncated inside that call: the child never returned), and the
        pairs of weighted segments, which are expected counts
        (:meth:`chirl.ContextPosterior.demonstrations`) whose next states are placeholders the
        statistics do not read. Construction with leaf problems runs this same check;
        :class:`~chirl.CHIRL` runs it on its demonstrations (which may have been built without
        problems, or loaded).

        Raises
        ------
        DemonstrationError
            When a context has no leaf problem, or a segment does not fit its leaf model: a state or
            action out of range, a pair at a terminal state or with an unavailable action, or a step
            of probability 0 under the model (``W(s_t, a_t, s_{t+1}) = 0``). The message names the
            trajectory and step.
        """
        table = problems_by_context(self.hierarchy, problems)
        for s in self.segments:
            if s.context not in table:
                raise DemonstrationError(
                    f"trajectory {s.trajectory}, step {int(s.steps[0])}: no leaf problem for context "
                    f"{s.context.label!r}"
                )
        self._check_dynamics(table)

    def _check_dynamics(self, table: Mapping[Context, LeafProblem]) -> None:
        """Run :func:`_check_segments` with the dynamics on each context's segments, vectorised per context.

        The check of :meth:`validate` (its exemptions included), which construction runs too; every
        segment's context must be in ``table``.
        """
        for ctx, segs in self.by_context().items():
            if segs:
                _check_segments(segs, table[ctx], dynamics=True, macro=self._macro_actions(table[ctx]))

    def _macro_actions(self, problem: LeafProblem) -> np.ndarray:
        """Return which actions of a leaf call a child subtask (A,): those with a context below its own."""
        out = np.zeros(problem.n_actions, dtype=bool)
        for a, name in enumerate(problem.actions):
            try:
                self.hierarchy.context(f"{problem.context.label}/{name}")
            except ContextError:
                continue
            out[a] = True
        return out

    def __repr__(self) -> str:
        weight = f", total weight {self.total_weight():.6g}" if self.weighted else ""
        return (
            f"Demonstrations({self.n_trajectories} trajectories, {len(self.segments)} segments, "
            f"{self.n_pairs()} pairs{weight}, {len(self.contexts)} contexts)"
        )

    # ---- construction ---------------------------------------------------------------------
    @classmethod
    def from_segments(
        cls,
        hierarchy: ContextHierarchy,
        segments: Iterable[tuple[Any, Sequence[Any], Sequence[Any]]],
        *,
        problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem] | None = None,
        weights: Sequence[Any] | None = None,
    ) -> Demonstrations:
        """Demonstrations from leaf-level segments ``(context label, states, actions)``.

        Parameters
        ----------
        hierarchy : ContextHierarchy
        segments : iterable of (label, states (n+1,), actions (n,))
            Leaf-state indices and leaf-action indices (or names, with ``problems``); each item is
            trajectory ``i`` of the error messages.
        problems : leaf problems, optional
            When given, action names are resolved and every segment is validated against its leaf,
            as by :meth:`validate` (the steps of weighted segments are not checked against the
            dynamics: their next states are placeholders).
        weights : sequence, optional
            One entry per segment: a float array (n,) of pair weights, a number (every pair of the
            segment), or None (weight 1). Default: unweighted.

        Raises
        ------
        DemonstrationError
            When an item is malformed, a label is not a context, or (with ``problems``) a context has
            no leaf problem or a segment does not fit its leaf model, a step of probability 0 under
            it included. The message names the trajectory and step.
        """
        table = problems_by_context(hierarchy, problems) if problems is not None else None
        items = list(segments)
        if weights is not None and len(weights) != len(items):
            raise DemonstrationError(f"from_segments: {len(weights)} weights for {len(items)} segments")
        out = []
        for i, item in enumerate(items):
            try:
                label, states, actions = item
            except (TypeError, ValueError) as exc:
                raise DemonstrationError(
                    f"trajectory {i}: expected (label, states, actions); got {item!r}"
                ) from exc
            ctx = _context(hierarchy, label, i, 0)
            st, ac = _states_actions(states, actions, i)
            if not ac:
                raise DemonstrationError(f"trajectory {i}, step 0: empty segment of context {ctx.label!r}")
            steps = np.arange(len(st), dtype=np.int64)
            prob = _problem(table, ctx, i, 0) if table is not None else None
            seg = _make_segment(ctx, st, ac, steps, i, prob, map_states=False)
            w = None if weights is None else weights[i]
            if w is not None:
                try:
                    arr = (
                        np.asarray(w, dtype=np.float64)
                        if np.ndim(w)
                        else np.full(len(ac), w, dtype=np.float64)
                    )
                except (TypeError, ValueError):
                    raise DemonstrationError(
                        f"trajectory {i}, step 0: weights of the segment of context {ctx.label!r} must be "
                        f"numbers (one per pair, shape ({len(ac)},), or one for all); got {w!r}"
                    ) from None
                seg = Segment(seg.context, seg.states, seg.actions, seg.trajectory, seg.steps, arr)
            out.append(seg)
        demos = cls(hierarchy, out, n_trajectories=len(out))
        if table is not None:
            demos._check_dynamics(table)
        return demos

    @classmethod
    def from_arrays(
        cls,
        hierarchy: ContextHierarchy,
        trajectories: Iterable[tuple[Sequence[Any], Sequence[Any], Sequence[Any]]],
        problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem],
    ) -> Demonstrations:
        """Demonstrations from trajectories with one context label per step (the paper's triplets).

        Each trajectory is split where its label changes; a segment ends in the state where the
        next one starts (or the trajectory's last state).

        Parameters
        ----------
        hierarchy : ContextHierarchy
        trajectories : iterable of (states (T+1,), actions (T,), labels (T,))
            Flat states (indices or hmdp States), actions (names, or indices into the context's
            leaf actions), a context label per action.
        problems : leaf problems
            One per labelled context; their ``state_map`` places flat states in the leaf models. Not
            task-graph leaves (:func:`~chirl.taskgraph_problems`, those with a ``path``): a label per
            primitive step does not record the decisions of the subtasks above a step (which child
            each called, from where to where), so the callers' leaves would get none of their macro
            pairs. Use :meth:`from_stacks` (a call stack per step), :meth:`from_episodes` or
            :meth:`from_segments` there.

        Raises
        ------
        DemonstrationError
            When a label is not a context, a context has no leaf problem or is a task-graph leaf, or a
            trajectory does not fit its leaf models (also a step of probability 0 under them); the
            message names the trajectory and step.
        """
        table = problems_by_context(hierarchy, problems)
        out: list[Segment] = []
        n = 0
        for i, item in enumerate(trajectories):
            n = i + 1
            states, actions, labels = _unpack(item, i, "labels")
            T = len(actions)
            ctxs = [_context(hierarchy, lab, i, t) for t, lab in enumerate(labels)]
            t0 = 0
            for t in range(1, T + 1):
                if t == T or ctxs[t] != ctxs[t0]:
                    ctx = ctxs[t0]
                    prob = _problem(table, ctx, i, t0)
                    if prob.path is not None:
                        raise _taskgraph_leaf_error(prob, i, t0)
                    steps = np.arange(t0, t + 1, dtype=np.int64)
                    out.append(_make_segment(ctx, states[t0 : t + 1], actions[t0:t], steps, i, prob))
                    t0 = t
        demos = cls(hierarchy, out, n_trajectories=n)
        demos._check_dynamics(table)
        return demos

    @classmethod
    def from_stacks(
        cls,
        hierarchy: ContextHierarchy,
        trajectories: Iterable[tuple[Sequence[Any], Sequence[Any], Sequence[Sequence[str]]]],
        problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem],
        *,
        include_root: bool | None = None,
    ) -> Demonstrations:
        """Demonstrations from flat trajectories labelled by call stacks (executor episodes).

        Every subtask call becomes one segment in that subtask's leaf model, child calls as macro
        pairs from the state where the child was called to the state where it returned.

        Parameters
        ----------
        hierarchy : ContextHierarchy
            Typically :meth:`ContextHierarchy.from_taskgraph`.
        trajectories : iterable of (states (T+1,), actions (T,), stacks (T,))
            ``stacks[t]``: subtask names from the root to the caller of primitive ``actions[t]``.
        problems : leaf problems
            One per context; leaf action names are primitive names and child subtask names.
        include_root : bool, optional
            Whether the root frame is a context (default: when the root's name is a context variable).

        Raises
        ------
        DemonstrationError
            When a stack is empty or not a context, a step does not fit its leaf model (also a step
            of probability 0 under it, such as a child call returning where the child's leaf has no
            exit), or a call returns to a caller that goes on at a state where its subtask has not
            terminated. The check of the dynamics exempts the last call of a frame that the end of the
            trajectory cut short (the child never returned; see :meth:`validate`). The message names
            the trajectory and step.
        """
        table = problems_by_context(hierarchy, problems)
        out: list[Segment] = []
        n = 0
        for i, item in enumerate(trajectories):
            n = i + 1
            states, actions, stacks = _unpack(item, i, "stacks")
            T = len(actions)
            stk = [tuple(s) for s in stacks]
            for t, s in enumerate(stk):
                if not s:
                    raise DemonstrationError(f"trajectory {i}, step {t}: empty call stack")
            root_in = include_root
            if root_in is None:
                root_in = stk[0][0] in hierarchy.variables
            skip = 0 if root_in else 1
            frames: list[_Frame] = []
            t = 0
            while t < T:  # depth-0 runs (one per root call)
                u = t
                while u < T and stk[u][0] == stk[t][0]:
                    u += 1
                _frames(stk, actions, t, u, 0, frames)
                t = u
            for path, pairs, end, caller_end in frames:
                below = path[skip:]
                if not below:
                    continue  # the dummy root: its decisions are not learnt
                try:
                    ctx = hierarchy.context(list(below))
                except ContextError as exc:
                    raise DemonstrationError(
                        f"trajectory {i}, step {pairs[0][0]}: call stack {'/'.join(path)} is not a "
                        f"context: {exc}"
                    ) from None
                prob = _problem(table, ctx, i, pairs[0][0])
                idx = [p[0] for p in pairs] + [end]
                seg_states = [states[k] for k in idx]
                seg_actions = [p[1] for p in pairs]
                seg = _make_segment(ctx, seg_states, seg_actions, np.asarray(idx, dtype=np.int64), i, prob)
                if end < T and caller_end != end:  # returned, and its caller went on
                    _check_return(seg, prob, states[end])
                out.append(seg)
        out.sort(key=lambda s: (s.trajectory, int(s.steps[0]), len(s.context)))
        demos = cls(hierarchy, out, n_trajectories=n)
        demos._check_dynamics(table)
        return demos

    @classmethod
    def from_episodes(
        cls,
        hierarchy: ContextHierarchy,
        episodes: Iterable[Any],
        problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem],
        *,
        include_root: bool | None = None,
    ) -> Demonstrations:
        """Demonstrations from :func:`hmdp.execution.execute` episodes.

        Uses each episode's call records (``calls``: one per frame, with its decisions) when it
        has them, else its ``states``, ``actions`` and ``stacks``.

        Raises
        ------
        DemonstrationError
            As :meth:`from_stacks`.
        """
        eps = list(episodes)
        if not all(hasattr(ep, "calls") for ep in eps):
            trajs = []
            for i, ep in enumerate(eps):
                try:
                    trajs.append((list(ep.states), list(ep.actions), list(ep.stacks)))
                except AttributeError as exc:
                    raise DemonstrationError(
                        f"trajectory {i}: not an episode with states, actions, stacks"
                    ) from exc
            return cls.from_stacks(hierarchy, trajs, problems, include_root=include_root)
        table = problems_by_context(hierarchy, problems)
        out: list[Segment] = []
        for i, ep in enumerate(eps):
            if len(ep.actions) == 0:
                raise DemonstrationError(f"trajectory {i}, step 0: empty trajectory (no action)")
            for call in ep.calls:
                path = tuple(call.path)
                root_in = include_root if include_root is not None else path[0] in hierarchy.variables
                below = path if root_in else path[1:]
                if not below or not call.decisions:
                    continue  # the dummy root, or a call the episode cut before its first choice
                first = int(call.decisions[0].step)
                try:
                    ctx = hierarchy.context(list(below))
                except ContextError as exc:
                    raise DemonstrationError(
                        f"trajectory {i}, step {first}: call stack {'/'.join(path)} is not a context: {exc}"
                    ) from None
                prob = _problem(table, ctx, i, first)
                dec = call.decisions
                states = [d.state for d in dec] + [dec[-1].end_state]
                steps = np.array([d.step for d in dec] + [dec[-1].end_step], dtype=np.int64)
                seg = _make_segment(ctx, states, [d.child for d in dec], steps, i, prob)
                end = int(dec[-1].end_step)
                parent = getattr(call, "parent", None)
                caller_end = None if parent is None else _call_end(ep.calls[parent])
                if end < len(ep.actions) and caller_end != end:  # returned, and its caller went on
                    _check_return(seg, prob, dec[-1].end_state)
                out.append(seg)
        out.sort(key=lambda s: (s.trajectory, int(s.steps[0]), len(s.context)))
        demos = cls(hierarchy, out, n_trajectories=len(eps))
        demos._check_dynamics(table)
        return demos

    # ---- the imitation library's trajectories -------------------------------------------
    def to_imitation(
        self, problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem] | None = None
    ) -> list[Any]:
        """Each segment as one ``imitation.data.types.Trajectory`` on its leaf model.

        ``imitation`` is imported here when it is installed; otherwise the trajectories are
        :class:`ImitationTrajectory`, a frozen dataclass with the same fields.

        Parameters
        ----------
        problems : leaf problems, optional
            When given, ``terminal`` says whether the segment ends in a terminal state of its leaf
            model; without them every ``terminal`` is True (a segment ends where its subtask returned).

        Returns
        -------
        list
            In segment order, one trajectory per segment: ``obs`` (n+1,) int64 leaf states, ``acts``
            (n,) int64 leaf actions, ``infos`` (n,) object array of dicts ``{"context": label,
            "chirl_trajectory": source trajectory, "chirl_step": primitive step of the state,
            "chirl_next_step": primitive step of the next state}``, and ``terminal``.
            :meth:`from_imitation` reads them back.
        """
        traj_cls = _trajectory_class()
        table = problems_by_context(self.hierarchy, problems) if problems is not None else None
        out = []
        for seg in self.segments:
            n = len(seg)
            infos = np.empty(n, dtype=object)
            for t in range(n):
                infos[t] = {
                    _INFO_CONTEXT: seg.context.label,
                    _INFO_TRAJ: int(seg.trajectory),
                    _INFO_STEP: int(seg.steps[t]),
                    _INFO_NEXT: int(seg.steps[t + 1]),
                }
            terminal = True
            if table is not None:
                prob = _problem(table, seg.context, seg.trajectory, int(seg.steps[0]))
                terminal = bool(prob.model.terminal[int(seg.states[-1])])
            out.append(
                traj_cls(obs=seg.states.copy(), acts=seg.actions.copy(), infos=infos, terminal=terminal)
            )
        return out

    @classmethod
    def from_imitation(
        cls,
        hierarchy: ContextHierarchy,
        trajectories: Iterable[Any],
        problems: Mapping[Context, LeafProblem] | Iterable[LeafProblem],
        labels: Sequence[Any] | None = None,
        *,
        leaf: bool | None = None,
    ) -> Demonstrations:
        """Demonstrations from ``imitation`` trajectories (anything with ``obs``, ``acts``, ``infos``).

        Parameters
        ----------
        hierarchy : ContextHierarchy
        trajectories : iterable of imitation.data.types.Trajectory
            ``obs`` (T+1,) state indices, ``acts`` (T,) actions (indices into the context's leaf
            actions, or names), ``infos`` (T,) dicts or None.
        problems : leaf problems
            One per labelled context.
        labels : sequence, optional
            One entry per trajectory: a context label (str or Context) for all its steps, or a list
            of T labels. Default: each step's ``infos[t]["context"]``.
        leaf : bool, optional
            True: ``obs`` are leaf states and each trajectory is one segment of one context (what
            :meth:`to_imitation` writes; its ``chirl_*`` infos restore the source trajectory and
            steps). False: ``obs`` are flat states, split where the label changes and mapped into
            the leaf models as by :meth:`from_arrays`. Default: True when every step's info carries
            the ``chirl_trajectory`` key that :meth:`to_imitation` writes, else False.

        Raises
        ------
        DemonstrationError
            When a trajectory lacks the fields, a label is missing or not a context, or a trajectory
            does not fit its leaf model.
        """
        trajs = list(trajectories)
        if labels is not None and len(labels) != len(trajs):
            raise DemonstrationError(f"from_imitation: {len(labels)} labels for {len(trajs)} trajectories")
        rows = [_imitation_fields(tr, i) for i, tr in enumerate(trajs)]
        labs = [
            _imitation_labels(infos, len(acts), None if labels is None else labels[i], i)
            for i, (_, acts, infos) in enumerate(rows)
        ]
        if leaf is None:
            leaf = bool(rows) and all(
                infos is not None and all(isinstance(x, Mapping) and _INFO_TRAJ in x for x in infos)
                for _, _, infos in rows
            )
        if not leaf:
            return cls.from_arrays(
                hierarchy,
                [(obs.tolist(), acts, lab) for (obs, acts, _), lab in zip(rows, labs, strict=True)],
                problems,
            )
        table = problems_by_context(hierarchy, problems)
        segs: list[Segment] = []
        for i, ((obs, acts, infos), lab) in enumerate(zip(rows, labs, strict=True)):
            ctxs = {_context(hierarchy, x, i, t) for t, x in enumerate(lab)}
            if len(ctxs) != 1:
                raise DemonstrationError(
                    f"trajectory {i}: a leaf-level trajectory is one segment of one context; got "
                    f"{', '.join(sorted(c.label for c in ctxs))}"
                )
            ctx = ctxs.pop()
            traj, steps = _imitation_steps(infos, len(acts), i)
            prob = _problem(table, ctx, traj, int(steps[0]))
            segs.append(_make_segment(ctx, list(obs), list(acts), steps, traj, prob, map_states=False))
        demos = cls(hierarchy, segs)
        demos._check_dynamics(table)
        return demos

    # ---- persistence ----------------------------------------------------------------------
    def _segment_arrays(self) -> dict[str, np.ndarray]:
        """Return the segments as the file's flat arrays, with ``weights`` (1 where unweighted)."""
        segs = self.segments
        empty = np.zeros(0, np.int64)
        return dict(
            seg_context=np.array([self.hierarchy.index(s.context) for s in segs], dtype=np.int64),
            seg_trajectory=np.array([s.trajectory for s in segs], dtype=np.int64),
            seg_length=np.array([len(s) for s in segs], dtype=np.int64),
            states=np.concatenate([s.states for s in segs]).astype(np.int64) if segs else empty,
            steps=np.concatenate([s.steps for s in segs]).astype(np.int64) if segs else empty,
            actions=np.concatenate([s.actions for s in segs]).astype(np.int64) if segs else empty,
            weights=np.concatenate(
                [np.ones(len(s)) if s.weights is None else s.weights for s in segs]
            ).astype(np.float64)
            if segs
            else np.zeros(0),
        )

    def digest(self) -> str:
        """SHA-256 (hex) of the demonstrations: hierarchy, trajectory count and every segment.

        Two sets have the same digest when they hold the same segments in the same order (contexts,
        source trajectories, leaf states, actions, steps and pair weights, an unweighted pair counting
        1), e.g. a set and its :meth:`save` / :meth:`load` round trip. :meth:`chirl.CHIRL.save` records
        it, so that :meth:`chirl.CHIRL.resume` can refuse other demonstrations.
        """
        h = hashlib.sha256(_FORMAT.encode())
        h.update(self.hierarchy.to_json().encode())
        h.update(f";{int(self.n_trajectories)};".encode())
        for name, arr in self._segment_arrays().items():
            c = np.ascontiguousarray(arr)
            h.update(f"{name}{c.dtype.str}{c.shape};".encode())
            h.update(c.data)
        return h.hexdigest()

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write to an ``.npz`` file (no pickle): hierarchy as JSON, segments as flat arrays.

        Weighted demonstrations add a ``weights`` array (one entry per pair, 1 for the pairs of
        unweighted segments); unweighted ones write no such array, as before weights existed.

        Parameters
        ----------
        path : path
            File to write; numpy appends ``.npz`` when the name lacks it (as :func:`hmdp.io.save_policy`
            does), and :meth:`load` accepts the same name.
        """
        labels = [c.label for c in self.hierarchy.contexts]
        arrays: dict[str, np.ndarray] = dict(
            format=np.array(_FORMAT),
            hierarchy=np.array(self.hierarchy.to_json()),
            labels=np.array(labels, dtype=str),
            n_trajectories=np.array(self.n_trajectories, dtype=np.int64),
            **self._segment_arrays(),
        )
        if not self.weighted:
            del arrays["weights"]
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]  # numpy's stub types **kwds as arrays

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> Demonstrations:
        """Read a file written by :meth:`save`.

        Parameters
        ----------
        path : path
            The file, or the name given to :meth:`save` (``x`` for the ``x.npz`` it wrote).

        Raises
        ------
        DemonstrationError
            When the file is not a demonstrations file, is truncated or corrupt, or its arrays do not
            fit together: an array missing or of the wrong dtype or shape, a context index outside
            the hierarchy, a trajectory index outside ``[0, n_trajectories)``, a segment length below
            1, or segment lengths that do not add up to the lengths of ``states``, ``steps`` and
            ``actions``. The message names the file and the problem. A missing file raises
            ``FileNotFoundError``.
        """
        path = os.fspath(path)
        if not os.path.exists(path) and not path.endswith(".npz") and os.path.isfile(path + ".npz"):
            path += ".npz"  # the file save(path) wrote: numpy appended the suffix
        where = repr(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                if "format" not in z.files or z["format"].shape != () or str(z["format"]) != _FORMAT:
                    raise DemonstrationError(f"{where} is not a chirl demonstrations file")
                arrays = {name: z[name] for name in (*_ARRAYS, *_OPTIONAL) if name in z.files}
        except (
            zipfile.BadZipFile,
            EOFError,
            KeyError,
            ValueError,
            zlib.error,
            pickle.UnpicklingError,
        ) as exc:
            if isinstance(exc, DemonstrationError):
                raise
            raise DemonstrationError(
                f"{where}: not a readable demonstrations file (truncated or corrupt?): "
                f"{type(exc).__name__}: {exc}"
            ) from exc
        for name, (ndim, kinds) in _ARRAYS.items():
            a = arrays.get(name)
            if a is None:
                raise DemonstrationError(f"{where}: array {name!r} is missing")
            if a.ndim != ndim or a.dtype.kind not in kinds:
                want = "a scalar" if ndim == 0 else "a 1-d array"
                kind = "string" if kinds == "U" else "integer"
                raise DemonstrationError(
                    f"{where}: array {name!r} must be {want} of {kind} dtype; got shape {a.shape}, "
                    f"dtype {a.dtype}"
                )
        for name, (ndim, kinds) in _OPTIONAL.items():
            a = arrays.get(name)
            if a is not None and (a.ndim != ndim or a.dtype.kind not in kinds):
                raise DemonstrationError(
                    f"{where}: array {name!r} must be a 1-d array of float dtype; got shape {a.shape}, "
                    f"dtype {a.dtype}"
                )
        try:
            hierarchy = ContextHierarchy.from_dict(json.loads(str(arrays["hierarchy"])))
        except (json.JSONDecodeError, TypeError, AttributeError, ContextError) as exc:
            raise DemonstrationError(f"{where}: bad hierarchy description: {exc}") from None
        labels = [str(x) for x in arrays["labels"]]
        if labels != [c.label for c in hierarchy.contexts]:
            raise DemonstrationError(f"{where}: context labels do not match its hierarchy")
        n_traj = int(arrays["n_trajectories"])
        ctx_idx, traj_idx, lengths = (
            arrays[k].astype(np.int64) for k in ("seg_context", "seg_trajectory", "seg_length")
        )
        states, steps, actions = (arrays[k].astype(np.int64) for k in ("states", "steps", "actions"))
        n_seg = ctx_idx.shape[0]
        if traj_idx.shape[0] != n_seg or lengths.shape[0] != n_seg:
            raise DemonstrationError(
                f"{where}: seg_context, seg_trajectory and seg_length must have one entry per segment; "
                f"got {n_seg}, {traj_idx.shape[0]} and {lengths.shape[0]}"
            )
        if n_traj < 0:
            raise DemonstrationError(f"{where}: n_trajectories must be >= 0; got {n_traj}")
        _check_indices(where, "seg_context", ctx_idx, hierarchy.n_contexts, "context index")
        _check_indices(where, "seg_trajectory", traj_idx, n_traj, "trajectory index")
        bad = np.flatnonzero((lengths < 1) | (lengths > actions.shape[0]))
        if bad.size:
            k = int(bad[0])
            raise DemonstrationError(
                f"{where}: segment {k} has length {int(lengths[k])}; a segment holds 1 to "
                f"{actions.shape[0]} actions (the length of 'actions')"
            )
        st_off = np.concatenate([[0], np.cumsum(lengths + 1)])
        ac_off = np.concatenate([[0], np.cumsum(lengths)])
        for name, arr, off in (
            ("states", states, st_off),
            ("steps", steps, st_off),
            ("actions", actions, ac_off),
        ):
            if int(off[-1]) != arr.shape[0]:
                raise DemonstrationError(
                    f"{where}: the segment lengths need {int(off[-1])} entries of {name!r}; it has "
                    f"{arr.shape[0]} (truncated or inconsistent file)"
                )
        weights = arrays.get("weights")
        if weights is not None:
            if weights.shape[0] != actions.shape[0]:
                raise DemonstrationError(
                    f"{where}: 'weights' has {weights.shape[0]} entries for {actions.shape[0]} pairs "
                    "(truncated or inconsistent file)"
                )
            if not np.all(np.isfinite(weights)) or (weights < 0).any():
                k = int(np.flatnonzero(~np.isfinite(weights) | (weights < 0))[0])
                raise DemonstrationError(
                    f"{where}: weights[{k}] = {weights[k]!r} is not a finite number >= 0"
                )

        def seg_weights(k: int) -> np.ndarray | None:
            if weights is None:
                return None
            w = weights[ac_off[k] : ac_off[k + 1]].astype(np.float64)
            return None if np.all(w == 1.0) else w

        segs = [
            Segment(
                hierarchy.contexts[int(c)],
                states[st_off[k] : st_off[k + 1]].copy(),
                actions[ac_off[k] : ac_off[k + 1]].copy(),
                int(tr),
                steps[st_off[k] : st_off[k + 1]].copy(),
                seg_weights(k),
            )
            for k, (c, tr) in enumerate(zip(ctx_idx, traj_idx, strict=True))
        ]
        return cls(hierarchy, segs, n_trajectories=n_traj)


# ---- helpers ---------------------------------------------------------------------------------
def _check_weights(w: Any, n: int, i: int, step: int, label: str) -> None:
    """Refuse pair weights that are not ``n`` finite numbers >= 0 (DemonstrationError naming the segment)."""
    arr = np.asarray(w)
    if arr.shape != (n,) or arr.dtype.kind not in "fiu":
        raise DemonstrationError(
            f"trajectory {i}, step {step}: weights of the segment of context {label!r} must be a float "
            f"array of shape ({n},); got shape {arr.shape}, dtype {arr.dtype}"
        )
    bad = np.flatnonzero(~np.isfinite(arr) | (arr < 0))
    if bad.size:
        k = int(bad[0])
        raise DemonstrationError(
            f"trajectory {i}, step {step}: weight {arr[k]!r} of pair {k} in the segment of context "
            f"{label!r} is not a finite number >= 0"
        )


def _check_indices(where: str, name: str, idx: np.ndarray, n: int, what: str) -> None:
    bad = np.flatnonzero((idx < 0) | (idx >= n))
    if bad.size:
        k = int(bad[0])
        raise DemonstrationError(f"{where}: {name}[{k}] = {int(idx[k])} is not a {what} in [0, {n})")


def _trajectory_class() -> Any:
    """``imitation.data.types.Trajectory`` when imitation is installed, else :class:`ImitationTrajectory`."""
    try:
        from imitation.data.types import Trajectory
    except ImportError:
        return ImitationTrajectory
    return Trajectory


def _imitation_fields(tr: Any, i: int) -> tuple[np.ndarray, list[Any], list[Any] | None]:
    """``(obs, acts, infos)`` of one imitation-style trajectory, checked for length."""
    try:
        obs, acts, infos = tr.obs, tr.acts, tr.infos
    except AttributeError:
        raise DemonstrationError(
            f"trajectory {i}: expected an imitation Trajectory (obs, acts, infos, terminal); got "
            f"{type(tr).__name__}"
        ) from None
    obs = np.asarray(obs)
    if obs.ndim != 1:
        raise DemonstrationError(
            f"trajectory {i}: obs must be state indices of shape (T+1,); got shape {obs.shape}"
        )
    acts_list = list(np.asarray(acts).tolist()) if isinstance(acts, np.ndarray) else list(acts)
    if obs.shape[0] != len(acts_list) + 1:
        raise DemonstrationError(
            f"trajectory {i}: {obs.shape[0]} observations for {len(acts_list)} actions; need one more"
        )
    if not acts_list:
        raise DemonstrationError(f"trajectory {i}, step 0: empty trajectory (no action)")
    info_list = None if infos is None else list(infos)
    if info_list is not None and len(info_list) != len(acts_list):
        raise DemonstrationError(f"trajectory {i}: {len(info_list)} infos for {len(acts_list)} actions")
    return obs, acts_list, info_list


def _imitation_labels(infos: list[Any] | None, T: int, given: Any, i: int) -> list[Any]:
    """Return trajectory ``i``'s T context labels: ``given`` (one or T), else ``infos[t]["context"]``."""
    if given is not None:
        if isinstance(given, (str, Context)):
            return [given] * T
        lab = list(given)
        if len(lab) != T:
            raise DemonstrationError(f"trajectory {i}: {len(lab)} labels for {T} actions")
        return lab
    if infos is None:
        raise DemonstrationError(f"trajectory {i}: no infos to read context labels from; pass labels=")
    out = []
    for t, x in enumerate(infos):
        if not isinstance(x, Mapping) or _INFO_CONTEXT not in x:
            raise DemonstrationError(
                f"trajectory {i}, step {t}: infos[{t}] has no {_INFO_CONTEXT!r} entry; pass labels="
            )
        out.append(x[_INFO_CONTEXT])
    return out


def _imitation_steps(infos: list[Any] | None, T: int, i: int) -> tuple[int, np.ndarray]:
    """Source trajectory and the (T+1,) primitive steps of a leaf-level trajectory ``i``.

    Read from :meth:`Demonstrations.to_imitation`'s ``chirl_*`` infos where present, else ``(i, 0..T)``.
    """
    if infos is None or not all(isinstance(x, Mapping) and _INFO_TRAJ in x for x in infos):
        return i, np.arange(T + 1, dtype=np.int64)
    trajs = {x[_INFO_TRAJ] for x in infos}
    if len(trajs) != 1:
        raise DemonstrationError(
            f"trajectory {i}: its infos name several source trajectories {sorted(trajs)}"
        )
    try:
        steps = [int(x[_INFO_STEP]) for x in infos] + [int(infos[-1][_INFO_NEXT])]
        traj = int(trajs.pop())
    except (KeyError, TypeError, ValueError) as exc:
        raise DemonstrationError(f"trajectory {i}: bad {_INFO_STEP}/{_INFO_NEXT} infos: {exc}") from None
    if traj < 0:
        raise DemonstrationError(f"trajectory {i}: source trajectory {traj} must be >= 0")
    return traj, np.asarray(steps, dtype=np.int64)


def _states_actions(states: Any, actions: Any, i: int) -> tuple[list[Any], list[Any]]:
    """Trajectory ``i``'s states and actions as lists, one state more than actions."""
    st, ac = list(states), list(actions)
    if len(st) != len(ac) + 1:
        raise DemonstrationError(
            f"trajectory {i}: {len(st)} states for {len(ac)} actions; need one state more than actions"
        )
    return st, ac


def _unpack(item: Any, i: int, third: str) -> tuple[list[Any], list[Any], list[Any]]:
    """Trajectory ``i`` as (states, actions, ``third``) lists: T >= 1 actions, T + 1 states, T labels."""
    try:
        states, actions, labels = item
    except (TypeError, ValueError) as exc:
        raise DemonstrationError(
            f"trajectory {i}: expected (states, actions, {third}); got {item!r}"
        ) from exc
    states, actions = _states_actions(states, actions, i)
    labels = list(labels)
    if not actions:
        raise DemonstrationError(f"trajectory {i}, step 0: empty trajectory (no action)")
    if len(labels) != len(actions):
        raise DemonstrationError(f"trajectory {i}: {len(labels)} {third} for {len(actions)} actions")
    return states, actions, labels


def _context(hierarchy: ContextHierarchy, label: Any, i: int, t: int) -> Context:
    try:
        return hierarchy.context(label)
    except ContextError as exc:
        raise DemonstrationError(f"trajectory {i}, step {t}: bad context label {label!r}: {exc}") from None


def _problem(table: Mapping[Context, LeafProblem] | None, ctx: Context, i: int, t: int) -> LeafProblem:
    p = table.get(ctx) if table is not None else None
    if p is None:
        raise DemonstrationError(f"trajectory {i}, step {t}: no leaf problem for context {ctx.label!r}")
    return p


#: one call frame read from call stacks: (path, its (step, child or action) pairs, end step, caller's end)
_Frame = tuple[tuple[str, ...], list[tuple[int, Any]], int, int | None]


def _frames(
    stk: list[tuple[str, ...]],
    actions: list[Any],
    lo: int,
    hi: int,
    depth: int,
    out: list[_Frame],
    parent_end: int | None = None,
) -> None:
    """Collect the frame of ``stk[lo][:depth+1]`` over steps [lo, hi) and, recursively, its children.

    Each frame records its end step ``hi`` and its caller's (None at depth 0).
    """
    pairs: list[tuple[int, Any]] = []
    out_pos = len(out)
    out.append((stk[lo][: depth + 1], pairs, hi, parent_end))
    t = lo
    while t < hi:
        s = stk[t]
        if len(s) == depth + 1:
            pairs.append((t, actions[t]))
            t += 1
            continue
        child = s[depth + 1]
        u = t
        while u < hi and len(stk[u]) > depth + 1 and stk[u][depth + 1] == child:
            u += 1
        pairs.append((t, child))
        _frames(stk, actions, t, u, depth + 1, out, hi)
        t = u
    out[out_pos] = (stk[lo][: depth + 1], pairs, hi, parent_end)


def _check_return(seg: Segment, prob: LeafProblem, state: Any) -> None:
    """Refuse a call segment that returned to its caller at a state where its subtask has not terminated.

    A call returns (MAXQ) where its own subtask terminates or where a caller's does; the callers then
    return at the same step. So a call whose caller goes on must end at a terminal state (an exit) of
    its leaf model. ``state`` is the flat state it returned at (for the message).
    """
    end = int(seg.states[-1])
    if not prob.model.terminal[end]:
        who = f"subtask {prob.subtask!r}" if prob.subtask else f"context {seg.context.label!r}"
        raise DemonstrationError(
            f"trajectory {seg.trajectory}, step {int(seg.steps[-1])}: the call of {who} (context "
            f"{seg.context.label!r}, called at step {int(seg.steps[0])}) returns to its caller at state "
            f"{_describe(state)} (leaf state {end}), where it has not terminated: not a terminal state of "
            "its leaf model; a call returns only where its subtask, or a caller's, terminates"
        )


def _make_segment(
    ctx: Context,
    states: Sequence[Any],
    actions: Sequence[Any],
    steps: np.ndarray,
    i: int,
    prob: LeafProblem | None,
    *,
    map_states: bool = True,
) -> Segment:
    n = len(actions)
    if n == 0:
        raise DemonstrationError(
            f"trajectory {i}, step {int(steps[0])}: empty segment of context {ctx.label!r}"
        )
    st = np.empty(n + 1, dtype=np.int64)
    ac = np.empty(n, dtype=np.int64)
    for k, x in enumerate(states):
        try:
            flat = _state_index(x)
        except TypeError as exc:
            raise DemonstrationError(f"trajectory {i}, step {int(steps[k])}: {exc}") from None
        if map_states and prob is not None and prob.state_map is not None:
            if not 0 <= flat < prob.state_map.shape[0]:
                raise DemonstrationError(
                    f"trajectory {i}, step {int(steps[k])}: state {flat} out of range "
                    f"[0, {prob.state_map.shape[0]}) of the flat model"
                )
            leaf = int(prob.state_map[flat])
            if leaf < 0:
                raise DemonstrationError(
                    f"trajectory {i}, step {int(steps[k])}: state {_describe(x)} is outside the leaf MDP of "
                    f"context {ctx.label!r}" + (f" (subtask {prob.subtask})" if prob.subtask else "")
                )
            st[k] = leaf
        else:
            st[k] = flat
    for k, a in enumerate(actions):
        if prob is None:
            if not isinstance(a, (int, np.integer)) or isinstance(a, bool) or a < 0:
                raise DemonstrationError(
                    f"trajectory {i}, step {int(steps[k])}: action {a!r} must be a leaf index without "
                    "leaf problems"
                )
            ac[k] = int(a)
            continue
        try:
            ac[k] = prob.action_index(a)
        except (KeyError, ValueError):
            raise DemonstrationError(
                f"trajectory {i}, step {int(steps[k])}: action {a!r} is not an action of the leaf MDP of "
                f"context {ctx.label!r}; actions: {', '.join(prob.actions)}"
            ) from None
    seg = Segment(ctx, st, ac, i, steps)
    if prob is not None:
        _check_segment(seg, prob)
    return seg


def _taskgraph_leaf_error(prob: LeafProblem, i: int, t: int) -> DemonstrationError:
    """Return the error of :meth:`Demonstrations.from_arrays` for a task-graph leaf (its docstring)."""
    path = "/".join(prob.path or ())
    return DemonstrationError(
        f"trajectory {i}, step {t}: context {prob.context.label!r} is a task-graph leaf (subtask "
        f"{prob.subtask!r}, call path {path}): per-step context labels do not record the decisions of "
        "the subtasks above it (their macro pairs); give call stacks (Demonstrations.from_stacks, "
        "from_episodes) or leaf-level segments (Demonstrations.from_segments)"
    )


def _call_end(call: Any) -> int | None:
    """Return the step at which an executor call record returned (None when it made no decision)."""
    end = getattr(call, "end", None)
    if end is not None:
        return int(end)
    dec = getattr(call, "decisions", ())
    return int(dec[-1].end_step) if dec else None


def _describe(x: Any) -> str:
    return repr(x) if not isinstance(x, (int, np.integer)) else str(int(x))


def _check_segment(seg: Segment, prob: LeafProblem) -> None:
    """Check one segment against its leaf problem (:func:`_check_segments`, without the dynamics)."""
    _check_segments([seg], prob)


def _check_segments(
    segs: Sequence[Segment], prob: LeafProblem, *, dynamics: bool = False, macro: np.ndarray | None = None
) -> None:
    """Refuse segments that do not fit their (one) leaf problem, vectorised over all their pairs.

    In this order, over every segment: a leaf state outside the model, a leaf action out of range,
    a pair at a terminal state, an action not available at its state, and with ``dynamics`` a step
    the model cannot make (``W(s_t, a_t, s_{t+1}) = 0``: probability 0 for a primitive action, an
    exit the child never reaches for a macro one; not for weighted segments, which are expected
    pair counts whose next states are no observation, nor for the last pair of a segment cut short
    when it is a macro action (``macro``, shape (A,) bool), see :meth:`Demonstrations.validate`). The
    message names the trajectory and primitive step of the first offending pair.
    """
    if not segs:
        return
    m = prob.model
    S, A = m.n_states, m.n_actions
    if len(segs) == 1:
        states, actions = segs[0].states, segs[0].actions
    else:
        states = np.concatenate([s.states for s in segs])
        actions = np.concatenate([s.actions for s in segs])
    lengths = np.fromiter((len(s) for s in segs), dtype=np.int64, count=len(segs))
    ac_off = np.concatenate([[0], np.cumsum(lengths)])  # first pair of each segment
    st_off = ac_off + np.arange(len(segs) + 1)  # first state of each segment (one state more each)

    def at_state(q: int) -> tuple[Segment, int]:
        j = int(np.searchsorted(st_off, q, side="right")) - 1
        return segs[j], q - int(st_off[j])

    def at_pair(p: int) -> tuple[Segment, int]:
        j = int(np.searchsorted(ac_off, p, side="right")) - 1
        return segs[j], p - int(ac_off[j])

    bad = np.flatnonzero((states < 0) | (states >= S))
    if bad.size:
        seg, k = at_state(int(bad[0]))
        raise DemonstrationError(
            f"trajectory {seg.trajectory}, step {int(seg.steps[k])}: leaf state {int(seg.states[k])} is "
            f"outside the leaf MDP of context {seg.context.label!r} ({S} states)"
        )
    bad = np.flatnonzero((actions < 0) | (actions >= A))
    if bad.size:
        seg, k = at_pair(int(bad[0]))
        raise DemonstrationError(
            f"trajectory {seg.trajectory}, step {int(seg.steps[k])}: leaf action {int(seg.actions[k])} "
            f"out of range [0, {A}) in context {seg.context.label!r}"
        )
    pre = np.arange(actions.shape[0], dtype=np.int64) + np.repeat(np.arange(len(segs)), lengths)
    s, nxt = states[pre], states[pre + 1]
    bad = np.flatnonzero(m.terminal[s])
    if bad.size:
        seg, k = at_pair(int(bad[0]))
        raise DemonstrationError(
            f"trajectory {seg.trajectory}, step {int(seg.steps[k])}: leaf state {int(seg.states[k])} is "
            f"terminal in the leaf MDP of context {seg.context.label!r}; no action can be demonstrated there"
        )
    bad = np.flatnonzero(~m.available[s, actions])
    if bad.size:
        seg, k = at_pair(int(bad[0]))
        raise DemonstrationError(
            f"trajectory {seg.trajectory}, step {int(seg.steps[k])}: action "
            f"{prob.actions[int(seg.actions[k])]!r} is not available at leaf state {int(seg.states[k])} in "
            f"context {seg.context.label!r}"
        )
    if not dynamics:
        return
    impossible = ~_reachable(m, s * A + actions, nxt)
    if macro is not None and macro.any():  # a call cut by the end of its trajectory: no return seen
        last = ac_off[1:] - 1
        cut = macro[actions[last]] & ~m.terminal[states[st_off[1:] - 1]]
        impossible[last[cut]] = False
    if any(seg.weights is not None for seg in segs):  # expected counts: their next states are not data
        counted = np.repeat(
            np.fromiter((seg.weights is None for seg in segs), dtype=bool, count=len(segs)), lengths
        )
        impossible &= counted
    bad = np.flatnonzero(impossible)
    if bad.size:
        seg, k = at_pair(int(bad[0]))
        a, here, there = int(seg.actions[k]), int(seg.states[k]), int(seg.states[k + 1])
        lo, hi = int(m.indptr[here * A + a]), int(m.indptr[here * A + a + 1])
        succ = np.unique(m.indices[lo:hi][m.weights[lo:hi] > 0])
        shown = ", ".join(str(int(x)) for x in succ[:8]) + (", ..." if succ.size > 8 else "")
        raise DemonstrationError(
            f"trajectory {seg.trajectory}, step {int(seg.steps[k])}: action {prob.actions[a]!r} at leaf "
            f"state {here} cannot lead to leaf state {there} in context {seg.context.label!r} (probability "
            f"0 under its leaf model, which reaches leaf states {shown or 'none'} from there)"
        )


def _reachable(m: Any, rows: np.ndarray, nxt: np.ndarray) -> np.ndarray:
    """Whether ``W(row, nxt) > 0`` for each state-action row (``s * A + a``) and next state, (n,) bool.

    Vectorised over the CSR rows of the model (indices within a row need not be sorted): every stored
    weight of each row is compared with its pair's next state.
    """
    start = m.indptr[rows]
    count = m.indptr[rows + 1] - start
    n = rows.shape[0]
    pair = np.repeat(np.arange(n, dtype=np.int64), count)
    first = np.cumsum(count) - count
    pos = np.arange(pair.shape[0], dtype=np.int64) - first[pair] + start[pair]
    hit = (m.indices[pos] == nxt[pair]) & (m.weights[pos] > 0)
    ok = np.zeros(n, dtype=bool)
    ok[pair[hit]] = True
    return ok
