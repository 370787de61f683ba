"""bimrl_minigrid plays like the `minigrid` package, seed for seed, through the
Gymnasium API: the same observations, rewards and flags on every step and the
same layouts after every reset (seeded, and seedless ones continuing the RNG
stream), on seeds the golden fixtures and the parity script never use."""
from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest

import bimrl_minigrid
from conftest import (ALL_IDS, FARAMA_IDS, assert_same_obs, assert_same_state, minigrid_planner,
                      our_env, random_actions, reference_env)

SEEDS = (3000, 3001, 3002)
STEPS = 150


def play_lockstep(env_id, seeds, steps, choose):
    """Steps both envs with the same actions; returns the number of successes."""
    ours, ref = our_env(env_id), reference_env(env_id)
    successes = 0
    for seed in seeds:
        obs_o, info_o = ours.reset(seed=seed)
        obs_r, _ = ref.reset(seed=seed)
        assert_same_obs(obs_o, obs_r, f"{env_id} seed {seed} reset")
        assert_same_state(ours, ref, f"{env_id} seed {seed} reset")
        assert info_o == {}
        actions = random_actions(seed)
        for t in range(1, steps + 1):
            action = choose(ref, next(actions))
            step_o = ours.step(action)
            step_r = ref.step(action)
            where = f"{env_id} seed {seed} t {t} action {action}"
            assert_same_obs(step_o[0], step_r[0], where)
            assert step_o[1] == step_r[1], f"{where}: reward"
            assert isinstance(step_o[1], float)
            assert (step_o[2], step_o[3]) == (step_r[2], step_r[3]), f"{where}: flags"
            if step_o[2] or step_o[3]:
                successes += int(step_o[1] > 0)
                assert_same_obs(ours.reset()[0], ref.reset()[0], f"{where}: seedless reset")
                assert_same_state(ours, ref, f"{where}: seedless reset")
    return successes


@pytest.mark.parametrize("env_id", ALL_IDS)
def test_random_play_matches_minigrid(env_id):
    play_lockstep(env_id, SEEDS, STEPS, lambda ref, random: random)


@pytest.mark.parametrize("env_id", FARAMA_IDS)
def test_planned_play_reaches_the_goal_like_minigrid(env_id):
    """The scripted planner (tools/minigrid_planner.py) reads the reference env and
    reaches what random play does not: goals, unlocks, the KeyCorridor ball."""
    def choose(ref, random):
        planned = minigrid_planner.next_action(ref.unwrapped)
        return random if planned is None else planned

    assert play_lockstep(env_id, (3100, 3101), STEPS, choose) > 0


@pytest.mark.parametrize("env_id", ["MiniGrid-MultiRoom-N4-S5-v1", "MiniGrid-KeyCorridorS3R2-v0",
                                    "MiniGrid-Empty-5x5-v0"])
def test_vector_env_matches_sync_vector_env(env_id):
    n, steps = 4, 300
    ours = bimrl_minigrid.VectorEnv(env_id, n)
    ref = gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n)])
    obs_o, _ = ours.reset(seed=3200)
    obs_r, _ = ref.reset(seed=3200)
    rng = np.random.default_rng(3200)
    ends = 0
    for t in range(steps + 1):
        where = f"{env_id} t {t}"
        assert np.array_equal(obs_o["image"], obs_r["image"]), f"{where}: image"
        assert np.array_equal(obs_o["direction"], obs_r["direction"]), f"{where}: direction"
        assert tuple(obs_o["mission"]) == tuple(obs_r["mission"]), f"{where}: mission"
        actions = rng.integers(0, 7, size=n)
        obs_o, rew_o, term_o, trunc_o, _ = ours.step(actions)
        obs_r, rew_r, term_r, trunc_r, _ = ref.step(actions)
        assert np.array_equal(rew_o, rew_r) and rew_o.dtype == np.float64, f"{where}: rewards"
        assert np.array_equal(term_o, term_r) and np.array_equal(trunc_o, trunc_r), f"{where}: flags"
        ends += int(term_o.sum() + trunc_o.sum())
    assert ends > 0, "the test should cross an autoreset"


def test_vector_env_seeds_each_env_like_single_envs():
    """Env i of VectorEnv(id, n, seed) starts where make(id).reset(seed=seed + i) does."""
    env_id = "MiniGrid-KeyCorridorS3R3-v0"
    obs, _ = bimrl_minigrid.VectorEnv(env_id, 3, seed=3300).reset()
    for i in range(3):
        single, _ = reference_env(env_id).reset(seed=3300 + i)
        assert np.array_equal(obs["image"][i], single["image"])
        assert obs["mission"][i] == single["mission"]


def test_vector_step_writes_into_the_same_arrays():
    envs = bimrl_minigrid.VectorEnv("MiniGrid-DoorKey-5x5-v0", 8, seed=1)
    obs0, _ = envs.reset()
    obs1, rew1, term1, _, _ = envs.step(np.full(8, 2))
    obs2, rew2, term2, _, _ = envs.step([1] * 8)
    assert obs0["image"] is obs1["image"] is obs2["image"]
    assert rew1 is rew2 and term1 is term2
    copying = bimrl_minigrid.VectorEnv("MiniGrid-DoorKey-5x5-v0", 8, seed=1, copy=True)
    a, _ = copying.reset()
    b = copying.step(np.full(8, 2))[0]
    assert a["image"] is not b["image"]


def test_task_wrapper_replays_one_layout_for_n_episodes():
    """episodes_per_task=3: each episode starts as minigrid's reset(seed=task seed);
    the flags come at the task end only; a finished task must be reset."""
    env_id, seed, episodes = "MiniGrid-Empty-5x5-v0", 3400, 3
    ours = bimrl_minigrid.make(env_id, episodes_per_task=episodes)
    ref = reference_env(env_id)
    obs, info = ours.reset(seed=seed)
    assert info == {"episode": 0}
    assert_same_obs(obs, ref.reset(seed=seed)[0], "task start")
    actions = random_actions(seed)
    episode = 0
    for t in range(1, 10_000):
        action = next(actions)
        obs, reward, terminated, truncated, info = ours.step(action)
        ref_obs, ref_reward, ref_term, ref_trunc, _ = ref.step(action)
        assert reward == ref_reward and info["episode"] == episode
        assert info["episode_end"] == (ref_term or ref_trunc)
        if not info["episode_end"]:
            assert_same_obs(obs, ref_obs, f"t {t}")
            assert not (terminated or truncated)
            continue
        episode += 1
        if episode == episodes:
            assert (terminated, truncated) == (ref_term, ref_trunc)
            break
        assert not (terminated or truncated), "inner episode ends are not Gymnasium ends"
        assert_same_obs(info["terminal_observation"], ref_obs, f"t {t} terminal")
        assert_same_obs(obs, ref.reset(seed=seed)[0], f"t {t}: the next episode, same layout")
        assert_same_state(ours, ref, f"t {t}")
    assert episode == episodes
    with pytest.raises(RuntimeError, match="task is over"):
        ours.step(2)
    obs, _ = ours.reset()  # a seedless reset starts a new task
    assert ours.step_count == 0


def test_vector_task_wrapper_autoresets_at_task_ends():
    envs = bimrl_minigrid.VectorEnv("MiniGrid-Empty-5x5-v0", 2, seed=3500, episodes_per_task=2)
    envs.reset()
    task_ends = 0
    saw_inner_end = False
    for _ in range(600):
        _, _, term, trunc, info = envs.step(np.full(2, 2))
        saw_inner_end |= bool((info["episode_end"] & ~(term | trunc)).any())
        assert set(info["episode"].tolist()) <= {0, 1}
        task_ends += int((term | trunc).sum())
    assert saw_inner_end and task_ends >= 2
