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

/// Relaxation factor of [`propagate`]'s successive over-relaxation: at 1.8 the fill of a 80 × 60 grid settles
/// in tens of sweeps, where plain Jacobi sweeps needed about 200 (`examples/flow_eval.rs`).
const OVER_RELAXATION: f32 = 1.8;

/// [`propagate`] stops once no patch moved by more than this in a sweep (pixels of the level).
const PROPAGATION_TOLERANCE_PX: f32 = 0.005;

/// Mean squared residual (intensities in `[0, 1]`) at which a patch's fit anchors the fill half as much as
/// its texture alone would: an RMS residual of about 4.4 grey levels. Chosen on the project's simulator
/// (`examples/flow_eval.rs`, median EPE 3.73 px without this term; 3.43 / 3.31 / 3.33 / 3.67 px at 1e-3 /
/// 3e-4 / 1e-4 / 3e-5).
const HALF_ANCHOR_RESIDUAL: f32 = 3e-4;

/// How strongly a patch's own fit holds in [`propagate`]: its texture confidence, lowered where the fit
/// does not explain the patch (an occlusion, a repeated texture locked one period off), so that such a
/// patch is corrected by its neighbours instead of spreading its error over the wall beside it.
fn anchor_weight(patch: &PatchFlow) -> f32 {
    patch.confidence / (1.0 + patch.residual / HALF_ANCHOR_RESIDUAL)
}

/// Solves `u = c · u_fit + (1 − c) · mean(4-neighbours of u)` on the `nx × ny` patch grid by at most
/// `max_sweeps` sweeps of successive over-relaxation: each patch is anchored to its own fit in proportion to
/// `c` ([`anchor_weight`]: its texture and how well the fit explains it) and interpolated from its
/// neighbours otherwise (a screened diffusion), so a flat wall takes the flow of the edges around it.
/// Solved to convergence rather than for a few sweeps, because a fill that stops early leaves the wall's
/// interior at its drifted fit. Patch means are left as fitted.
pub(super) fn propagate(patches: &mut [PatchFlow], nx: usize, ny: usize, max_sweeps: usize) {
    if nx * ny != patches.len() || patches.is_empty() {
        return;
    }
    let fit: Vec<[f32; 2]> = patches.iter().map(|p| p.u).collect();
    let anchors: Vec<f32> = patches.iter().map(anchor_weight).collect();
    let mut u = fit.clone();
    for _ in 0..max_sweeps {
        let mut largest_step = 0.0f32;
        for i in 0..nx * ny {
            let (x, y) = (i % nx, i / nx);
            let (mut sum, mut n) = ([0.0f32; 2], 0.0f32);
            for (inside, j) in
                [(x > 0, i.wrapping_sub(1)), (x + 1 < nx, i + 1), (y > 0, i.wrapping_sub(nx)), (y + 1 < ny, i + nx)]
            {
                if inside {
                    sum = [sum[0] + u[j][0], sum[1] + u[j][1]];
                    n += 1.0;
                }
            }
            if n == 0.0 {
                continue;
            }
            let c = anchors[i];
            for k in 0..2 {
                let step = OVER_RELAXATION * (c * fit[i][k] + (1.0 - c) * sum[k] / n - u[i][k]);
                u[i][k] += step;
                largest_step = largest_step.max(step.abs());
            }
        }
        if largest_step < PROPAGATION_TOLERANCE_PX {
            break;
        }
    }
    for (p, v) in patches.iter_mut().zip(u) {
        p.u = v;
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

#[cfg(test)]
mod tests {
    use super::*;

    /// Between two columns of textured patches, a flat stretch whose fits drifted takes the harmonic
    /// interpolation of their flows, which on this grid is linear across it; the textured patches keep
    /// their own fits.
    #[test]
    fn a_flat_stretch_between_two_edges_takes_their_flows_linearly() {
        let (nx, ny) = (12, 7);
        let patch = |u, confidence| PatchFlow { u, mean_t: 0.5, mean_s: 0.5, confidence, residual: 0.0 };
        let mut patches: Vec<PatchFlow> = (0..nx * ny)
            .map(|i| match i % nx {
                0 => patch([0.0, 0.0], 1.0),
                x if x == nx - 1 => patch([11.0, -5.5], 1.0),
                _ => patch([40.0, 30.0], 0.0),
            })
            .collect();
        propagate(&mut patches, nx, ny, 1000);
        for (i, p) in patches.iter().enumerate() {
            let t = (i % nx) as f32 / (nx - 1) as f32;
            let want = [11.0 * t, -5.5 * t];
            assert!(
                (p.u[0] - want[0]).abs() < 0.05 && (p.u[1] - want[1]).abs() < 0.05,
                "{:?} at {i}, want {want:?}",
                p.u
            );
        }
        // Without sweeps the fits stay as they are.
        let mut untouched = vec![patch([40.0, 30.0], 0.0); nx * ny];
        propagate(&mut untouched, nx, ny, 0);
        assert!(untouched.iter().all(|p| p.u == [40.0, 30.0]));
    }

    /// A textured patch whose fit leaves a large residual (an occlusion, a texture locked one period off)
    /// takes its neighbours' flow; one that its fit explains keeps its own.
    #[test]
    fn a_textured_patch_that_its_fit_does_not_explain_takes_its_neighbours_flow() {
        let (nx, ny, centre) = (5, 5, 12);
        let neighbour = PatchFlow { u: [1.0, 2.0], mean_t: 0.5, mean_s: 0.5, confidence: 1.0, residual: 0.0 };
        for (residual, want) in [(0.0, [20.0, 0.0]), (0.05, [1.0, 2.0])] {
            let mut patches = vec![neighbour; nx * ny];
            patches[centre] = PatchFlow { u: [20.0, 0.0], residual, ..neighbour };
            propagate(&mut patches, nx, ny, 100);
            let u = patches[centre].u;
            assert!(
                (u[0] - want[0]).abs() < 0.5 && (u[1] - want[1]).abs() < 0.5,
                "residual {residual}: {u:?}, want {want:?}"
            );
        }
    }
}
