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
/// in tens of sweeps, where plain Jacobi sweeps needed about 200 (`examples/flow_eval`).
const OVER_RELAXATION: f32 = 1.8;

/// [`propagate`] stops once no patch moved by more than this in a sweep (pixels of the level).
const PROPAGATION_TOLERANCE_PX: f32 = 0.005;

/// Mean squared residual (intensities in `[0, 1]`) at which a patch's fit anchors the fill half as much as
/// its texture alone would: an RMS residual of about 4.4 grey levels. Chosen on the project's simulator
/// (`examples/flow_eval`, median EPE 3.73 px without this term; 3.43 / 3.31 / 3.33 / 3.67 px at 1e-3 /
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
///
/// Each output row gathers the rows of patches that cover it, patch by patch: a patch's displacement is the
/// same for all its pixels, so its row segment is sampled with one set of bilinear weights
/// ([`GrayImage::sample_shifted_block`], as the patches themselves are) instead of locating and clamping
/// four taps per pixel and patch. Every pixel still adds its patches in the same order, row of patches
/// first.
pub(super) fn densify(target: &GrayImage, source: &GrayImage, grid: &PatchGrid<'_>) -> FlowField {
    let (w, h) = (target.width(), target.height());
    let nx = grid.xs.len();
    let mut out = vec![[0.0f32; 2]; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        let trow = target.row(y);
        let mut sums = vec![[0.0f32; 3]; w];
        let mut samples = vec![0.0f32; grid.p];
        for iy in covering(grid.ys, grid.p, y) {
            for (ix, &ox) in grid.xs.iter().enumerate() {
                let end = (ox + grid.p).min(w);
                let pf = &grid.patches[iy * nx + ix];
                add_patch(source, (ox, y), pf, &trow[ox..end], &mut sums[ox..end], &mut samples);
            }
        }
        for (o, [sx, sy, sw]) in row.iter_mut().zip(sums) {
            *o = if sw > 0.0 { [sx / sw, sy / sw] } else { [0.0, 0.0] };
        }
    });
    Image::from_vec(w, h, out).expect("same size")
}

/// Adds patch `pf`'s weighted displacement to the pixels `left ..` of row `y` (`target` holds their values,
/// `sums` their running `[Σ w·u, Σ w·v, Σ w]`, `samples` room for as many source samples): the weight is
/// the patch's texture confidence over the mean-normalised difference that its displacement leaves at each
/// pixel.
fn add_patch(
    source: &GrayImage,
    (left, y): (usize, usize),
    pf: &PatchFlow,
    target: &[f32],
    sums: &mut [[f32; 3]],
    samples: &mut [f32],
) {
    let samples = &mut samples[..target.len()];
    source.sample_shifted_block((left, y), (target.len(), 1), pf.u, samples);
    for ((sum, &t), &s) in sums.iter_mut().zip(target).zip(samples.iter()) {
        let d = 255.0 * ((s - pf.mean_s) - (t - pf.mean_t));
        let wgt = (pf.confidence + 0.05) / d.abs().max(1.0);
        *sum = [sum[0] + wgt * pf.u[0], sum[1] + wgt * pf.u[1], sum[2] + wgt];
    }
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

    /// The row-segment reads give every pixel the flow of the per-pixel definition: the average of its
    /// covering patches' displacements, each weighted by its confidence over the mean-normalised difference
    /// that it leaves at that pixel, the source sampled bilinearly with clamping; patches reaching past the
    /// source's borders included.
    #[test]
    fn densify_averages_the_covering_patches_as_each_pixel_defines_it() {
        let (w, h, p) = (37, 29, 8);
        let image = |phase: f32| {
            GrayImage::from_fn(w, h, |x, y| 0.5 + 0.4 * ((x as f32 * 0.37 + phase).sin() * (y as f32 * 0.23).cos()))
        };
        let (target, source) = (image(0.0), image(0.9));
        let (xs, ys) = (super::super::patch::axis_origins(w, p, 4), super::super::patch::axis_origins(h, p, 4));
        let patches: Vec<PatchFlow> = (0..xs.len() * ys.len())
            .map(|i| PatchFlow {
                u: [(i as f32 * 0.77).sin() * 6.0, (i as f32 * 0.31).cos() * 5.0],
                mean_t: 0.5,
                mean_s: 0.45 + 0.001 * i as f32,
                confidence: (i % 5) as f32 / 5.0,
                residual: 0.0,
            })
            .collect();
        let flow = densify(&target, &source, &PatchGrid { xs: &xs, ys: &ys, p, patches: &patches });
        for y in 0..h {
            for x in 0..w {
                let (mut sx, mut sy, mut sw) = (0.0f32, 0.0f32, 0.0f32);
                for iy in covering(&ys, p, y) {
                    for ix in covering(&xs, p, x) {
                        let pf = &patches[iy * xs.len() + ix];
                        let s = source.sample_clamped(x as f32 + pf.u[0], y as f32 + pf.u[1]);
                        let d = 255.0 * ((s - pf.mean_s) - (target.get(x, y) - pf.mean_t));
                        let wgt = (pf.confidence + 0.05) / d.abs().max(1.0);
                        (sx, sy, sw) = (sx + wgt * pf.u[0], sy + wgt * pf.u[1], sw + wgt);
                    }
                }
                let (want, got) = ([sx / sw, sy / sw], flow.get(x, y));
                assert!(
                    (want[0] - got[0]).abs() < 1e-3 && (want[1] - got[1]).abs() < 1e-3,
                    "({x},{y}): {got:?}, want {want:?}"
                );
            }
        }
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
