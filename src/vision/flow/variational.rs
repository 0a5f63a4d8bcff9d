//! Optional variational refinement: a few Jacobi sweeps of a linearised Horn–Schunck energy.
//!
//! DIS follows densification with a variational step that removes patch-grid artefacts and fills weakly
//! textured areas from their neighbours. This is the simplest version: brightness constancy linearised
//! around the current flow, plus quadratic smoothness with weight `α²`, solved by Jacobi iterations.
//! Brightness constancy is applied to high-passed images (each minus its Gaussian blur, σ = 3 px), because
//! reference and live runs are lit differently; and the update is clamped to one pixel per level, the
//! range where the linearisation holds.

use super::FlowField;
use crate::vision::filter::{gaussian_blur, sobel};
use crate::vision::image::{GrayImage, Image};
use rayon::prelude::*;

/// Refines `flow` (target → source) by `iterations` Jacobi sweeps with smoothness weight `alpha`
/// (in intensity units per pixel of flow, intensities in `[0, 1]`).
pub(super) fn refine(
    target: &GrayImage,
    source: &GrayImage,
    flow: &FlowField,
    alpha: f32,
    iterations: usize,
) -> FlowField {
    let (w, h) = (target.width(), target.height());
    if iterations == 0 || w < 3 || h < 3 {
        return flow.clone();
    }
    let warped = GrayImage::from_fn_par(w, h, |x, y| {
        let f = flow.get(x, y);
        source.sample_clamped(x as f32 + f[0], y as f32 + f[1])
    });
    let high_pass = |img: &GrayImage| {
        let low = gaussian_blur(img, 3.0);
        Image::from_fn_par(w, h, |x, y| img.get(x, y) - low.get(x, y))
    };
    let (warped, target) = (high_pass(&warped), high_pass(target));
    let (ix, iy) = sobel(&warped);
    let a2 = alpha * alpha;
    let mut cur = flow.clone();
    for _ in 0..iterations {
        let mut next = vec![[0.0f32; 2]; w * h];
        next.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
            let up = cur.row(y.saturating_sub(1));
            let mid = cur.row(y);
            let dn = cur.row((y + 1).min(h - 1));
            for (x, o) in row.iter_mut().enumerate() {
                let l = mid[x.saturating_sub(1)];
                let r = mid[(x + 1).min(w - 1)];
                let avg = [(l[0] + r[0] + up[x][0] + dn[x][0]) / 4.0, (l[1] + r[1] + up[x][1] + dn[x][1]) / 4.0];
                let f0 = flow.get(x, y);
                let (gx, gy) = (ix.get(x, y), iy.get(x, y));
                let it = warped.get(x, y) - target.get(x, y);
                let lin = gx * (avg[0] - f0[0]) + gy * (avg[1] - f0[1]) + it;
                let k = lin / (a2 + gx * gx + gy * gy);
                let d = [(avg[0] - gx * k - f0[0]).clamp(-1.0, 1.0), (avg[1] - gy * k - f0[1]).clamp(-1.0, 1.0)];
                *o = [f0[0] + d[0], f0[1] + d[1]];
            }
        });
        cur = Image::from_vec(w, h, next).expect("same size");
    }
    cur
}
