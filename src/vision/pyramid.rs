//! Factor-2 Gaussian image pyramids.
//!
//! Coarse-to-fine flow needs the same scene at halving resolutions. Level `l` keeps pixel `2 i` of level
//! `l - 1` after a 5-tap binomial blur, so a point `p` at level `l - 1` is at `p / 2` at level `l` (with
//! pixel centres at integer coordinates) and flow vectors halve exactly.

use super::filter::convolve_separable_every;
use super::image::GrayImage;

const BINOMIAL5: [f32; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];

/// Blurs with a 5-tap binomial kernel and keeps every second pixel (`ceil(w/2) × ceil(h/2)`).
pub fn downsample2(img: &GrayImage) -> GrayImage {
    convolve_separable_every(img, &BINOMIAL5, 2)
}

/// Images of one frame at halving resolutions; level 0 is the input.
#[derive(Debug, Clone)]
pub struct Pyramid {
    levels: Vec<GrayImage>,
}

impl Pyramid {
    /// Builds at most `max_levels` levels (at least one), stopping before a level's shorter side would drop
    /// below `min_side` pixels. `img` becomes level 0.
    pub fn build(img: GrayImage, max_levels: usize, min_side: usize) -> Self {
        let mut levels = vec![img];
        while levels.len() < max_levels.max(1) {
            let last = levels.last().expect("non-empty");
            if last.width().min(last.height()).div_ceil(2) < min_side {
                break;
            }
            levels.push(downsample2(last));
        }
        Self { levels }
    }

    /// Number of levels.
    pub fn len(&self) -> usize {
        self.levels.len()
    }

    /// Always false: a pyramid has at least the input level.
    pub fn is_empty(&self) -> bool {
        self.levels.is_empty()
    }

    /// Level `l` (0 = full resolution).
    pub fn level(&self, l: usize) -> &GrayImage {
        &self.levels[l]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pyramid_halves_sizes_and_keeps_ramps_aligned() {
        let img = GrayImage::from_fn(65, 40, |x, _| x as f32);
        let p = Pyramid::build(img, 10, 8);
        assert_eq!(p.len(), 3);
        assert_eq!((p.level(1).width(), p.level(1).height()), (33, 20));
        assert_eq!((p.level(2).width(), p.level(2).height()), (17, 10));
        // Interior pixel i of level 1 sits at x = 2 i of level 0.
        assert!((p.level(1).get(10, 5) - 20.0).abs() < 1e-4);
    }
}
