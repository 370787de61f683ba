//! The grid, its world objects and their `(type, colour, state)` encoding.
//!
//! Objects are small `Copy` values stored inline in a flat row-major array,
//! so stepping and observing never allocate. Semantics follow
//! `minigrid/core/world_object.py` (minigrid-spec.md §1).

/// Object type indices (`OBJECT_TO_IDX`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum ObjectKind {
    /// Closed, open or locked door.
    Door = 4,
    /// Wall.
    Wall = 2,
    /// Walkable floor tile.
    Floor = 3,
    /// Key: opens a locked door of its colour.
    Key = 5,
    /// Ball.
    Ball = 6,
    /// Box, possibly holding another object.
    Box = 7,
    /// Goal square.
    Goal = 8,
    /// Lava: stepping on it ends the episode with no reward.
    Lava = 9,
}

/// The encoding of a cell nobody can see.
pub const UNSEEN: [u8; 3] = [0, 0, 0];
/// The encoding of an empty cell.
pub const EMPTY: [u8; 3] = [1, 0, 0];

impl ObjectKind {
    /// From an object index; `None` for unseen/empty/agent and unknown indices.
    pub fn from_index(idx: u8) -> Option<ObjectKind> {
        Some(match idx {
            2 => ObjectKind::Wall,
            3 => ObjectKind::Floor,
            4 => ObjectKind::Door,
            5 => ObjectKind::Key,
            6 => ObjectKind::Ball,
            7 => ObjectKind::Box,
            8 => ObjectKind::Goal,
            9 => ObjectKind::Lava,
            _ => return None,
        })
    }

    /// The lower-case name used in missions ("ball", "key", ...).
    pub fn name(self) -> &'static str {
        match self {
            ObjectKind::Door => "door",
            ObjectKind::Wall => "wall",
            ObjectKind::Floor => "floor",
            ObjectKind::Key => "key",
            ObjectKind::Ball => "ball",
            ObjectKind::Box => "box",
            ObjectKind::Goal => "goal",
            ObjectKind::Lava => "lava",
        }
    }
}

/// Colours with their encoding index (`COLOR_TO_IDX`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum Color {
    /// red
    Red = 0,
    /// green
    Green = 1,
    /// blue
    Blue = 2,
    /// purple
    Purple = 3,
    /// yellow
    Yellow = 4,
    /// grey
    Grey = 5,
}

impl Color {
    /// `COLOR_NAMES = sorted(COLORS)`: the **alphabetical** order that every
    /// random colour pick indexes into.
    pub const SORTED: [Color; 6] = [
        Color::Blue,
        Color::Green,
        Color::Grey,
        Color::Purple,
        Color::Red,
        Color::Yellow,
    ];

    /// From an encoding index.
    pub fn from_index(idx: u8) -> Option<Color> {
        Some(match idx {
            0 => Color::Red,
            1 => Color::Green,
            2 => Color::Blue,
            3 => Color::Purple,
            4 => Color::Yellow,
            5 => Color::Grey,
            _ => return None,
        })
    }

    /// From a colour name ("red", ...).
    pub fn from_name(name: &str) -> Option<Color> {
        Color::SORTED.into_iter().find(|c| c.name() == name)
    }

    /// The colour's name.
    pub fn name(self) -> &'static str {
        match self {
            Color::Red => "red",
            Color::Green => "green",
            Color::Blue => "blue",
            Color::Purple => "purple",
            Color::Yellow => "yellow",
            Color::Grey => "grey",
        }
    }

    /// RGB used by the renderer (`COLORS` in `core/constants.py`).
    pub fn rgb(self) -> [u8; 3] {
        match self {
            Color::Red => [255, 0, 0],
            Color::Green => [0, 255, 0],
            Color::Blue => [0, 0, 255],
            Color::Purple => [112, 39, 195],
            Color::Yellow => [255, 255, 0],
            Color::Grey => [100, 100, 100],
        }
    }
}

/// A door's state; the encoding index is `STATE_TO_IDX`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
#[repr(u8)]
pub enum DoorState {
    /// Open: walkable and see-through.
    Open = 0,
    /// Closed but unlocked: one toggle opens it.
    Closed = 1,
    /// Locked: a toggle while carrying the same-coloured key opens it.
    Locked = 2,
}

/// What a box holds: an object that is not itself a box with contents
/// (no MiniGrid env nests boxes; a nested box is kept as an empty box).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct Contents {
    /// The contained object's kind.
    pub kind: ObjectKind,
    /// Its colour.
    pub color: Color,
    /// Its door state (doors only; `Closed` otherwise, ignored).
    pub door: DoorState,
}

/// One world object. `door` matters for doors only and `contains` for boxes
/// only; `is_target` marks KeyCorridor's mission object, whose identity
/// (`carrying is self.obj` in Python) survives pickups and drops.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub struct WorldObj {
    /// Object kind.
    pub kind: ObjectKind,
    /// Colour.
    pub color: Color,
    /// Door state.
    pub door: DoorState,
    /// Box contents.
    pub contains: Option<Contents>,
    /// The env's mission object.
    pub is_target: bool,
}

impl WorldObj {
    fn plain(kind: ObjectKind, color: Color) -> WorldObj {
        WorldObj {
            kind,
            color,
            door: DoorState::Closed,
            contains: None,
            is_target: false,
        }
    }

    /// A grey wall.
    pub fn wall() -> WorldObj {
        WorldObj::plain(ObjectKind::Wall, Color::Grey)
    }
    /// The green goal.
    pub fn goal() -> WorldObj {
        WorldObj::plain(ObjectKind::Goal, Color::Green)
    }
    /// Lava (always red).
    pub fn lava() -> WorldObj {
        WorldObj::plain(ObjectKind::Lava, Color::Red)
    }
    /// A floor tile.
    pub fn floor(color: Color) -> WorldObj {
        WorldObj::plain(ObjectKind::Floor, color)
    }
    /// A key.
    pub fn key(color: Color) -> WorldObj {
        WorldObj::plain(ObjectKind::Key, color)
    }
    /// A ball.
    pub fn ball(color: Color) -> WorldObj {
        WorldObj::plain(ObjectKind::Ball, color)
    }
    /// A box with optional contents.
    pub fn boxed(color: Color, contains: Option<Contents>) -> WorldObj {
        WorldObj {
            contains,
            ..WorldObj::plain(ObjectKind::Box, color)
        }
    }
    /// A door in the given state.
    pub fn door(color: Color, door: DoorState) -> WorldObj {
        WorldObj {
            door,
            ..WorldObj::plain(ObjectKind::Door, color)
        }
    }

    /// Rebuilds an object from its encoding (for injected states); `None` for
    /// unseen/empty cells or indices that name no object.
    pub fn from_encoding(code: [u8; 3]) -> Option<WorldObj> {
        let kind = ObjectKind::from_index(code[0])?;
        let color = Color::from_index(code[1])?;
        let door = match code[2] {
            0 => DoorState::Open,
            2 => DoorState::Locked,
            _ => DoorState::Closed,
        };
        Some(match kind {
            ObjectKind::Door => WorldObj::door(color, door),
            _ => WorldObj::plain(kind, color),
        })
    }

    /// `encode()`: `(type, colour, state)`; state is non-zero for doors only,
    /// and a box never reveals its contents.
    #[inline]
    pub fn encode(&self) -> [u8; 3] {
        let state = if self.kind == ObjectKind::Door {
            self.door as u8
        } else {
            0
        };
        [self.kind as u8, self.color as u8, state]
    }

    /// Whether the agent may walk onto it.
    #[inline]
    pub fn can_overlap(&self) -> bool {
        match self.kind {
            ObjectKind::Floor | ObjectKind::Goal | ObjectKind::Lava => true,
            ObjectKind::Door => self.door == DoorState::Open,
            _ => false,
        }
    }

    /// Whether the agent may pick it up.
    #[inline]
    pub fn can_pickup(&self) -> bool {
        matches!(
            self.kind,
            ObjectKind::Key | ObjectKind::Ball | ObjectKind::Box
        )
    }

    /// Whether light passes it (walls and closed doors block the view).
    #[inline]
    pub fn see_behind(&self) -> bool {
        match self.kind {
            ObjectKind::Wall => false,
            ObjectKind::Door => self.door == DoorState::Open,
            _ => true,
        }
    }

    /// The object as box contents.
    pub fn as_contents(&self) -> Contents {
        Contents {
            kind: self.kind,
            color: self.color,
            door: self.door,
        }
    }
}

impl Contents {
    /// The contents as a free-standing object.
    pub fn to_obj(self) -> WorldObj {
        WorldObj {
            door: self.door,
            ..WorldObj::plain(self.kind, self.color)
        }
    }
}

/// A `width × height` grid of optional objects, row-major (`y * width + x`).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Grid {
    width: usize,
    height: usize,
    cells: Vec<Option<WorldObj>>,
}

impl Grid {
    /// An empty grid.
    pub fn new(width: usize, height: usize) -> Grid {
        Grid {
            width,
            height,
            cells: vec![None; width * height],
        }
    }

    /// Width in cells.
    #[inline]
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in cells.
    #[inline]
    pub fn height(&self) -> usize {
        self.height
    }

    /// Empties every cell, keeping the allocation.
    pub fn clear(&mut self) {
        self.cells.fill(None);
    }

    /// Whether `(x, y)` lies on the grid.
    #[inline]
    pub fn in_bounds(&self, x: i32, y: i32) -> bool {
        x >= 0 && y >= 0 && (x as usize) < self.width && (y as usize) < self.height
    }

    /// The object at `(x, y)`. Panics off the grid, like the reference's assert.
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> Option<WorldObj> {
        assert!(
            x < self.width && y < self.height,
            "cell ({x}, {y}) is off the grid"
        );
        self.cells[y * self.width + x]
    }

    /// A mutable reference to the cell at `(x, y)`.
    #[inline]
    pub fn get_mut(&mut self, x: usize, y: usize) -> &mut Option<WorldObj> {
        assert!(
            x < self.width && y < self.height,
            "cell ({x}, {y}) is off the grid"
        );
        &mut self.cells[y * self.width + x]
    }

    /// Sets the cell at `(x, y)`.
    #[inline]
    pub fn set(&mut self, x: usize, y: usize, obj: Option<WorldObj>) {
        *self.get_mut(x, y) = obj;
    }

    /// `horz_wall(x, y, length)`.
    pub fn horz_wall(&mut self, x: usize, y: usize, length: usize) {
        for i in 0..length {
            self.set(x + i, y, Some(WorldObj::wall()));
        }
    }

    /// `vert_wall(x, y, length)`.
    pub fn vert_wall(&mut self, x: usize, y: usize, length: usize) {
        for j in 0..length {
            self.set(x, y + j, Some(WorldObj::wall()));
        }
    }

    /// `wall_rect(x, y, w, h)`: the rectangle's outline.
    pub fn wall_rect(&mut self, x: usize, y: usize, w: usize, h: usize) {
        self.horz_wall(x, y, w);
        self.horz_wall(x, y + h - 1, w);
        self.vert_wall(x, y, h);
        self.vert_wall(x + w - 1, y, h);
    }

    /// The encoding of one cell (`(1,0,0)` when empty).
    #[inline]
    pub fn encode_cell(&self, x: usize, y: usize) -> [u8; 3] {
        self.get(x, y).map_or(EMPTY, |o| o.encode())
    }

    /// `Grid.encode()` of the full grid, indexed `[x][y][c]`.
    pub fn encode(&self) -> Vec<Vec<[u8; 3]>> {
        (0..self.width)
            .map(|x| (0..self.height).map(|y| self.encode_cell(x, y)).collect())
            .collect()
    }

    /// Every cell in row-major order with its coordinates.
    pub fn iter(&self) -> impl Iterator<Item = (usize, usize, Option<WorldObj>)> + '_ {
        self.cells
            .iter()
            .enumerate()
            .map(move |(i, c)| (i % self.width, i / self.width, *c))
    }
}
