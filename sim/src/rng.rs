//! Named random streams: every part of the world draws from its own stream, derived from the
//! dataset seed and a label, so that adding a person to one session does not reshuffle the
//! furniture of another.
//!
//! Owns: seeding. Never: global or time-based randomness.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// The stream `label` of `seed` (ChaCha8: the same numbers on every platform and release of
/// rand_chacha 0.9).
pub fn stream(seed: u64, label: &str) -> ChaCha8Rng {
    // FNV-1a of the label, mixed with the seed.
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for b in label.bytes() {
        h ^= b as u64;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    ChaCha8Rng::seed_from_u64(h ^ seed.wrapping_mul(0x9e37_79b9_7f4a_7c15))
}
