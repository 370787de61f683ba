"""Shared helpers of the bimrl_minigrid tests: the reference envs (the real
`minigrid` package, and the SpecZoo test room of tools/minigrid_dump.py), the
SplitMix64 action stream and the scripted planner from tools/."""
from __future__ import annotations

import pathlib
import sys
import warnings

import gymnasium as gym
import minigrid  # noqa: F401  (registers MiniGrid-*)
import numpy as np

import bimrl_minigrid

TOOLS = pathlib.Path(__file__).resolve().parents[2] / "tools"
sys.path.insert(0, str(TOOLS))

import minigrid_dump  # noqa: E402
import minigrid_planner  # noqa: E402

warnings.filterwarnings("ignore", module="gymnasium")

ZOO = minigrid_dump.ZOO_ID
ALL_IDS = bimrl_minigrid.registered_ids()
FARAMA_IDS = [i for i in ALL_IDS if i != ZOO]


def reference_env(env_id: str):
    """The real package's env, as users make it (SpecZoo: the dump tool's class)."""
    return minigrid_dump.SpecZoo() if env_id == ZOO else gym.make(env_id)


def our_env(env_id: str, **kwargs):
    return gym.make(f"{bimrl_minigrid.NAMESPACE}/{env_id}", **kwargs)


def random_actions(seed: int):
    """The dump's SplitMix64 stream as actions."""
    for out in minigrid_dump.splitmix64(seed):
        yield minigrid_dump.ACTION_TABLE[out % 20]


def assert_same_obs(ours, ref, where: str):
    assert np.array_equal(ours["image"], ref["image"]), f"{where}: image"
    assert ours["image"].dtype == np.uint8 and ours["image"].shape == (7, 7, 3), where
    assert int(ours["direction"]) == int(ref["direction"]), f"{where}: direction"
    assert ours["mission"] == ref["mission"], f"{where}: mission"


def assert_same_state(ours_env, ref_env, where: str):
    ours, ref = ours_env.unwrapped, ref_env.unwrapped
    assert np.array_equal(ours.grid_encoding(), ref.grid.encode()), f"{where}: grid"
    assert tuple(ours.agent_pos) == tuple(int(v) for v in ref.agent_pos), f"{where}: agent_pos"
    assert ours.agent_dir == int(ref.agent_dir), f"{where}: agent_dir"
