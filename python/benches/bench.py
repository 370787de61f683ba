"""Steps per second of bimrl_minigrid against Farama's minigrid, in one run.

Single env: both through ``gymnasium.make`` (with its checker wrappers), and ours
also bare (``bimrl_minigrid.make``). Vector env: ``bimrl_minigrid.VectorEnv``
against ``gymnasium.vector.SyncVectorEnv`` of ``gymnasium.make`` envs, both with
next-step autoreset. One process, one thread; the protocol is
tools/minigrid_speed.py's (random actions, resets inside the timed loop), best of
``--trials`` trials of ``--seconds`` each.

    scripts/bench-python.sh [--seconds 2] [--trials 3] [--num-envs 64] [--envs ID,ID]
"""
from __future__ import annotations

import argparse
import os
import pathlib
import platform
import sys
import warnings

import gymnasium as gym
import minigrid  # noqa: F401  (registers MiniGrid-*)

import bimrl_minigrid

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[2] / "tools"))
import minigrid_speed  # noqa: E402

warnings.filterwarnings("ignore")

DEFAULT_ENVS = "MiniGrid-MultiRoom-N4-S5-v1,MiniGrid-KeyCorridorS3R2-v0,MiniGrid-DoorKey-5x5-v0"


def best(trials, run):
    return max(run() for _ in range(trials))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=2.0)
    ap.add_argument("--trials", type=int, default=3)
    ap.add_argument("--num-envs", type=int, default=64)
    ap.add_argument("--envs", default=DEFAULT_ENVS)
    a = ap.parse_args()
    secs, trials, n = a.seconds, a.trials, a.num_envs
    print(f"python {platform.python_version()}, minigrid {minigrid.__version__}, "
          f"gymnasium {gym.__version__}; {os.cpu_count()} cores on this machine, one used; "
          f"best of {trials} x {secs:g} s")
    print(f"{'env':30} {'minigrid':>10} {'ours gym.make':>14} {'x':>6} {'ours bare':>11} {'x':>6}"
          f" | {'Sync' + str(n):>9} {'VectorEnv' + str(n):>12} {'x':>6}")
    for env_id in a.envs.split(","):
        ref = best(trials, lambda: minigrid_speed.bench(gym.make(env_id), secs))
        wrapped = best(trials, lambda: minigrid_speed.bench(
            gym.make(f"bimrl_minigrid/{env_id}"), secs))
        bare = best(trials, lambda: minigrid_speed.bench(bimrl_minigrid.make(env_id), secs))
        sync = best(trials, lambda: minigrid_speed.bench_vector(
            gym.vector.SyncVectorEnv([lambda: gym.make(env_id) for _ in range(n)]), secs))
        vec = best(trials, lambda: minigrid_speed.bench_vector(
            bimrl_minigrid.VectorEnv(env_id, n), secs))
        print(f"{env_id:30} {ref:10,.0f} {wrapped:14,.0f} {wrapped / ref:5.0f}x {bare:11,.0f}"
              f" {bare / ref:5.0f}x | {sync:9,.0f} {vec:12,.0f} {vec / sync:5.0f}x", flush=True)
    print("(steps/s; vector columns count env steps: calls x num_envs)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
