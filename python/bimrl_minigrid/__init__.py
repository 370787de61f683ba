"""bimrl_minigrid: BIMRL's native MiniGrid engine with the Gymnasium API.

Seed for seed the same layouts, observations, rewards and flags as Farama's
``minigrid`` 3.3.0, stepped in Rust::

    import gymnasium as gym
    import bimrl_minigrid                      # registers "bimrl_minigrid/<id>"

    env = gym.make("bimrl_minigrid/MiniGrid-MultiRoom-N4-S5-v1")
    obs, info = env.reset(seed=7)              # obs: image (7, 7, 3) uint8, direction, mission
    obs, reward, terminated, truncated, info = env.step(2)

    env = bimrl_minigrid.make("MiniGrid-DoorKey-5x5-v0")           # no Gymnasium wrappers
    envs = bimrl_minigrid.VectorEnv("MiniGrid-DoorKey-5x5-v0", 64, seed=0)

Meta-RL tasks (one layout for N episodes, reseeded before each) instead of
episodes: ``episodes_per_task=N`` on ``make``, ``gym.make`` or ``VectorEnv``.
Then ``terminated``/``truncated`` come at the task end only; ``info`` has
``episode`` (index of the step's episode) and ``episode_end``; after an inner
episode end the observation is the next episode's first one and the single env's
``info["terminal_observation"]`` holds the one the episode ended on.
"""
from __future__ import annotations

import string

import gymnasium as gym
import numpy as np
from gymnasium import spaces
from gymnasium.vector import AutoresetMode
from gymnasium.vector.utils import batch_space

from . import _native

__all__ = ["MiniGridEnv", "VectorEnv", "make", "registered_ids", "NAMESPACE"]

NAMESPACE = "bimrl_minigrid"
VIEW_SIZE = _native.view_size()
# The longest mission ("use the key to open the door and then get to the goal")
# has 54 characters; all are lowercase letters and spaces.
MISSION_CHARSET = string.ascii_lowercase + " "
MISSION_MAX_LENGTH = 64


def registered_ids() -> list[str]:
    """Every env id the engine knows (Farama's ids plus the test room SpecZoo-9x9)."""
    return list(_native.registered_ids())


def observation_space() -> spaces.Dict:
    """The single env's observation space (minigrid's, with a Text mission)."""
    return spaces.Dict({
        "image": spaces.Box(0, 255, (VIEW_SIZE, VIEW_SIZE, 3), dtype=np.uint8),
        "direction": spaces.Discrete(4),
        "mission": spaces.Text(MISSION_MAX_LENGTH, min_length=1, charset=MISSION_CHARSET),
    })


class MiniGridEnv(gym.Env):
    """One env as a ``gymnasium.Env``; the engine steps it (``_native.Env``)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, env_id: str, episodes_per_task: int | None = None,
                 render_mode: str | None = None):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', not {render_mode!r}")
        self._core = _native.Env(env_id, episodes_per_task)
        self.env_id = env_id
        self.episodes_per_task = episodes_per_task
        self.render_mode = render_mode
        self.observation_space = observation_space()
        self.action_space = spaces.Discrete(7)
        self.max_steps = self._core.max_steps
        self.width, self.height = self._core.width, self._core.height

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        _check_seed(seed)
        # Seeds self.np_random as Gymnasium expects; the engine keeps its own
        # numpy-exact generator, seeded from the same seed.
        super().reset(seed=seed)
        return self._core.reset(seed)

    def step(self, action):
        return self._core.step(action)

    def render(self):
        """The full grid as an RGB array (height * 32, width * 32, 3)."""
        if self.render_mode == "rgb_array":
            return self._core.render()
        return None

    @property
    def agent_pos(self) -> tuple[int, int]:
        return self._core.agent_pos

    @property
    def agent_dir(self) -> int:
        return self._core.agent_dir

    @property
    def step_count(self) -> int:
        return self._core.step_count

    def grid_encoding(self) -> np.ndarray:
        """``Grid.encode()`` of the full grid, shape (width, height, 3), as minigrid's."""
        return self._core.grid_encoding()


def make(env_id: str, episodes_per_task: int | None = None,
         render_mode: str | None = None) -> MiniGridEnv:
    """The env without Gymnasium's wrappers (``gymnasium.make`` adds its checkers)."""
    return MiniGridEnv(env_id, episodes_per_task=episodes_per_task, render_mode=render_mode)


class VectorEnv(gym.vector.VectorEnv):
    """``num_envs`` envs stepped in one native call, with the GIL released.

    Gymnasium's vector API with next-step autoreset (``AutoresetMode.NEXT_STEP``,
    as ``SyncVectorEnv``): the step after an episode end resets that env (its
    action is ignored; reward 0, flags False). Env ``i``'s first reset uses
    ``seed + i``, later seedless resets continue its RNG stream.

    The results live in numpy arrays allocated once: every ``step`` and ``reset``
    overwrites and returns the same ``image``, ``direction``, reward and flag
    arrays. Copy them to keep them past the next step, or pass ``copy=True``.
    """

    def __init__(self, env_id: str, num_envs: int, seed: int | None = None, *,
                 episodes_per_task: int | None = None, copy: bool = False):
        self._core = _native.VectorEnv(env_id, num_envs, seed, episodes_per_task)
        self.env_id = env_id
        self.num_envs = num_envs
        self.episodes_per_task = episodes_per_task
        self.copy = copy
        self.metadata = {"autoreset_mode": AutoresetMode.NEXT_STEP}
        self.single_observation_space = observation_space()
        self.single_action_space = spaces.Discrete(7)
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        if copy:
            self.step = self._copying_step

    def reset(self, *, seed: int | list[int | None] | None = None, options: dict | None = None):
        if isinstance(seed, (int, np.integer)):
            _check_seed(int(seed) + self.num_envs - 1)
            _check_seed(int(seed))
            super().reset(seed=int(seed))
            seeds = [int(seed) + i for i in range(self.num_envs)]
        elif seed is None:
            seeds = None
        else:
            seeds = [None if s is None else int(s) for s in seed]
            for s in seeds:
                _check_seed(s)
        obs, info = self._core.reset(seeds)
        return (_copied(obs), dict(info)) if self.copy else (obs, info)

    def step(self, actions):
        return self._core.step(actions)

    def _copying_step(self, actions):
        obs, reward, terminated, truncated, info = self._core.step(actions)
        return (_copied(obs), reward.copy(), terminated.copy(), truncated.copy(),
                {k: v.copy() for k, v in info.items()})


def _check_seed(seed) -> None:
    if seed is not None and not (isinstance(seed, (int, np.integer)) and 0 <= seed < 2**64):
        raise ValueError(f"seed must be an integer in [0, 2**64) or None, not {seed!r}")


def _copied(obs: dict) -> dict:
    return {"image": obs["image"].copy(), "direction": obs["direction"].copy(),
            "mission": obs["mission"]}


def _register_all() -> None:
    for env_id in registered_ids():
        gym_id = f"{NAMESPACE}/{env_id}"
        if gym_id not in gym.registry:
            gym.register(id=gym_id, entry_point=f"{__name__}:MiniGridEnv",
                         kwargs={"env_id": env_id})


_register_all()
