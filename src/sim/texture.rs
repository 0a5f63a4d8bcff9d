//! Procedural textures: wood, tiles, carpet, paint, checker, label bands.
//!
//! Textures are pure functions of a surface point, so they need no image storage, cost a few hash
//! evaluations per sample, and are identical whichever thread renders the pixel. They are evaluated in
//! 2D face coordinates (the two axes orthogonal to the face normal) because every surface in the simulator
//! is axis-aligned or a vertical cylinder. Real indoor scenes are dominated by such repetitive textures,
//! which is what makes small changes hard to spot.

use super::math::Vec3;
use super::rng::{hash_unit, hash2, mix64};

/// A procedural pattern modulating a material's base colour.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Texture {
    /// Uniform colour.
    Solid,
    /// Planks of width `plank` metres running along the first face axis, with grain rings.
    Wood {
        /// Plank width, metres.
        plank: f32,
    },
    /// Square tiles of side `size` metres with grout lines of colour `grout`.
    Tiles {
        /// Tile side, metres.
        size: f32,
        /// Grout colour (linear RGB).
        grout: Vec3,
    },
    /// Fine fibrous noise with low-frequency mottling.
    Carpet {
        /// Fibre scale, metres.
        scale: f32,
    },
    /// Faint low-frequency roller marks on a painted surface.
    Paint,
    /// Two-colour checkerboard of squares `size` metres.
    Checker {
        /// Square side, metres.
        size: f32,
        /// Second colour.
        other: Vec3,
    },
    /// A horizontal band of colour `other` across the middle of the surface (a product label), in
    /// coordinates relative to the object's base height `z0` and height `h`.
    Label {
        /// Band colour.
        other: Vec3,
    },
}

/// Surface appearance: base albedo, a pattern, and a seed decorrelating identical patterns.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Material {
    /// Base albedo (linear RGB, 0..1).
    pub base: Vec3,
    /// Pattern applied on top of the base colour.
    pub texture: Texture,
    /// Pattern seed.
    pub seed: u64,
}

impl Material {
    /// A uniformly coloured material.
    pub fn solid(base: Vec3) -> Self {
        Self { base, texture: Texture::Solid, seed: 0 }
    }

    /// Albedo at surface point `p` with dominant normal axis `axis` (0 = x, 1 = y, 2 = z). `rel_z` is the
    /// height of `p` above the owning object's base divided by the object's height (used by labels).
    pub fn albedo(&self, p: Vec3, axis: usize, rel_z: f32) -> Vec3 {
        let (u, v) = match axis {
            0 => (p.y, p.z),
            1 => (p.x, p.z),
            _ => (p.x, p.y),
        };
        let s = self.seed;
        match self.texture {
            Texture::Solid => self.base,
            Texture::Wood { plank } => {
                let row = (v / plank).floor();
                let tint = 0.85 + 0.3 * hash_unit(hash2(s, row as i64 as u64));
                let offset = 7.0 * hash_unit(hash2(s ^ 1, row as i64 as u64));
                let grain = value_noise(u * 1.5 + offset, v * 25.0, s);
                let rings = (((u + offset) * 9.0 + 6.0 * grain).sin() * 0.5 + 0.5).powi(3);
                let fv = (v / plank).fract();
                let seam = if !(0.03..=0.97).contains(&fv) { 0.6 } else { 1.0 };
                self.base * (tint * (1.0 - 0.3 * rings) * seam)
            }
            Texture::Tiles { size, grout } => {
                let (fu, fv) = ((u / size).fract().abs(), (v / size).fract().abs());
                let g = 0.04;
                if fu < g || fu > 1.0 - g || fv < g || fv > 1.0 - g {
                    return grout;
                }
                let cell = hash2((u / size).floor() as i64 as u64, (v / size).floor() as i64 as u64);
                let tint = 0.92 + 0.16 * hash_unit(hash2(s, cell));
                let speck = 0.95 + 0.1 * value_noise(u * 30.0, v * 30.0, s);
                self.base * (tint * speck)
            }
            Texture::Carpet { scale } => {
                let fine = value_noise(u / scale, v / scale, s);
                let fine2 = value_noise(u / (0.37 * scale), v / (0.37 * scale), s ^ 7);
                let mottle = value_noise(u * 1.3, v * 1.3, s ^ 3);
                self.base * (0.7 + 0.25 * fine + 0.15 * fine2 + 0.2 * mottle)
            }
            Texture::Paint => {
                let n = value_noise(u * 2.0, v * 0.7, s);
                self.base * (0.95 + 0.08 * n)
            }
            Texture::Checker { size, other } => {
                let parity = ((u / size).floor() as i64 + (v / size).floor() as i64) & 1;
                if parity == 0 { self.base } else { other }
            }
            Texture::Label { other } => {
                if (0.3..0.7).contains(&rel_z) {
                    other
                } else {
                    self.base
                }
            }
        }
    }
}

/// Smooth value noise in `[0, 1]` on the integer lattice.
#[inline]
pub fn value_noise(u: f32, v: f32, seed: u64) -> f32 {
    let (iu, iv) = (u.floor(), v.floor());
    let (fu, fv) = (u - iu, v - iv);
    let (su, sv) = (fu * fu * (3.0 - 2.0 * fu), fv * fv * (3.0 - 2.0 * fv));
    let (a, b) = (iu as i64 as u64, iv as i64 as u64);
    let h = |x: u64, y: u64| {
        let k = seed ^ x.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ y.wrapping_mul(0xc2b2_ae3d_27d4_eb4f);
        hash_unit(mix64(k))
    };
    let top = h(a, b) + (h(a.wrapping_add(1), b) - h(a, b)) * su;
    let b1 = b.wrapping_add(1);
    let bottom = h(a, b1) + (h(a.wrapping_add(1), b1) - h(a, b1)) * su;
    top + (bottom - top) * sv
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn textures_stay_in_range_and_vary() {
        let base = Vec3::new(0.6, 0.5, 0.4);
        let kinds = [
            Texture::Wood { plank: 0.15 },
            Texture::Tiles { size: 0.3, grout: Vec3::splat(0.2) },
            Texture::Carpet { scale: 0.01 },
            Texture::Paint,
        ];
        for texture in kinds {
            let m = Material { base, texture, seed: 3 };
            let samples: Vec<f32> =
                (0..200).map(|i| m.albedo(Vec3::new(i as f32 * 0.037, i as f32 * 0.011, 0.0), 2, 0.5).x).collect();
            let (lo, hi) = samples.iter().fold((f32::MAX, f32::MIN), |(l, h), &s| (l.min(s), h.max(s)));
            assert!(lo >= 0.0 && hi <= 1.0, "{texture:?}: {lo}..{hi}");
            assert!(hi - lo > 0.01, "{texture:?} does not vary");
        }
    }
}
