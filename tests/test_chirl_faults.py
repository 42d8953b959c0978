"""chirl's errors: one hierarchy under CHIRLError, each also the builtin that fits, raised with a message."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

import chirl._errors as errors
from chirl import CHIRL, CHIRLError, ContextError, DemonstrationError
from chirl._demos import _state_index
from chirl._errors import CheckpointError, CHIRLTypeError, ConfigError
from chirl.bench import BenchError
from tests._chirl_helpers import goalnav_demos, goalnav_hierarchy, goalnav_problems

ROOT = Path(__file__).resolve().parent.parent
# every chirl module: each raise is one of chirl's errors (they subclass ValueError / TypeError as fits)
CHECKED = sorted(str(p.relative_to(ROOT)) for p in (ROOT / "chirl").rglob("*.py"))
BUILTINS = {
    "ValueError",
    "TypeError",
    "KeyError",
    "IndexError",
    "RuntimeError",
    "Exception",
    "AssertionError",
}


def test_every_error_class_is_a_chirl_error_and_a_builtin():
    for name in errors.__all__:
        cls = getattr(errors, name)
        assert issubclass(cls, CHIRLError), name
        if cls is not CHIRLError:
            assert issubclass(cls, (ValueError, TypeError)), name
    assert issubclass(CHIRLTypeError, TypeError)
    for cls in (ConfigError, ContextError, DemonstrationError, CheckpointError, BenchError):
        assert issubclass(cls, ValueError)


@pytest.mark.parametrize("module", CHECKED)
def test_no_bare_builtin_raise(module):
    tree = ast.parse((ROOT / module).read_text())
    bare = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Raise) and node.exc is not None:
            exc = node.exc.func if isinstance(node.exc, ast.Call) else node.exc
            if isinstance(exc, ast.Name) and exc.id in BUILTINS:
                bare.append(f"{module}:{node.lineno} raise {exc.id}")
    assert not bare, bare


@pytest.fixture(scope="module")
def goalnav():
    h = goalnav_hierarchy()
    probs = goalnav_problems(h)
    return probs, goalnav_demos(h, probs, n_per_context=1, seed=0)


@pytest.mark.parametrize(
    ("kwargs", "cls", "match"),
    [
        ({"scale": "median"}, ConfigError, r"scale must be 'sum' or 'mean'; got 'median'"),
        ({"lr": -1.0}, ConfigError, r"lr must be a finite number >= 0; got -1.0"),
        ({"l2": float("nan")}, ConfigError, r"l2 must be a finite number >= 0; got nan"),
        ({"contexts_per_epoch": 0}, ConfigError, r"contexts_per_epoch must be None or an int >= 1; got 0"),
        ({"eval_every": -2}, ConfigError, r"eval_every must be an int >= 0; got -2"),
        ({"eval_every": 1.5}, CHIRLTypeError, r"eval_every must be an int >= 0; got 1.5 \(float\)"),
        ({"reward_model": object()}, CHIRLTypeError, r"reward_model must be a torch nn.Module; got object"),
    ],
)
def test_learner_configuration_errors(goalnav, kwargs, cls, match):
    probs, demos = goalnav
    with pytest.raises(cls, match=match):
        CHIRL(probs, demos, **kwargs)


def test_learner_argument_kinds(goalnav):
    probs, demos = goalnav
    with pytest.raises(CHIRLTypeError, match="demonstrations must be Demonstrations; got list"):
        CHIRL(probs, [])
    with pytest.raises(ConfigError, match="at least one leaf problem"):
        CHIRL([], demos)
    learner = CHIRL(probs, demos, eval_every=0)
    for bad, cls in ((-1, ConfigError), ("3", CHIRLTypeError), (None, CHIRLTypeError)):
        with pytest.raises(cls, match="epochs must be an int >= 0"):
            learner.fit(bad, progress=False)


def test_state_index_error_is_a_type_error():
    with pytest.raises(
        CHIRLTypeError, match=r"a state must be an int index or an hmdp State; got 'a'"
    ) as info:
        _state_index("a")
    assert isinstance(info.value, TypeError)


def test_checkpoint_of_a_custom_model_needs_it_again(goalnav, tmp_path):
    import torch

    from chirl import ModularReward

    probs, demos = goalnav
    model = ModularReward(demos.hierarchy, probs[0].features.shape[1], seed=0)
    learner = CHIRL(probs, demos, reward_model=model, eval_every=0)
    learner.fit(1, progress=False, checkpoint=tmp_path)
    with pytest.raises(ConfigError, match="has a custom reward model: pass reward_model="):
        CHIRL.resume(tmp_path, probs, demos)
    again = CHIRL.resume(
        tmp_path, probs, demos, ModularReward(demos.hierarchy, probs[0].features.shape[1], seed=9)
    )
    for x, y in zip(again.model.parameters(), learner.model.parameters(), strict=True):
        assert torch.equal(x, y)
