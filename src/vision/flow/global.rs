//! Global seeds of the pyramid: a translation search, and the check that picks between it and the caller's
//! homography.
//!
//! Coarse-to-fine Lucas–Kanade only captures displacements of a few pixels at the coarsest level, and the
//! fine textures of indoor scenes (carpet, wood grain) vanish there, so a robot's yaw offset of a few
//! degrees (tens of pixels) is often missed. Edges (wall corners, furniture outlines) do survive
//! downsampling, so an exhaustive search of the translation that best correlates the gradient-magnitude
//! images of a coarse level recovers the dominant shift robustly.
//!
//! The caller's homography (the pipeline's comes from RANSAC on patch-descriptor matches) is usually the
//! better seed, but on repetitive floors and shelves it can lock onto the wrong repetition and send the
//! whole pyramid hundreds of pixels astray. The same edge correlation, evaluated under each candidate,
//! decides which seed the pyramid starts from.

use crate::vision::filter::sobel;
use crate::vision::image::GrayImage;
use crate::vision::ransac::Homography;
use rayon::prelude::*;

/// Zero-mean gradient magnitude of `img`.
fn edges(img: &GrayImage) -> GrayImage {
    let (gx, gy) = sobel(img);
    let mag = GrayImage::from_fn_par(img.width(), img.height(), |x, y| gx.get(x, y).hypot(gy.get(x, y)));
    let mean = mag.data().iter().sum::<f32>() / mag.data().len().max(1) as f32;
    mag.map(|v| v - mean)
}

/// Normalised correlation from its sums, `None` without edges.
fn correlation(ts: f32, ss: f32, st: f32) -> Option<f32> {
    let den = (ts * ss).sqrt();
    (den > 1e-12).then(|| st / den)
}

/// Sums of squares over rectangles in constant time (a summed-area table).
struct Energy {
    width: usize,
    table: Vec<f64>,
}

impl Energy {
    fn of(img: &GrayImage) -> Self {
        let (w, h) = (img.width(), img.height());
        let mut table = vec![0.0f64; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0.0f64;
            for (x, &v) in img.row(y).iter().enumerate() {
                row += f64::from(v) * f64::from(v);
                table[(y + 1) * (w + 1) + x + 1] = table[y * (w + 1) + x + 1] + row;
            }
        }
        Self { width: w + 1, table }
    }

    /// `Σ v²` over `[x0, x1) × [y0, y1)`.
    fn sum(&self, x0: usize, y0: usize, x1: usize, y1: usize) -> f32 {
        let at = |x: usize, y: usize| self.table[y * self.width + x];
        (at(x1, y1) - at(x0, y1) - at(x1, y0) + at(x0, y0)) as f32
    }
}

/// The gradient-magnitude images of a target and a source at one (coarse) pyramid level.
pub(super) struct Edges {
    target: GrayImage,
    source: GrayImage,
    target_energy: Energy,
    source_energy: Energy,
}

impl Edges {
    /// Edges of both images; they must have the same size.
    pub fn new(target: &GrayImage, source: &GrayImage) -> Self {
        let (target, source) = rayon::join(|| edges(target), || edges(source));
        let (target_energy, source_energy) = (Energy::of(&target), Energy::of(&source));
        Self { target, source, target_energy, source_energy }
    }

    /// Integer translation `d` (within `±radius` pixels) maximising the normalised correlation of
    /// `target(x)` and `source(x + d)` over their overlap, which must cover at least half of the image;
    /// `None` when no shift qualifies or the images carry no edges. Each shift costs one dot product per
    /// row; the two energies of its overlap come from summed-area tables.
    pub fn best_translation(&self, radius: usize) -> Option<[f32; 2]> {
        let (t, s) = (&self.target, &self.source);
        let (w, h) = (t.width() as isize, t.height() as isize);
        let r = radius as isize;
        let shifts: Vec<(isize, isize)> = (-r..=r).flat_map(|dy| (-r..=r).map(move |dx| (dx, dy))).collect();
        let scored: Vec<(f32, isize, isize)> = shifts
            .par_iter()
            .filter_map(|&(dx, dy)| {
                let (x0, x1) = (0.max(-dx), w.min(w - dx));
                let (y0, y1) = (0.max(-dy), h.min(h - dy));
                if (x1 - x0) * (y1 - y0) * 2 < w * h {
                    return None;
                }
                let (xa, xb) = (x0 as usize, x1 as usize);
                let (sa, sb) = ((x0 + dx) as usize, (x1 + dx) as usize);
                let mut st = 0.0f32;
                for y in y0..y1 {
                    let (tr, sr) = (&t.row(y as usize)[xa..xb], &s.row((y + dy) as usize)[sa..sb]);
                    st += tr.iter().zip(sr).map(|(a, b)| a * b).sum::<f32>();
                }
                let (ya, yb) = (y0 as usize, y1 as usize);
                let ts = self.target_energy.sum(xa, ya, xb, yb);
                let ss = self.source_energy.sum(sa, (y0 + dy) as usize, sb, (y1 + dy) as usize);
                correlation(ts, ss, st).map(|c| (c, dx, dy))
            })
            .collect();
        let best = scored.into_iter().max_by(|a, b| a.0.total_cmp(&b.0))?;
        (best.0 > 0.0).then_some([best.1 as f32, best.2 as f32])
    }

    /// The same correlation for a homography `h` (target → source pixels of this level): `target(x)`
    /// against `source(h(x))` over the pixels `h` keeps inside the source, at least half of the image.
    pub fn score(&self, h: &Homography) -> Option<f32> {
        let (t, s) = (&self.target, &self.source);
        let sums = (0..t.height())
            .into_par_iter()
            .map(|y| {
                let (mut ts, mut ss, mut st, mut n) = (0.0f32, 0.0f32, 0.0f32, 0usize);
                for (x, &a) in t.row(y).iter().enumerate() {
                    let Some(q) = h.apply([x as f64, y as f64]) else { continue };
                    if let Some(b) = s.sample(q[0] as f32, q[1] as f32) {
                        ts += a * a;
                        ss += b * b;
                        st += a * b;
                        n += 1;
                    }
                }
                (ts, ss, st, n)
            })
            .reduce(|| (0.0, 0.0, 0.0, 0), |a, b| (a.0 + b.0, a.1 + b.1, a.2 + b.2, a.3 + b.3));
        let (ts, ss, st, n) = sums;
        if n * 2 < t.width() * t.height() {
            return None;
        }
        correlation(ts, ss, st)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn finds_the_shift_of_a_blocky_scene() {
        let scene = |x: f32, y: f32| {
            if (x / 9.0).floor() as i32 % 3 == 0 || (y / 7.0).floor() as i32 % 4 == 1 { 0.8 } else { 0.2 }
        };
        let source = GrayImage::from_fn(80, 60, |x, y| scene(x as f32, y as f32));
        let target = GrayImage::from_fn(80, 60, |x, y| scene(x as f32 + 5.0, y as f32 - 3.0));
        let edges = Edges::new(&target, &source);
        assert_eq!(edges.best_translation(10), Some([5.0, -3.0]));
        assert_eq!(Edges::new(&GrayImage::new(80, 60, 0.5), &source).best_translation(10), None);
        // Scoring a homography agrees: the true shift beats a wrong one and the identity.
        let right = edges.score(&Homography::translation(5.0, -3.0)).unwrap();
        assert!(right > 0.99, "{right}");
        assert!(right > edges.score(&Homography::translation(-4.0, 2.0)).unwrap());
        assert!(right > edges.score(&Homography::identity()).unwrap());
        // A homography that maps most of the target outside the source is not scored.
        assert_eq!(edges.score(&Homography::translation(60.0, 0.0)), None);
    }
}
