//! Mutual nearest neighbours between two descriptor grids (stage 2's matching, paper Algorithm 1).
//!
//! Descriptors are unit vectors, so the nearest neighbour in L2 is the largest dot product. Two forms:
//!
//! * [`mutual_nearest_neighbours`] compares every pair: one blocked GEMM (matrixmultiply, through
//!   nalgebra) of `n × d × m`; 1200 × 128 × 1200 for the shipped model, ≈ 9 ms per reference on one core.
//! * [`windowed_mutual_nearest_neighbours`] compares a live cell only with the reference cells within a
//!   window around where it is expected (the "spatial window around the expected position"). The
//!   live grid is cut into tiles; each tile is multiplied by the union of its cells' windows (a small GEMM,
//!   so the vector units stay busy) and the products outside a cell's own window are ignored, so the result
//!   does not depend on the tiling. A 6-cell window computes about a quarter of the products.
//!
//! Ties go to the lower index on both sides, as a plain argmax would.

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::descriptors::DescriptorGrid;

/// Reference cells per thread of the full search.
const FULL_SEARCH_CHUNK: usize = 300;

/// Live cells per tile of [`windowed_mutual_nearest_neighbours`] (rows, columns): 6×8 took 24–27 ms for the
/// 20 windowed references of `benches/pipeline.rs` where 5×8 took 28–32 ms, 3×8 32 ms, 4×20 30 ms.
const TILE: (usize, usize) = (6, 8);

/// Mutual nearest neighbours between two grids of the same layout, `(a cell, b cell)` in `a` order.
pub fn mutual_nearest_neighbours(a: &DescriptorGrid, b: &DescriptorGrid) -> Vec<(usize, usize)> {
    let (n, m, d) = (a.len(), b.len(), a.dim());
    if n == 0 || m == 0 {
        return Vec::new();
    }
    // Cell-major data is row-major n×d (and column-major d×m); similarity = A·B is n×m, column j
    // contiguous, one call of nalgebra's blocked GEMM (matrixmultiply): MNN + RANSAC over 21 references
    // took 98–100 ms instead of 654–675 ms with `tr_mul`'s dot product per entry (benches/README.md). Both
    // sides are copied into owned matrices: a strided view of A makes nalgebra's path for thin products
    // index out of bounds (test below). The columns are split across threads (the window of the other
    // references waits for this one search).
    let am = DMatrix::from_row_slice(n, d, a.as_slice());
    let parts: Vec<Best> = b
        .as_slice()
        .par_chunks(FULL_SEARCH_CHUNK * d)
        .enumerate()
        .map(|(chunk, values)| {
            let columns = values.len() / d;
            let sim = &am * DMatrix::from_column_slice(d, columns, values);
            let mut best = Best::new(n, m);
            for (k, column) in sim.as_slice().chunks_exact(n).enumerate() {
                for (i, &v) in column.iter().enumerate() {
                    best.offer(i, chunk * FULL_SEARCH_CHUNK + k, v);
                }
            }
            best
        })
        .collect();
    let mut best = Best::new(n, m);
    for part in &parts {
        best.merge(part);
    }
    best.mutual()
}

/// Mutual nearest neighbours where live cell `i` of `a` may only match the cells of `b` within `radius`
/// cells (rows and columns) of `expected[i]`, its expected position in `b`'s grid coordinates
/// (`[column, row]`, cell centres at integers); a cell expected nowhere (`None`) matches nothing.
/// With a radius that covers the grid this is [`mutual_nearest_neighbours`].
pub fn windowed_mutual_nearest_neighbours(
    a: &DescriptorGrid,
    b: &DescriptorGrid,
    expected: &[Option<[f64; 2]>],
    radius: usize,
) -> Vec<(usize, usize)> {
    let (n, m, d) = (a.len(), b.len(), a.dim());
    assert_eq!(expected.len(), n, "one expected position per live cell");
    if n == 0 || m == 0 {
        return Vec::new();
    }
    // Each cell's window, inclusive row and column ranges of `b`, clamped to the grid.
    let windows: Vec<Option<Window>> = expected.iter().map(|e| e.and_then(|p| Window::around(p, radius, b))).collect();
    let mut best = Best::new(n, m);
    let (mut tile_a, mut tile_b) = (Vec::new(), Vec::new());
    for tile_row in (0..a.rows()).step_by(TILE.0) {
        for tile_col in (0..a.cols()).step_by(TILE.1) {
            let cells: Vec<(usize, Window)> = (tile_row..(tile_row + TILE.0).min(a.rows()))
                .flat_map(|r| (tile_col..(tile_col + TILE.1).min(a.cols())).map(move |c| r * a.cols() + c))
                .filter_map(|i| windows[i].map(|w| (i, w)))
                .collect();
            let Some(union) = cells.iter().map(|&(_, w)| w).reduce(Window::union) else { continue };
            let targets: Vec<usize> = union.cells(b.cols()).collect();
            tile_a.clear();
            cells.iter().for_each(|&(i, _)| tile_a.extend_from_slice(a.cell(i)));
            tile_b.clear();
            targets.iter().for_each(|&j| tile_b.extend_from_slice(b.cell(j)));
            let at = DMatrix::from_row_slice(cells.len(), d, &tile_a);
            let bm = DMatrix::from_column_slice(d, targets.len(), &tile_b);
            let sim = at * bm;
            // Column t of `sim` is target t of the union (row-major in it); only a cell's own window counts.
            let (values, width) = (sim.as_slice(), union.cols.1 - union.cols.0 + 1);
            for (k, &(i, window)) in cells.iter().enumerate() {
                for row in window.rows.0..=window.rows.1 {
                    let first = (row - union.rows.0) * width;
                    for col in window.cols.0..=window.cols.1 {
                        let t = first + col - union.cols.0;
                        best.offer(i, row * b.cols() + col, values[t * cells.len() + k]);
                    }
                }
            }
        }
    }
    best.mutual()
}

/// Inclusive row and column ranges of a grid.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Window {
    rows: (usize, usize),
    cols: (usize, usize),
}

impl Window {
    /// The cells within `radius` of the cell nearest `p` (`[column, row]`), clamped to `grid`; `None` when
    /// that window lies wholly outside it.
    fn around(p: [f64; 2], radius: usize, grid: &DescriptorGrid) -> Option<Self> {
        let span = |centre: f64, len: usize| -> Option<(usize, usize)> {
            let (c, r, last) = (centre.round(), radius as f64, len as f64 - 1.0);
            (centre.is_finite() && c + r >= 0.0 && c - r <= last)
                .then(|| ((c - r).max(0.0) as usize, (c + r).min(last) as usize))
        };
        Some(Self { cols: span(p[0], grid.cols())?, rows: span(p[1], grid.rows())? })
    }

    fn union(self, other: Self) -> Self {
        let hull = |a: (usize, usize), b: (usize, usize)| (a.0.min(b.0), a.1.max(b.1));
        Self { rows: hull(self.rows, other.rows), cols: hull(self.cols, other.cols) }
    }

    /// Row-major cell indices of the window in a grid of `cols` columns.
    fn cells(self, cols: usize) -> impl Iterator<Item = usize> {
        (self.rows.0..=self.rows.1).flat_map(move |r| (self.cols.0..=self.cols.1).map(move |c| r * cols + c))
    }
}

/// Whether partner `index` at similarity `v` beats `best`: higher, or as high with a lower index.
fn better(best: (usize, f32), index: usize, v: f32) -> bool {
    v > best.1 || (v == best.1 && index < best.0)
}

/// The best partner found so far of every cell on both sides.
struct Best {
    in_b: Vec<(usize, f32)>,
    in_a: Vec<(usize, f32)>,
}

impl Best {
    fn new(n: usize, m: usize) -> Self {
        Self { in_b: vec![(usize::MAX, f32::NEG_INFINITY); n], in_a: vec![(usize::MAX, f32::NEG_INFINITY); m] }
    }

    /// Records the similarity `v` of `a` cell `i` and `b` cell `j`.
    fn offer(&mut self, i: usize, j: usize, v: f32) {
        self.offer_in_b(i, j, v);
        if better(self.in_a[j], i, v) {
            self.in_a[j] = (i, v);
        }
    }

    fn offer_in_b(&mut self, i: usize, j: usize, v: f32) {
        if better(self.in_b[i], j, v) {
            self.in_b[i] = (j, v);
        }
    }

    /// Takes in what another search over other `b` cells found.
    fn merge(&mut self, other: &Self) {
        for (i, &(j, v)) in other.in_b.iter().enumerate() {
            if j != usize::MAX {
                self.offer_in_b(i, j, v);
            }
        }
        for (mine, theirs) in self.in_a.iter_mut().zip(&other.in_a) {
            if theirs.0 != usize::MAX && better(*mine, theirs.0, theirs.1) {
                *mine = *theirs;
            }
        }
    }

    /// Pairs that are each other's best, in `a` order.
    fn mutual(&self) -> Vec<(usize, usize)> {
        self.in_b
            .iter()
            .enumerate()
            .filter(|&(i, &(j, _))| j != usize::MAX && self.in_a[j].0 == i)
            .map(|(i, &(j, _))| (i, j))
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Unit descriptors from a deterministic pseudo-random sequence.
    fn random_grid(rows: usize, cols: usize, dim: usize, seed: u64) -> DescriptorGrid {
        let mut state = seed.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1);
        let mut data: Vec<f32> = (0..rows * cols * dim)
            .map(|_| {
                state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
                ((state >> 33) as f32 / (1u64 << 31) as f32) - 0.5
            })
            .collect();
        for cell in data.chunks_exact_mut(dim) {
            let norm = cell.iter().map(|v| v * v).sum::<f32>().sqrt();
            cell.iter_mut().for_each(|v| *v /= norm);
        }
        DescriptorGrid::new(rows, cols, dim, 16, data).unwrap()
    }

    /// `b` is `a` shifted by `(dr, dc)` cells, with fresh descriptors where `a` has no cell.
    fn shifted(a: &DescriptorGrid, dr: isize, dc: isize) -> DescriptorGrid {
        let fresh = random_grid(a.rows(), a.cols(), a.dim(), 99);
        let mut data = Vec::with_capacity(a.as_slice().len());
        for r in 0..a.rows() as isize {
            for c in 0..a.cols() as isize {
                let (sr, sc) = (r - dr, c - dc);
                let inside = (0..a.rows() as isize).contains(&sr) && (0..a.cols() as isize).contains(&sc);
                let index = (r as usize) * a.cols() + c as usize;
                let source = if inside { a.cell(sr as usize * a.cols() + sc as usize) } else { fresh.cell(index) };
                data.extend_from_slice(source);
            }
        }
        DescriptorGrid::new(a.rows(), a.cols(), a.dim(), 16, data).unwrap()
    }

    fn identity(grid: &DescriptorGrid) -> Vec<Option<[f64; 2]>> {
        (0..grid.len()).map(|i| Some([(i % grid.cols()) as f64, (i / grid.cols()) as f64])).collect()
    }

    /// Mutual nearest neighbours by dot products one pair at a time.
    fn naive(a: &DescriptorGrid, b: &DescriptorGrid) -> Vec<(usize, usize)> {
        let dot = |i: usize, j: usize| a.cell(i).iter().zip(b.cell(j)).map(|(x, y)| x * y).sum::<f32>();
        let argmax = |n: usize, f: &dyn Fn(usize) -> f32| (0..n).max_by(|&p, &q| f(p).total_cmp(&f(q)).then(q.cmp(&p)));
        (0..a.len())
            .filter_map(|i| {
                let j = argmax(b.len(), &|j| dot(i, j))?;
                (argmax(a.len(), &|k| dot(k, j)) == Some(i)).then_some((i, j))
            })
            .collect()
    }

    #[test]
    fn the_full_search_agrees_with_pairwise_dot_products_whatever_the_shapes() {
        // 7 × 43 = 301 reference cells: the last thread's share is a single column; 1 × 1 and 1 × 5 grids.
        for (a, b) in [((7, 43), (7, 43)), ((1, 1), (1, 1)), ((1, 5), (7, 43)), ((30, 40), (30, 40))] {
            let (a, b) = (random_grid(a.0, a.1, 24, 7), random_grid(b.0, b.1, 24, 8));
            assert_eq!(mutual_nearest_neighbours(&a, &b), naive(&a, &b));
        }
    }

    #[test]
    fn a_window_covering_the_grid_is_the_full_search() {
        for (rows, cols, seed) in [(12, 17, 1), (30, 40, 2), (3, 4, 3)] {
            let (a, b) = (random_grid(rows, cols, 32, seed), random_grid(rows, cols, 32, seed + 10));
            let full = mutual_nearest_neighbours(&a, &b);
            assert!(!full.is_empty());
            assert_eq!(windowed_mutual_nearest_neighbours(&a, &b, &identity(&a), rows.max(cols)), full);
        }
    }

    #[test]
    fn a_window_around_the_expected_position_finds_the_shifted_cells() {
        let a = random_grid(30, 40, 64, 5);
        let b = shifted(&a, 2, -3);
        // Expected where the shift puts them, with a window of one cell: every overlapping cell matches.
        let expected: Vec<Option<[f64; 2]>> =
            (0..a.len()).map(|i| Some([(i % 40) as f64 - 3.0 + 0.4, (i / 40) as f64 + 2.0 - 0.3])).collect();
        let found = windowed_mutual_nearest_neighbours(&a, &b, &expected, 1);
        let truth: Vec<(usize, usize)> = (0..a.len())
            .filter_map(|i| {
                let (r, c) = ((i / 40) as isize + 2, (i % 40) as isize - 3);
                ((0..30).contains(&r) && (0..40).contains(&c)).then(|| (i, r as usize * 40 + c as usize))
            })
            .collect();
        assert_eq!(found, truth);
        // The full search finds them too (and may pair some of the cells that have no partner).
        let full = mutual_nearest_neighbours(&a, &b);
        assert!(truth.iter().all(|pair| full.contains(pair)));
        // A window that misses the true partner cannot match it; a cell expected nowhere matches nothing.
        let found = windowed_mutual_nearest_neighbours(&a, &b, &identity(&a), 1);
        assert!(found.iter().all(|&(i, j)| !truth.contains(&(i, j))), "{found:?}");
        let mut nowhere = expected.clone();
        nowhere[45] = None;
        nowhere[46] = Some([500.0, 2.0]);
        let found = windowed_mutual_nearest_neighbours(&a, &b, &nowhere, 1);
        assert!(found.iter().all(|&(i, _)| i != 45 && i != 46));
        assert_eq!(found.len(), truth.len() - 2);
    }
}
