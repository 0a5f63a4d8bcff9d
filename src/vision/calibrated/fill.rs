//! Inverse depth for every live pixel, and the flow it gives.
//!
//! Confident matches that lie on their epipolar lines give their own inverse depth; the rest of the frame
//! is filled by an edge-aware harmonic fill. Inverse depth is affine in the image over a plane and harmonic
//! fills reproduce affine data, so a textureless wall bounded by textured edges gets its own plane; the
//! floor bounds everything from below, since nothing visible is farther than the floor.

use super::CalibratedParams;
use super::geometry::Geometry;
use crate::vision::GrayImage;
use crate::vision::flow::FlowField;
use crate::vision::image::Image;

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
        for (y, row) in target.data().chunks_exact(w).enumerate() {
            let cells = (y / CELL_PX) * width;
            for (x, &v) in row.iter().enumerate() {
                level.intensity_sum[cells + x / CELL_PX] += v;
                level.pixels[cells + x / CELL_PX] += 1.0;
            }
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

    /// Each cell's mean intensity.
    fn mean_intensities(&self) -> Vec<f32> {
        self.intensity_sum.iter().zip(&self.pixels).map(|(s, p)| s / p.max(1.0)).collect()
    }

    /// `sweeps` of SOR ([`OMEGA`]) from `rho`: seeded cells are held to their seeds' mean with a weight of
    /// 4 Σw, and every cell relaxes towards its four neighbours, each coupled by `exp(−|ΔI| / σ)` of the
    /// cells' mean intensity.
    fn relax(&self, rho: &mut [f64], sweeps: usize) {
        let (gw, n) = (self.width, self.width * self.height);
        let intensity = self.mean_intensities();
        let cells: Vec<Relaxation> = (0..n)
            .map(|c| {
                let (x, y) = (c % gw, c / gw);
                let link = |ok: bool, m: usize| if ok { (m, coupling(&intensity, c, m)) } else { (c, 0.0) };
                let links = [
                    link(x > 0, c.wrapping_sub(1)),
                    link(x + 1 < gw, c + 1),
                    link(y > 0, c.wrapping_sub(gw)),
                    link(y + 1 < self.height, c + gw),
                ];
                Relaxation::new(self.seed_sum[c], self.seed_weight[c], links)
            })
            .collect();
        for _ in 0..sweeps {
            for (c, cell) in cells.iter().enumerate() {
                rho[c] = cell.update(rho, c);
            }
        }
    }

    /// The start of this level's relaxation from the coarser level's solution, bilinear between the
    /// coarse cells' centres.
    fn prolong(&self, coarse: &Level, rho: &[f64]) -> Vec<f64> {
        BetweenCentres::new((coarse.width, coarse.height), 2, (self.width, self.height)).all(rho)
    }
}

/// Over-relaxation factor of the fill's SOR sweeps.
const OMEGA: f64 = 1.9;

/// The fill's coupling between cells `a` and `b` of mean intensities `intensity`: `exp(−|ΔI| / σ)`, never
/// quite zero so that every cell is connected.
fn coupling(intensity: &[f32], a: usize, b: usize) -> f64 {
    f64::from((-(intensity[a] - intensity[b]).abs() / FILL_EDGE_SIGMA).exp()) + 1e-4
}

/// One cell's SOR update, `ρ ← (1 − ω) ρ + ω (4a + Σ k_i ρ_i) / (4w + Σ k_i)` for its seeds' weighted sum
/// `a` and weight `w` and its neighbours' couplings `k_i`, with `ω` and the division folded into the
/// coefficients once for all sweeps: a division in the sweep's dependency chain (each cell waits for its
/// left neighbour's new value) made the sweeps twice as slow.
struct Relaxation {
    /// `1 − ω`, or 1 for a cell with nothing to relax towards.
    own: f64,
    /// `ω 4a / d` for the denominator `d`.
    anchor: f64,
    /// `ω k_i / d`, for the left, right, upper and lower neighbour.
    weights: [f64; 4],
    neighbours: [usize; 4],
}

impl Relaxation {
    /// From the cell's seeds' weighted sum and weight and its `(neighbour, coupling)` links (a coupling
    /// of 0 where there is no neighbour).
    fn new(seed_sum: f64, seed_weight: f64, links: [(usize, f64); 4]) -> Self {
        let den = 4.0 * seed_weight + links.iter().map(|l| l.1).sum::<f64>();
        let neighbours = links.map(|l| l.0);
        if den > 0.0 {
            Self {
                own: 1.0 - OMEGA,
                anchor: OMEGA * 4.0 * seed_sum / den,
                weights: links.map(|l| OMEGA * l.1 / den),
                neighbours,
            }
        } else {
            // Neither seeds nor neighbours (a one-cell level without seeds), or a NaN: the cell keeps
            // its value.
            Self { own: 1.0, anchor: 0.0, weights: [0.0; 4], neighbours }
        }
    }

    /// The cell's new value from its own `rho[c]` and its neighbours'; the left neighbour, updated just
    /// before in the sweep, is added last so that the rest need not wait for it.
    fn update(&self, rho: &[f64], c: usize) -> f64 {
        let ([left, right, up, down], [kl, kr, ku, kd]) = (self.neighbours, self.weights);
        let rest = self.own * rho[c] + self.anchor + kr * rho[right] + ku * rho[up] + kd * rho[down];
        rest + kl * rho[left]
    }
}

/// Where each position of a fine grid lies between the centres of one axis's cells: the two cells and the
/// second one's weight.
struct CellAxis {
    lo: Vec<usize>,
    hi: Vec<usize>,
    weight: Vec<f64>,
}

impl CellAxis {
    /// `positions` positions at integers, `cells` cells of `side` positions each (cell c's centre is at
    /// (c + 0.5)·side − 0.5), clamped at the border.
    fn new(cells: usize, side: usize, positions: usize) -> Self {
        let mut axis = Self {
            lo: Vec::with_capacity(positions),
            hi: Vec::with_capacity(positions),
            weight: Vec::with_capacity(positions),
        };
        for p in 0..positions {
            let g = ((p as f64 + 0.5) / side as f64 - 0.5).clamp(0.0, (cells - 1) as f64);
            let lo = g.floor() as usize;
            axis.lo.push(lo);
            axis.hi.push((lo + 1).min(cells - 1));
            axis.weight.push(g - lo as f64);
        }
        axis
    }
}

/// Bilinear interpolation between the centres of a row-major grid of cells, each covering `side × side`
/// positions of a finer grid, at every position of that grid (the axes' weights computed once).
struct BetweenCentres {
    cells_wide: usize,
    columns: CellAxis,
    rows: CellAxis,
}

impl BetweenCentres {
    fn new(cells: (usize, usize), side: usize, positions: (usize, usize)) -> Self {
        let (columns, rows) = (CellAxis::new(cells.0, side, positions.0), CellAxis::new(cells.1, side, positions.1));
        Self { cells_wide: cells.0, columns, rows }
    }

    /// The value of `cells` at fine position `(x, y)`.
    fn at(&self, cells: &[f64], x: usize, y: usize) -> f64 {
        let (c, r) = (&self.columns, &self.rows);
        let v = |cx: usize, cy: usize| cells[cy * self.cells_wide + cx];
        let (fx, fy) = (c.weight[x], r.weight[y]);
        let row = |cy: usize| v(c.lo[x], cy) * (1.0 - fx) + v(c.hi[x], cy) * fx;
        row(r.lo[y]) * (1.0 - fy) + row(r.hi[y]) * fy
    }

    /// The values at every fine position, row-major.
    fn all(&self, cells: &[f64]) -> Vec<f64> {
        let (w, h) = (self.columns.lo.len(), self.rows.lo.len());
        (0..w * h).map(|i| self.at(cells, i % w, i / w)).collect()
    }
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
    let floor = |x: [f64; 2]| if params.floor { geometry.floor_inverse_depth(x) } else { 0.0 };
    // A confident match on its epipolar line, at a depth between the floor and the nearest surface, keeps
    // its own inverse depth (the cheapest tests first).
    let own_inverse_depth = |px: usize, py: usize| {
        let i = py * w + px;
        (unc.data()[i] < params.max_uncertainty).then_some(())?;
        let (x, f) = ([px as f64, py as f64], flow.data()[i]);
        let y = [x[0] + f64::from(f[0]), x[1] + f64::from(f[1])];
        (geometry.epipolar_distance(x, y) < params.max_epipolar_px).then_some(())?;
        let rho = geometry.inverse_depth(x, y);
        (rho > 0.95 * floor(x) - 0.01 && rho < 1.0 / NEAREST_M).then_some(rho)
    };
    let own = Image::from_fn_par(w, h, own_inverse_depth);
    let own = own.data();
    let seeds: Vec<(usize, f64, f64)> =
        own.iter().enumerate().filter_map(|(i, r)| r.map(|rho| (i, rho, f64::from(1.0 - unc.data()[i])))).collect();
    let (gw, gh, cells) = fill(target, &seeds);
    let filled = BetweenCentres::new((gw, gh), CELL_PX, (w, h));
    FlowField::from_fn_par(w, h, |px, py| {
        let i = py * w + px;
        let x = [px as f64, py as f64];
        let rho = own[i].unwrap_or_else(|| filled.at(&cells, px, py)).max(floor(x));
        geometry.project(x, rho).map_or(flow.data()[i], |q| [(q[0] - x[0]) as f32, (q[1] - x[1]) as f32])
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// A level of `w × h` cells with intensities that make some couplings weak (an edge down the middle)
    /// and a few seeds.
    fn level(w: usize, h: usize, seeds: &[(usize, f64, f64)]) -> Level {
        let mut level = Level::empty(w, h);
        for c in 0..w * h {
            let x = c % w;
            level.pixels[c] = 16.0;
            level.intensity_sum[c] = 16.0 * if x < w / 2 { 0.3 } else { 0.34 + 0.002 * (c / w) as f32 };
        }
        for &(c, rho, weight) in seeds {
            level.seed_sum[c] += rho * weight;
            level.seed_weight[c] += weight;
        }
        level
    }

    /// The sweeps converge to the fill's linear system itself, `(4 w_c + Σ k) ρ_c − Σ k ρ_m = 4 a_c` for
    /// every cell (seeds' weighted sum `a_c` and weight `w_c`, couplings `k` to the four neighbours),
    /// solved here directly: the coefficients folded for speed still mean that system.
    #[test]
    fn the_sweeps_solve_the_fills_linear_system() {
        let (w, h) = (7, 5);
        let seeds = [(3, 0.8, 0.9), (9, 0.25, 0.5), (30, 0.5, 1.0), (24, 0.6, 0.2)];
        let level = level(w, h, &seeds);
        let n = w * h;
        let intensity = level.mean_intensities();
        let (mut a, mut b) = (DMatrix::<f64>::zeros(n, n), DVector::<f64>::zeros(n));
        for c in 0..n {
            let (x, y) = (c % w, c / w);
            a[(c, c)] = 4.0 * level.seed_weight[c];
            b[c] = 4.0 * level.seed_sum[c];
            let neighbours =
                [(x > 0, c.wrapping_sub(1)), (x + 1 < w, c + 1), (y > 0, c.wrapping_sub(w)), (y + 1 < h, c + w)];
            for (_, m) in neighbours.into_iter().filter(|(inside, _)| *inside) {
                let k = coupling(&intensity, c, m);
                a[(c, c)] += k;
                a[(c, m)] -= k;
            }
        }
        let want = a.lu().solve(&b).expect("a seeded fill has one solution");
        let mut rho = vec![0.0; n];
        level.relax(&mut rho, 2000);
        for c in 0..n {
            assert!((rho[c] - want[c]).abs() < 1e-9, "cell {c}: {} against {}", rho[c], want[c]);
        }
        assert!(rho.iter().all(|r| (0.25..=0.8).contains(r)), "a harmonic fill stays within its seeds");
    }

    /// A one-cell level without seeds has nothing to relax towards and keeps its start exactly.
    #[test]
    fn a_lone_unseeded_cell_keeps_its_value() {
        for start in [0.7, -3.3, 1.0 / 3.0, 4.1e-7] {
            let mut rho = vec![start];
            level(1, 1, &[]).relax(&mut rho, 10);
            assert_eq!(rho, vec![start]);
        }
    }
}
