//! `DoorKeyEnv`: a vertical wall splits the room; the agent and a yellow key
//! start on the left, a locked yellow door leads to the goal on the right.

use crate::env::{MiniGridEnv, Mission};
use crate::grid::{Color, DoorState, WorldObj};

/// Builds the layout.
pub fn generate(env: &mut MiniGridEnv) {
    let (w, h) = (env.spec().width, env.spec().height);
    let grid = env.canvas();
    grid.wall_rect(0, 0, w, h);
    grid.set(w - 2, h - 2, Some(WorldObj::goal()));
    // For 5x5 this span holds one value and draws nothing.
    let split = env.rand_int(2, w as i64 - 2);
    env.canvas().vert_wall(split as usize, 0, h);
    env.place_agent((0, 0), (split, h as i64));
    let door_y = env.rand_int(1, h as i64 - 2);
    env.canvas().set(
        split as usize,
        door_y as usize,
        Some(WorldObj::door(Color::Yellow, DoorState::Locked)),
    );
    env.place_obj(
        Some(WorldObj::key(Color::Yellow)),
        (0, 0),
        (split, h as i64),
        |_, _| false,
    );
    env.mission = Mission::Fixed("use the key to open the door and then get to the goal");
}
