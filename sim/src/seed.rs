//! Deterministic seed derivation, shared by the motion source and the fault injection (below both, so
//! neither reaches into the other).
//!
//! One SplitMix64 step: cheap, well mixed and bit-for-bit stable, so a scenario and a seed replay the same
//! run on every machine. The motion noise itself comes from the truth model's ChaCha generators; this only
//! derives seeds and drives the fault dice.

/// SplitMix64's increment (the golden ratio in 64 bits).
const GOLDEN_GAMMA: u64 = 0x9E37_79B9_7F4A_7C15;

/// A derived seed for the next stream (SplitMix64 step): deterministic and well mixed.
pub(crate) fn next_seed(seed: u64) -> u64 {
    let mut z = seed.wrapping_add(GOLDEN_GAMMA);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A SplitMix64 generator over [`next_seed`]: the n-th output is `next_seed(state + n·γ)`.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(u64);

impl SplitMix64 {
    /// A generator starting at `state`.
    pub(crate) fn new(state: u64) -> Self {
        Self(state)
    }

    /// The next output.
    pub(crate) fn next_u64(&mut self) -> u64 {
        let out = next_seed(self.0);
        self.0 = self.0.wrapping_add(GOLDEN_GAMMA);
        out
    }
}
