//! `SpecZoo-9x9`: the test room of `tools/minigrid_dump.py` holding every object
//! kind, so the dynamics are covered without relying on a generator. The only
//! draw is the agent's start.

use crate::env::{MiniGridEnv, Mission};
use crate::grid::{Color, DoorState, WorldObj};

/// Builds the layout.
pub fn generate(env: &mut MiniGridEnv) {
    let grid = env.canvas();
    grid.wall_rect(0, 0, 9, 9);
    grid.set(2, 2, Some(WorldObj::key(Color::Red)));
    grid.set(4, 2, Some(WorldObj::ball(Color::Blue)));
    let yellow_key = WorldObj::key(Color::Yellow).as_contents();
    grid.set(6, 2, Some(WorldObj::boxed(Color::Green, Some(yellow_key))));
    grid.set(2, 4, Some(WorldObj::boxed(Color::Purple, None)));
    grid.set(4, 4, Some(WorldObj::floor(Color::Blue)));
    grid.set(6, 4, Some(WorldObj::lava()));
    grid.horz_wall(1, 6, 7);
    grid.set(2, 6, Some(WorldObj::door(Color::Red, DoorState::Locked)));
    grid.set(3, 6, Some(WorldObj::door(Color::Green, DoorState::Closed)));
    grid.set(4, 6, Some(WorldObj::door(Color::Yellow, DoorState::Locked)));
    grid.set(6, 6, Some(WorldObj::door(Color::Grey, DoorState::Open)));
    grid.set(2, 7, Some(WorldObj::goal()));
    grid.set(6, 7, Some(WorldObj::ball(Color::Grey)));
    env.place_agent((1, 1), (7, 5));
    env.mission = Mission::Fixed("zoo");
}
