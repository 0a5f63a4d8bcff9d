//! Stage 2: the attention mask (paper §III-C, Algorithm 1).
//!
//! For each frame of the reference sequence: mutual nearest neighbours between
//! the live and the reference patch descriptors (L2 on unit vectors, so the
//! largest dot product), RANSAC over the matched patch centres, and the live
//! patches that are inliers, binarised. The per-reference masks are combined
//! by element-wise product. The paper's text reads two ways (DESIGN §2), so
//! [`Polarity`] offers both: [`Polarity::Inliers`] is the literal equation
//! (attend where every reference agrees with the live geometry),
//! [`Polarity::Unexplained`] the prose (attend where no reference explains the
//! live patch).
//!
//! The all-pairs similarities are one matrix product per reference (nalgebra's
//! blocked GEMM), and references are matched in parallel.

use nalgebra::{DMatrix, DMatrixView};
use rayon::prelude::*;

use super::descriptors::DescriptorGrid;
use super::image::Mask;
use super::ransac::{
    Correspondence, Homography, RansacConfig, RansacResult, estimate_fundamental, estimate_homography,
};

/// How the per-reference inlier masks become the attention mask.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Polarity {
    /// Product of the inlier masks: patches that every reference explains.
    Inliers,
    /// Product of their complements: patches that no reference explains.
    Unexplained,
    /// No attention: all ones (a model trained without attention).
    None,
}

impl Polarity {
    /// The name used in model metadata and requests.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Inliers => "inliers",
            Self::Unexplained => "unexplained",
            Self::None => "none",
        }
    }

    /// Parses [`Polarity::as_str`].
    pub fn from_name(name: &str) -> Option<Self> {
        [Self::Inliers, Self::Unexplained, Self::None].into_iter().find(|p| p.as_str() == name)
    }
}

/// The geometric model that verifies matches.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
#[serde(rename_all = "snake_case")]
pub enum Verification {
    /// Homography (the paper's choice, after PatchNetVLAD).
    Homography,
    /// Fundamental matrix (general scenes with strong parallax).
    Fundamental,
}

/// Settings of stage 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttentionParams {
    /// Model fitted by RANSAC.
    pub verification: Verification,
    /// RANSAC settings; the threshold is in pixels of the described image.
    pub ransac: RansacConfig,
}

impl Default for AttentionParams {
    fn default() -> Self {
        // A cell centre is only known to ±stride/2, so the threshold is about one stride (16 px).
        let ransac = RansacConfig { inlier_threshold_px: 16.0, max_iterations: 1000, ..RansacConfig::default() };
        Self { verification: Verification::Homography, ransac }
    }
}

/// Matching one reference against the live frame.
#[derive(Debug, Clone, PartialEq)]
pub struct ReferenceMatch {
    /// Mutual nearest neighbours, `(live cell, reference cell)`.
    pub matches: Vec<(usize, usize)>,
    /// Per live cell, whether it is a RANSAC inlier (all false when RANSAC found no consensus).
    pub inliers: Vec<bool>,
    /// The homography live → reference pixels, when verification is by homography and succeeded.
    pub homography: Option<Homography>,
}

impl ReferenceMatch {
    /// Live cells that are inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// Mutual nearest neighbours between two grids of the same layout, `(a cell, b cell)` in `a` order.
pub fn mutual_nearest_neighbours(a: &DescriptorGrid, b: &DescriptorGrid) -> Vec<(usize, usize)> {
    let (n, m, d) = (a.len(), b.len(), a.dim());
    if n == 0 || m == 0 {
        return Vec::new();
    }
    // Cell-major data is column-major d×n (d×m); similarity = Aᵀ·B is n×m, column j contiguous. Aᵀ is a
    // strided view, so the product goes to nalgebra's blocked GEMM (matrixmultiply): MNN + RANSAC over 21
    // references took 98–100 ms instead of 654–675 ms with `tr_mul`'s dot product per entry
    // (benches/README.md).
    let at = DMatrixView::from_slice_with_strides(a.as_slice(), n, d, d, 1);
    let bm = DMatrix::from_column_slice(d, m, b.as_slice());
    let sim = at * bm;
    let mut best_in_b = vec![(0usize, f32::NEG_INFINITY); n];
    let mut best_in_a = vec![0usize; m];
    for (j, column) in sim.as_slice().chunks_exact(n).enumerate() {
        best_in_a[j] = argmax(column.iter().copied());
        for (best, &v) in best_in_b.iter_mut().zip(column) {
            if v > best.1 {
                *best = (j, v);
            }
        }
    }
    best_in_b.iter().enumerate().filter(|&(i, &(j, _))| best_in_a[j] == i).map(|(i, &(j, _))| (i, j)).collect()
}

/// Index of the largest value (the first one on ties).
fn argmax(values: impl Iterator<Item = f32>) -> usize {
    let mut best = (0, f32::NEG_INFINITY);
    for (i, v) in values.enumerate() {
        if v > best.1 {
            best = (i, v);
        }
    }
    best.0
}

/// Matches one reference grid against the live grid and verifies the matches geometrically.
pub fn match_reference(live: &DescriptorGrid, reference: &DescriptorGrid, params: &AttentionParams) -> ReferenceMatch {
    let matches = mutual_nearest_neighbours(live, reference);
    let correspondences: Vec<Correspondence> =
        matches.iter().map(|&(l, r)| Correspondence { from: live.centre(l), to: reference.centre(r) }).collect();
    let mut inliers = vec![false; live.len()];
    let mut mark = |mask: &[bool]| {
        for (&(l, _), _) in matches.iter().zip(mask).filter(|(_, inlier)| **inlier) {
            inliers[l] = true;
        }
    };
    let homography = match params.verification {
        Verification::Homography => match estimate_homography(&correspondences, &params.ransac) {
            Ok(RansacResult { model, inliers: mask, .. }) => {
                mark(&mask);
                Some(model)
            }
            Err(_) => None,
        },
        Verification::Fundamental => {
            if let Ok(result) = estimate_fundamental(&correspondences, &params.ransac) {
                mark(&result.inliers);
            }
            None
        }
    };
    ReferenceMatch { matches, inliers, homography }
}

/// The attention mask over the live grid (`rows × cols`, true = attend) from the per-reference matches.
pub fn combine(live: &DescriptorGrid, matches: &[ReferenceMatch], polarity: Polarity) -> Mask {
    let mut mask = Mask::new(live.cols(), live.rows(), true);
    if polarity == Polarity::None {
        return mask;
    }
    for m in matches {
        for (cell, value) in mask.data_mut().iter_mut().enumerate() {
            let explained = m.inliers[cell];
            *value &= match polarity {
                Polarity::Inliers => explained,
                Polarity::Unexplained => !explained,
                Polarity::None => true,
            };
        }
    }
    mask
}

/// Matches every reference of the sequence (in parallel), in order; `None` for a grid whose layout differs
/// from the live one (descriptors of another model), which then takes no part.
pub fn match_sequence(
    live: &DescriptorGrid,
    references: &[DescriptorGrid],
    params: &AttentionParams,
) -> Vec<Option<ReferenceMatch>> {
    references.par_iter().map(|r| r.same_layout(live).then(|| match_reference(live, r, params))).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A grid whose cell descriptors are one-hot codes of a texture id, so matches are exact.
    fn grid(rows: usize, cols: usize, id: impl Fn(usize, usize) -> usize) -> DescriptorGrid {
        let dim = rows * cols + 8;
        let mut data = vec![0.0; rows * cols * dim];
        for r in 0..rows {
            for c in 0..cols {
                data[(r * cols + c) * dim + id(r, c)] = 1.0;
            }
        }
        DescriptorGrid::new(rows, cols, dim, 16, data).unwrap()
    }

    #[test]
    fn a_shifted_view_matches_and_verifies_and_a_new_patch_is_unexplained() {
        let (rows, cols) = (12, 16);
        let reference = grid(rows, cols, |r, c| r * cols + c);
        // The live view is the reference shifted by two columns; one live cell shows something new.
        let new_cell = 5 * cols + 7;
        let live =
            grid(
                rows,
                cols,
                |r, c| {
                    if r * cols + c == new_cell { rows * cols + 3 } else { r * cols + (c + 2).min(cols - 1) }
                },
            );
        let m = match_reference(&live, &reference, &AttentionParams::default());
        assert!(m.matches.contains(&(0, 2)));
        let h = m.homography.expect("a pure shift is a homography");
        let p = h.apply([8.0, 8.0]).unwrap();
        assert!((p[0] - 40.0).abs() < 1e-6 && (p[1] - 8.0).abs() < 1e-6, "{p:?}");
        assert!(!m.inliers[new_cell]);
        let unexplained = combine(&live, std::slice::from_ref(&m), Polarity::Unexplained);
        let inliers = combine(&live, std::slice::from_ref(&m), Polarity::Inliers);
        assert!(unexplained.data()[new_cell] && !inliers.data()[new_cell]);
        assert!(inliers.data()[3] && !unexplained.data()[3]);
        assert!(combine(&live, &[m], Polarity::None).data().iter().all(|&b| b));
    }

    #[test]
    fn the_product_over_the_sequence_needs_every_reference() {
        let (rows, cols) = (10, 10);
        let live = grid(rows, cols, |r, c| r * cols + c);
        let same = grid(rows, cols, |r, c| r * cols + c);
        // A reference that shares nothing with the live frame gives no consensus.
        let other = grid(rows, cols, |_, _| rows * cols + 1);
        let found: Vec<ReferenceMatch> =
            match_sequence(&live, &[same, other], &AttentionParams::default()).into_iter().flatten().collect();
        assert_eq!(found.len(), 2);
        assert_eq!(found[0].inlier_count(), rows * cols);
        assert_eq!(found[1].inlier_count(), 0);
        assert!(combine(&live, &found, Polarity::Inliers).data().iter().all(|&b| !b));
        assert!(combine(&live, &found[..1], Polarity::Inliers).data().iter().all(|&b| b));
    }
}
