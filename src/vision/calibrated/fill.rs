//! Inverse depth for every live pixel, and the flow it gives.
//!
//! Confident matches that lie on their epipolar lines give their own inverse depth; the rest of the frame
//! is filled by an edge-aware harmonic fill. Inverse depth is affine in the image over a plane and harmonic
//! fills reproduce affine data, so a textureless wall bounded by textured edges gets its own plane; the
//! floor bounds everything from below, since nothing visible is farther than the floor.

use rayon::prelude::*;

use super::CalibratedParams;
use super::geometry::Geometry;
use crate::vision::GrayImage;
use crate::vision::flow::FlowField;

/// Side of the fill's cells, pixels.
const CELL_PX: usize = 4;
/// Intensity step (of [0, 1] intensities) at which the fill's coupling between cells falls by e.
const FILL_EDGE_SIGMA: f32 = 0.02;
/// SOR sweeps per level of the fill, coarsest (cells of 8 · [`CELL_PX`]) first.
const FILL_SWEEPS: [usize; 4] = [200, 60, 30, 15];
/// The nearest surface considered, metres: larger inverse depths are refused as matches.
const NEAREST_M: f64 = 0.2;

/// One level of the fill: cells with their seeds' weighted sum and weight, and their pixels' summed
/// intensity and count (sums, so that a coarser level is the sum of four cells).
struct Level {
    width: usize,
    height: usize,
    seed_sum: Vec<f64>,
    seed_weight: Vec<f64>,
    intensity_sum: Vec<f32>,
    pixels: Vec<f32>,
}

impl Level {
    /// The finest level, cells of [`CELL_PX`].
    fn finest(target: &GrayImage, seeds: &[(usize, f64, f64)]) -> Self {
        let w = target.width();
        let (width, height) = (w.div_ceil(CELL_PX), target.height().div_ceil(CELL_PX));
        let cell = |i: usize| (i / w / CELL_PX) * width + (i % w) / CELL_PX;
        let mut level = Self::empty(width, height);
        for &(i, rho, weight) in seeds {
            level.seed_sum[cell(i)] += rho * weight;
            level.seed_weight[cell(i)] += weight;
        }
        for (i, &v) in target.data().iter().enumerate() {
            level.intensity_sum[cell(i)] += v;
            level.pixels[cell(i)] += 1.0;
        }
        level
    }

    fn empty(width: usize, height: usize) -> Self {
        let n = width * height;
        Self {
            width,
            height,
            seed_sum: vec![0.0; n],
            seed_weight: vec![0.0; n],
            intensity_sum: vec![0.0; n],
            pixels: vec![0.0; n],
        }
    }

    /// Cells twice as large, each the sum of up to four of these.
    fn coarser(&self) -> Self {
        let mut up = Self::empty(self.width.div_ceil(2), self.height.div_ceil(2));
        for y in 0..self.height {
            for x in 0..self.width {
                let (c, u) = (y * self.width + x, (y / 2) * up.width + x / 2);
                up.seed_sum[u] += self.seed_sum[c];
                up.seed_weight[u] += self.seed_weight[c];
                up.intensity_sum[u] += self.intensity_sum[c];
                up.pixels[u] += self.pixels[c];
            }
        }
        up
    }

    /// `sweeps` of SOR (ω = 1.9) from `rho`: seeded cells are held to their seeds' mean with a weight of
    /// 4 Σw, and every cell relaxes towards its four neighbours, each coupled by `exp(−|ΔI| / σ)` of the
    /// cells' mean intensity.
    fn relax(&self, rho: &mut [f64], sweeps: usize) {
        let (gw, n) = (self.width, self.width * self.height);
        let intensity: Vec<f32> = self.intensity_sum.iter().zip(&self.pixels).map(|(s, p)| s / p.max(1.0)).collect();
        let coupling =
            |a: usize, b: usize| f64::from((-(intensity[a] - intensity[b]).abs() / FILL_EDGE_SIGMA).exp()) + 1e-4;
        // Each cell's neighbours (left, right, up, down) and their couplings, computed once for all sweeps.
        let neighbours: Vec<[(usize, f64); 4]> = (0..n)
            .map(|c| {
                let (x, y) = (c % gw, c / gw);
                let link = |ok: bool, m: usize| if ok { (m, coupling(c, m)) } else { (c, 0.0) };
                [
                    link(x > 0, c.wrapping_sub(1)),
                    link(x + 1 < gw, c + 1),
                    link(y > 0, c.wrapping_sub(gw)),
                    link(y + 1 < self.height, c + gw),
                ]
            })
            .collect();
        for _ in 0..sweeps {
            for c in 0..n {
                let (mut num, mut den) = (4.0 * self.seed_sum[c], 4.0 * self.seed_weight[c]);
                for &(m, k) in &neighbours[c] {
                    num += k * rho[m];
                    den += k;
                }
                if den > 0.0 {
                    rho[c] += 1.9 * (num / den - rho[c]);
                }
            }
        }
    }

    /// The start of this level's relaxation from the coarser level's solution, bilinear between the
    /// coarse cells' centres.
    fn prolong(&self, coarse: &Level, rho: &[f64]) -> Vec<f64> {
        (0..self.width * self.height)
            .map(|c| {
                let at = [(c % self.width) as f64, (c / self.width) as f64];
                between_centres(rho, (coarse.width, coarse.height), 2, at)
            })
            .collect()
    }
}

/// The value at `at` of a row-major grid of `size` cells, each covering `side × side` positions of a finer
/// grid whose centres are at integers (so cell c's centre is at (c + 0.5)·side − 0.5): bilinear between
/// cell centres, clamped at the border.
fn between_centres(cells: &[f64], size: (usize, usize), side: usize, at: [f64; 2]) -> f64 {
    let (gw, gh) = size;
    let gx = ((at[0] + 0.5) / side as f64 - 0.5).clamp(0.0, (gw - 1) as f64);
    let gy = ((at[1] + 0.5) / side as f64 - 0.5).clamp(0.0, (gh - 1) as f64);
    let (x0, y0) = (gx.floor() as usize, gy.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(gw - 1), (y0 + 1).min(gh - 1));
    let (fx, fy) = (gx - x0 as f64, gy - y0 as f64);
    let v = |x: usize, y: usize| cells[y * gw + x];
    (v(x0, y0) * (1.0 - fx) + v(x1, y0) * fx) * (1.0 - fy) + (v(x0, y1) * (1.0 - fx) + v(x1, y1) * fx) * fy
}

/// Edge-aware harmonic fill of inverse depth on cells of [`CELL_PX`] from seeds `(pixel index, ρ, weight)`,
/// coarse to fine ([`FILL_SWEEPS`] per level, finest last; a cascade: each level starts from the coarser
/// one's solution, so that a few sweeps per level carry the seeds across the frame). Returns the finest
/// cells, row-major.
fn fill(target: &GrayImage, seeds: &[(usize, f64, f64)]) -> (usize, usize, Vec<f64>) {
    let mut levels = vec![Level::finest(target, seeds)];
    while levels.len() < FILL_SWEEPS.len() {
        let next = levels[levels.len() - 1].coarser();
        levels.push(next);
    }
    let coarsest = &levels[levels.len() - 1];
    let seeded = coarsest.seed_weight.iter().sum::<f64>();
    let mean = if seeded > 0.0 { coarsest.seed_sum.iter().sum::<f64>() / seeded } else { 0.0 };
    let mut rho = vec![mean; coarsest.width * coarsest.height];
    for (depth, sweeps) in FILL_SWEEPS.iter().enumerate() {
        let level = &levels[levels.len() - 1 - depth];
        if depth > 0 {
            rho = level.prolong(&levels[levels.len() - depth], &rho);
        }
        level.relax(&mut rho, *sweeps);
    }
    let finest = &levels[0];
    (finest.width, finest.height, rho)
}

/// The flow that `geometry` gives every pixel of `target` once its inverse depth is known: confident
/// matches of `flow` keep their own, the rest are filled ([`fill`], bilinear between cell centres); with
/// the floor on, no pixel lies under the floor.
pub fn geometric_flow(
    target: &GrayImage,
    flow: &FlowField,
    unc: &GrayImage,
    geometry: &Geometry,
    params: &CalibratedParams,
) -> FlowField {
    let (w, h) = (target.width(), target.height());
    let pixel = |i: usize| [(i % w) as f64, (i / w) as f64];
    let floor = |x: [f64; 2]| if params.floor { geometry.floor_inverse_depth(x) } else { 0.0 };
    let own: Vec<Option<f64>> = (0..w * h)
        .into_par_iter()
        .map(|i| {
            let x = pixel(i);
            let f = flow.data()[i];
            let y = [x[0] + f64::from(f[0]), x[1] + f64::from(f[1])];
            let rho = geometry.inverse_depth(x, y);
            let lowest = 0.95 * floor(x) - 0.01;
            (unc.data()[i] < params.max_uncertainty
                && geometry.epipolar_distance(x, y) < params.max_epipolar_px
                && rho > lowest
                && rho < 1.0 / NEAREST_M)
                .then_some(rho)
        })
        .collect();
    let seeds: Vec<(usize, f64, f64)> =
        own.iter().enumerate().filter_map(|(i, r)| r.map(|rho| (i, rho, f64::from(1.0 - unc.data()[i])))).collect();
    let (gw, gh, cells) = fill(target, &seeds);
    let filled = |x: [f64; 2]| between_centres(&cells, (gw, gh), CELL_PX, x);
    FlowField::from_fn_par(w, h, |px, py| {
        let i = py * w + px;
        let x = pixel(i);
        let rho = own[i].unwrap_or_else(|| filled(x)).max(floor(x));
        geometry.project(x, rho).map_or(flow.data()[i], |q| [(q[0] - x[0]) as f32, (q[1] - x[1]) as f32])
    })
}
