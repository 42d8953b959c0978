"""Model-based MAXQ: the recursively optimal solution of a task graph (Dietterich 2000).

Every subtask ``i`` is an SMDP over its own (abstract) active states, solved children
first. Its actions are its children:

- a primitive action ``a``: reward ``R(s, a)``, weights ``W(s, a, s') = gamma T(s, a, s')``;
- a child subtask ``g`` (a macro action): reward ``V(g, s)``, the expected discounted reward
  the child's policy collects until the call returns, and weights
  ``W(s, g, s') = E[gamma^N 1{exit = s'}]``, the child's discounted exit kernel under its
  policy (rows sum to less than 1).

so ``Q(i, s, a) = V(a, s) + C(i, s, a)`` with ``C(i, s, a) = sum_s' W(s, a, s') V(i, s')``
and ``V(i, s) = max_a Q(i, s, a)``: the MAXQ decomposition, solved by the value iteration
kernels of :mod:`hmdp.solvers` on the weight form (:class:`~hmdp.SMDP`). Terminal
(exit) states hold the subtask's pseudo-reward, which shapes its own policy only: the
value passed up to the parents (``V(g, s)`` above) is the real expected reward of the
chosen policy, evaluated exactly, without the pseudo-reward.

Where calls end (what the executor does)
----------------------------------------
A call of ``g`` ends as soon as the state is terminal for ``g`` (its predicate or an MDP
terminal state) or for any subtask above it on the stack. The exit kernel of ``g`` is
therefore a property of ``g`` *in a calling context*. The solver decides, from the model,
whether any caller's termination can interrupt ``g`` (a primitive transition, taken while
both run, into a state where the caller ends but ``g`` does not; see
``hmdp.abstraction._check``). If not, ``g`` has one solution shared by all its callers
(MAXQ's usual case: Taxi's Nav under Get and under Put). If so, ``g`` is solved in that
context with the callers' terminal states added to its own, where it collects no
pseudo-reward; its policy then depends on the call path, and :class:`SolvedPolicy` looks
the path up. Either way the solver's model of a call ends exactly where the executor
ends it, so the executed value of :attr:`HierarchySolution.policy` equals the solved value.

Abstraction
-----------
With ``abstraction=True`` each subtask works on the projection of its active states onto
its kept variables, one representative full state per abstract state (safe when the
conditions of ``hmdp.abstraction._check`` hold; ``check=True`` tests them first and
raises :class:`~hmdp.AbstractionError`). Dropped variables that the subtask never
changes carry through the call: exits are stored with those variables zeroed
(``exit_keys``) and shifted back to the caller's values.

Solving fast
------------
Most states of a subtask with macro children are never the *successor* of another
state: a macro jumps to a handful of exit states. The solver runs value iteration only
on the states that are (``Z``), then gets every other state in closed form: with a
self-loop of weight ``w`` (an illegal ``pickup`` that stays put), the fixed point of
``V = max_a (alpha_a + w_a V)`` is ``max_a alpha_a / (1 - w_a)``. The greedy policy is
evaluated exactly on ``Z`` (its values and exit kernel), and one pass over the other
states, in row order, picks each one's action and evaluates it from ``Z``'s exact values
and kernel rows. An exact evaluation (on ``Z``, or on the whole model where most states
are successors) takes one pass, each state after its successors, when the policy's chain
is acyclic (navigation: shortest paths), and otherwise one sparse LU factorization (one
right-hand side at a time: multi-column triangular solves go through threaded BLAS, which
is slow on a busy machine). Small subtasks of the same height in the graph (the 16 Nav
bindings of a 50 x 50 Taxi) are solved together as one block-diagonal SMDP. Value
iteration is Gauss-Seidel in breadth-first order from the exits (a navigation subtask
converges in a few sweeps, not its diameter), with the start values and stopping rule of
``value_iteration(method="gauss-seidel")``, which it defers to for undiscounted models.

A model is built by numba kernels (``_hkernels``) in one pass over its rows in CSR order,
straight from the flat model and the children's exit kernels. What does not depend on
rewards is kept per calling context in the solve's :class:`HierarchyCache` (the caller's,
passed as ``cache=`` to every solve of one graph; else a fresh one): each representative's row
in each child, the exit-key shifts, and the model's CSR pattern, which depends on the
children's kernels only through their sparsity patterns and exit keys. A later solve whose
children have the same patterns (the same model with other rewards, when every policy
still reaches the same exits) reuses that pattern and only gathers the new weights and
rewards; otherwise it builds afresh. Either way the model is built and solved in working
arrays kept with the pattern for the next solve (fresh memory costs a page fault per 4 KiB,
which on a busy machine outweighed the solve), and a :class:`SubtaskSolution` keeps only
what builds its model again: its :attr:`~SubtaskSolution.smdp` (and ``child_values``), Q
and C tables are computed on first use, with the same numbers.

Exactness: every value is exact, with or without abstraction. With abstraction, the
conditions are checked on the states reachable from ``mdp.initial``; the active states
outside that scope (gymnasium's Taxi keeps 96 of them: the passenger at its destination,
the taxi elsewhere, where the abstraction is unsafe) are solved again on full states, on
their forward closure, by the same solver without abstraction (on first use of their
values or policy, or at once with ``outside="solve"``; :class:`HierarchySolution`), and
:class:`SolvedPolicy` uses those full-state solutions there. The returned ``values`` are
the exact values of the returned (greedy) policy, within the value-iteration tolerance of
the recursively optimal ones.

The safety check and the abstract state sets (fibers, representatives) are properties of
the model and the graph: they are computed on a cache's first solve (``timings["check"]``)
and reused by later solves of the same graph with the same :class:`HierarchyCache`
(CHIRL's re-solves with learned rewards).

Modules: ``_solve`` (:func:`solve_hierarchy`, the overrides), ``_levels`` (the calling
contexts, children first), ``_build`` (plans, patterns, building a model), ``_batching``
(block-diagonal solves of siblings), ``_evaluation`` (value iteration, the closed-form
split, exact evaluation), ``_outside`` (the full-state pass), ``_results`` (what the solve
returns), ``_cache`` (:class:`HierarchyCache`). The numba kernels are in
:mod:`hmdp.solvers._hkernels`.

References
----------
T. G. Dietterich, "Hierarchical Reinforcement Learning with the MAXQ Value Function
Decomposition", JAIR 13, 227-303, 2000 (sections 3-5).
R. S. Sutton, D. Precup, S. Singh, "Between MDPs and semi-MDPs", Artificial Intelligence
112, 181-211, 1999.
"""

from hmdp.solvers._hierarchy._cache import HierarchyCache
from hmdp.solvers._hierarchy._results import HierarchySolution, SolvedPolicy, SubtaskSolution
from hmdp.solvers._hierarchy._solve import solve_hierarchy

__all__ = ["HierarchyCache", "HierarchySolution", "SolvedPolicy", "SubtaskSolution", "solve_hierarchy"]
