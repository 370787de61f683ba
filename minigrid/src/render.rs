//! Pixel rendering of the full grid and of the agent's 7×7 view, in the
//! reference's visual language (tile shapes from `minigrid/core/world_object.py`
//! `render`), for people to look at. Produces raw RGB; encoding to PNG is the
//! caller's business.

use super::env::MiniGridEnv;
use super::grid::{DoorState, ObjectKind, WorldObj};
use super::view::{view_to_world, Observation, VIEW_SIZE};

/// Side of one tile in pixels.
pub const TILE: usize = 32;

/// An RGB8 image, row-major.
#[derive(Clone, Debug)]
pub struct RgbImage {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// `height * width * 3` bytes.
    pub pixels: Vec<u8>,
}

impl RgbImage {
    fn new(width: usize, height: usize, fill: [u8; 3]) -> RgbImage {
        let mut pixels = Vec::with_capacity(width * height * 3);
        for _ in 0..width * height {
            pixels.extend_from_slice(&fill);
        }
        RgbImage {
            width,
            height,
            pixels,
        }
    }

    fn put(&mut self, x: usize, y: usize, rgb: [u8; 3]) {
        if x < self.width && y < self.height {
            let i = (y * self.width + x) * 3;
            self.pixels[i..i + 3].copy_from_slice(&rgb);
        }
    }

    /// The pixel at `(x, y)`.
    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.pixels[i], self.pixels[i + 1], self.pixels[i + 2]]
    }
}

/// One tile being drawn; shapes take coordinates as fractions of the tile.
struct Tile<'a> {
    img: &'a mut RgbImage,
    x0: usize,
    y0: usize,
}

impl Tile<'_> {
    fn fill(&mut self, inside: impl Fn(f32, f32) -> bool, rgb: [u8; 3]) {
        for py in 0..TILE {
            for px in 0..TILE {
                let fx = (px as f32 + 0.5) / TILE as f32;
                let fy = (py as f32 + 0.5) / TILE as f32;
                if inside(fx, fy) {
                    self.img.put(self.x0 + px, self.y0 + py, rgb);
                }
            }
        }
    }

    fn rect(&mut self, xmin: f32, xmax: f32, ymin: f32, ymax: f32, rgb: [u8; 3]) {
        self.fill(|x, y| x >= xmin && x <= xmax && y >= ymin && y <= ymax, rgb);
    }

    fn circle(&mut self, cx: f32, cy: f32, r: f32, rgb: [u8; 3]) {
        self.fill(|x, y| (x - cx).powi(2) + (y - cy).powi(2) <= r * r, rgb);
    }

    /// The agent's triangle pointing along `dir` (0 east … 3 north).
    fn agent(&mut self, dir: u8) {
        let angle = f32::from(dir) * std::f32::consts::FRAC_PI_2;
        let (sin, cos) = angle.sin_cos();
        let rot = |(x, y): (f32, f32)| {
            let (dx, dy) = (x - 0.5, y - 0.5);
            (0.5 + dx * cos - dy * sin, 0.5 + dx * sin + dy * cos)
        };
        let (a, b, c) = (rot((0.12, 0.19)), rot((0.87, 0.50)), rot((0.12, 0.81)));
        let edge = |p: (f32, f32), q: (f32, f32), r: (f32, f32)| {
            (q.0 - p.0) * (r.1 - p.1) - (q.1 - p.1) * (r.0 - p.0)
        };
        self.fill(
            |x, y| {
                let p = (x, y);
                let (d1, d2, d3) = (edge(a, b, p), edge(b, c, p), edge(c, a, p));
                let neg = d1 < 0.0 || d2 < 0.0 || d3 < 0.0;
                let pos = d1 > 0.0 || d2 > 0.0 || d3 > 0.0;
                !(neg && pos)
            },
            [255, 0, 0],
        );
    }

    fn object(&mut self, obj: &WorldObj) {
        let c = obj.color.rgb();
        let dark = [c[0] / 2, c[1] / 2, c[2] / 2];
        const BLACK: [u8; 3] = [0, 0, 0];
        match obj.kind {
            ObjectKind::Wall => self.rect(0.0, 1.0, 0.0, 1.0, c),
            ObjectKind::Floor => self.rect(0.031, 1.0, 0.031, 1.0, dark),
            ObjectKind::Goal => self.rect(0.0, 1.0, 0.0, 1.0, c),
            ObjectKind::Lava => {
                self.rect(0.0, 1.0, 0.0, 1.0, [255, 128, 0]);
                for row in [0.3f32, 0.5, 0.7] {
                    self.fill(
                        |x, y| {
                            x > 0.1 && x < 0.9 && (y - row - 0.03 * (x * 25.0).sin()).abs() < 0.03
                        },
                        BLACK,
                    );
                }
            }
            ObjectKind::Door => match obj.door {
                DoorState::Open => {
                    self.rect(0.88, 1.0, 0.0, 1.0, c);
                    self.rect(0.92, 0.96, 0.04, 0.96, BLACK);
                }
                DoorState::Closed => {
                    self.rect(0.0, 1.0, 0.0, 1.0, c);
                    self.rect(0.04, 0.96, 0.04, 0.96, BLACK);
                    self.rect(0.08, 0.92, 0.08, 0.92, c);
                    self.rect(0.12, 0.88, 0.12, 0.88, BLACK);
                    self.circle(0.75, 0.5, 0.08, c);
                }
                DoorState::Locked => {
                    self.rect(0.0, 1.0, 0.0, 1.0, c);
                    let shade = [
                        (f32::from(c[0]) * 0.45) as u8,
                        (f32::from(c[1]) * 0.45) as u8,
                        (f32::from(c[2]) * 0.45) as u8,
                    ];
                    self.rect(0.06, 0.94, 0.06, 0.94, shade);
                    self.rect(0.52, 0.75, 0.50, 0.56, c);
                }
            },
            ObjectKind::Key => {
                self.rect(0.50, 0.63, 0.31, 0.88, c);
                self.rect(0.38, 0.50, 0.59, 0.66, c);
                self.rect(0.38, 0.50, 0.81, 0.88, c);
                self.circle(0.56, 0.28, 0.19, c);
                self.circle(0.56, 0.28, 0.064, BLACK);
            }
            ObjectKind::Ball => self.circle(0.5, 0.5, 0.31, c),
            ObjectKind::Box => {
                self.rect(0.12, 0.88, 0.12, 0.88, c);
                self.rect(0.18, 0.82, 0.18, 0.82, BLACK);
                self.rect(0.16, 0.84, 0.47, 0.53, c);
            }
        }
    }

    fn grid_lines(&mut self) {
        const LINE: [u8; 3] = [100, 100, 100];
        for i in 0..TILE {
            self.img.put(self.x0 + i, self.y0, LINE);
            self.img.put(self.x0, self.y0 + i, LINE);
        }
    }

    fn highlight(&mut self) {
        for py in 0..TILE {
            for px in 0..TILE {
                let (x, y) = (self.x0 + px, self.y0 + py);
                if x < self.img.width && y < self.img.height {
                    let p = self.img.pixel(x, y);
                    let lift = |v: u8| (u16::from(v) + (255 - u16::from(v)) * 3 / 10) as u8;
                    self.img.put(x, y, [lift(p[0]), lift(p[1]), lift(p[2])]);
                }
            }
        }
    }
}

/// The full grid, the agent, and (lightened) the cells the agent can see.
pub fn render_full(env: &MiniGridEnv) -> RgbImage {
    let grid = env.grid();
    let mut img = RgbImage::new(grid.width() * TILE, grid.height() * TILE, [0, 0, 0]);
    let mask = env.visibility_mask();
    let mut visible = vec![false; grid.width() * grid.height()];
    for vx in 0..VIEW_SIZE {
        for vy in 0..VIEW_SIZE {
            if mask[vx * VIEW_SIZE + vy] {
                let (wx, wy) = view_to_world(env.agent_pos(), env.agent_dir(), vx, vy);
                if grid.in_bounds(wx, wy) {
                    visible[wy as usize * grid.width() + wx as usize] = true;
                }
            }
        }
    }
    for (x, y, cell) in grid.iter() {
        let mut tile = Tile {
            img: &mut img,
            x0: x * TILE,
            y0: y * TILE,
        };
        tile.grid_lines();
        if let Some(obj) = cell {
            tile.object(&obj);
        }
        if (x as i32, y as i32) == env.agent_pos() {
            tile.agent(env.agent_dir());
        }
        if visible[y * grid.width() + x] {
            tile.highlight();
        }
    }
    img
}

/// The agent's 7×7 view as the observation encodes it: forward is up, the
/// agent sits bottom-centre, unseen cells are dark.
pub fn render_view(obs: &Observation) -> RgbImage {
    let mut img = RgbImage::new(VIEW_SIZE * TILE, VIEW_SIZE * TILE, [0, 0, 0]);
    for vx in 0..VIEW_SIZE {
        for vy in 0..VIEW_SIZE {
            let code = obs.cell(vx, vy);
            let mut tile = Tile {
                img: &mut img,
                x0: vx * TILE,
                y0: vy * TILE,
            };
            if code[0] == 0 {
                tile.rect(0.0, 1.0, 0.0, 1.0, [30, 30, 40]);
                continue;
            }
            tile.grid_lines();
            let is_agent = (vx, vy) == (3, 6);
            // The agent's own cell encodes the carried object: draw it small.
            if let Some(obj) = WorldObj::from_encoding(code) {
                if !is_agent {
                    tile.object(&obj);
                }
            }
            if is_agent {
                tile.agent(3);
            }
        }
    }
    img
}

/// Both images side by side with a gap, the view on the right.
pub fn render_side_by_side(env: &MiniGridEnv) -> RgbImage {
    let full = render_full(env);
    let view = render_view(env.observation());
    let gap = TILE / 2;
    let width = full.width + gap + view.width;
    let height = full.height.max(view.height);
    let mut img = RgbImage::new(width, height, [255, 255, 255]);
    for (src, x_off) in [(&full, 0), (&view, full.width + gap)] {
        for y in 0..src.height {
            for x in 0..src.width {
                img.put(x + x_off, y, src.pixel(x, y));
            }
        }
    }
    img
}
