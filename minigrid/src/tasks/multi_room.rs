//! `MultiRoomEnv`: a chain of rooms joined by closed doors, the agent in the
//! first and the goal in the last.
//!
//! Quirks reproduced on purpose (they decide the layouts): the entry y is
//! drawn with the width, the bounds check is asymmetric (`ty + sy >= H`
//! rejects), the overlap test skips the previous room, and `place_room`
//! returns true even when none of its children could be placed.

use crate::env::{MiniGridEnv, Mission};
use crate::grid::{Color, DoorState, WorldObj};

const MIN_ROOM_SIZE: i64 = 4;

#[derive(Clone, Copy, Debug)]
struct Room {
    top: (i64, i64),
    size: (i64, i64),
    entry_door: (i64, i64),
}

struct Placer {
    max_size: i64,
    width: i64,
    height: i64,
}

impl Placer {
    /// `_placeRoom`.
    fn place_room(
        &self,
        env: &mut MiniGridEnv,
        num_left: usize,
        rooms: &mut Vec<Room>,
        entry_wall: u8,
        entry: (i64, i64),
    ) -> bool {
        let sx = env.rand_int(MIN_ROOM_SIZE, self.max_size + 1);
        let sy = env.rand_int(MIN_ROOM_SIZE, self.max_size + 1);
        let (tx, ty) = if rooms.is_empty() {
            entry
        } else {
            match entry_wall {
                0 => (entry.0 - sx + 1, env.rand_int(entry.1 - sy + 2, entry.1)),
                1 => (env.rand_int(entry.0 - sx + 2, entry.0), entry.1 - sy + 1),
                2 => (entry.0, env.rand_int(entry.1 - sy + 2, entry.1)),
                _ => (env.rand_int(entry.0 - sx + 2, entry.0), entry.1),
            }
        };
        if tx < 0 || ty < 0 || tx + sx > self.width || ty + sy >= self.height {
            return false;
        }
        let others = &rooms[..rooms.len().saturating_sub(1)];
        for r in others {
            let non_overlap = tx + sx < r.top.0
                || r.top.0 + r.size.0 <= tx
                || ty + sy < r.top.1
                || r.top.1 + r.size.1 <= ty;
            if !non_overlap {
                return false;
            }
        }
        rooms.push(Room {
            top: (tx, ty),
            size: (sx, sy),
            entry_door: entry,
        });
        if num_left == 1 {
            return true;
        }
        for _ in 0..8 {
            // sorted({0, 1, 2, 3} - {entry_wall})
            let walls: Vec<u8> = (0..4).filter(|&w| w != entry_wall).collect();
            let exit_wall = walls[env.rand_int(0, 3) as usize];
            let exit_door = match exit_wall {
                0 => (tx + sx - 1, ty + env.rand_int(1, sy - 1)),
                1 => (tx + env.rand_int(1, sx - 1), ty + sy - 1),
                2 => (tx, ty + env.rand_int(1, sy - 1)),
                _ => (tx + env.rand_int(1, sx - 1), ty),
            };
            if self.place_room(env, num_left - 1, rooms, (exit_wall + 2) % 4, exit_door) {
                break;
            }
        }
        true
    }
}

/// Builds the layout.
pub fn generate(env: &mut MiniGridEnv, min_rooms: usize, max_rooms: usize, max_room_size: usize) {
    let (w, h) = (env.spec().width as i64, env.spec().height as i64);
    let placer = Placer {
        max_size: max_room_size as i64,
        width: w,
        height: h,
    };
    let num_rooms = env.rand_int(min_rooms as i64, max_rooms as i64 + 1) as usize;
    let mut rooms: Vec<Room> = Vec::new();
    while rooms.len() < num_rooms {
        let mut cur = Vec::with_capacity(num_rooms);
        // The reference draws the entry's y with the width too.
        let entry = (env.rand_int(0, w - 2), env.rand_int(0, w - 2));
        placer.place_room(env, num_rooms, &mut cur, 2, entry);
        if cur.len() > rooms.len() {
            rooms = cur;
        }
    }

    let mut prev_color: Option<Color> = None;
    for (idx, room) in rooms.iter().enumerate() {
        let (tx, ty) = (room.top.0 as usize, room.top.1 as usize);
        let (sx, sy) = (room.size.0 as usize, room.size.1 as usize);
        let grid = env.canvas();
        for i in 0..sx {
            grid.set(tx + i, ty, Some(WorldObj::wall()));
            grid.set(tx + i, ty + sy - 1, Some(WorldObj::wall()));
        }
        for j in 0..sy {
            grid.set(tx, ty + j, Some(WorldObj::wall()));
            grid.set(tx + sx - 1, ty + j, Some(WorldObj::wall()));
        }
        if idx > 0 {
            let choices: Vec<Color> = Color::SORTED
                .into_iter()
                .filter(|&c| Some(c) != prev_color)
                .collect();
            let color = choices[env.rand_int(0, choices.len() as i64) as usize];
            let (ex, ey) = (room.entry_door.0 as usize, room.entry_door.1 as usize);
            env.canvas()
                .set(ex, ey, Some(WorldObj::door(color, DoorState::Closed)));
            prev_color = Some(color);
        }
    }
    let first = rooms[0];
    let last = rooms[rooms.len() - 1];
    env.place_agent(first.top, first.size);
    env.place_obj(Some(WorldObj::goal()), last.top, last.size, |_, _| false);
    env.mission = Mission::Fixed("traverse the rooms to get to the goal");
}
