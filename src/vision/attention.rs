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
//! [`Polarity::Disagreement`] keeps the matching and RANSAC but binarises
//! differently: a live patch is explained when, at the position each verified
//! homography predicts, the reference holds a similar descriptor, in the median
//! over the sequence. Being a mutual nearest neighbour is a relative test that
//! a repeated texture defeats (every checker cell is as near as the next, so
//! few are mutual) and that a small change passes (its cell still resembles its
//! old self more than any other cell). Compared where the geometry says it
//! should be, on the four test sites the mask holds 59–97 % of the changed
//! pixels, against 37–94 % for [`Polarity::Unexplained`], and flags less of the
//! frame on three of them (docs/results.md, twenty-ninth session).
//!
//! The matched reference (the one stage 1 aligns) is matched against every live
//! cell ([`super::mnn`]). The others are walked outwards from it, one chain each
//! way along the run: a reference's homography says where each live cell should
//! appear in the next one, which is only searched in a window around that
//! position ([`AttentionParams::search_radius_cells`]) and verified with a
//! smaller RANSAC budget ([`AttentionParams::window_ransac_samples`]). Each
//! window is placed by the frame one step nearer the matched one rather than by
//! the matched one up to T steps away, so it can be small: 4 cells (validation
//! F1 0.831, against 0.832 with 6-cell windows placed by the matched reference;
//! placed that way, 4 cells had cost 0.013 in the eighth session;
//! docs/results.md). The two chains run side by side, and each window search
//! shares its cells out between the cores. Without the matched reference's
//! homography every reference is searched in full.

use std::borrow::Borrow;

use rayon::prelude::*;

use super::descriptors::DescriptorGrid;
use super::image::Mask;
use super::mnn::{WindowedSearch, mutual_nearest_neighbours};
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
    /// Patches whose descriptor the sequence does not hold where its homographies put them: the median
    /// over the references with a homography of [`ReferenceMatch::agreement`] is below
    /// [`AGREEMENT_THRESHOLD`] (or no reference predicts the patch's position).
    Disagreement,
    /// No attention: all ones (a model trained without attention).
    None,
}

impl Polarity {
    /// The name used in model metadata and requests.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Inliers => "inliers",
            Self::Unexplained => "unexplained",
            Self::Disagreement => "disagreement",
            Self::None => "none",
        }
    }

    /// Parses [`Polarity::as_str`].
    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|p| p.as_str() == name)
    }

    /// Every polarity, in the order messages list them.
    pub const ALL: [Self; 4] = [Self::Inliers, Self::Unexplained, Self::Disagreement, Self::None];

    /// The names, for messages: "inliers, unexplained, disagreement or none".
    pub fn names() -> String {
        let names = Self::ALL.map(Self::as_str);
        format!("{} or {}", names[..names.len() - 1].join(", "), names[names.len() - 1])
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

/// Default of [`AttentionParams::search_radius_cells`], chosen on the simulator (docs/results.md).
pub const SEARCH_RADIUS_CELLS: usize = 4;

/// Default of [`AttentionParams::window_ransac_samples`], chosen on the validation site (docs/results.md).
pub const WINDOW_RANSAC_SAMPLES: usize = 300;

/// [`Polarity::Disagreement`]'s bound on the median agreement. Chosen on the flooring validation site
/// as the smallest of 0.50, 0.55, …, 0.70 whose mask holds at least 98 % of the changed pixels (98.4 %,
/// flagging 25 % of the frame; docs/results.md). A model is trained on masks of one bound, so it is a
/// property of the polarity, not a setting.
pub const AGREEMENT_THRESHOLD: f32 = 0.65;

/// Settings of stage 2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AttentionParams {
    /// Model fitted by RANSAC.
    pub verification: Verification,
    /// RANSAC settings; the threshold is in pixels of the described image.
    pub ransac: RansacConfig,
    /// Radius (cells) of the window in which the other references of the sequence are searched, around
    /// the position the homography of their neighbour towards the matched reference predicts; `None`
    /// searches every pair.
    pub search_radius_cells: Option<usize>,
    /// RANSAC's most samples for the references searched in a window, in place of
    /// `ransac.max_iterations` (which the matched reference keeps: its homography starts both chains and
    /// seeds DIS). The bound only binds where few matches agree on a homography (an inlier ratio below
    /// about 0.4; the adaptive count stops earlier otherwise), a far reference of the sequence, whose 1000
    /// samples were most of stage 2's RANSAC time and changed no validation result (docs/results.md).
    pub window_ransac_samples: usize,
    /// Whether to compute [`ReferenceMatch::agreement`], which only [`Polarity::Disagreement`] combines
    /// (the pipeline sets it from the polarity): over 21 references it adds 5–8 ms to stage 2 in the
    /// service (benches/README.md). Off, the vector is empty.
    pub agreement: bool,
}

impl Default for AttentionParams {
    fn default() -> Self {
        // A cell centre is only known to ±stride/2, so the threshold is about one stride (16 px).
        let ransac = RansacConfig { inlier_threshold_px: 16.0, max_iterations: 1000, ..RansacConfig::default() };
        Self {
            verification: Verification::Homography,
            ransac,
            search_radius_cells: Some(SEARCH_RADIUS_CELLS),
            window_ransac_samples: WINDOW_RANSAC_SAMPLES,
            agreement: false,
        }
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
    /// Per live cell, the largest dot product of its descriptor with the reference's in the 3 × 3 cells
    /// around where `homography` puts its centre (a cell centre is only known to about a cell); `None`
    /// without a homography or where the block lies outside the reference grid. Empty unless
    /// [`AttentionParams::agreement`] asked for it.
    pub agreement: Vec<Option<f32>>,
}

impl ReferenceMatch {
    /// Live cells that are inliers.
    pub fn inlier_count(&self) -> usize {
        self.inliers.iter().filter(|&&b| b).count()
    }
}

/// Matches one reference grid against the live grid (every pair) and verifies the matches geometrically.
pub fn match_reference(live: &DescriptorGrid, reference: &DescriptorGrid, params: &AttentionParams) -> ReferenceMatch {
    verify(live, reference, mutual_nearest_neighbours(live, reference), params)
}

/// RANSAC over matched cell centres, and the live cells that are inliers.
fn verify(
    live: &DescriptorGrid,
    reference: &DescriptorGrid,
    matches: Vec<(usize, usize)>,
    params: &AttentionParams,
) -> ReferenceMatch {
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
    let agreement = match (&homography, params.agreement) {
        (_, false) => Vec::new(),
        (Some(h), true) => (0..live.len()).map(|cell| agreement_at(live, reference, cell, h)).collect(),
        (None, true) => vec![None; live.len()],
    };
    ReferenceMatch { matches, inliers, homography, agreement }
}

/// [`ReferenceMatch::agreement`] of one live cell.
fn agreement_at(
    live: &DescriptorGrid,
    reference: &DescriptorGrid,
    cell: usize,
    homography: &Homography,
) -> Option<f32> {
    let [col, row] = reference.grid_position(homography.apply(live.centre(cell))?).map(|v| v.round() as i64);
    let (rows, cols) = (reference.rows() as i64, reference.cols() as i64);
    let descriptor = live.cell(cell);
    (row - 1..=row + 1)
        .filter(|r| (0..rows).contains(r))
        .flat_map(|r| (col - 1..=col + 1).filter(|c| (0..cols).contains(c)).map(move |c| (r * cols + c) as usize))
        .map(|other| dot(descriptor, reference.cell(other)))
        .reduce(f32::max)
}

/// Dot product in eight independent sums, so that it vectorises.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let mut sums = [0.0f32; 8];
    let (a8, b8) = (a.chunks_exact(8), b.chunks_exact(8));
    let tail: f32 = a8.remainder().iter().zip(b8.remainder()).map(|(x, y)| x * y).sum();
    for (x, y) in a8.zip(b8) {
        for ((sum, x), y) in sums.iter_mut().zip(x).zip(y) {
            *sum += x * y;
        }
    }
    sums.iter().sum::<f32>() + tail
}

/// The median of the values present (the mean of the middle two for an even count); `None` when none is.
/// `present` is scratch space, reused across cells so that a mask allocates once.
fn median(values: impl Iterator<Item = Option<f32>>, present: &mut Vec<f32>) -> Option<f32> {
    present.clear();
    present.extend(values.flatten());
    present.sort_by(f32::total_cmp);
    let mid = present.len() / 2;
    match present.len() {
        0 => None,
        n if n % 2 == 1 => Some(present[mid]),
        _ => Some((present[mid - 1] + present[mid]) / 2.0),
    }
}

/// The attention mask over the live grid (`rows × cols`, true = attend) from the per-reference matches
/// ([`Polarity::Disagreement`] needs them matched with [`AttentionParams::agreement`]).
pub fn combine(live: &DescriptorGrid, matches: &[ReferenceMatch], polarity: Polarity) -> Mask {
    let mut mask = Mask::new(live.cols(), live.rows(), true);
    match polarity {
        Polarity::None => return mask,
        Polarity::Disagreement => {
            assert!(
                matches.iter().all(|m| m.agreement.len() == live.len()),
                "the disagreement polarity combines matches made with AttentionParams::agreement"
            );
            let mut present = Vec::with_capacity(matches.len());
            for (cell, value) in mask.data_mut().iter_mut().enumerate() {
                // No median: no reference predicts where the cell lies, so nothing explains it.
                *value = median(matches.iter().map(|m| m.agreement[cell]), &mut present)
                    .is_none_or(|a| a < AGREEMENT_THRESHOLD);
            }
            return mask;
        }
        Polarity::Inliers | Polarity::Unexplained => {}
    }
    for m in matches {
        for (cell, value) in mask.data_mut().iter_mut().enumerate() {
            let explained = m.inliers[cell];
            *value &= match polarity {
                Polarity::Inliers => explained,
                Polarity::Unexplained => !explained,
                Polarity::Disagreement | Polarity::None => true,
            };
        }
    }
    mask
}

/// Matches every reference of the sequence, in order; `None` for a grid whose layout differs from the
/// live one (descriptors of another model), which then takes no part. `matched` is the position of the
/// reference stage 1 aligns: it is searched in full. The others are searched in a window (see the module
/// docs) along two chains walking away from it, one each way: each reference's windows sit where the
/// homography of its neighbour towards `matched` puts the live cells (the last one RANSAC verified, so a
/// reference without consensus passes its predecessor's on). The grids may be owned or shared (`Arc`, as
/// the service's cache holds them).
pub fn match_sequence<G: Borrow<DescriptorGrid> + Sync>(
    live: &DescriptorGrid,
    references: &[G],
    matched: usize,
    params: &AttentionParams,
) -> Vec<Option<ReferenceMatch>> {
    let usable = |r: &DescriptorGrid| r.same_layout(live);
    let anchor = references.get(matched).map(G::borrow).filter(|r| usable(r)).map(|r| match_reference(live, r, params));
    let mut found: Vec<Option<ReferenceMatch>> =
        match params.search_radius_cells.zip(anchor.as_ref().and_then(|m| m.homography)) {
            Some((radius, homography)) => {
                let chain = Chain { live, search: WindowedSearch::new(live), radius, params, from: homography };
                // Nearest first on both sides; the matched reference's own slot is filled below.
                let before: Vec<&DescriptorGrid> = references[..matched].iter().rev().map(G::borrow).collect();
                let after: Vec<&DescriptorGrid> = references[matched + 1..].iter().map(G::borrow).collect();
                let (before, after) = rayon::join(|| chain.walk(&before), || chain.walk(&after));
                before.into_iter().rev().chain([None]).chain(after).collect()
            }
            None => references
                .par_iter()
                .enumerate()
                .map(|(k, r)| {
                    let r = r.borrow();
                    (k != matched && usable(r)).then(|| match_reference(live, r, params))
                })
                .collect(),
        };
    if let Some(slot) = found.get_mut(matched) {
        *slot = anchor;
    }
    found
}

/// The windowed search of the references on one side of the matched one, nearest first.
struct Chain<'a> {
    live: &'a DescriptorGrid,
    search: WindowedSearch,
    radius: usize,
    params: &'a AttentionParams,
    /// The matched reference's homography, where the walk starts.
    from: Homography,
}

impl Chain<'_> {
    /// Matches `references` in order, each in windows placed by the last homography verified before it;
    /// `None` for a grid of another layout.
    fn walk(&self, references: &[&DescriptorGrid]) -> Vec<Option<ReferenceMatch>> {
        let windowed = AttentionParams {
            ransac: RansacConfig { max_iterations: self.params.window_ransac_samples, ..self.params.ransac },
            ..*self.params
        };
        let live = self.live;
        let mut homography = self.from;
        references
            .iter()
            .map(|r| {
                if !r.same_layout(live) {
                    return None;
                }
                let expected: Vec<Option<[f64; 2]>> =
                    (0..live.len()).map(|i| homography.apply(live.centre(i)).map(|p| live.grid_position(p))).collect();
                let found = verify(live, r, self.search.matches(r, &expected, self.radius), &windowed);
                homography = found.homography.unwrap_or(homography);
                Some(found)
            })
            .collect()
    }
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

    /// A reference, a live view of it shifted by two columns, and the live cell (row 5, column 7) that
    /// shows something new.
    fn shifted_with_a_new_cell(rows: usize, cols: usize) -> (DescriptorGrid, DescriptorGrid, usize) {
        let reference = grid(rows, cols, |r, c| r * cols + c);
        let new_cell = 5 * cols + 7;
        let live =
            grid(
                rows,
                cols,
                |r, c| {
                    if r * cols + c == new_cell { rows * cols + 3 } else { r * cols + (c + 2).min(cols - 1) }
                },
            );
        (reference, live, new_cell)
    }

    #[test]
    fn a_shifted_view_matches_and_verifies_and_a_new_patch_is_unexplained() {
        let (reference, live, new_cell) = shifted_with_a_new_cell(12, 16);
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
            match_sequence(&live, &[same, other], 0, &AttentionParams::default()).into_iter().flatten().collect();
        assert_eq!(found.len(), 2);
        assert_eq!(found[0].inlier_count(), rows * cols);
        assert_eq!(found[1].inlier_count(), 0);
        assert!(combine(&live, &found, Polarity::Inliers).data().iter().all(|&b| !b));
        assert!(combine(&live, &found[..1], Polarity::Inliers).data().iter().all(|&b| b));
    }

    #[test]
    fn the_references_searched_in_a_window_have_their_own_ransac_budget() {
        let (rows, cols) = (10, 12);
        let live = grid(rows, cols, |r, c| r * cols + c);
        let sequence = [grid(rows, cols, |r, c| r * cols + c), grid(rows, cols, |r, c| r * cols + c)];
        let verified: Vec<ReferenceMatch> =
            match_sequence(&live, &sequence, 0, &AttentionParams::default()).into_iter().flatten().collect();
        assert_eq!(verified.iter().map(ReferenceMatch::inlier_count).collect::<Vec<_>>(), [rows * cols; 2]);
        // Without samples the windowed reference finds no consensus; the matched one keeps its budget.
        let params = AttentionParams { window_ransac_samples: 0, ..AttentionParams::default() };
        let found: Vec<ReferenceMatch> = match_sequence(&live, &sequence, 0, &params).into_iter().flatten().collect();
        assert_eq!(found[0], verified[0]);
        assert_eq!(found[1].matches, verified[1].matches);
        assert_eq!((found[1].inlier_count(), found[1].homography), (0, None));
        // Searched in full (no window), every reference keeps the full budget.
        let full = AttentionParams { search_radius_cells: None, ..params };
        let found: Vec<ReferenceMatch> = match_sequence(&live, &sequence, 0, &full).into_iter().flatten().collect();
        assert_eq!(found[1].inlier_count(), rows * cols);
    }

    /// Live cell (r, c) shows up at (r, c + shift) of the grid; cells with no source show something new.
    fn shifted_view(rows: usize, cols: usize, shift: isize) -> DescriptorGrid {
        grid(rows, cols, move |r, c| {
            let source = c as isize - shift;
            if (0..cols as isize).contains(&source) { r * cols + source as usize } else { rows * cols + 1 }
        })
    }

    #[test]
    fn each_reference_is_searched_where_its_neighbour_towards_the_matched_one_puts_the_live_cells() {
        let (rows, cols) = (12, 24);
        // The view drifts 3 cells per reference away from the matched one (position 0): by the third it is
        // 9 cells from where the matched reference's homography puts the live cells, beyond the 4-cell
        // window, but never more than 3 from where its neighbour's puts them.
        let sequence = [
            shifted_view(rows, cols, 0),
            shifted_view(rows, cols, 3),
            shifted_view(rows, cols, 6),
            shifted_view(rows, cols, 9),
        ];
        let params = AttentionParams { search_radius_cells: Some(4), ..AttentionParams::default() };
        let found: Vec<ReferenceMatch> =
            match_sequence(&live_of(rows, cols), &sequence, 0, &params).into_iter().flatten().collect();
        let inliers: Vec<usize> = found.iter().map(ReferenceMatch::inlier_count).collect();
        assert_eq!(inliers, [0, 3, 6, 9].map(|shift| rows * (cols - shift)));
        // A reference with no consensus in between passes the last verified homography on.
        let unrelated = grid(rows, cols, |_, _| rows * cols + 2);
        let sequence =
            [shifted_view(rows, cols, 0), shifted_view(rows, cols, 3), unrelated, shifted_view(rows, cols, 6)];
        let found: Vec<ReferenceMatch> =
            match_sequence(&live_of(rows, cols), &sequence, 0, &params).into_iter().flatten().collect();
        let inliers: Vec<usize> = found.iter().map(ReferenceMatch::inlier_count).collect();
        assert_eq!(inliers, [rows * cols, rows * (cols - 3), 0, rows * (cols - 6)]);
        // The chains walk both ways from the matched reference.
        let sequence = [shifted_view(rows, cols, 6), shifted_view(rows, cols, 3), shifted_view(rows, cols, 0)];
        let found: Vec<ReferenceMatch> =
            match_sequence(&live_of(rows, cols), &sequence, 2, &params).into_iter().flatten().collect();
        let inliers: Vec<usize> = found.iter().map(ReferenceMatch::inlier_count).collect();
        assert_eq!(inliers, [rows * (cols - 6), rows * (cols - 3), rows * cols]);
    }

    #[test]
    fn disagreement_attends_where_the_predicted_position_holds_another_descriptor() {
        let (rows, cols) = (12, 16);
        let (reference, live, new_cell) = shifted_with_a_new_cell(rows, cols);
        let m = match_reference(&live, &reference, &with_agreement());
        assert!(m.homography.is_some());
        assert!(match_reference(&live, &reference, &AttentionParams::default()).agreement.is_empty());
        assert_eq!(m.agreement[new_cell], Some(0.0));
        assert_eq!(m.agreement[5 * cols + 3], Some(1.0));
        let attended = combine(&live, std::slice::from_ref(&m), Polarity::Disagreement);
        // Cells of the last column are predicted outside the reference (no agreement: attended), the second
        // last on its edge, where the 3 × 3 block still holds their cell.
        for cell in 0..rows * cols {
            assert_eq!(attended.data()[cell], cell == new_cell || cell % cols == cols - 1, "cell {cell}");
        }
        assert_eq!(Polarity::from_name("disagreement"), Some(Polarity::Disagreement));
        assert_eq!(Polarity::names(), "inliers, unexplained, disagreement or none");
    }

    #[test]
    fn disagreement_takes_the_median_over_the_sequence_and_unexplained_any_reference() {
        let (rows, cols) = (10, 12);
        let cell = 4 * cols + 5;
        let live = live_of(rows, cols);
        let same = live_of(rows, cols);
        // The same view, but the cell shows something else (a change between the runs).
        let changed = grid(rows, cols, |r, c| if r * cols + c == cell { rows * cols + 1 } else { r * cols + c });
        let attended = |sequence: &[DescriptorGrid], polarity| {
            let params = AttentionParams { search_radius_cells: None, ..with_agreement() };
            let found: Vec<ReferenceMatch> =
                match_sequence(&live, sequence, 0, &params).into_iter().flatten().collect();
            assert!(found.iter().all(|m| m.homography.is_some()));
            combine(&live, &found, polarity).data()[cell]
        };
        // Agreements 1 and 0: the median 0.5 is below the bound. One reference explains the cell.
        let two = [same.clone(), changed.clone()];
        assert!(attended(&two, Polarity::Disagreement));
        assert!(!attended(&two, Polarity::Unexplained));
        // 1, 1, 0: the median holds it.
        assert!(!attended(&[same.clone(), same.clone(), changed.clone()], Polarity::Disagreement));
        // 0, 0, 1: it does not, though one reference still explains the cell.
        let mostly_changed = [changed.clone(), changed, same];
        assert!(attended(&mostly_changed, Polarity::Disagreement));
        assert!(!attended(&mostly_changed, Polarity::Unexplained));
    }

    #[test]
    fn without_a_homography_no_reference_predicts_a_position_and_disagreement_attends_everywhere() {
        let (rows, cols) = (10, 10);
        let live = live_of(rows, cols);
        let unrelated = grid(rows, cols, |_, _| rows * cols + 1);
        let m = match_reference(&live, &unrelated, &with_agreement());
        assert!(m.homography.is_none() && m.agreement.iter().all(Option::is_none));
        assert!(combine(&live, &[m], Polarity::Disagreement).data().iter().all(|&b| b));
        assert!(combine(&live, &[], Polarity::Disagreement).data().iter().all(|&b| b));
    }

    /// The default settings, with [`ReferenceMatch::agreement`] computed.
    fn with_agreement() -> AttentionParams {
        AttentionParams { agreement: true, ..AttentionParams::default() }
    }

    /// The live grid the shifted views are views of.
    fn live_of(rows: usize, cols: usize) -> DescriptorGrid {
        grid(rows, cols, |r, c| r * cols + c)
    }

    #[test]
    fn the_other_references_are_searched_near_where_the_matched_one_puts_the_live_cells() {
        let (rows, cols) = (12, 16);
        let live = live_of(rows, cols);
        let shifted = |shift| shifted_view(rows, cols, shift);
        // The matched reference (position 1) and another frame agree; the third is 8 cells off what the
        // matched one predicts, beyond the 4-cell window.
        let sequence = [shifted(2), shifted(2), shifted(-6)];
        let windowed: Vec<ReferenceMatch> =
            match_sequence(&live, &sequence, 1, &AttentionParams::default()).into_iter().flatten().collect();
        let full_params = AttentionParams { search_radius_cells: None, ..AttentionParams::default() };
        let full: Vec<ReferenceMatch> =
            match_sequence(&live, &sequence, 1, &full_params).into_iter().flatten().collect();
        assert_eq!(windowed[1], full[1], "the matched reference is searched in full either way");
        assert_eq!(windowed[0].inlier_count(), rows * (cols - 2));
        assert_eq!(windowed[0].inliers, full[0].inliers);
        assert_eq!(full[2].inlier_count(), rows * (cols - 6));
        assert!(windowed[2].matches.iter().all(|&(l, r)| r % cols + 6 != l % cols), "{:?}", windowed[2].matches);
        assert!(windowed[2].inlier_count() < rows * (cols - 6) / 2, "{}", windowed[2].inlier_count());
    }
}
