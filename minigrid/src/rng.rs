//! numpy's random stack, bit for bit: `SeedSequence` → `PCG64` →
//! `Generator.integers(low, high)`.
//!
//! Farama MiniGrid draws every layout through
//! `np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))`, so a
//! port that wants the same layout for the same seed must reproduce that chain
//! exactly, including the 32-bit output buffer that lives in the bit generator
//! and survives across `integers()` calls and seedless resets. Spec:
//! `minigrid-spec.md` §4; sources: numpy `bit_generator.pyx`,
//! `src/pcg64/pcg64.h`, `src/distributions/distributions.c`.
//!
//! This module knows nothing about grids; it is a plain generator.

const INIT_A: u32 = 0x43b0_d7e5;
const MULT_A: u32 = 0x931e_8875;
const INIT_B: u32 = 0x8b51_f9dd;
const MULT_B: u32 = 0x58f3_8ded;
const MIX_MULT_L: u32 = 0xca01_f9dd;
const MIX_MULT_R: u32 = 0x4973_f715;
const XSHIFT: u32 = 16;
const POOL_SIZE: usize = 4;

const PCG_MULT: u128 = 0x2360_ed05_1fc6_5da4_4385_df64_9fcc_f645;

/// numpy's `SeedSequence(entropy)` for a non-negative integer entropy with no
/// spawn key and the default pool size of 4 words.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct SeedSequence {
    pool: [u32; POOL_SIZE],
}

impl SeedSequence {
    /// Mixes `entropy` into the pool as numpy does (little-endian 32-bit words).
    pub fn new(entropy: u128) -> SeedSequence {
        let mut words = Vec::with_capacity(4);
        let mut rest = entropy;
        if rest == 0 {
            words.push(0);
        }
        while rest > 0 {
            words.push((rest & 0xffff_ffff) as u32);
            rest >>= 32;
        }
        let mut hash_const = INIT_A;
        let mut hashmix = |value: u32| -> u32 {
            let mut v = value ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_A);
            v = v.wrapping_mul(hash_const);
            v ^ (v >> XSHIFT)
        };
        let mix = |x: u32, y: u32| -> u32 {
            let r = MIX_MULT_L
                .wrapping_mul(x)
                .wrapping_sub(MIX_MULT_R.wrapping_mul(y));
            r ^ (r >> XSHIFT)
        };
        let mut pool = [0u32; POOL_SIZE];
        for (i, slot) in pool.iter_mut().enumerate() {
            *slot = hashmix(words.get(i).copied().unwrap_or(0));
        }
        for src in 0..POOL_SIZE {
            for dst in 0..POOL_SIZE {
                if src != dst {
                    let hashed = hashmix(pool[src]);
                    pool[dst] = mix(pool[dst], hashed);
                }
            }
        }
        for &word in words.iter().skip(POOL_SIZE) {
            for slot in pool.iter_mut() {
                let hashed = hashmix(word);
                *slot = mix(*slot, hashed);
            }
        }
        SeedSequence { pool }
    }

    /// `generate_state(n_words, np.uint64)`.
    pub fn generate_state_u64<const N: usize>(&self) -> [u64; N] {
        let mut hash_const = INIT_B;
        let mut words32 = vec![0u32; 2 * N];
        for (i, out) in words32.iter_mut().enumerate() {
            let mut v = self.pool[i % POOL_SIZE] ^ hash_const;
            hash_const = hash_const.wrapping_mul(MULT_B);
            v = v.wrapping_mul(hash_const);
            *out = v ^ (v >> XSHIFT);
        }
        let mut res = [0u64; N];
        for (i, out) in res.iter_mut().enumerate() {
            *out = u64::from(words32[2 * i]) | (u64::from(words32[2 * i + 1]) << 32);
        }
        res
    }
}

/// numpy's `PCG64` bit generator (XSL-RR 128/64) with its 32-bit buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Pcg64 {
    state: u128,
    inc: u128,
    /// The high half of the last 64-bit output, when it has not been used yet
    /// (numpy's `has_uint32` / `uinteger`).
    buffered_u32: Option<u32>,
}

impl Pcg64 {
    /// `PCG64(SeedSequence(entropy))`.
    pub fn from_entropy(entropy: u128) -> Pcg64 {
        let s = SeedSequence::new(entropy).generate_state_u64::<4>();
        let initstate = (u128::from(s[0]) << 64) | u128::from(s[1]);
        let initseq = (u128::from(s[2]) << 64) | u128::from(s[3]);
        Pcg64::from_state_seq(initstate, initseq)
    }

    /// `pcg_setseq_128_srandom_r(initstate, initseq)`.
    pub fn from_state_seq(initstate: u128, initseq: u128) -> Pcg64 {
        let mut rng = Pcg64 {
            state: 0,
            inc: (initseq << 1) | 1,
            buffered_u32: None,
        };
        rng.step();
        rng.state = rng.state.wrapping_add(initstate);
        rng.step();
        rng
    }

    #[inline]
    fn step(&mut self) {
        self.state = self.state.wrapping_mul(PCG_MULT).wrapping_add(self.inc);
    }

    /// The raw 64-bit stream (`random_raw`).
    #[inline]
    pub fn next_u64(&mut self) -> u64 {
        self.step();
        let hi = (self.state >> 64) as u64;
        let lo = self.state as u64;
        (hi ^ lo).rotate_right((self.state >> 122) as u32)
    }

    /// `pcg64_next32`: the low half of a fresh 64-bit output, then its high half.
    #[inline]
    pub fn next_u32(&mut self) -> u32 {
        if let Some(v) = self.buffered_u32.take() {
            return v;
        }
        let full = self.next_u64();
        self.buffered_u32 = Some((full >> 32) as u32);
        full as u32
    }

    /// The 128-bit LCG state and increment, for tests against numpy's
    /// `bit_generator.state`.
    pub fn state_and_inc(&self) -> (u128, u128) {
        (self.state, self.inc)
    }
}

/// numpy's `Generator` restricted to what MiniGrid calls: `integers(low, high)`
/// with int64 output and `endpoint=False`.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct NpRandom {
    bit_gen: Pcg64,
}

impl NpRandom {
    /// `np.random.Generator(np.random.PCG64(np.random.SeedSequence(seed)))`,
    /// i.e. gymnasium's `np_random(seed)`.
    pub fn from_seed(seed: u128) -> NpRandom {
        NpRandom {
            bit_gen: Pcg64::from_entropy(seed),
        }
    }

    /// The underlying bit generator.
    pub fn bit_generator(&mut self) -> &mut Pcg64 {
        &mut self.bit_gen
    }

    /// `Generator.integers(low, high)`: uniform on `low..high`.
    ///
    /// A one-value span returns `low` and consumes nothing, exactly as numpy.
    /// Panics when `high <= low` (numpy raises `ValueError`); every call site in
    /// the generators passes a non-empty span by construction.
    #[inline]
    pub fn integers(&mut self, low: i64, high: i64) -> i64 {
        assert!(high > low, "integers({low}, {high}): empty range");
        let rng = (high - 1 - low) as u64;
        if rng == 0 {
            return low;
        }
        if rng < u64::from(u32::MAX) {
            low + i64::from(self.bounded_lemire_u32(rng as u32))
        } else if rng == u64::from(u32::MAX) {
            low + i64::from(self.bit_gen.next_u32())
        } else {
            low + self.bounded_lemire_u64(rng) as i64
        }
    }

    /// `buffered_bounded_lemire_uint32`: uniform on `0..=rng` for rng < 2³²−1.
    #[inline]
    fn bounded_lemire_u32(&mut self, rng: u32) -> u32 {
        let rng_excl = rng + 1;
        let mut m = u64::from(self.bit_gen.next_u32()) * u64::from(rng_excl);
        let mut leftover = m as u32;
        if leftover < rng_excl {
            let threshold = (u32::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u64::from(self.bit_gen.next_u32()) * u64::from(rng_excl);
                leftover = m as u32;
            }
        }
        (m >> 32) as u32
    }

    /// `bounded_lemire_uint64`: uniform on `0..=rng` for rng ≥ 2³². MiniGrid
    /// never reaches it; it is here so `integers` is total over i64 spans.
    fn bounded_lemire_u64(&mut self, rng: u64) -> u64 {
        if rng == u64::MAX {
            return self.bit_gen.next_u64();
        }
        let rng_excl = rng + 1;
        let mut m = u128::from(self.bit_gen.next_u64()) * u128::from(rng_excl);
        let mut leftover = m as u64;
        if leftover < rng_excl {
            let threshold = (u64::MAX - rng) % rng_excl;
            while leftover < threshold {
                m = u128::from(self.bit_gen.next_u64()) * u128::from(rng_excl);
                leftover = m as u64;
            }
        }
        (m >> 64) as u64
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    // The vectors printed in minigrid-spec.md §4, taken from the real numpy.
    #[test]
    fn seed_zero_state_matches_numpy() {
        let s = SeedSequence::new(0).generate_state_u64::<4>();
        assert_eq!(
            s,
            [
                0xdb2cd7e7b0f478be,
                0xabf4641a2c71ba49,
                0x20c6ed6d9d7b8d41,
                0x2c4099de223c39d4
            ]
        );
        let mut bg = Pcg64::from_entropy(0);
        let (state, inc) = bg.state_and_inc();
        assert_eq!(state, 0x1aa1b5345996452d09585eb7a69561e3);
        assert_eq!(inc, 0x418ddadb3af71a82588133bc447873a9);
        assert_eq!(bg.next_u64(), 0xa30febcfd9c2825f);
        assert_eq!(bg.next_u64(), 0x4510bdf882d9d721);
    }

    #[test]
    fn small_spans_match_numpy() {
        let mut g = NpRandom::from_seed(0);
        let got: Vec<i64> = (0..8).map(|_| g.integers(0, 6)).collect();
        assert_eq!(got, [5, 3, 3, 1, 1, 0, 0, 0]);
        let mut g = NpRandom::from_seed(42);
        let got: Vec<i64> = (0..8).map(|_| g.integers(0, 6)).collect();
        assert_eq!(got, [0, 4, 3, 2, 2, 5, 0, 4]);
    }

    #[test]
    fn zero_span_consumes_nothing() {
        let mut a = NpRandom::from_seed(7);
        let mut b = NpRandom::from_seed(7);
        assert_eq!(a.integers(2, 3), 2);
        assert_eq!(a.integers(-4, -3), -4);
        assert_eq!(a, b);
        assert_eq!(a.integers(0, 100), b.integers(0, 100));
    }
}
