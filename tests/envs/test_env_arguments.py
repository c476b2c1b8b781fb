"""Issue 16 item 6 (Python API): the envs' bad arguments raise ConfigError naming the argument."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from factories import make_scenario
from rectify.envs.gym_env import TargetReplayEnv
from rectify.errors import ActionError, ConfigError


@pytest.fixture(scope="module")
def scenarios():
    return [make_scenario(scenario_id=f"s{i}") for i in range(2)]


@pytest.mark.parametrize("kwargs,name", [
    ({"scenarios": "abc"}, "scenarios"),
    ({"render_size": ("a", "b")}, "render_size"),
    ({"render_size": (0, 10)}, "render_size"),
    ({"h_step": "2"}, "h_step"),
    ({"h_step": True}, "h_step"),
    ({"num_modes": 2.0}, "num_modes"),
    ({"mode_selection": "bogus"}, "mode_selection"),
    ({"detach": "yes"}, "detach"),
    ({"device": "bogus"}, "device"),
    ({"observation": {"bogus": 1}}, "observation"),
    ({"agents": "bogus"}, "agents"),
    ({"agents": None}, "agents"),
])
def test_gym_constructor_names_the_bad_argument(scenarios, kwargs, name):
    kwargs = {"scenarios": scenarios, **kwargs}
    with pytest.raises(ConfigError, match=name):
        TargetReplayEnv(**kwargs)


def test_gym_negative_stride_action_is_valid(scenarios):
    env = TargetReplayEnv(scenarios=scenarios)
    _, info = env.reset(seed=0)
    scores = np.linspace(0.1, 0.5, 5).astype(np.float32)
    traj = np.broadcast_to(info["gt_future"], (5, 12, 2)).astype(np.float32).copy()
    obs, reward, *_ = env.step({"trajectories": traj[::-1], "scores": scores[::-1]})
    assert env.observation_space.contains(obs) and np.isfinite(reward)


def test_gym_ragged_lists_are_an_action_error(scenarios):
    env = TargetReplayEnv(scenarios=scenarios)
    env.reset(seed=0)
    with pytest.raises(ActionError, match="rectangular"):
        env.step({"trajectories": [[1.0], [1.0, 2.0]], "scores": [0.2] * 5})


@pytest.mark.parametrize("kwargs,name", [
    ({"batch_size": 2.0}, "batch_size"), ({"batch_size": [2, 2]}, "batch_size"), ({"batch_size": "2"}, "batch_size"),
    ({"seed": 2**70}, "seed"), ({"seed": -1}, "seed"), ({"seed": 1.5}, "seed"), ({"h_step": "2"}, "h_step"),
])
def test_torch_constructor_names_the_bad_argument(scenarios, kwargs, name):
    from rectify.envs.torch_env import TargetReplayTorchEnv

    with pytest.raises(ConfigError, match=name):
        TargetReplayTorchEnv(**{"scenarios": scenarios, **kwargs})


@pytest.mark.parametrize("index,message", [
    (torch.tensor([[0, 1, 0], [1, 0, 1]]), "shape"), (torch.tensor([0.0, 1.0]), "integer"),
    (torch.tensor([0, 5]), "lie in"),
])
def test_torch_reset_scenario_index_is_checked(scenarios, index, message):
    from rectify.envs.torch_env import TargetReplayTorchEnv
    from tensordict import TensorDict

    env = TargetReplayTorchEnv(batch_size=2, scenarios=scenarios)
    with pytest.raises(ConfigError, match=message):
        env.reset(TensorDict({"scenario_index": index}, batch_size=[2]))
    with pytest.raises(ConfigError, match="seed"):
        env.set_seed(2**70)
