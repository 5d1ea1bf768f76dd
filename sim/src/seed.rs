//! Deterministic seed derivation, shared by the motion source and the fault injection (below both, so
//! neither reaches into the other).
//!
//! SplitMix64 (the `rand_xoshiro` crate's): cheap, well mixed and bit-for-bit stable, so a scenario and a seed
//! replay the same run on every machine. The motion noise itself comes from the truth model's ChaCha
//! generators; this only derives seeds and drives the fault dice.

use rand_xoshiro::rand_core::{RngCore, SeedableRng};

/// A derived seed for the next stream: the first SplitMix64 output from `seed`, deterministic and well mixed.
pub(crate) fn next_seed(seed: u64) -> u64 {
    SplitMix64::new(seed).next_u64()
}

/// A SplitMix64 generator: the n-th output mixes `state + n·γ` (γ the golden ratio in 64 bits).
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(rand_xoshiro::SplitMix64);

impl SplitMix64 {
    /// A generator starting at `state`.
    pub(crate) fn new(state: u64) -> Self {
        Self(rand_xoshiro::SplitMix64::from_seed(state.to_le_bytes()))
    }

    /// The next output.
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stream the simulator's scenarios and fault tests were written against: SplitMix64's published
    /// first outputs for state 0 and a hand check of one step.
    #[test]
    fn the_stream_is_splitmix64() {
        let mut g = SplitMix64::new(0);
        assert_eq!(g.next_u64(), 0xe220_a839_7b1d_cdaf);
        assert_eq!(g.next_u64(), 0x6e78_9e6a_a1b9_65f4);
        let mut z = 1234_u64.wrapping_add(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        assert_eq!(next_seed(1234), z ^ (z >> 31));
    }
}
