//! Seeded randomness without a dependency.
//!
//! Two kinds are needed. Scene and run generation draw a *sequence* of numbers in a fixed order on one
//! thread ([`Rng`], SplitMix64). Per-pixel effects (sensor noise, texture noise) must not depend on which
//! thread renders which pixel, so they use a pure *hash* of their coordinates ([`hash2`], [`hash_unit`]):
//! the same seed gives the same bytes whatever the thread count.

/// Mixes a 64-bit value (the SplitMix64 finaliser).
#[inline]
pub fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
    z ^ (z >> 31)
}

/// Hashes two values into one, order-sensitive.
#[inline]
pub fn hash2(a: u64, b: u64) -> u64 {
    mix64(a ^ mix64(b.wrapping_add(0x9e37_79b9_7f4a_7c15)))
}

/// Maps a hash to a float in `[0, 1)`.
#[inline]
pub fn hash_unit(h: u64) -> f32 {
    (h >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
}

/// A small sequential PRNG (SplitMix64) for scene and run generation.
#[derive(Debug, Clone)]
pub struct Rng {
    state: u64,
}

impl Rng {
    /// Creates a generator; different seeds give independent-looking streams.
    pub fn new(seed: u64) -> Self {
        Self { state: mix64(seed ^ 0x5851_f42d_4c95_7f2d) }
    }

    /// Derives an independent child generator, so that adding draws to one part of the generation does not
    /// shift the numbers another part sees.
    pub fn fork(&mut self, tag: u64) -> Rng {
        Rng::new(hash2(self.next_u64(), tag))
    }

    /// Next raw 64-bit value.
    pub fn next_u64(&mut self) -> u64 {
        self.state = self.state.wrapping_add(0x9e37_79b9_7f4a_7c15);
        mix64(self.state)
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f32 {
        (self.next_u64() >> 40) as f32 * (1.0 / (1u64 << 24) as f32)
    }

    /// Uniform in `[lo, hi)`.
    pub fn range(&mut self, lo: f32, hi: f32) -> f32 {
        lo + (hi - lo) * self.unit()
    }

    /// Uniform integer in `[lo, hi]` (inclusive).
    pub fn int(&mut self, lo: usize, hi: usize) -> usize {
        lo + (self.next_u64() % (hi - lo + 1) as u64) as usize
    }

    /// True with probability `p`.
    pub fn chance(&mut self, p: f32) -> bool {
        self.unit() < p
    }

    /// Picks one element of a non-empty slice.
    pub fn pick<'a, T>(&mut self, items: &'a [T]) -> &'a T {
        &items[self.int(0, items.len() - 1)]
    }

    /// Standard normal sample (Box–Muller, in f64 for accurate statistics).
    pub fn normal(&mut self) -> f64 {
        let u1 = ((self.next_u64() >> 11) as f64 + 0.5) / (1u64 << 53) as f64;
        let u2 = (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64;
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }
}

/// Approximately normal noise from a hash (sum of four uniforms, rescaled to unit variance).
#[inline]
pub fn hash_normal(h: u64) -> f32 {
    let s = (h & 0xffff) + ((h >> 16) & 0xffff) + ((h >> 32) & 0xffff) + (h >> 48);
    // Each term is uniform on [0, 65535]: mean 32767.5, variance 65536^2 / 12.
    (s as f32 - 4.0 * 32767.5) / (65536.0 * (4.0f32 / 12.0).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_has_unit_variance() {
        let mut r = Rng::new(7);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| r.normal()).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "mean {mean}");
        assert!((var - 1.0).abs() < 0.05, "var {var}");
        let hs: Vec<f32> = (0..n).map(|i| hash_normal(mix64(i))).collect();
        let hv = hs.iter().map(|x| x * x).sum::<f32>() / n as f32;
        assert!((hv - 1.0).abs() < 0.05, "hash var {hv}");
    }
}
