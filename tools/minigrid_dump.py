#!/usr/bin/env python3
"""Reference trajectories of the real Farama `minigrid` package, as JSON lines.

This is the project's own reference-dump tool: `scripts/check-minigrid-parity.sh`
diffs its output against `minigrid replay` record for record, and
`scripts/gen-fixtures.sh` makes the committed golden fixtures with it. Run it with
the reference venv's python (`$BIMRL_REF_VENV`, made by `scripts/setup.sh`: minigrid
3.3.0, gymnasium 1.4.0, numpy 2.4.6).

What it plays, per env id and seed:

    reset(seed=seed)                     -> a "reset" record, reset_kind "seed"
    for t in 1..=steps:
        step(policy's action)            -> a "step" record
        after terminated or truncated:
            reset()  (no seed: the env's numpy Generator goes on with its stream)
                                         -> a "reset" record, reset_kind "continue"

Policies (`--policy`):

- `random` (the default): SplitMix64 seeded with `seed ^ 0x9E3779B97F4A7C15`, one
  output per step, action `ACTION_TABLE[out % 20]` (weights 3,3,6,2,2,3,1 over the
  seven actions). The Rust side regenerates these actions from the seed, so its
  output must equal this file byte for byte, meta line included.
- `planner`: the scripted solver of `minigrid_planner.py`, which reaches what random
  play never does (MultiRoom and DoorKey goals, KeyCorridor unlock and ball pickup).
  The same SplitMix64 output is drawn every step; when `(out >> 32) % 100` is below
  `--noise-pct`, or when the planner has no move, the step takes the random action.
  A port replays the recorded `action` fields (`minigrid replay --actions`).

The record format is the contract with `minigrid replay`
(`minigrid/src/bin/minigrid/records.rs`): the same keys in the same order, compact
separators, `grid` and `image` as `[x][y][object, colour, state]`.

Output: `<env_id>.jsonl.gz` per env in `--out`, and `index.json` with per-env counts
(episodes, terminated, truncated, successes, records). A one-line summary per env goes
to stdout.

    $BIMRL_REF_VENV/bin/python tools/minigrid_dump.py --out DIR --seeds 0-19 --steps 200 \\
        [--envs ID,ID] [--zoo-seeds 0-199] [--policy random|planner] [--noise-pct 10]
"""
from __future__ import annotations

import argparse
import gzip
import json
import os
import sys
import warnings

import gymnasium as gym
import numpy as np

import minigrid
from minigrid.core.grid import Grid
from minigrid.core.mission import MissionSpace
from minigrid.core.world_object import Ball, Box, Door, Floor, Goal, Key, Lava
from minigrid.minigrid_env import MiniGridEnv

import minigrid_planner

warnings.filterwarnings("ignore")

ZOO_ID = "SpecZoo-9x9"

# How often each action appears in the 20-entry table the random policy indexes.
ACTION_WEIGHTS = (3, 3, 6, 2, 2, 3, 1)
ACTION_TABLE = [action for action, weight in enumerate(ACTION_WEIGHTS) for _ in range(weight)]
RANDOM_ACTIONS = "SplitMix64(seed ^ 0x9E3779B97F4A7C15); ACTION_TABLE[out % 20]"
GRID_LAYOUT = "grid[x][y] = [object_idx, color_idx, state]"

MASK64 = 0xFFFF_FFFF_FFFF_FFFF
GOLDEN_GAMMA = 0x9E37_79B9_7F4A_7C15


def splitmix64(seed: int):
    """The action stream: an endless generator of SplitMix64 outputs."""
    state = (seed ^ GOLDEN_GAMMA) & MASK64
    while True:
        state = (state + GOLDEN_GAMMA) & MASK64
        z = state
        z = ((z ^ (z >> 30)) * 0xBF58_476D_1CE4_E5B9) & MASK64
        z = ((z ^ (z >> 27)) * 0x94D0_49BB_1331_11EB) & MASK64
        yield z ^ (z >> 31)


class SpecZoo(MiniGridEnv):
    """The test room of every object kind (minigrid-spec.md section 5.6): a fixed
    9x9 layout whose only random draw is the agent's start pose."""

    def __init__(self):
        super().__init__(mission_space=MissionSpace(mission_func=lambda: "zoo"),
                         grid_size=9, max_steps=150, see_through_walls=False)

    def _gen_grid(self, width, height):
        self.grid = Grid(width, height)
        self.grid.wall_rect(0, 0, width, height)
        self.grid.horz_wall(1, 6, 7)
        objects = {
            (2, 2): Key("red"), (4, 2): Ball("blue"),
            (6, 2): Box("green", contains=Key("yellow")), (2, 4): Box("purple"),
            (4, 4): Floor("blue"), (6, 4): Lava(),
            (2, 6): Door("red", is_locked=True), (3, 6): Door("green"),
            (4, 6): Door("yellow", is_locked=True), (6, 6): Door("grey", is_open=True),
            (2, 7): Goal(), (6, 7): Ball("grey"),
        }
        for (x, y), obj in objects.items():
            self.put_obj(obj, x, y)
        self.place_agent(top=(1, 1), size=(7, 5))
        self.mission = "zoo"


def make_env(env_id: str) -> MiniGridEnv:
    """The unwrapped env: records read its full state, which wrappers hide."""
    return SpecZoo() if env_id == ZOO_ID else gym.make(env_id).unwrapped


def encode(obj):
    return None if obj is None else [int(v) for v in obj.encode()]


class Recorder:
    """Writes one env's records and keeps its counts."""

    def __init__(self, path: str, env: MiniGridEnv):
        self.file = gzip.open(path, "wt", encoding="utf-8")
        self.env = env
        self.counts = {"episodes": 0, "terminated": 0, "truncated": 0, "success": 0,
                       "records": 0}
        self.grid = None

    def write(self, record: dict):
        self.file.write(json.dumps(record, separators=(",", ":")) + "\n")
        self.counts["records"] += 1

    def reset(self, obs, seed: int, kind: str, t: int):
        env = self.env
        self.grid = env.grid.encode().tolist()
        boxes = [[x, y, encode(env.grid.get(x, y).contains)]
                 for y in range(env.height) for x in range(env.width)
                 if env.grid.get(x, y) is not None and env.grid.get(x, y).type == "box"]
        self.counts["episodes"] += 1
        self.write({"type": "reset", "seed": seed, "reset_kind": kind, "t": t,
                    "grid": self.grid, "agent_pos": [int(v) for v in env.agent_pos],
                    "agent_dir": int(env.agent_dir), "carrying": encode(env.carrying),
                    "box_contents": boxes, "mission": obs["mission"],
                    "image": obs["image"].tolist(), "direction": int(obs["direction"])})

    def step(self, seed: int, t: int, action: int, obs, reward, terminated, truncated):
        env = self.env
        grid = env.grid.encode().tolist()
        changes = [[x, y, *grid[x][y]] for x in range(env.width) for y in range(env.height)
                   if grid[x][y] != self.grid[x][y]]
        self.grid = grid
        self.write({"type": "step", "seed": seed, "t": t, "step_count": int(env.step_count),
                    "action": action, "image": obs["image"].tolist(),
                    "direction": int(obs["direction"]), "reward": float(reward),
                    "terminated": bool(terminated), "truncated": bool(truncated),
                    "agent_pos": [int(v) for v in env.agent_pos],
                    "carrying": encode(env.carrying), "grid_changes": changes})
        if terminated or truncated:
            self.counts["terminated"] += int(terminated)
            self.counts["truncated"] += int(truncated)
            self.counts["success"] += int(reward > 0)

    def close(self):
        self.file.close()


def meta_record(env_id: str, env: MiniGridEnv, seeds, steps: int, policy: str, noise_pct: int):
    meta = {"type": "meta", "env_id": env_id, "width": env.width, "height": env.height,
            "max_steps": env.max_steps, "see_through_walls": env.see_through_walls,
            "agent_view_size": env.agent_view_size, "seeds": seeds, "steps": steps,
            "minigrid": minigrid.__version__, "gymnasium": gym.__version__,
            "numpy": np.__version__, "actions": RANDOM_ACTIONS,
            "action_table": ACTION_TABLE, "grid_layout": GRID_LAYOUT}
    if policy == "planner":
        meta["actions"] = ("scripted planner (tools/minigrid_planner.py); out = SplitMix64("
                           "seed ^ 0x9E3779B97F4A7C15) per step, ACTION_TABLE[out % 20] when "
                           "(out >> 32) % 100 < noise_pct or the planner has no move; "
                           "replay the recorded actions")
        meta["policy"] = "planner"
        meta["noise_pct"] = noise_pct
    return meta


def dump_env(env_id: str, seeds, steps: int, out_dir: str, policy: str, noise_pct: int) -> dict:
    env = make_env(env_id)
    rec = Recorder(os.path.join(out_dir, env_id + ".jsonl.gz"), env)
    rec.write(meta_record(env_id, env, seeds, steps, policy, noise_pct))
    planned = 0
    for seed in seeds:
        obs, _ = env.reset(seed=seed)
        rec.reset(obs, seed, "seed", 0)
        stream = splitmix64(seed)
        for t in range(1, steps + 1):
            out = next(stream)
            action = ACTION_TABLE[out % 20]
            if policy == "planner" and (out >> 32) % 100 >= noise_pct:
                move = minigrid_planner.next_action(env)
                if move is not None:
                    action = move
                    planned += 1
            obs, reward, terminated, truncated, _ = env.step(action)
            rec.step(seed, t, action, obs, reward, terminated, truncated)
            if terminated or truncated:
                obs, _ = env.reset()
                rec.reset(obs, seed, "continue", t)
    rec.close()
    counts = dict(rec.counts)
    if policy == "planner":
        counts["planned_actions"] = planned
    return counts


def seed_list(text: str) -> list[int]:
    """"0-19", "3", "0-4,9" -> the seeds, in order."""
    seeds = []
    for part in text.split(","):
        first, _, last = part.partition("-")
        seeds.extend(range(int(first), int(last or first) + 1))
    return seeds


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output folder (created)")
    ap.add_argument("--envs", required=True, help="comma-separated env ids (SpecZoo-9x9 too)")
    ap.add_argument("--seeds", default="0-19", help="seeds, e.g. 0-19 or 1,5,9-12")
    ap.add_argument("--zoo-seeds", help="seeds for SpecZoo-9x9 (default: --seeds)")
    ap.add_argument("--steps", type=int, default=200, help="steps per seed")
    ap.add_argument("--policy", choices=["random", "planner"], default="random")
    ap.add_argument("--noise-pct", type=int, default=10,
                    help="planner: percent of steps that take the random action")
    args = ap.parse_args(argv)
    if not 0 <= args.noise_pct <= 100:
        ap.error("--noise-pct must be in 0..100")
    seeds = seed_list(args.seeds)
    zoo_seeds = seed_list(args.zoo_seeds) if args.zoo_seeds else seeds
    os.makedirs(args.out, exist_ok=True)
    index = {"tool": "tools/minigrid_dump.py", "minigrid": minigrid.__version__,
             "gymnasium": gym.__version__, "numpy": np.__version__,
             "python": sys.version.split()[0], "policy": args.policy, "seeds": seeds,
             "steps": args.steps, "envs": {}}
    if args.policy == "planner":
        index["noise_pct"] = args.noise_pct
    for env_id in args.envs.split(","):
        env_seeds = zoo_seeds if env_id == ZOO_ID else seeds
        counts = dump_env(env_id, env_seeds, args.steps, args.out, args.policy, args.noise_pct)
        index["envs"][env_id] = counts
        print(env_id, json.dumps(counts), flush=True)
    with open(os.path.join(args.out, "index.json"), "w") as f:
        json.dump(index, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
