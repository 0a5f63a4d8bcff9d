//! Densification: from overlapping patch displacements to one flow vector per pixel (DIS §2.2).
//!
//! Each pixel takes the average of the displacements of the patches that cover it, weighted by how well
//! each displacement explains that very pixel: `λ = 1 / max(1, |d|)`, with `d` the mean-normalised
//! photometric difference in 8-bit levels. A patch straddling a depth edge thus contributes mostly to the
//! pixels on its own surface. The weight is also scaled by the patch's texture confidence, so a textured
//! patch overrides a flat one that overlaps it.
//!
//! Before that, [`propagate`] fills weakly textured patches (walls, plain floors) from their neighbours on
//! the patch grid: the photometric fit says nothing there, and the flow of the surrounding edges is a far
//! better guess than the drift a noise-fitting patch would produce.

use super::FlowField;
use super::patch::{PatchFlow, covering};
use crate::vision::image::{GrayImage, Image};
use rayon::prelude::*;

/// Overlapping patches on a grid: origins along x and y, patch size, and per-patch flows (row-major).
pub(super) struct PatchGrid<'a> {
    /// Patch origins along x.
    pub xs: &'a [usize],
    /// Patch origins along y.
    pub ys: &'a [usize],
    /// Patch side.
    pub p: usize,
    /// Refined patches, `ys.len() × xs.len()`, row-major.
    pub patches: &'a [PatchFlow],
}

/// Jacobi sweeps of `u ← c · u_fit + (1 − c) · mean(4-neighbours)` on the `nx × ny` patch grid: each
/// patch is anchored to its own fit in proportion to its confidence `c` and interpolated from its
/// neighbours otherwise (a screened diffusion). Patch means are left as fitted.
pub(super) fn propagate(patches: &mut [PatchFlow], nx: usize, ny: usize, iterations: usize) {
    if nx * ny != patches.len() || patches.is_empty() {
        return;
    }
    let fit: Vec<[f32; 2]> = patches.iter().map(|p| p.u).collect();
    let mut cur = fit.clone();
    for _ in 0..iterations {
        let next: Vec<[f32; 2]> = (0..nx * ny)
            .into_par_iter()
            .map(|i| {
                let (x, y) = (i % nx, i / nx);
                let (mut s, mut n) = ([0.0f32; 2], 0.0f32);
                for (ok, j) in
                    [(x > 0, i.wrapping_sub(1)), (x + 1 < nx, i + 1), (y > 0, i.wrapping_sub(nx)), (y + 1 < ny, i + nx)]
                {
                    if ok {
                        s = [s[0] + cur[j][0], s[1] + cur[j][1]];
                        n += 1.0;
                    }
                }
                let c = patches[i].confidence;
                if n == 0.0 {
                    return fit[i];
                }
                [c * fit[i][0] + (1.0 - c) * s[0] / n, c * fit[i][1] + (1.0 - c) * s[1] / n]
            })
            .collect();
        cur = next;
    }
    for (p, u) in patches.iter_mut().zip(cur) {
        p.u = u;
    }
}

/// Dense flow on the target grid from the refined patches.
pub(super) fn densify(target: &GrayImage, source: &GrayImage, grid: &PatchGrid<'_>) -> FlowField {
    let (w, h) = (target.width(), target.height());
    let cols: Vec<_> = (0..w).map(|x| covering(grid.xs, grid.p, x)).collect();
    let nx = grid.xs.len();
    let mut out = vec![[0.0f32; 2]; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let ry = covering(grid.ys, grid.p, y);
        let trow = target.row(y);
        for (x, o) in row.iter_mut().enumerate() {
            let (mut sx, mut sy, mut sw) = (0.0f32, 0.0f32, 0.0f32);
            for iy in ry.clone() {
                for ix in cols[x].clone() {
                    let pf = &grid.patches[iy * nx + ix];
                    let s = source.sample_clamped(x as f32 + pf.u[0], y as f32 + pf.u[1]);
                    let d = 255.0 * ((s - pf.mean_s) - (trow[x] - pf.mean_t));
                    let wgt = (pf.confidence + 0.05) / d.abs().max(1.0);
                    sx += wgt * pf.u[0];
                    sy += wgt * pf.u[1];
                    sw += wgt;
                }
            }
            *o = if sw > 0.0 { [sx / sw, sy / sw] } else { [0.0, 0.0] };
        }
    });
    Image::from_vec(w, h, out).expect("same size")
}
