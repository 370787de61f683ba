//! `MiniGridEnv`: state, `reset`, `step` and the placement helpers that the
//! generators share, with the reference's exact order of RNG draws
//! (`minigrid_env.py`; minigrid-spec.md §3 and §5).

use super::action::Action;
use super::grid::{Color, Grid, ObjectKind, WorldObj};
use super::registry::{EnvFamily, EnvSpec};
use super::rng::NpRandom;
use super::tasks;
use super::view::{observe, Observation, DIR_TO_VEC, VIEW_SIZE};

/// What one `step` reports (the observation is kept in the env).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Step {
    /// `1 − 0.9·step_count/max_steps` on success, else 0.
    pub reward: f64,
    /// The episode ended by success or lava.
    pub terminated: bool,
    /// `step_count >= max_steps`.
    pub truncated: bool,
}

impl Step {
    /// Whether the episode is over either way.
    #[inline]
    pub fn done(&self) -> bool {
        self.terminated || self.truncated
    }
}

/// The mission text, kept symbolic so a reset never allocates.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mission {
    /// A fixed sentence.
    Fixed(&'static str),
    /// "pick up the {colour} {kind}".
    PickUp(Color, ObjectKind),
}

impl std::fmt::Display for Mission {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Mission::Fixed(text) => f.write_str(text),
            Mission::PickUp(color, kind) => {
                write!(f, "pick up the {} {}", color.name(), kind.name())
            }
        }
    }
}

/// A state injected from outside (a reference dump's reset record): the full
/// grid including box contents, the agent pose and what it carries.
#[derive(Clone, Debug)]
pub struct InjectedState {
    /// The grid.
    pub grid: Grid,
    /// Agent position.
    pub agent_pos: (i32, i32),
    /// Agent direction (0..4).
    pub agent_dir: u8,
    /// Carried object.
    pub carrying: Option<WorldObj>,
    /// Mission.
    pub mission: Mission,
}

/// One MiniGrid environment. Construct it from a registry spec, `reset` it
/// with a seed, then `step` it; stepping never fails, also after the episode
/// has ended (step_count keeps growing and truncation stays on).
#[derive(Clone, Debug)]
pub struct MiniGridEnv {
    spec: EnvSpec,
    pub(crate) grid: Grid,
    pub(crate) agent_pos: (i32, i32),
    pub(crate) agent_dir: u8,
    pub(crate) carrying: Option<WorldObj>,
    pub(crate) step_count: u32,
    pub(crate) mission: Mission,
    pub(crate) rng: NpRandom,
    seeded: bool,
    obs: Observation,
}

impl MiniGridEnv {
    /// A new env of the given spec. Call `reset` before stepping.
    pub fn new(spec: EnvSpec) -> MiniGridEnv {
        MiniGridEnv {
            grid: Grid::new(spec.width, spec.height),
            spec,
            agent_pos: (-1, -1),
            agent_dir: 0,
            carrying: None,
            step_count: 0,
            mission: Mission::Fixed(""),
            rng: NpRandom::from_seed(0),
            seeded: false,
            obs: Observation::default(),
        }
    }

    /// The env's registry spec.
    pub fn spec(&self) -> &EnvSpec {
        &self.spec
    }

    /// `reset(seed)`: with a seed the RNG is rebuilt from it (gymnasium's
    /// `np_random(seed)`); without one the stream continues where it stopped.
    /// A first reset without any seed draws one from the OS, as Python does.
    pub fn reset(&mut self, seed: Option<u64>) -> &Observation {
        match seed {
            Some(s) => {
                self.rng = NpRandom::from_seed(u128::from(s));
                self.seeded = true;
            }
            None if !self.seeded => {
                self.rng = NpRandom::from_seed(os_entropy());
                self.seeded = true;
            }
            None => {}
        }
        self.agent_pos = (-1, -1);
        self.agent_dir = 0;
        self.grid.clear();
        self.generate();
        self.carrying = None;
        self.step_count = 0;
        self.refresh_obs();
        &self.obs
    }

    /// Replaces the whole state (no RNG involved): the "inject" half of the
    /// differential tests, and a way to set up hand-made situations.
    pub fn inject(&mut self, state: InjectedState) -> &Observation {
        assert_eq!(
            (state.grid.width(), state.grid.height()),
            (self.spec.width, self.spec.height),
            "injected grid has the wrong size"
        );
        self.grid = state.grid;
        self.agent_pos = state.agent_pos;
        self.agent_dir = state.agent_dir & 3;
        self.carrying = state.carrying;
        self.mission = state.mission;
        self.step_count = 0;
        self.refresh_obs();
        &self.obs
    }

    fn generate(&mut self) {
        match self.spec.family {
            EnvFamily::Empty => tasks::empty::generate(self),
            EnvFamily::DoorKey => tasks::door_key::generate(self),
            EnvFamily::MultiRoom {
                min_rooms,
                max_rooms,
                max_room_size,
            } => tasks::multi_room::generate(self, min_rooms, max_rooms, max_room_size),
            EnvFamily::KeyCorridor {
                room_size,
                num_rows,
            } => tasks::key_corridor::generate(self, room_size, num_rows),
            EnvFamily::SpecZoo => tasks::spec_zoo::generate(self),
        }
    }

    /// The current observation.
    #[inline]
    pub fn observation(&self) -> &Observation {
        &self.obs
    }

    /// The grid.
    pub fn grid(&self) -> &Grid {
        &self.grid
    }

    /// Agent position `(x, y)`.
    pub fn agent_pos(&self) -> (i32, i32) {
        self.agent_pos
    }

    /// Agent direction: 0 east, 1 south, 2 west, 3 north.
    pub fn agent_dir(&self) -> u8 {
        self.agent_dir
    }

    /// What the agent carries.
    pub fn carrying(&self) -> Option<WorldObj> {
        self.carrying
    }

    /// Steps taken in this episode.
    pub fn step_count(&self) -> u32 {
        self.step_count
    }

    /// The mission.
    pub fn mission(&self) -> Mission {
        self.mission
    }

    /// The cell in front of the agent.
    #[inline]
    pub fn front_pos(&self) -> (i32, i32) {
        let (dx, dy) = DIR_TO_VEC[self.agent_dir as usize];
        (self.agent_pos.0 + dx, self.agent_pos.1 + dy)
    }

    /// The visibility mask of the current view (`mask[vx * 7 + vy]`).
    pub fn visibility_mask(&self) -> [bool; VIEW_SIZE * VIEW_SIZE] {
        let mut mask = [false; VIEW_SIZE * VIEW_SIZE];
        let mut scratch = Observation::default();
        observe(
            &self.grid,
            self.agent_pos,
            self.agent_dir,
            self.carrying,
            self.spec.see_through_walls,
            &mut scratch,
            Some(&mut mask),
        );
        mask
    }

    fn refresh_obs(&mut self) {
        observe(
            &self.grid,
            self.agent_pos,
            self.agent_dir,
            self.carrying,
            self.spec.see_through_walls,
            &mut self.obs,
            None,
        );
    }

    /// `_reward()`, evaluated in the reference's operation order so the f64
    /// is bit-identical.
    #[inline]
    fn success_reward(&self) -> f64 {
        1.0 - 0.9 * (f64::from(self.step_count) / f64::from(self.spec.max_steps))
    }

    /// `step(action)`.
    pub fn step(&mut self, action: Action) -> Step {
        self.step_count += 1;
        let mut reward = 0.0;
        let mut terminated = false;
        let (fx, fy) = self.front_pos();
        // Every registered env has a solid outer wall, so the front cell is on
        // the grid; the check keeps injected states without one well defined.
        let in_bounds = self.grid.in_bounds(fx, fy);
        let fwd_cell = if in_bounds {
            self.grid.get(fx as usize, fy as usize)
        } else {
            None
        };
        match action {
            Action::Left => self.agent_dir = (self.agent_dir + 3) % 4,
            Action::Right => self.agent_dir = (self.agent_dir + 1) % 4,
            Action::Forward => {
                if in_bounds && fwd_cell.is_none_or(|c| c.can_overlap()) {
                    self.agent_pos = (fx, fy);
                }
                match fwd_cell.map(|c| c.kind) {
                    Some(ObjectKind::Goal) => {
                        terminated = true;
                        reward = self.success_reward();
                    }
                    Some(ObjectKind::Lava) => terminated = true,
                    _ => {}
                }
            }
            Action::Pickup => {
                if let Some(cell) = fwd_cell {
                    if cell.can_pickup() && self.carrying.is_none() {
                        self.carrying = Some(cell);
                        self.grid.set(fx as usize, fy as usize, None);
                    }
                }
            }
            Action::Drop => {
                if in_bounds && fwd_cell.is_none() {
                    if let Some(obj) = self.carrying.take() {
                        self.grid.set(fx as usize, fy as usize, Some(obj));
                    }
                }
            }
            Action::Toggle => {
                if let Some(cell) = fwd_cell {
                    self.toggle(cell, fx as usize, fy as usize);
                }
            }
            Action::Done => {}
        }
        let truncated = self.step_count >= self.spec.max_steps;
        // KeyCorridor (and any env with a target object): picking up, or
        // trying to pick up while holding, the mission object wins.
        if action == Action::Pickup && self.carrying.is_some_and(|c| c.is_target) {
            reward = self.success_reward();
            terminated = true;
        }
        self.refresh_obs();
        Step {
            reward,
            terminated,
            truncated,
        }
    }

    fn toggle(&mut self, cell: WorldObj, x: usize, y: usize) {
        use super::grid::DoorState;
        match cell.kind {
            ObjectKind::Door => {
                let new_state = match cell.door {
                    DoorState::Locked => {
                        let has_key = self
                            .carrying
                            .is_some_and(|c| c.kind == ObjectKind::Key && c.color == cell.color);
                        if has_key {
                            DoorState::Open
                        } else {
                            DoorState::Locked
                        }
                    }
                    DoorState::Open => DoorState::Closed,
                    DoorState::Closed => DoorState::Open,
                };
                self.grid.set(
                    x,
                    y,
                    Some(WorldObj {
                        door: new_state,
                        ..cell
                    }),
                );
            }
            ObjectKind::Box => self.grid.set(x, y, cell.contains.map(|c| c.to_obj())),
            _ => {}
        }
    }

    // ---- generator helpers (the reference's draw order) -------------------

    /// `_rand_int(low, high)`.
    #[inline]
    pub(crate) fn rand_int(&mut self, low: i64, high: i64) -> i64 {
        self.rng.integers(low, high)
    }

    /// `_rand_color()`: an index into the alphabetical colour list.
    pub(crate) fn rand_color(&mut self) -> Color {
        Color::SORTED[self.rand_int(0, 6) as usize]
    }

    /// `place_obj(obj, top, size, reject_fn)`: draws x then y until the cell
    /// is empty, is not the agent's and passes `reject`; returns the cell.
    pub(crate) fn place_obj(
        &mut self,
        obj: Option<WorldObj>,
        top: (i64, i64),
        size: (i64, i64),
        reject: impl Fn(&MiniGridEnv, (i64, i64)) -> bool,
    ) -> (i64, i64) {
        let top = (top.0.max(0), top.1.max(0));
        let width = self.spec.width as i64;
        let height = self.spec.height as i64;
        loop {
            let x = self.rand_int(top.0, (top.0 + size.0).min(width));
            let y = self.rand_int(top.1, (top.1 + size.1).min(height));
            if self.grid.get(x as usize, y as usize).is_some() {
                continue;
            }
            if (x as i32, y as i32) == self.agent_pos {
                continue;
            }
            if reject(self, (x, y)) {
                continue;
            }
            self.grid.set(x as usize, y as usize, obj);
            return (x, y);
        }
    }

    /// `place_agent(top, size)`: a free cell, then a random direction.
    pub(crate) fn place_agent(&mut self, top: (i64, i64), size: (i64, i64)) {
        self.agent_pos = (-1, -1);
        let (x, y) = self.place_obj(None, top, size, |_, _| false);
        self.agent_pos = (x as i32, y as i32);
        self.agent_dir = self.rand_int(0, 4) as u8;
    }

    /// The whole grid as the generators' canvas.
    pub(crate) fn canvas(&mut self) -> &mut Grid {
        &mut self.grid
    }
}

/// A seed from the OS for a first reset without a seed (Python does the same).
fn os_entropy() -> u128 {
    use std::collections::hash_map::RandomState;
    use std::hash::{BuildHasher, Hasher};
    let mut hasher = RandomState::new().build_hasher();
    hasher.write_u128(
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_nanos()),
    );
    u128::from(hasher.finish())
}
