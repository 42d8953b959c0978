"""hmdp.envs: any TabularMDP as a gymnasium Env, checked against gymnasium's own Taxi-v4."""

from __future__ import annotations

import subprocess
import sys
import warnings

import numpy as np
import pytest

from hmdp import ExecutionError, ModelError, ModelTypeError, TabularMDP

gym = pytest.importorskip("gymnasium")

from gymnasium.utils.env_checker import check_env  # noqa: E402

from hmdp.envs import TabularEnv, make_env  # noqa: E402


@pytest.fixture(scope="module")
def taxi_mdp() -> TabularMDP:
    return TabularMDP.from_gymnasium(gym.make("Taxi-v4"), gamma=0.95)


@pytest.fixture(scope="module")
def rainy_mdp() -> TabularMDP:
    return TabularMDP.from_gymnasium(gym.make("Taxi-v4", is_rainy=True), gamma=0.95)


def _chain(n: int = 4) -> TabularMDP:
    """0 - 1 - ... - n-1 (terminal); actions left/right; 'jump' unavailable except in state 0."""
    S, A = n, 3
    P = np.zeros((A, S, S))
    for s in range(S):
        P[0, s, max(s - 1, 0)] = 1.0
        P[1, s, min(s + 1, S - 1)] = 1.0
        P[2, s, S - 1] = 1.0
    R = np.full((S, A), -1.0)
    avail = np.ones((S, A), dtype=bool)
    avail[1:, 2] = False
    term = np.zeros(S, dtype=bool)
    term[-1] = True
    return TabularMDP.from_arrays(
        P, R, 0.9, terminal=term, initial=np.eye(S)[0], available=avail, actions=["left", "right", "jump"]
    )


def test_spaces_and_types(taxi_mdp: TabularMDP) -> None:
    env = make_env(taxi_mdp)
    assert isinstance(env, TabularEnv) and isinstance(env, gym.Env)
    assert env.observation_space == gym.spaces.Discrete(500)
    assert env.action_space == gym.spaces.Discrete(6)
    obs, info = env.reset(seed=3)
    assert isinstance(obs, int) and env.observation_space.contains(obs)
    assert info["state"] == taxi_mdp.space.state(obs)
    assert info["action_mask"].dtype == np.int8 and info["action_mask"].shape == (6,)


def test_check_env_passes(taxi_mdp: TabularMDP) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any gymnasium checker warning fails the test
        warnings.filterwarnings("ignore", message=".*not having a spec.*")
        check_env(make_env(taxi_mdp, max_episode_steps=200))
        check_env(make_env(taxi_mdp, render_mode="ansi"))
        check_env(make_env(_chain(), invalid_action="stay"))


@pytest.mark.parametrize("seed", [0, 1, 7, 123])
def test_matches_gymnasium_taxi_step_by_step(taxi_mdp: TabularMDP, seed: int) -> None:
    """Same seed and same actions: identical observations, rewards, termination, truncation."""
    ours = make_env(taxi_mdp, max_episode_steps=200)
    theirs = gym.make("Taxi-v4")
    o1, _ = ours.reset(seed=seed)
    o2, _ = theirs.reset(seed=seed)
    assert o1 == o2  # same start distribution sampled by the same rule
    rng = np.random.default_rng(seed)
    steps = 0
    for _ in range(600):
        a = int(rng.integers(6))
        r1 = ours.step(a)
        r2 = theirs.step(a)
        steps += 1
        assert r1[0] == r2[0] and r1[1] == r2[1] and r1[2] == r2[2] and r1[3] == r2[3], (steps, r1, r2)
        if r1[2] or r1[3]:
            o1, _ = ours.reset(seed=seed + steps)
            o2, _ = theirs.reset(seed=seed + steps)
            assert o1 == o2
    assert steps == 600


def test_reset_distribution_matches_initial(taxi_mdp: TabularMDP) -> None:
    env = make_env(taxi_mdp)
    gym_env = gym.make("Taxi-v4")
    starts = [env.reset(seed=k)[0] for k in range(300)]
    assert starts == [gym_env.reset(seed=k)[0] for k in range(300)]
    assert all(taxi_mdp.initial[s] > 0 for s in starts)
    assert len(set(starts)) > 150  # spread over the 300 start states


def test_rainy_taxi_transition_frequencies(rainy_mdp: TabularMDP) -> None:
    """Empirical successor frequencies of env.step equal gymnasium's P within 5 sigma."""
    u = gym.make("Taxi-v4", is_rainy=True).unwrapped
    env = make_env(rainy_mdp)
    n = 4000
    for s, a in [(222, 0), (137, 1), (61, 2), (333, 3)]:
        ref: dict[int, float] = {}
        for p, s2, _, _ in u.P[s][a]:
            ref[int(s2)] = ref.get(int(s2), 0.0) + p
        env.reset(seed=s)
        counts: dict[int, int] = {}
        for _ in range(n):
            env.reset(options={"state": s})
            s2, r, *_ = env.step(a)
            counts[s2] = counts.get(s2, 0) + 1
            assert r == -1.0
        assert set(counts) <= set(ref)
        for s2, p in ref.items():
            f = counts.get(s2, 0) / n
            assert abs(f - p) <= 5 * np.sqrt(p * (1 - p) / n) + 1e-12, (s, a, s2, f, p)


def test_truncation_and_termination() -> None:
    mdp = _chain(4)
    env = make_env(mdp, max_episode_steps=3)
    obs, _ = env.reset(seed=0)
    assert obs == 0
    out = [env.step(0) for _ in range(3)]  # keep pressing left: never terminal
    assert [o[3] for o in out] == [False, False, True]
    assert [o[2] for o in out] == [False, False, False]
    env.reset()
    rewards = []
    for a in (1, 1, 1):
        obs, r, term, trunc, _ = env.step(a)
        rewards.append(r)
    assert obs == 3 and term and not trunc  # terminated wins over truncation on the same step
    assert rewards == [-1.0, -1.0, -1.0]
    with pytest.raises(ExecutionError, match="terminal state 3"):
        env.step(0)


def test_reset_from_given_state_and_render() -> None:
    mdp = _chain(4)
    env = make_env(mdp, render_mode="ansi")
    assert env.render() == "(not reset)\n"
    obs, _ = env.reset(options={"state": 2})
    assert obs == 2 and env.state == mdp.space.state(2)
    env.step("left")
    assert env.render() == "State(state=1)  (left)\n"


def test_bad_actions_raise() -> None:
    env = make_env(_chain(4))
    with pytest.raises(ExecutionError, match="before reset"):
        env.step(0)
    env.reset(seed=0)
    env.step(1)  # to state 1, where 'jump' is unavailable
    with pytest.raises(ModelError, match=r"'jump' is not available in state 1.*available: left, right"):
        env.step(2)
    with pytest.raises(ModelError, match="out of range"):
        env.step(5)
    with pytest.raises(ModelTypeError, match="must be an int"):
        env.step(1.5)
    with pytest.raises(ModelError, match="unknown action 'up'"):
        env.step("up")
    stay = make_env(_chain(4), invalid_action="stay", invalid_reward=-5.0)
    stay.reset(options={"state": 1})
    assert stay.step(2)[:3] == (1, -5.0, False)
    np.testing.assert_array_equal(stay.action_masks(), [True, True, False])


def test_bad_configuration_raises(taxi_mdp: TabularMDP) -> None:
    with pytest.raises(ModelTypeError, match="needs a TabularMDP"):
        make_env("taxi")  # type: ignore[arg-type]
    with pytest.raises(ModelError, match="max_episode_steps must be >= 1"):
        make_env(taxi_mdp, max_episode_steps=0)
    with pytest.raises(ModelError, match="invalid_action"):
        make_env(taxi_mdp, invalid_action="ignore")
    with pytest.raises(ModelError, match="render_mode"):
        make_env(taxi_mdp, render_mode="human")


def test_same_seed_same_episode(rainy_mdp: TabularMDP) -> None:
    def run(seed: int) -> list[tuple[int, float]]:
        env = make_env(rainy_mdp, max_episode_steps=50)
        env.reset(seed=seed)
        env.action_space.seed(seed)
        out = []
        while True:
            obs, r, term, trunc, _ = env.step(env.action_space.sample())
            out.append((obs, r))
            if term or trunc:
                return out

    assert run(5) == run(5)
    assert run(5) != run(6)


def test_hmdp_envs_imports_without_gymnasium() -> None:
    code = (
        "import sys; sys.modules['gymnasium'] = None\n"
        "import hmdp, hmdp.envs\n"
        "from hmdp import TabularMDP\n"
        "import numpy as np\n"
        "m = TabularMDP.from_arrays(np.ones((1, 2, 2)) / 2, np.zeros((2, 1)), 0.9)\n"
        "try:\n"
        "    hmdp.envs.make_env(m)\n"
        "except ImportError as e:\n"
        "    print('ImportError:', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "ImportError: hmdp.envs needs gymnasium" in out.stdout, out.stderr


def test_our_taxi_domain_as_env_matches_gymnasium() -> None:
    """hmdp.domains.taxi at size 5 is Taxi-v4 state for state: so is its environment."""
    from hmdp.domains import taxi

    ours = make_env(taxi.make(size=5, terminals=4).mdp, max_episode_steps=200)
    theirs = gym.make("Taxi-v4")
    rng = np.random.default_rng(0)
    for episode in range(5):
        assert ours.reset(seed=episode)[0] == theirs.reset(seed=episode)[0]
        for _ in range(200):
            a = int(rng.integers(6))
            r1, r2 = ours.step(a), theirs.step(a)
            assert r1[:4] == r2[:4]
            if r1[2] or r1[3]:
                break


def test_large_domain_env_steps_in_constant_time() -> None:
    import time

    from hmdp.domains import taxi

    mdp = taxi.make(size=20, terminals=8, slip=0.2).mdp  # 20 x 20 x 9 x 8 = 28,800 states
    env = make_env(mdp, max_episode_steps=1000)
    env.reset(seed=0)
    env.action_space.seed(0)
    t0 = time.perf_counter()
    n = 0
    while n < 2000:
        _, _, term, trunc, _ = env.step(env.action_space.sample())
        n += 1
        if term or trunc:
            env.reset()
    assert (time.perf_counter() - t0) / n < 2e-3  # per step, far below a pass over the states


# ---- registered environments ----------------------------------------------------------------
def _successors(mdp: TabularMDP, s: int, a: int) -> dict[int, float]:
    T = mdp.transitions
    row = s * mdp.n_actions + a
    lo, hi = T.indptr[row], T.indptr[row + 1]
    out: dict[int, float] = {}
    for k, p in zip(T.indices[lo:hi].tolist(), T.data[lo:hi].tolist(), strict=True):
        out[k] = out.get(k, 0.0) + p
    return out


def _check_against_model(env: gym.Env, mdp: TabularMDP, steps: int = 300) -> None:
    """Every sampled transition lies in the model's successors, with its probability and reward."""
    s, info = env.reset(seed=0)
    assert mdp.initial[s] > 0 and info["state"] == mdp.space.state(s)
    env.action_space.seed(0)
    for _ in range(steps):
        a = int(env.action_space.sample())
        s2, r, term, trunc, info = env.step(a)
        succ = _successors(mdp, s, a)
        assert s2 in succ, (s, a, s2, succ)
        assert info["prob"] == pytest.approx(succ[s2])
        assert r == pytest.approx(mdp.rewards[s, a])
        assert term == bool(mdp.terminal[s2])
        s = s2
        if term or trunc:
            s, _ = env.reset()


def test_registered_taxi_has_a_spec_and_follows_the_model() -> None:
    import hmdp.envs
    from hmdp.domains import taxi

    assert "hmdp/Taxi-v0" in gym.registry and set(hmdp.envs.ENV_IDS) <= set(gym.registry)
    env = gym.make("hmdp/Taxi-v0", size=10, terminals=6, slip=0.2, rules="dietterich")
    assert env.spec is not None and env.spec.id == "hmdp/Taxi-v0"
    assert env.spec.namespace == "hmdp" and env.spec.max_episode_steps == 200
    assert env.spec.kwargs == {"size": 10, "terminals": 6, "slip": 0.2, "rules": "dietterich"}
    assert env.observation_space == gym.spaces.Discrete(10 * 10 * 7 * 6)
    mdp = env.unwrapped.mdp
    ref = taxi.make_mdp(10, 6, 0.2, rules="dietterich")
    assert (mdp.transitions != ref.transitions).nnz == 0 and np.array_equal(mdp.rewards, ref.rewards)
    _check_against_model(env, ref)


def test_registered_taxi_truncates_at_200_and_defaults_to_gymnasium_taxi() -> None:
    env = gym.make("hmdp/Taxi-v0")
    theirs = gym.make("Taxi-v4")
    assert env.reset(seed=4)[0] == theirs.reset(seed=4)[0]
    for t in range(200):
        r1, r2 = env.step(0), theirs.step(0)  # south forever: never delivers
        assert r1[:4] == r2[:4]
        assert r1[3] is (t == 199)


def test_registered_goalnav_and_jctnav() -> None:
    from hmdp.domains import goalnav, jctnav

    env = gym.make("hmdp/GoalNav-v0", size=6, episode_end="landmark")
    assert env.spec is not None and env.spec.id == "hmdp/GoalNav-v0"
    _check_against_model(env, goalnav.make_mdp(size=6, episode_end="landmark"))
    env = gym.make("hmdp/JctNav-v0", context="LS/TL", seed=3)
    assert env.spec is not None and env.spec.id == "hmdp/JctNav-v0"
    ref = jctnav.make(seed=3).mdp_for("LS/TL")
    assert np.array_equal(env.unwrapped.mdp.initial, ref.initial)
    _check_against_model(env, ref)


def test_registration_is_idempotent_and_make_can_import_the_module() -> None:
    from hmdp.envs import register_envs

    assert register_envs() == []  # already registered on import
    env = gym.make("hmdp.envs:hmdp/GoalNav-v0")
    assert env.spec is not None and env.spec.id == "hmdp/GoalNav-v0"


def test_registered_env_passes_gymnasium_checker() -> None:
    env = gym.make("hmdp/Taxi-v0", size=6, disable_env_checker=True)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env.unwrapped)


def test_registration_on_plain_import() -> None:
    code = (
        "import gymnasium, hmdp.envs\n"
        "env = gymnasium.make('hmdp/Taxi-v0', size=10)\n"
        "assert env.spec.id == 'hmdp/Taxi-v0'\n"
        "print(env.observation_space.n)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "2000"


def test_reset_into_a_terminal_state_and_non_finite_invalid_reward_are_refused(taxi_mdp: TabularMDP) -> None:
    env = make_env(taxi_mdp)
    term = int(np.flatnonzero(taxi_mdp.terminal)[0])
    with pytest.raises(ExecutionError, match=f"state {term} .* is terminal; an episode cannot start there"):
        env.reset(options={"state": term})
    live = int(np.flatnonzero(~taxi_mdp.terminal)[0])
    assert env.reset(options={"state": live})[0] == live
    for bad in (float("nan"), float("inf")):
        with pytest.raises(ModelError, match="invalid_reward must be finite"):
            make_env(taxi_mdp, invalid_action="stay", invalid_reward=bad)
