"""A scripted MiniGrid solver for the reference dumps (`minigrid_dump.py --policy planner`).

Random play never reaches a MultiRoom goal or a KeyCorridor ball, so the parity check
and the golden fixtures would never see those rewards. This planner reads the env's
full state before every step and returns one action that makes progress, or None when
it finds none. It keeps no memory between calls, so noise actions (the dump mixes some
in) and any state the env reaches are handled by re-planning from scratch.

How it chooses:

1. The target is the mission's object ("pick up the C T": face it, then pick it up)
   or the goal square (stand on it).
2. `route` runs Dijkstra over poses (x, y, direction) with turns and forward moves;
   a closed door costs one extra step (toggle first), a locked one is passable only
   with the matching key in hand. When a route exists, the planner follows it.
3. Otherwise a relaxed route may also cross locked doors and movable objects, at a
   high cost. Its first obstacle becomes a sub-target: fetch the key of that door's
   colour, or pick up the object in the way. Sub-targets nest a few levels deep.
4. Picking something up needs empty hands: once the target can be reached without
   what it carries (a key is kept until its door is open), the planner drops it on
   the nearest free cell that leaves the target reachable (for a sub-target: a cell
   that is no articulation point of the walkable area), so a drop never walls it in.

Ties break by a fixed neighbour order and insertion count, so the actions depend on the
state alone: the dump is deterministic.
"""
from __future__ import annotations

import heapq
import re

LEFT, RIGHT, FORWARD, PICKUP, DROP, TOGGLE = 0, 1, 2, 3, 4, 5
DIRECTIONS = ((1, 0), (0, 1), (-1, 0), (0, -1))
FETCH_MISSION = re.compile(r"pick up the (\w+) (\w+)")

# Cost of crossing an obstacle in the relaxed search: larger than any detour in the
# largest registered grid (16x16), so a relaxed route crosses one only when it must.
OBSTACLE_COST = 1000
MAX_SUBTARGETS = 3
WALKABLE = ("goal", "floor", "door")


def next_action(env):
    """One action towards the mission, or None."""
    target = mission_target(env)
    if target is None:
        return None
    carrying = env.carrying
    if target.kind == "face" and carrying is not None and \
            (carrying.type, carrying.color) == target.want:
        return PICKUP  # KeyCorridor counts a pickup while holding the ball
    return pursue(env, target, 0)


class Target:
    """Where the agent must get: `face` one of `cells` (to pick it up) or `reach` one."""

    def __init__(self, kind, cells, want=None):
        self.kind, self.cells, self.want = kind, frozenset(cells), want

    def met(self, pose):
        x, y, d = pose
        if self.kind == "reach":
            return (x, y) in self.cells
        dx, dy = DIRECTIONS[d]
        return (x + dx, y + dy) in self.cells


def cells_of(env, kind, color=None):
    return [(x, y) for x in range(env.width) for y in range(env.height)
            if (o := env.grid.get(x, y)) is not None and o.type == kind
            and (color is None or o.color == color)]


def mission_target(env):
    fetch = FETCH_MISSION.match(env.mission or "")
    if fetch:
        color, kind = fetch.groups()
        cells = cells_of(env, kind, color)
        return Target("face", cells, (kind, color)) if cells else None
    goals = cells_of(env, "goal")
    return Target("reach", goals) if goals else None


def pose_of(env):
    return int(env.agent_pos[0]), int(env.agent_pos[1]), int(env.agent_dir)


def step_cost(obj, carrying, relaxed):
    """(cost, obstacle) of moving into a cell holding obj, or None if impassable.
    The obstacle is what a relaxed route had to cross: ("door", colour) or ("object",)."""
    if obj is None or obj.type in ("goal", "floor"):
        return 1, None
    if obj.type == "door":
        if obj.is_open:
            return 1, None
        if not obj.is_locked:
            return 2, None
        if carrying is not None and carrying.type == "key" and carrying.color == obj.color:
            return 2, None
        return (OBSTACLE_COST, ("door", obj.color)) if relaxed else None
    if obj.type in ("key", "ball", "box"):
        return (OBSTACLE_COST, ("object",)) if relaxed else None
    return None  # walls, lava


def explore(env, start, carrying, relaxed=False, stop=None, blocked=None):
    """Dijkstra from start. Returns (goal pose or None, dist, parent), where
    parent[pose] = (previous pose, action, obstacle crossed, cell entered).
    `blocked` is a free cell to treat as impassable (a drop being considered)."""
    dist, parent = {start: 0}, {}
    heap, pushed = [(0, 0, start)], 1
    while heap:
        cost, _, pose = heapq.heappop(heap)
        if cost > dist[pose]:
            continue
        if stop is not None and stop(pose):
            return pose, dist, parent
        x, y, d = pose
        dx, dy = DIRECTIONS[d]
        moves = []
        fx, fy = x + dx, y + dy
        if 0 <= fx < env.width and 0 <= fy < env.height and (fx, fy) != blocked:
            entered = step_cost(env.grid.get(fx, fy), carrying, relaxed)
            if entered is not None:
                moves.append((FORWARD, (fx, fy, d), entered[0], entered[1], (fx, fy)))
        moves.append((LEFT, (x, y, (d - 1) % 4), 1, None, None))
        moves.append((RIGHT, (x, y, (d + 1) % 4), 1, None, None))
        for action, nxt, w, obstacle, cell in moves:
            if cost + w < dist.get(nxt, float("inf")):
                dist[nxt] = cost + w
                parent[nxt] = (pose, action, obstacle, cell)
                heapq.heappush(heap, (cost + w, pushed, nxt))
                pushed += 1
    return None, dist, parent


def path_to(parent, start, pose):
    """The edges (action, obstacle, cell) from start to pose."""
    edges = []
    while pose != start:
        prev, action, obstacle, cell = parent[pose]
        edges.append((action, obstacle, cell))
        pose = prev
    edges.reverse()
    return edges


def first_move(env, edges):
    action, _, cell = edges[0]
    if action == FORWARD:
        door = env.grid.get(*cell)
        if door is not None and door.type == "door" and not door.is_open:
            return TOGGLE  # open (or unlock with the key in hand) before walking in
    return action


def pursue(env, target, depth):
    if depth > MAX_SUBTARGETS:
        return None
    start = pose_of(env)
    if target.kind == "face" and env.carrying is not None:
        # Hands must be empty to pick up. Drop what is carried as soon as the
        # target can be reached without it (a key is kept until its door is open).
        free_handed, _, _ = explore(env, start, None, stop=target.met)
        if free_handed is not None:
            return drop_nearby(env, target, depth)
    goal, _, parent = explore(env, start, env.carrying, stop=target.met)
    if goal is not None:
        edges = path_to(parent, start, goal)
        if edges:
            return first_move(env, edges)
        if target.kind == "face":
            return PICKUP if env.carrying is None else drop_nearby(env, target, depth)
        return None
    goal, _, parent = explore(env, start, env.carrying, relaxed=True, stop=target.met)
    if goal is None:
        return None
    for _, obstacle, cell in path_to(parent, start, goal):
        if obstacle is None:
            continue
        if obstacle[0] == "door":
            keys = cells_of(env, "key", obstacle[1])
            return pursue(env, Target("face", keys), depth + 1) if keys else None
        return pursue(env, Target("face", [cell]), depth + 1)
    return None


def walkable_area(env, blocked=None):
    """Cells reachable on foot from the agent (doors count as walkable: they open),
    4-connected, optionally with one more cell blocked."""
    start = (int(env.agent_pos[0]), int(env.agent_pos[1]))
    seen, todo = {start}, [start]
    while todo:
        x, y = todo.pop()
        for dx, dy in DIRECTIONS:
            c = (x + dx, y + dy)
            if c in seen or c == blocked or not (0 <= c[0] < env.width and 0 <= c[1] < env.height):
                continue
            o = env.grid.get(*c)
            if o is None or o.type in WALKABLE:
                seen.add(c)
                todo.append(c)
    return seen


def drop_nearby(env, target, depth):
    """Walk to a pose facing a free cell where the carried object blocks nothing that
    matters, and drop it there. For the mission's own target: the drop that gets the
    agent to the target soonest (walk + drop + the rest of the way with the cell
    blocked). For a sub-target, whose detour may lead anywhere: the nearest cell that
    is no articulation point of the walkable area. Failing both, the nearest free cell."""
    start = pose_of(env)
    _, dist, parent = explore(env, start, env.carrying)
    area = walkable_area(env) if depth > 0 else None
    best, fallback, seen = None, None, set()
    for pose in sorted(dist, key=lambda p: (dist[p], p)):
        x, y, d = pose
        cell = (x + DIRECTIONS[d][0], y + DIRECTIONS[d][1])
        if cell in seen or not (0 <= cell[0] < env.width and 0 <= cell[1] < env.height):
            continue
        seen.add(cell)
        if env.grid.get(*cell) is not None:
            continue
        fallback = fallback or pose
        if depth > 0:
            if len(walkable_area(env, blocked=cell)) == len(area) - 1:
                best = (0, pose)
                break
            continue
        if best is not None and dist[pose] >= best[0]:
            break  # no later drop can be sooner: the rest of the way costs >= 0
        reached, rest, _ = explore(env, pose, None, stop=target.met, blocked=cell)
        if reached is not None:
            total = dist[pose] + 1 + rest[reached]
            if best is None or total < best[0]:
                best = (total, pose)
    pose = best[1] if best is not None else fallback
    if pose is None:
        return None
    return DROP if pose == start else first_move(env, path_to(parent, start, pose))
