"""The Gymnasium contract (the env checker), registration, and clear Python
exceptions for bad ids, actions, seeds and call orders."""
from __future__ import annotations

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import bimrl_minigrid
from conftest import ALL_IDS


@pytest.mark.parametrize("env_id", ["MiniGrid-MultiRoom-N4-S5-v1", "MiniGrid-KeyCorridorS3R1-v0",
                                    "MiniGrid-DoorKey-5x5-v0", "SpecZoo-9x9"])
@pytest.mark.parametrize("episodes_per_task", [None, 4])
def test_env_checker_passes(env_id, episodes_per_task):
    # The checker wants the unwrapped env, and a spec to try other render modes.
    env = gym.make(f"bimrl_minigrid/{env_id}", episodes_per_task=episodes_per_task,
                   render_mode="rgb_array").unwrapped
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        check_env(env)


def test_every_id_is_registered_with_gymnasium():
    assert len(ALL_IDS) == 19
    for env_id in ALL_IDS:
        env = gym.make(f"bimrl_minigrid/{env_id}")
        assert isinstance(env.unwrapped, bimrl_minigrid.MiniGridEnv)
        assert env.unwrapped.env_id == env_id
    env = gym.make("bimrl_minigrid/MiniGrid-MultiRoom-N4-S5-v1", episodes_per_task=4)
    assert env.unwrapped.episodes_per_task == 4


def test_render_shows_the_grid():
    env = bimrl_minigrid.make("MiniGrid-DoorKey-5x5-v0", render_mode="rgb_array")
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (5 * 32, 5 * 32, 3) and frame.dtype == np.uint8
    assert bimrl_minigrid.make("MiniGrid-DoorKey-5x5-v0").render() is None


def test_unknown_ids_are_clear_errors():
    with pytest.raises(ValueError, match="unknown env id.*MiniGrid-Bogus-v0.*MiniGrid-DoorKey-5x5-v0"):
        bimrl_minigrid.make("MiniGrid-Bogus-v0")
    with pytest.raises(ValueError, match="unknown env id"):
        bimrl_minigrid.VectorEnv("MiniGrid-Bogus-v0", 2)
    with pytest.raises(gym.error.NameNotFound):
        gym.make("bimrl_minigrid/MiniGrid-Bogus-v0")


@pytest.mark.parametrize("bad", [7, -1, 100])
def test_out_of_range_actions_are_value_errors(bad):
    env = bimrl_minigrid.make("MiniGrid-Empty-5x5-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match=f"invalid action {bad}: MiniGrid actions are 0..=6"):
        env.step(bad)
    envs = bimrl_minigrid.VectorEnv("MiniGrid-Empty-5x5-v0", 3, seed=0)
    envs.reset()
    with pytest.raises(ValueError, match=f"invalid action {bad}"):
        envs.step(np.array([0, bad, 2]))
    with pytest.raises(ValueError, match=f"invalid action {bad}"):
        envs.step([0, 1, bad])


def test_malformed_actions_are_clear_errors():
    env = bimrl_minigrid.make("MiniGrid-Empty-5x5-v0")
    env.reset(seed=0)
    with pytest.raises(TypeError):
        env.step(2.5)
    env.step(np.int64(2))  # numpy integers are fine
    envs = bimrl_minigrid.VectorEnv("MiniGrid-Empty-5x5-v0", 3, seed=0)
    envs.reset()
    with pytest.raises(ValueError, match="expected 3 actions"):
        envs.step(np.array([0, 1]))
    with pytest.raises(ValueError, match="actions must be 3 integers"):
        envs.step("forward")
    envs.step(np.array([0, 1, 2], dtype=np.int32))  # other integer dtypes are fine


def test_call_order_and_arguments_are_checked():
    with pytest.raises(RuntimeError, match="reset"):
        bimrl_minigrid.make("MiniGrid-Empty-5x5-v0").step(2)
    with pytest.raises(RuntimeError, match="reset"):
        bimrl_minigrid.VectorEnv("MiniGrid-Empty-5x5-v0", 2).step([2, 2])
    with pytest.raises(ValueError, match="num_envs"):
        bimrl_minigrid.VectorEnv("MiniGrid-Empty-5x5-v0", 0)
    with pytest.raises(ValueError, match="episodes_per_task"):
        bimrl_minigrid.make("MiniGrid-Empty-5x5-v0", episodes_per_task=0)
    with pytest.raises(ValueError, match="seed"):
        bimrl_minigrid.make("MiniGrid-Empty-5x5-v0").reset(seed=-1)
    with pytest.raises(ValueError, match="expected 2 seeds"):
        bimrl_minigrid.VectorEnv("MiniGrid-Empty-5x5-v0", 2).reset(seed=[1, 2, 3])
