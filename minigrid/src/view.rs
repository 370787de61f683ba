//! The egocentric 7×7×3 observation with MiniGrid's visibility pass.
//!
//! The reference slices a window out of the grid, rotates it and sweeps a
//! visibility mask over it (`gen_obs_grid`, `Grid.process_vis`). Here the same
//! result comes from a closed form: view cell `(vx, vy)` shows world cell
//! `A + F·(6−vy) + R·(vx−3)` (minigrid-spec.md §2), so no grid is copied.

use super::grid::{Grid, WorldObj, EMPTY, UNSEEN};

/// Side of the square view (`agent_view_size`; 7 for every registered env).
pub const VIEW_SIZE: usize = 7;
/// Bytes in one observation image.
pub const IMAGE_LEN: usize = VIEW_SIZE * VIEW_SIZE * 3;

/// Unit vectors of the four directions: east, south, west, north.
pub const DIR_TO_VEC: [(i32, i32); 4] = [(1, 0), (0, 1), (-1, 0), (0, -1)];

/// One observation: `image[(vx * 7 + vy) * 3 + c]` (the reference's
/// `[vx][vy][c]` in C order) and the agent's direction (0..4).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Observation {
    /// `[7][7][3]` object/colour/state codes, flattened.
    pub image: [u8; IMAGE_LEN],
    /// Agent direction: 0 east, 1 south, 2 west, 3 north.
    pub direction: u8,
}

impl Default for Observation {
    fn default() -> Self {
        Observation {
            image: [0; IMAGE_LEN],
            direction: 0,
        }
    }
}

impl Observation {
    /// The code triple at view cell `(vx, vy)`.
    #[inline]
    pub fn cell(&self, vx: usize, vy: usize) -> [u8; 3] {
        let i = (vx * VIEW_SIZE + vy) * 3;
        [self.image[i], self.image[i + 1], self.image[i + 2]]
    }

    /// The image as nested `[vx][vy][c]` vectors (the reference's layout).
    pub fn image_nested(&self) -> Vec<Vec<[u8; 3]>> {
        (0..VIEW_SIZE)
            .map(|vx| (0..VIEW_SIZE).map(|vy| self.cell(vx, vy)).collect())
            .collect()
    }
}

/// The world cell that view cell `(vx, vy)` shows.
#[inline]
pub fn view_to_world(agent: (i32, i32), dir: u8, vx: usize, vy: usize) -> (i32, i32) {
    let (fx, fy) = DIR_TO_VEC[dir as usize & 3];
    let (rx, ry) = (-fy, fx);
    let fwd = 6 - vy as i32;
    let side = vx as i32 - 3;
    (
        agent.0 + fx * fwd + rx * side,
        agent.1 + fy * fwd + ry * side,
    )
}

/// Builds the observation and the visibility mask (`mask[vx * 7 + vy]`).
///
/// `see_through_walls` skips the visibility pass (Empty-* envs). The agent's
/// own cell always shows what it carries, or an empty cell.
pub fn observe(
    grid: &Grid,
    agent: (i32, i32),
    dir: u8,
    carrying: Option<WorldObj>,
    see_through_walls: bool,
    out: &mut Observation,
    mask_out: Option<&mut [bool; VIEW_SIZE * VIEW_SIZE]>,
) {
    const N: usize = VIEW_SIZE;
    // [7 * 7] codes and see-through flags of the view window.
    let mut codes = [[0u8; 3]; N * N];
    let mut clear = [false; N * N];
    let (fx, fy) = DIR_TO_VEC[dir as usize & 3];
    let (rx, ry) = (-fy, fx);
    for vx in 0..N {
        let side = vx as i32 - 3;
        let bx = agent.0 + rx * side;
        let by = agent.1 + ry * side;
        for vy in 0..N {
            let fwd = 6 - vy as i32;
            let wx = bx + fx * fwd;
            let wy = by + fy * fwd;
            let idx = vx * N + vy;
            if grid.in_bounds(wx, wy) {
                match grid.get(wx as usize, wy as usize) {
                    None => {
                        codes[idx] = EMPTY;
                        clear[idx] = true;
                    }
                    Some(obj) => {
                        codes[idx] = obj.encode();
                        clear[idx] = obj.see_behind();
                    }
                }
            } else {
                codes[idx] = WorldObj::wall().encode();
                clear[idx] = false;
            }
        }
    }

    let mut mask = [true; N * N];
    if !see_through_walls {
        mask = [false; N * N];
        mask[3 * N + 6] = true;
        for j in (0..N).rev() {
            for i in 0..N - 1 {
                if !mask[i * N + j] || !clear[i * N + j] {
                    continue;
                }
                mask[(i + 1) * N + j] = true;
                if j > 0 {
                    mask[(i + 1) * N + j - 1] = true;
                    mask[i * N + j - 1] = true;
                }
            }
            for i in (1..N).rev() {
                if !mask[i * N + j] || !clear[i * N + j] {
                    continue;
                }
                mask[(i - 1) * N + j] = true;
                if j > 0 {
                    mask[(i - 1) * N + j - 1] = true;
                    mask[i * N + j - 1] = true;
                }
            }
        }
    }

    codes[3 * N + 6] = carrying.map_or(EMPTY, |o| o.encode());
    for idx in 0..N * N {
        let code = if mask[idx] { codes[idx] } else { UNSEEN };
        out.image[idx * 3..idx * 3 + 3].copy_from_slice(&code);
    }
    out.direction = dir;
    if let Some(m) = mask_out {
        *m = mask;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn agent_sits_at_bottom_centre_facing_up_the_view() {
        // Facing east from (3, 3): forward runs toward vy = 0, right toward vx = 6.
        assert_eq!(view_to_world((3, 3), 0, 3, 6), (3, 3));
        assert_eq!(view_to_world((3, 3), 0, 3, 5), (4, 3));
        assert_eq!(view_to_world((3, 3), 0, 4, 6), (3, 4));
        // Facing north: right is east.
        assert_eq!(view_to_world((3, 3), 3, 4, 6), (4, 3));
        assert_eq!(view_to_world((3, 3), 3, 3, 0), (3, -3));
    }

    #[test]
    fn walls_block_the_view_but_are_shown() {
        let mut grid = Grid::new(9, 9);
        grid.wall_rect(0, 0, 9, 9);
        grid.vert_wall(5, 1, 7);
        let mut obs = Observation::default();
        let mut mask = [false; 49];
        observe(&grid, (2, 4), 0, None, false, &mut obs, Some(&mut mask));
        // Three cells ahead is the wall at x = 5: visible, and nothing past it.
        assert_eq!(obs.cell(3, 3), [2, 5, 0]);
        assert_eq!(obs.cell(3, 2), UNSEEN);
        assert!(!mask[3 * 7 + 2]);
        assert_eq!(obs.cell(3, 6), EMPTY);
        // With see-through walls everything is visible (out-of-grid = wall).
        observe(&grid, (2, 4), 0, None, true, &mut obs, None);
        assert_eq!(obs.cell(3, 2), [1, 0, 0]);
        assert_eq!(obs.cell(3, 0), [2, 5, 0]);
    }
}
