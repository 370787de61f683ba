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

    /// A uniform draw in `[0, 1)`: the next output's top 53 bits, so every
    /// value is an exact multiple of 2^-53 and 1.0 is never returned.
    #[inline]
    pub fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }

    /// `ACTION_TABLE[out % 20]` of the next output.
    #[inline]
    pub fn next_action(&mut self) -> Action {
        let idx = ACTION_TABLE[(self.next_u64() % 20) as usize];
        Action::ALL[idx as usize]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn next_f64_is_the_top_53_bits_of_next_u64() {
        let mut ints = SplitMix64::for_seed(7);
        let mut floats = SplitMix64::for_seed(7);
        for _ in 0..1000 {
            let expected = (ints.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
            let u = floats.next_f64();
            assert_eq!(u, expected);
            assert!((0.0..1.0).contains(&u), "{u} outside [0, 1)");
        }
    }

    #[test]
    fn next_f64_spreads_over_the_unit_interval() {
        let mut rng = SplitMix64::for_seed(3);
        let mut bins = [0usize; 10];
        let n = 10_000;
        for _ in 0..n {
            bins[(rng.next_f64() * 10.0) as usize] += 1;
        }
        // Each bin expects 1000 draws (sd ~30); 850..1150 is a 5-sd band.
        for (i, &count) in bins.iter().enumerate() {
            assert!((850..1150).contains(&count), "bin {i}: {count} of {n}");
        }
    }
}
