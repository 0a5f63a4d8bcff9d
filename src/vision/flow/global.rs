//! Global translation search: a cheap stand-in prior when the caller has no homography.
//!
//! Coarse-to-fine Lucas–Kanade only captures displacements of a few pixels at the coarsest level, and the
//! fine textures of indoor scenes (carpet, wood grain) vanish there, so a robot's yaw offset of a few
//! degrees (tens of pixels) is often missed. Edges (wall corners, furniture outlines) do survive
//! downsampling, so an exhaustive search of the translation that best correlates the gradient-magnitude
//! images of a coarse level recovers the dominant shift robustly; it then seeds the pyramid like a prior.

use crate::vision::filter::sobel;
use crate::vision::image::GrayImage;
use rayon::prelude::*;

/// Zero-mean gradient magnitude of `img`.
fn edges(img: &GrayImage) -> GrayImage {
    let (gx, gy) = sobel(img);
    let mag = GrayImage::from_fn_par(img.width(), img.height(), |x, y| gx.get(x, y).hypot(gy.get(x, y)));
    let mean = mag.data().iter().sum::<f32>() / mag.data().len().max(1) as f32;
    mag.map(|v| v - mean)
}

/// Integer translation `d` (within `±radius` pixels) maximising the normalised correlation of the
/// gradient magnitudes of `target(x)` and `source(x + d)` over their overlap, which must cover at least half
/// of the image; `None` when no shift qualifies or the images carry no edges.
pub(super) fn best_translation(target: &GrayImage, source: &GrayImage, radius: usize) -> Option<[f32; 2]> {
    let (t, s) = (edges(target), edges(source));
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
            let (mut ts, mut ss, mut st) = (0.0f32, 0.0f32, 0.0f32);
            for y in y0..y1 {
                let (tr, sr) = (t.row(y as usize), s.row((y + dy) as usize));
                for x in x0..x1 {
                    let (a, b) = (tr[x as usize], sr[(x + dx) as usize]);
                    ts += a * a;
                    ss += b * b;
                    st += a * b;
                }
            }
            let den = (ts * ss).sqrt();
            (den > 1e-12).then(|| (st / den, dx, dy))
        })
        .collect();
    let best = scored.into_iter().max_by(|a, b| a.0.total_cmp(&b.0))?;
    (best.0 > 0.0).then_some([best.1 as f32, best.2 as f32])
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
        assert_eq!(best_translation(&target, &source, 10), Some([5.0, -3.0]));
        assert_eq!(best_translation(&GrayImage::new(80, 60, 0.5), &source, 10), None);
    }
}
