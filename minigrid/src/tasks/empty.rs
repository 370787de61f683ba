//! `EmptyEnv`: border walls, goal in the bottom-right corner, agent at (1, 1)
//! facing east. No RNG draws at all.

use crate::env::{MiniGridEnv, Mission};
use crate::grid::WorldObj;

/// Builds the layout.
pub fn generate(env: &mut MiniGridEnv) {
    let (w, h) = (env.spec().width, env.spec().height);
    let grid = env.canvas();
    grid.wall_rect(0, 0, w, h);
    grid.set(w - 2, h - 2, Some(WorldObj::goal()));
    env.agent_pos = (1, 1);
    env.agent_dir = 0;
    env.mission = Mission::Fixed("get to the green goal square");
}
