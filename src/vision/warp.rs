//! Backward warping of the reference onto the live grid.
//!
//! CSCDNet compares the live frame with the reference *as seen from the live viewpoint*; with a flow field
//! (live → reference) that is a bilinear lookup per live pixel. Pixels whose correspondence falls outside
//! the reference are marked invalid (and set to zero) so later stages can ignore them.

use super::VisionError;
use super::flow::FlowField;
use super::image::{Image, Mask, Pixel};
use rayon::prelude::*;

/// A warped image and where it is valid.
#[derive(Debug, Clone, PartialEq)]
pub struct Warped<T> {
    /// The source resampled on the flow's grid (zero where invalid).
    pub image: Image<T>,
    /// `true` where the correspondence lies inside the source.
    pub valid: Mask,
}

/// Resamples `source` at `target_xy + flow(target_xy)` for every pixel of the flow's grid.
///
/// Works for any pixel type: grey ([`crate::vision::GrayImage`]), RGB ([`crate::vision::RgbImage`]) or
/// flow fields themselves. The source may have a different size from the flow.
pub fn warp<T: Pixel>(source: &Image<T>, flow: &FlowField) -> Result<Warped<T>, VisionError> {
    let (w, h) = (flow.width(), flow.height());
    if source.width() == 0 || source.height() == 0 {
        return Err(VisionError::SizeMismatch { a: (w, h), b: (source.width(), source.height()) });
    }
    let mut px = vec![T::zero(); w * h];
    let mut valid = vec![false; w * h];
    px.par_chunks_mut(w.max(1)).zip(valid.par_chunks_mut(w.max(1))).enumerate().for_each(|(y, (prow, vrow))| {
        for (x, f) in flow.row(y).iter().enumerate() {
            if let Some(v) = source.sample(x as f32 + f[0], y as f32 + f[1]) {
                prow[x] = v;
                vrow[x] = true;
            }
        }
    });
    Ok(Warped { image: Image::from_vec(w, h, px)?, valid: Image::from_vec(w, h, valid)? })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::RgbImage;

    #[test]
    fn warping_a_shifted_image_reproduces_the_target() {
        let f = |x: f32, y: f32| [(0.1 * x).sin() * 0.5 + 0.5, (0.07 * y).cos() * 0.5 + 0.5, 0.01 * (x + y)];
        let (dx, dy) = (2.5f32, -1.25f32);
        let source = RgbImage::from_fn(64, 48, |x, y| f(x as f32, y as f32));
        let flow = FlowField::new(64, 48, [dx, dy]);
        let out = warp(&source, &flow).unwrap();
        for y in 0..48 {
            for x in 0..64 {
                let inside = (x as f32 + dx) <= 63.5 && (y as f32 + dy) >= -0.5;
                assert_eq!(out.valid.get(x, y), inside, "({x},{y})");
                if x < 60 && y > 2 {
                    let want = f(x as f32 + dx, y as f32 + dy);
                    let got = out.image.get(x, y);
                    for c in 0..3 {
                        assert!((got[c] - want[c]).abs() < 2e-3, "({x},{y}) {got:?} {want:?}");
                    }
                }
            }
        }
    }
}
