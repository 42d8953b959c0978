"""Starting numba's threading layer keeps the OpenMP thread count that torch shares."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from hmdp.solvers import max_threads

pytest.importorskip("torch")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# torch's count is set and read (which sets up torch's OpenMP state), then a model above
# PARALLEL_MIN_STATES is solved on 2 threads: the solve starts numba's threading layer. With
# "no-restore" the restore is disabled, which shows the reset the solvers prevent
_SCRIPT = """
import sys
import numpy as np
import scipy.sparse as sp
import torch

torch.set_num_threads(1)
assert torch.get_num_threads() == 1
from hmdp import TabularMDP
from hmdp.solvers import _openmp, value_iteration

if sys.argv[1] == "no-restore":
    _openmp._runtime = lambda: None
S = 30_000
s = np.arange(S)
succ = np.stack([(s + 1) % S, (s + 7) % S], 1).ravel()
T = sp.csr_matrix((np.ones(2 * S), (np.arange(2 * S), succ)))
if sys.argv[2] == "hmdp":
    res = value_iteration(TabularMDP(T, np.stack([s % 5, s % 3], 1).astype(float), 0.9), n_threads=2)
    assert res.iterations > 1
else:  # chirl.roads' grid soft VI launches its parallel kernels outside hmdp's solvers
    from chirl.roads import soft_value_iteration

    assert soft_value_iteration(-np.ones((4, 8, 8)), 0.9).iterations > 1
print(torch.get_num_threads())
"""


def _torch_threads_after_solve(mode: str, solver: str) -> int:
    out = subprocess.run(
        [sys.executable, "-c", _SCRIPT, mode, solver], capture_output=True, text=True, check=True, cwd=ROOT
    )
    return int(out.stdout.split()[-1])


@pytest.mark.skipif(max_threads() < 2, reason="on one core numba's layer sets one thread: nothing to reset")
@pytest.mark.parametrize("solver", ["hmdp", "roads"])
def test_first_parallel_solve_keeps_torchs_thread_count(solver):
    assert _torch_threads_after_solve("no-restore", solver) == 2  # numba's layer start resets it
    assert _torch_threads_after_solve("restore", solver) == 1
