//! SplitMix64 and the weighted action table of the reference dump script
//! (`tools/minigrid_dump.py`), so fixed pseudo-random action streams can be
//! replayed without Python.

use super::action::Action;

/// The golden-ratio increment, also xored into the seed.
pub const GOLDEN: u64 = 0x9E37_79B9_7F4A_7C15;

/// Weights 3,3,6,2,2,3,1 over actions 0..6.
pub const ACTION_TABLE: [u8; 20] = [0, 0, 0, 1, 1, 1, 2, 2, 2, 2, 2, 2, 3, 3, 4, 4, 5, 5, 5, 6];

/// SplitMix64 seeded with `seed ^ GOLDEN`.
#[derive(Clone, Debug)]
pub struct SplitMix64 {
    state: u64,
}

impl SplitMix64 {
    /// The dump script's stream for `seed`.
    pub fn for_seed(seed: u64) -> SplitMix64 {
        SplitMix64 {
            state: seed ^ GOLDEN,
        }
    }

    /// The generator's state (for checkpoints).
    pub fn state(&self) -> u64 {
        self.state
    }

    /// A generator resumed from `state()`.
    pub fn from_state(state: u64) -> SplitMix64 {
        SplitMix64 { state }
    }

    /// The next output.
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(GOLDEN);
        let mut z = self.state;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// `ACTION_TABLE[out % 20]` of the next output.
    #[inline]
    pub fn next_action(&mut self) -> Action {
        let idx = ACTION_TABLE[(self.next_u64() % 20) as usize];
        Action::ALL[idx as usize]
    }
}
