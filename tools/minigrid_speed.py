"""Steps per second of a MiniGrid env through its Python API: the protocol that
`scripts/bench-minigrid.sh` (the reference package against `minigrid bench`) and
`python/bench.py` (the reference against `bimrl_minigrid`) share.

One process, one thread: random actions drawn in advance (numpy, seed 0), the
observation built every step as the API returns it, a reset after every episode
end inside the timed loop. The clock is read every 1,000 steps.
"""
from __future__ import annotations

import time

import numpy as np

ACTIONS = np.random.default_rng(0).integers(0, 7, size=1 << 16).tolist()


def bench(env, seconds: float) -> float:
    """Single-env steps per second of a Gymnasium env over about `seconds`."""
    env.reset(seed=0)
    steps = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(1000):
            _, _, terminated, truncated, _ = env.step(ACTIONS[steps & 0xFFFF])
            steps += 1
            if terminated or truncated:
                env.reset()
        if time.perf_counter() >= deadline:
            return steps / (time.perf_counter() - start)


def bench_vector(envs, seconds: float) -> float:
    """Env steps per second (calls x num_envs) of a Gymnasium vector env; its own
    autoreset handles episode ends."""
    n = envs.num_envs
    batches = np.random.default_rng(0).integers(0, 7, size=(256, n))
    envs.reset(seed=0)
    calls = 0
    start = time.perf_counter()
    deadline = start + seconds
    while True:
        for _ in range(50):
            envs.step(batches[calls & 0xFF])
            calls += 1
        if time.perf_counter() >= deadline:
            return calls * n / (time.perf_counter() - start)
