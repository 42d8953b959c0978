"""imitation 1.0.1's side of ``benchmarks/irl.py``: tabular MCE IRL iterations, timed.

Run by ``benchmarks/irl.py`` with the interpreter of ``.venv-imitation/`` (imitation pins
gymnasium 0.29, so it cannot share our virtual environment)::

    .venv-imitation/bin/python benchmarks/_imitation_side.py --data GRID.npz --out RESULT.npz --threads 1

It reads one grid written by ``irl.py`` (successor form, true reward, start distribution,
horizon, demonstration trajectories, initial reward weights, learning rate, iteration count),
builds seals' ``TabularModelPOMDP`` (one-hot observations) and imitation's ``MCEIRL`` with a
linear ``BasicRewardNet`` (``hid_sizes=[]``, float64, loaded with the given weights), then runs
``MCEIRL._train_step`` (one iteration: reward forward, ``mce_partition_fh``,
``mce_occupancy_measures``, ``loss.backward()``, Adam step) ``iterations`` times, timing each.
It also times ``mce_partition_fh`` (backward pass) and ``mce_occupancy_measures`` with the
policy given (forward pass) on their own, and writes the first iteration's V, pi, D, Dcum, the
demonstrations' occupancy and the reward-net gradient, for the cross-check on our side.
Thread counts are set by the caller through the environment (OMP/OPENBLAS/MKL_NUM_THREADS)
before numpy loads; torch's intra-op threads are set here.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--component-repeats", type=int, default=3)
    parser.add_argument("--full-arrays", action="store_true", help="also write V, pi and D of every step")
    args = parser.parse_args(argv)

    import gymnasium
    import imitation
    import seals
    import torch as th
    from imitation.algorithms import mce_irl
    from imitation.data import types
    from imitation.rewards import reward_nets
    from seals import base_envs

    th.set_num_threads(args.threads)
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from gridworld import GridWorld, dense_transitions

    d = np.load(args.data)
    n = int(d["n"])
    grid = GridWorld(
        n=n,
        slip=float(d["slip"]),
        horizon=int(d["horizon"]),
        successors=d["successors"],
        probabilities=d["probabilities"],
        reward=d["reward"],
        initial=d["initial"],
    )
    S, H = grid.n_states, grid.horizon
    T = dense_transitions(grid)
    env = base_envs.TabularModelPOMDP(
        transition_matrix=T,
        observation_matrix=np.eye(S, dtype=np.float64),
        reward_matrix=grid.reward,
        horizon=H,
        initial_state_dist=grid.initial,
    )
    states, actions = d["demo_states"], d["demo_actions"]
    trajs = [
        types.Trajectory(obs=states[i], acts=actions[i], infos=None, terminal=True)
        for i in range(states.shape[0])
    ]
    net = reward_nets.BasicRewardNet(
        env.observation_space,
        env.action_space,
        use_action=False,
        use_next_state=False,
        use_done=False,
        hid_sizes=[],
    ).double()
    (linear,) = [m for m in net.modules() if isinstance(m, th.nn.Linear)]
    with th.no_grad():
        linear.weight.copy_(th.as_tensor(d["init_weight"]).reshape(1, S))
        linear.bias.copy_(th.as_tensor(d["init_bias"]).reshape(1))
    algo = mce_irl.MCEIRL(
        trajs,
        env,
        net,
        optimizer_cls=th.optim.Adam,
        optimizer_kwargs={"lr": float(d["lr"])},
        discount=1.0,
        log_interval=None,
        rng=np.random.default_rng(0),
    )
    obs_mat = th.as_tensor(env.observation_matrix, dtype=net.dtype, device=net.device)
    out: dict[str, np.ndarray] = {"demo_om": np.asarray(algo.demo_state_om, dtype=np.float64)}

    # the first iteration's quantities (before any step), for the cross-check
    r0 = mce_irl.squeeze_r(net(obs_mat, None, None, None)).detach().cpu().numpy()
    V, _, pi = mce_irl.mce_partition_fh(env, reward=r0)
    D, Dcum = mce_irl.mce_occupancy_measures(env, reward=r0, pi=pi)
    out.update(r0=r0, V0=V[0], pi0=pi[0], Dcum=Dcum)
    if args.full_arrays:
        out.update(V=V, pi=pi, D=D)

    iterations = int(d["iterations"])
    times = np.empty(iterations)
    cpu = np.empty(iterations)
    with th.enable_grad():
        net.train()
        for k in range(iterations):
            t0, c0 = time.perf_counter(), time.process_time()
            algo._train_step(obs_mat)
            times[k], cpu[k] = time.perf_counter() - t0, time.process_time() - c0
            if k == 0:
                out["grad_weight"] = linear.weight.grad.detach().cpu().numpy().reshape(S).copy()
                out["grad_bias"] = linear.bias.grad.detach().cpu().numpy().reshape(1).copy()
    out["times_iteration"] = times
    out["cpu_iteration"] = cpu  # process CPU time (all threads): robust to other processes' load
    out["learned_reward"] = mce_irl.squeeze_r(net(obs_mat, None, None, None)).detach().cpu().numpy()

    t_back = np.empty(args.component_repeats)
    t_fwd = np.empty(args.component_repeats)
    r = out["learned_reward"]
    for k in range(args.component_repeats):
        t0 = time.perf_counter()
        _, _, pi = mce_irl.mce_partition_fh(env, reward=r)
        t_back[k] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mce_irl.mce_occupancy_measures(env, reward=r, pi=pi)
        t_fwd[k] = time.perf_counter() - t0
    out["times_backward"] = t_back
    out["times_forward"] = t_fwd
    versions = {
        "imitation": imitation.__version__,
        "seals": getattr(seals, "__version__", "?"),
        "gymnasium": gymnasium.__version__,
        "torch": th.__version__,
        "numpy": np.__version__,
        "torch_threads": th.get_num_threads(),
    }
    out["versions"] = np.array(json.dumps(versions))
    np.savez(args.out, **out)  # type: ignore[arg-type]  # numpy's stub wants positional arrays
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
