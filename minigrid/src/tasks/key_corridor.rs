//! `KeyCorridorEnv` on the `RoomGrid` base (3 columns of rooms): a hallway in
//! the middle column, a ball behind a locked door on the right, its key in a
//! room on the left, and random doors until every room is reachable.

use crate::env::{MiniGridEnv, Mission};
use crate::grid::{Color, DoorState, ObjectKind, WorldObj};

const NUM_COLS: usize = 3;

/// A room of the `RoomGrid`; `doors[k]` is true for a door or a removed wall
/// (the reference stores the Door object or `True`; only truthiness is read).
#[derive(Clone, Copy, Debug, Default)]
struct Room {
    top: (i64, i64),
    door_pos: [Option<(i64, i64)>; 4],
    doors: [bool; 4],
    neighbors: [Option<(usize, usize)>; 4],
    locked: bool,
}

struct RoomGrid {
    room_size: i64,
    num_rows: usize,
    rooms: Vec<Room>,
}

impl RoomGrid {
    fn room(&mut self, i: usize, j: usize) -> &mut Room {
        &mut self.rooms[j * NUM_COLS + i]
    }

    /// `RoomGrid._gen_grid`: walls, then door slots in row-major order.
    fn new(env: &mut MiniGridEnv, room_size: usize, num_rows: usize) -> RoomGrid {
        let rs = room_size as i64;
        let mut rg = RoomGrid {
            room_size: rs,
            num_rows,
            rooms: Vec::new(),
        };
        for j in 0..num_rows {
            for i in 0..NUM_COLS {
                let top = (i as i64 * (rs - 1), j as i64 * (rs - 1));
                rg.rooms.push(Room {
                    top,
                    ..Room::default()
                });
                env.canvas()
                    .wall_rect(top.0 as usize, top.1 as usize, room_size, room_size);
            }
        }
        for j in 0..num_rows {
            for i in 0..NUM_COLS {
                let top = rg.room(i, j).top;
                let (x_l, y_l) = (top.0 + 1, top.1 + 1);
                let (x_m, y_m) = (top.0 + rs - 1, top.1 + rs - 1);
                if i < NUM_COLS - 1 {
                    let y = env.rand_int(y_l, y_m);
                    let room = rg.room(i, j);
                    room.neighbors[0] = Some((i + 1, j));
                    room.door_pos[0] = Some((x_m, y));
                }
                if j < num_rows - 1 {
                    let x = env.rand_int(x_l, x_m);
                    let room = rg.room(i, j);
                    room.neighbors[1] = Some((i, j + 1));
                    room.door_pos[1] = Some((x, y_m));
                }
                if i > 0 {
                    let pos = rg.room(i - 1, j).door_pos[0];
                    let room = rg.room(i, j);
                    room.neighbors[2] = Some((i - 1, j));
                    room.door_pos[2] = pos;
                }
                if j > 0 {
                    let pos = rg.room(i, j - 1).door_pos[1];
                    let room = rg.room(i, j);
                    room.neighbors[3] = Some((i, j - 1));
                    room.door_pos[3] = pos;
                }
            }
        }
        // A temporary pose: later placements reject it and measure from it.
        env.agent_pos = (
            ((NUM_COLS / 2) as i64 * (rs - 1) + rs / 2) as i32,
            ((num_rows / 2) as i64 * (rs - 1) + rs / 2) as i32,
        );
        env.agent_dir = 0;
        rg
    }

    /// `add_door(i, j, k, color, locked)` with k, colour and lock given.
    fn add_door(
        &mut self,
        env: &mut MiniGridEnv,
        i: usize,
        j: usize,
        k: usize,
        color: Color,
        locked: bool,
    ) {
        let room = self.room(i, j);
        room.locked = locked;
        let pos = room.door_pos[k].expect("door slot exists");
        let (ni, nj) = room.neighbors[k].expect("door slot has a neighbour");
        room.doors[k] = true;
        self.room(ni, nj).doors[(k + 2) % 4] = true;
        let state = if locked {
            DoorState::Locked
        } else {
            DoorState::Closed
        };
        env.canvas().set(
            pos.0 as usize,
            pos.1 as usize,
            Some(WorldObj::door(color, state)),
        );
    }

    /// `remove_wall(i, j, 3)`: opens the wall above room (i, j).
    fn remove_wall_up(&mut self, env: &mut MiniGridEnv, i: usize, j: usize) {
        let top = self.room(i, j).top;
        for k in 1..self.room_size - 1 {
            env.canvas().set((top.0 + k) as usize, top.1 as usize, None);
        }
        self.room(i, j).doors[3] = true;
        self.room(i, j - 1).doors[1] = true;
    }

    /// `place_in_room(i, j, obj)`: anywhere in the room's rectangle, not next
    /// to the agent's (temporary) position.
    fn place_in_room(&mut self, env: &mut MiniGridEnv, i: usize, j: usize, obj: WorldObj) {
        let top = self.room(i, j).top;
        let size = (self.room_size, self.room_size);
        env.place_obj(Some(obj), top, size, |env, (x, y)| {
            let (ax, ay) = env.agent_pos;
            (i64::from(ax) - x).abs() + (i64::from(ay) - y).abs() < 2
        });
    }

    /// `RoomGrid.place_agent(i, j)`: retried until the agent faces empty space
    /// or a wall (every retry draws a position and a direction again).
    fn place_agent(&mut self, env: &mut MiniGridEnv, i: usize, j: usize) {
        let top = self.room(i, j).top;
        loop {
            env.place_agent(top, (self.room_size, self.room_size));
            let (fx, fy) = env.front_pos();
            match env.grid.get(fx as usize, fy as usize) {
                None => break,
                Some(obj) if obj.kind == ObjectKind::Wall => break,
                Some(_) => {}
            }
        }
    }

    /// `connect_all()`: random doors until every room is reachable from the
    /// agent's room.
    fn connect_all(&mut self, env: &mut MiniGridEnv) {
        let rs1 = self.room_size - 1;
        let start = (
            (i64::from(env.agent_pos.0) / rs1) as usize,
            (i64::from(env.agent_pos.1) / rs1) as usize,
        );
        let total = self.num_rows * NUM_COLS;
        let mut iterations = 0;
        loop {
            assert!(iterations <= 5000, "connect_all failed");
            iterations += 1;
            if self.reachable(start) == total {
                break;
            }
            let i = env.rand_int(0, NUM_COLS as i64) as usize;
            let j = env.rand_int(0, self.num_rows as i64) as usize;
            let k = env.rand_int(0, 4) as usize;
            let room = *self.room(i, j);
            if room.door_pos[k].is_none() || room.doors[k] {
                continue;
            }
            let Some((ni, nj)) = room.neighbors[k] else {
                continue;
            };
            if room.locked || self.room(ni, nj).locked {
                continue;
            }
            let color = Color::SORTED[env.rand_int(0, 6) as usize];
            self.add_door(env, i, j, k, color, false);
        }
    }

    fn reachable(&mut self, start: (usize, usize)) -> usize {
        let mut seen = vec![false; self.rooms.len()];
        let mut stack = vec![start];
        let mut count = 0;
        while let Some((i, j)) = stack.pop() {
            let idx = j * NUM_COLS + i;
            if seen[idx] {
                continue;
            }
            seen[idx] = true;
            count += 1;
            let room = self.rooms[idx];
            for k in 0..4 {
                if room.doors[k] {
                    if let Some(n) = room.neighbors[k] {
                        stack.push(n);
                    }
                }
            }
        }
        count
    }
}

/// Builds the layout.
pub fn generate(env: &mut MiniGridEnv, room_size: usize, num_rows: usize) {
    let mut rg = RoomGrid::new(env, room_size, num_rows);
    for j in 1..num_rows {
        rg.remove_wall_up(env, 1, j);
    }
    let room_idx = env.rand_int(0, num_rows as i64) as usize;
    let door_color = env.rand_color();
    rg.add_door(env, 2, room_idx, 2, door_color, true);
    let ball_color = env.rand_color();
    let ball = WorldObj {
        is_target: true,
        ..WorldObj::ball(ball_color)
    };
    rg.place_in_room(env, 2, room_idx, ball);
    // The key's row is drawn before its placement (argument evaluation order).
    let key_row = env.rand_int(0, num_rows as i64) as usize;
    rg.place_in_room(env, 0, key_row, WorldObj::key(door_color));
    rg.place_agent(env, 1, num_rows / 2);
    rg.connect_all(env);
    env.mission = Mission::PickUp(ball_color, ObjectKind::Ball);
}
