//! Mutual nearest neighbours between two descriptor grids (stage 2's matching, paper Algorithm 1).
//!
//! Descriptors are unit vectors, so the nearest neighbour in L2 is the largest dot product. Two forms:
//!
//! * [`mutual_nearest_neighbours`] compares every pair: one blocked GEMM (matrixmultiply, through
//!   nalgebra) of `n × d × m`; 1200 × 128 × 1200 for the shipped model, ≈ 5 ms per reference on one core.
//! * [`WindowedSearch`] compares a live cell only with the reference cells within a
//!   window around where it is expected (the "spatial window around the expected position"). The
//!   live grid is cut into groups of 8 cells of a row; each group's products with the union of its cells'
//!   windows come from a small kernel of its own (`group_products`) that reads the reference in place,
//!   and the products outside a cell's own window are ignored, so the result does not depend on the
//!   grouping. A 4-cell window computes about a tenth of the products. The kernel replaced one GEMM per
//!   6 × 8 tile (nalgebra), which multiplied each cell by a union about twice its window after copying the
//!   union out and packing it: 20 windowed references of `benches/pipeline.rs` took 20.7–22.6 ms with the
//!   GEMM at 6 cells and 15.5–16.9 ms with the kernel at 4 (benches/README.md, fourteenth session).
//!
//! Ties go to the lower index on both sides, as a plain argmax would. After its products, each form finds
//! the best partners of both sides in one pass over the products it needs (the whole block, or each cell's
//! window as contiguous runs) instead of offering every product to both sides' running best; that halved
//! the time spent after the products when both forms used GEMMs (one reference on one core, `benches/pipeline.rs`'s frames: windowed
//! 2.3–2.8 → 1.6–2.1 ms, full 5.7–7.2 → 4.9–6.6 ms).

use nalgebra::DMatrix;
use rayon::prelude::*;

use super::descriptors::DescriptorGrid;

/// Reference cells per thread of the full search.
const FULL_SEARCH_CHUNK: usize = 300;

/// Live cells per group of [`WindowedSearch`]: consecutive cells of one grid row, one per vector lane of
/// the product kernel ([`group_products`]; 8 lanes are one AVX2 register).
const GROUP: usize = 8;

/// Reference cells per step of [`group_products`], one accumulator of [`GROUP`] lanes each (the kernel's
/// loop is written for eight).
const TARGETS_PER_STEP: usize = 8;

/// Groups per task of [`WindowedSearch::matches`]: the 150 groups of a 30 × 40 grid in 5 tasks, so that
/// the two chains of `vision::attention::match_sequence` share both cores even when one is longer.
const GROUPS_PER_TASK: usize = 30;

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
    b.as_slice()
        .par_chunks(FULL_SEARCH_CHUNK * d)
        .enumerate()
        .map(|(chunk, values)| {
            let columns = values.len() / d;
            let sim = &am * DMatrix::from_column_slice(d, columns, values);
            // Column k of the n × columns product is row k of a row-major columns × n block.
            let (for_b, for_a) = maxima(sim.as_slice(), columns, n);
            let mut best = Best::new(n, m);
            let first = chunk * FULL_SEARCH_CHUNK;
            best.in_a[first..first + columns].copy_from_slice(&for_b);
            for (i, (k, v)) in for_a.into_iter().enumerate() {
                best.in_b[i] = (first + k, v);
            }
            best
        })
        .reduce(|| Best::new(n, m), Best::merged)
        .mutual()
}

/// Mutual nearest neighbours where live cell `i` of `a` may only match the cells of a reference within
/// `radius` cells (rows and columns) of `expected[i]`, its expected position in the reference grid
/// (`[column, row]`, cell centres at integers); a cell expected nowhere (`None`) matches nothing. With a
/// radius that covers the grid this is [`mutual_nearest_neighbours`].
///
/// Stage 2 searches every other reference of the sequence with the same live grid, so what depends only on
/// it is prepared once, in [`WindowedSearch::new`]: the live grid in groups of 8 cells of a row,
/// each group's descriptors transposed so that one vector lane holds one cell. [`WindowedSearch::matches`]
/// then takes one reference with its own expected positions and, per group, computes the products of its
/// cells with the union of their windows straight from the reference's rows (no copy of the reference),
/// and reads each cell's own window of them; the groups are shared out between threads.
pub struct WindowedSearch {
    rows: usize,
    cols: usize,
    dim: usize,
    groups: Vec<Group>,
}

/// Up to [`GROUP`] consecutive live cells of one row.
struct Group {
    /// The first cell's index; the group holds `first..first + len`.
    first: usize,
    len: usize,
    /// `transposed[k * GROUP + lane]`: component `k` of cell `first + lane` (zero past `len`).
    transposed: Vec<f32>,
}

impl WindowedSearch {
    /// Prepares the search of `a`'s cells in references laid out as `a`.
    pub fn new(a: &DescriptorGrid) -> Self {
        let d = a.dim();
        let mut groups = Vec::new();
        for row in 0..a.rows() {
            for col in (0..a.cols()).step_by(GROUP) {
                let (first, len) = (row * a.cols() + col, GROUP.min(a.cols() - col));
                let mut transposed = vec![0.0; d * GROUP];
                for lane in 0..len {
                    for (k, &v) in a.cell(first + lane).iter().enumerate() {
                        transposed[k * GROUP + lane] = v;
                    }
                }
                groups.push(Group { first, len, transposed });
            }
        }
        Self { rows: a.rows(), cols: a.cols(), dim: d, groups }
    }

    /// The mutual nearest neighbours `(live cell, reference cell)` with reference `b` around `expected`
    /// (one position per live cell, see the type's docs), in live order; `b` must have the live grid's
    /// layout.
    pub fn matches(&self, b: &DescriptorGrid, expected: &[Option<[f64; 2]>], radius: usize) -> Vec<(usize, usize)> {
        assert_eq!((b.rows(), b.cols(), b.dim()), (self.rows, self.cols, self.dim), "the live grid's layout");
        assert_eq!(expected.len(), self.rows * self.cols, "one expected position per live cell");
        let windows: Vec<Option<Window>> =
            expected.iter().map(|e| e.and_then(|p| Window::around(p, radius, self.rows, self.cols))).collect();
        self.groups
            .par_chunks(GROUPS_PER_TASK)
            .map(|groups| {
                let mut best = Best::new(b.len(), b.len());
                let mut scratch = Scratch::default();
                for group in groups {
                    self.search_group(group, &windows, b, &mut best, &mut scratch);
                }
                best
            })
            .reduce(|| Best::new(b.len(), b.len()), Best::merged)
            .mutual()
    }

    /// One group against the union of its cells' windows in `b`, offered to `best`.
    fn search_group(
        &self,
        group: &Group,
        windows: &[Option<Window>],
        b: &DescriptorGrid,
        best: &mut Best,
        scratch: &mut Scratch,
    ) {
        let cells = group.first..group.first + group.len;
        let Some(union) = windows[cells.clone()].iter().flatten().copied().reduce(Window::union) else { return };
        let width = union.cols.1 - union.cols.0 + 1;
        let targets = width * (union.rows.1 - union.rows.0 + 1);
        // Union position t (row-major in the union) as a reference cell.
        let reference_cell = |t: usize| (union.rows.0 + t / width) * b.cols() + union.cols.0 + t % width;
        // products[lane * targets + t]: the group's cell `lane` against union cell t, so that each cell's
        // window is read as contiguous runs.
        let Scratch { products, by_value, by_lane } = scratch;
        products.resize(GROUP * targets, 0.0);
        group_products(&group.transposed, &|t| b.cell(reference_cell(t)), targets, products);
        // Per union cell, the group's cell it is nearest (lane, similarity), among those whose window holds it.
        by_value.clear();
        by_value.resize(targets, f32::NEG_INFINITY);
        by_lane.clear();
        by_lane.resize(targets, u32::MAX);
        for (lane, window) in windows[cells].iter().enumerate() {
            let Some(window) = window else { continue };
            let lane_products = &products[lane * targets..(lane + 1) * targets];
            let mut nearest = (usize::MAX, f32::NEG_INFINITY);
            let lane_id = lane as u32;
            for r in window.rows.0..=window.rows.1 {
                let first = (r - union.rows.0) * width + window.cols.0 - union.cols.0;
                let run = first..first + window.cols.1 - window.cols.0 + 1;
                // Strictly greater: ties keep the lower index on both sides. Selects, not branches.
                for (t, &v) in run.clone().zip(&lane_products[run.clone()]) {
                    nearest = if v > nearest.1 { (t, v) } else { nearest };
                }
                for ((&v, best_value), best_lane) in
                    lane_products[run.clone()].iter().zip(&mut by_value[run.clone()]).zip(&mut by_lane[run])
                {
                    let take = v > *best_value;
                    *best_value = if take { v } else { *best_value };
                    *best_lane = if take { lane_id } else { *best_lane };
                }
            }
            best.in_b[group.first + lane] = (reference_cell(nearest.0), nearest.1);
        }
        for (t, (&lane, &v)) in
            by_lane.iter().zip(by_value.iter()).enumerate().filter(|(_, (lane, _))| **lane != u32::MAX)
        {
            best.offer_in_a(reference_cell(t), group.first + lane as usize, v);
        }
    }
}

/// Buffers of [`WindowedSearch::search_group`], reused from group to group.
#[derive(Default)]
struct Scratch {
    /// The group's products with the union of its windows, see [`group_products`].
    products: Vec<f32>,
    /// Per union cell, the largest product with a group cell whose window holds it, and that cell's lane.
    by_value: Vec<f32>,
    by_lane: Vec<u32>,
}

/// `products[lane * targets + t]` = the dot product of the group's cell `lane` (`transposed`, see
/// [`Group`]) with `target(t)`, for `t < targets`. [`TARGETS_PER_STEP`] targets at a time, each with its own
/// accumulator so that the multiply–adds do not wait on each other; the last step repeats its last target
/// where fewer are left (taken one at a time, the few left over per row of a union took about 40 % of the
/// kernel's time). Fused multiply–adds in a fixed order, so every build gives the same bits: on a CPU with
/// AVX2 and FMA the same code runs compiled for it, 8 lanes wide (`multiversion` picks the build at run
/// time); elsewhere `mul_add` is the C library's exact `fmaf`, slower but the same.
#[multiversion::multiversion(targets("x86_64+avx2+fma"))]
fn group_products<'a>(transposed: &[f32], target: &dyn Fn(usize) -> &'a [f32], targets: usize, products: &mut [f32]) {
    let lanes = || transposed.chunks_exact(GROUP).map(|c| <&[f32; GROUP]>::try_from(c).expect("GROUP lanes"));
    for first in (0..targets).step_by(TARGETS_PER_STEP) {
        let b: [&[f32]; TARGETS_PER_STEP] = std::array::from_fn(|j| target((first + j).min(targets - 1)));
        let mut acc = [[0.0f32; GROUP]; TARGETS_PER_STEP];
        // One zip over the eight targets, so that the loop has no bounds checks.
        let components = lanes().zip(b[0]).zip(b[1]).zip(b[2]).zip(b[3]).zip(b[4]).zip(b[5]).zip(b[6]).zip(b[7]);
        for ((((((((a, &x0), &x1), &x2), &x3), &x4), &x5), &x6), &x7) in components {
            for (acc, x) in acc.iter_mut().zip([x0, x1, x2, x3, x4, x5, x6, x7]) {
                for lane in 0..GROUP {
                    acc[lane] = a[lane].mul_add(x, acc[lane]);
                }
            }
        }
        for (j, acc) in acc.iter().enumerate().take(targets - first) {
            for (lane, &v) in acc.iter().enumerate() {
                products[lane * targets + first + j] = v;
            }
        }
    }
}

/// The first largest entry of every row and of every column of the row-major `rows × cols` matrix `sim`
/// (finite entries), as `(position, value)`; "first" gives ties to the lower index, as [`better`] does.
/// The loops are selects without branches, so that the compiler turns them into vector instructions.
fn maxima(sim: &[f32], rows: usize, cols: usize) -> (Vec<Partner>, Vec<Partner>) {
    const LANES: usize = 16;
    let larger = |m: f32, v: f32| if v > m { v } else { m };
    let (mut col_value, mut col_row) = (vec![f32::NEG_INFINITY; cols], vec![0u32; cols]);
    let mut by_row = vec![(0, f32::NEG_INFINITY); rows];
    // Rows last to first, replacing on ties: each column ends with its first largest row.
    for (r, row) in sim.chunks_exact(cols).enumerate().rev() {
        let mut lanes = [f32::NEG_INFINITY; LANES];
        let chunks = row.chunks_exact(LANES);
        let tail = chunks.remainder().iter().copied().fold(f32::NEG_INFINITY, larger);
        for chunk in chunks {
            for (m, &v) in lanes.iter_mut().zip(chunk) {
                *m = larger(*m, v);
            }
        }
        let max = lanes.into_iter().fold(tail, larger);
        by_row[r] = (row.iter().position(|&v| v == max).unwrap_or(0), max);
        let r = u32::try_from(r).expect("fewer than 2³² rows");
        for ((m, at), &v) in col_value.iter_mut().zip(&mut col_row).zip(row) {
            let take = v >= *m;
            *m = if take { v } else { *m };
            *at = if take { r } else { *at };
        }
    }
    (by_row, col_row.into_iter().map(|r| r as usize).zip(col_value).collect())
}

/// Inclusive row and column ranges of a grid.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Window {
    rows: (usize, usize),
    cols: (usize, usize),
}

impl Window {
    /// The cells within `radius` of the cell nearest `p` (`[column, row]`), clamped to a `rows × cols` grid;
    /// `None` when that window lies wholly outside it.
    fn around(p: [f64; 2], radius: usize, rows: usize, cols: usize) -> Option<Self> {
        let span = |centre: f64, len: usize| -> Option<(usize, usize)> {
            let (c, r, last) = (centre.round(), radius as f64, len as f64 - 1.0);
            (centre.is_finite() && c + r >= 0.0 && c - r <= last)
                .then(|| ((c - r).max(0.0) as usize, (c + r).min(last) as usize))
        };
        Some(Self { cols: span(p[0], cols)?, rows: span(p[1], rows)? })
    }

    fn union(self, other: Self) -> Self {
        let hull = |a: (usize, usize), b: (usize, usize)| (a.0.min(b.0), a.1.max(b.1));
        Self { rows: hull(self.rows, other.rows), cols: hull(self.cols, other.cols) }
    }
}

/// A cell's best partner so far: its index on the other side and their similarity.
type Partner = (usize, f32);

/// Whether partner `index` at similarity `v` beats `best`: higher, or as high with a lower index.
fn better(best: Partner, index: usize, v: f32) -> bool {
    v > best.1 || (v == best.1 && index < best.0)
}

/// The best partner found so far of every cell on both sides.
struct Best {
    in_b: Vec<Partner>,
    in_a: Vec<Partner>,
}

impl Best {
    fn new(n: usize, m: usize) -> Self {
        Self { in_b: vec![(usize::MAX, f32::NEG_INFINITY); n], in_a: vec![(usize::MAX, f32::NEG_INFINITY); m] }
    }

    /// Records that `a` cell `i` is `b` cell `j`'s best partner among some cells, at similarity `v`.
    fn offer_in_a(&mut self, j: usize, i: usize, v: f32) {
        if better(self.in_a[j], i, v) {
            self.in_a[j] = (i, v);
        }
    }

    fn offer_in_b(&mut self, i: usize, j: usize, v: f32) {
        if better(self.in_b[i], j, v) {
            self.in_b[i] = (j, v);
        }
    }

    /// This search and another over other cells as one; the order does not matter (ties go to the lower
    /// index whichever search found them), so partial searches can be combined in any order.
    fn merged(mut self, other: Self) -> Self {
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
        self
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
    fn the_windowed_search_agrees_with_pairwise_dot_products_inside_each_window() {
        let (a, b) = (random_grid(30, 40, 16, 21), random_grid(30, 40, 16, 22));
        let radius = 3;
        // Expected positions scattered over and past the grid, some cells expected nowhere.
        let expected: Vec<Option<[f64; 2]>> = (0..a.len())
            .map(|i| (i % 11 != 0).then(|| [((i * 7) % 47) as f64 - 3.6, ((i * 13) % 37) as f64 - 2.4]))
            .collect();
        let near = |i: usize, j: usize| {
            expected[i].is_some_and(|[c, r]| {
                let (jr, jc) = ((j / 40) as f64, (j % 40) as f64);
                (jr - r.round()).abs() <= radius as f64 && (jc - c.round()).abs() <= radius as f64
            })
        };
        let dot = |i: usize, j: usize| a.cell(i).iter().zip(b.cell(j)).map(|(x, y)| x * y).sum::<f32>();
        let best = |candidates: Vec<(usize, f32)>| {
            candidates.into_iter().max_by(|p, q| p.1.total_cmp(&q.1).then(q.0.cmp(&p.0))).map(|(k, _)| k)
        };
        let truth: Vec<(usize, usize)> = (0..a.len())
            .filter_map(|i| {
                let j = best((0..b.len()).filter(|&j| near(i, j)).map(|j| (j, dot(i, j))).collect())?;
                let back = best((0..a.len()).filter(|&k| near(k, j)).map(|k| (k, dot(k, j))).collect());
                (back == Some(i)).then_some((i, j))
            })
            .collect();
        assert!(truth.len() > 100, "{}", truth.len());
        assert_eq!(WindowedSearch::new(&a).matches(&b, &expected, radius), truth);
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
        // 1 × 5 and 2 × 3: tiles of at most five cells, which nalgebra multiplies by its path for thin products.
        for (rows, cols, seed) in [(12, 17, 1), (30, 40, 2), (3, 4, 3), (1, 5, 4), (2, 3, 5)] {
            let (a, b) = (random_grid(rows, cols, 32, seed), random_grid(rows, cols, 32, seed + 10));
            let full = mutual_nearest_neighbours(&a, &b);
            assert!(!full.is_empty());
            assert_eq!(WindowedSearch::new(&a).matches(&b, &identity(&a), rows.max(cols)), full);
        }
    }

    #[test]
    fn a_window_around_the_expected_position_finds_the_shifted_cells() {
        let a = random_grid(30, 40, 64, 5);
        let b = shifted(&a, 2, -3);
        // Expected where the shift puts them, with a window of one cell: every overlapping cell matches.
        let expected: Vec<Option<[f64; 2]>> =
            (0..a.len()).map(|i| Some([(i % 40) as f64 - 3.0 + 0.4, (i / 40) as f64 + 2.0 - 0.3])).collect();
        let found = WindowedSearch::new(&a).matches(&b, &expected, 1);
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
        let found = WindowedSearch::new(&a).matches(&b, &identity(&a), 1);
        assert!(found.iter().all(|&(i, j)| !truth.contains(&(i, j))), "{found:?}");
        let mut nowhere = expected.clone();
        nowhere[45] = None;
        nowhere[46] = Some([500.0, 2.0]);
        let found = WindowedSearch::new(&a).matches(&b, &nowhere, 1);
        assert!(found.iter().all(|&(i, _)| i != 45 && i != 46));
        assert_eq!(found.len(), truth.len() - 2);
    }
}
