//! Farama env ids → `EnvSpec` (size, max_steps, visibility rule, generator),
//! with the values `gymnasium.make(id)` uses in minigrid 3.3.0.
//!
//! Trap kept on purpose: `MiniGrid-MultiRoom-N4-S5-v0` is the legacy 6-room
//! registration; the paper's 4-room task is `-v1`.

/// Which generator builds the layout, with its parameters.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum EnvFamily {
    /// `EmptyEnv`: fixed layout, agent at (1, 1) facing east.
    Empty,
    /// `DoorKeyEnv`.
    DoorKey,
    /// `MultiRoomEnv(minNumRooms, maxNumRooms, maxRoomSize)`.
    MultiRoom {
        /// Fewest rooms.
        min_rooms: usize,
        /// Most rooms.
        max_rooms: usize,
        /// Largest room side (smallest is 4).
        max_room_size: usize,
    },
    /// `KeyCorridorEnv(room_size, num_rows)` (3 columns, ball target).
    KeyCorridor {
        /// Room side including walls.
        room_size: usize,
        /// Rows of rooms.
        num_rows: usize,
    },
    /// The 9×9 test room with every object kind (defined by the reference
    /// dump script, not by Farama).
    SpecZoo,
}

/// Everything that defines one registered env.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct EnvSpec {
    /// The registered id.
    pub id: &'static str,
    /// Grid width.
    pub width: usize,
    /// Grid height.
    pub height: usize,
    /// Steps until truncation.
    pub max_steps: u32,
    /// Skip the visibility pass (Empty-* only).
    pub see_through_walls: bool,
    /// The generator.
    pub family: EnvFamily,
}

/// An id the registry does not know.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
#[error("unknown env id {id:?}; known ids: {}", known_ids().join(", "))]
pub struct UnknownEnv {
    /// The id that was asked for.
    pub id: String,
}

const fn empty(id: &'static str, size: usize) -> EnvSpec {
    EnvSpec {
        id,
        width: size,
        height: size,
        max_steps: (4 * size * size) as u32,
        see_through_walls: true,
        family: EnvFamily::Empty,
    }
}

const fn door_key(id: &'static str, size: usize) -> EnvSpec {
    EnvSpec {
        id,
        width: size,
        height: size,
        max_steps: (10 * size * size) as u32,
        see_through_walls: false,
        family: EnvFamily::DoorKey,
    }
}

const fn multi_room(
    id: &'static str,
    min_rooms: usize,
    max_rooms: usize,
    max_room_size: usize,
) -> EnvSpec {
    EnvSpec {
        id,
        width: 25,
        height: 25,
        max_steps: (max_rooms * 20) as u32,
        see_through_walls: false,
        family: EnvFamily::MultiRoom {
            min_rooms,
            max_rooms,
            max_room_size,
        },
    }
}

const fn key_corridor(id: &'static str, room_size: usize, num_rows: usize) -> EnvSpec {
    EnvSpec {
        id,
        width: (room_size - 1) * 3 + 1,
        height: (room_size - 1) * num_rows + 1,
        max_steps: (30 * room_size * room_size) as u32,
        see_through_walls: false,
        family: EnvFamily::KeyCorridor {
            room_size,
            num_rows,
        },
    }
}

/// Every registered env, in a stable order.
pub const REGISTRY: &[EnvSpec] = &[
    empty("MiniGrid-Empty-5x5-v0", 5),
    empty("MiniGrid-Empty-6x6-v0", 6),
    empty("MiniGrid-Empty-8x8-v0", 8),
    empty("MiniGrid-Empty-16x16-v0", 16),
    door_key("MiniGrid-DoorKey-5x5-v0", 5),
    door_key("MiniGrid-DoorKey-6x6-v0", 6),
    door_key("MiniGrid-DoorKey-8x8-v0", 8),
    door_key("MiniGrid-DoorKey-16x16-v0", 16),
    multi_room("MiniGrid-MultiRoom-N2-S4-v0", 2, 2, 4),
    multi_room("MiniGrid-MultiRoom-N4-S5-v0", 6, 6, 5),
    multi_room("MiniGrid-MultiRoom-N4-S5-v1", 4, 4, 5),
    multi_room("MiniGrid-MultiRoom-N6-v0", 6, 6, 10),
    key_corridor("MiniGrid-KeyCorridorS3R1-v0", 3, 1),
    key_corridor("MiniGrid-KeyCorridorS3R2-v0", 3, 2),
    key_corridor("MiniGrid-KeyCorridorS3R3-v0", 3, 3),
    key_corridor("MiniGrid-KeyCorridorS4R3-v0", 4, 3),
    key_corridor("MiniGrid-KeyCorridorS5R3-v0", 5, 3),
    key_corridor("MiniGrid-KeyCorridorS6R3-v0", 6, 3),
    EnvSpec {
        id: "SpecZoo-9x9",
        width: 9,
        height: 9,
        max_steps: 150,
        see_through_walls: false,
        family: EnvFamily::SpecZoo,
    },
];

/// The paper's four benchmark tasks.
pub const PAPER_ENVS: [&str; 4] = [
    "MiniGrid-MultiRoom-N4-S5-v1",
    "MiniGrid-MultiRoom-N6-v0",
    "MiniGrid-KeyCorridorS3R1-v0",
    "MiniGrid-KeyCorridorS3R2-v0",
];

/// Looks an id up.
pub fn lookup(id: &str) -> Result<EnvSpec, UnknownEnv> {
    REGISTRY
        .iter()
        .find(|s| s.id == id)
        .copied()
        .ok_or_else(|| UnknownEnv { id: id.to_owned() })
}

/// All known ids.
pub fn known_ids() -> Vec<&'static str> {
    REGISTRY.iter().map(|s| s.id).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn max_steps_follow_the_reference() {
        let steps = |id| lookup(id).map(|s| s.max_steps);
        assert_eq!(steps("MiniGrid-Empty-5x5-v0"), Ok(100));
        assert_eq!(steps("MiniGrid-Empty-8x8-v0"), Ok(256));
        assert_eq!(steps("MiniGrid-DoorKey-5x5-v0"), Ok(250));
        assert_eq!(steps("MiniGrid-DoorKey-16x16-v0"), Ok(2560));
        assert_eq!(steps("MiniGrid-MultiRoom-N2-S4-v0"), Ok(40));
        assert_eq!(steps("MiniGrid-MultiRoom-N4-S5-v0"), Ok(120));
        assert_eq!(steps("MiniGrid-MultiRoom-N4-S5-v1"), Ok(80));
        assert_eq!(steps("MiniGrid-MultiRoom-N6-v0"), Ok(120));
        assert_eq!(steps("MiniGrid-KeyCorridorS3R1-v0"), Ok(270));
        assert_eq!(steps("MiniGrid-KeyCorridorS6R3-v0"), Ok(1080));
        let kc = lookup("MiniGrid-KeyCorridorS3R2-v0").map(|s| (s.width, s.height));
        assert_eq!(kc, Ok((7, 5)));
    }

    #[test]
    fn unknown_id_lists_the_known_ones() {
        let err = lookup("MiniGrid-Nope-v0")
            .map(|_| ())
            .unwrap_err()
            .to_string();
        assert!(err.contains("MiniGrid-Nope-v0"), "{err}");
        assert!(err.contains("MiniGrid-MultiRoom-N4-S5-v1"), "{err}");
        assert!(err.contains("MiniGrid-KeyCorridorS3R1-v0"), "{err}");
    }
}
