//! Seeded RANSAC for homographies and fundamental matrices.
//!
//! The aligner's global prior (descriptor matches → homography) and the attention stage's geometric
//! verification (matched patch centres → homography or fundamental matrix, paper Algorithm 1) need a robust
//! estimator that is reproducible: the same request must give the same mask, so the sampler is seeded.
//!
//! The loop draws minimal samples (resampling degenerate ones, e.g. collinear points), scores each model by
//! the truncated quadratic cost (MSAC), shrinks the iteration budget adaptively from the best inlier ratio
//! (`N = log(1 − confidence) / log(1 − wˢ)`), and refits every new best model on its inliers while that
//! lowers the cost (the local optimisation of LO-RANSAC, Chum et al. 2003); the returned model is the
//! least-squares fit on all inliers of the best one.

mod fundamental;
mod homography;
mod normalize;
#[cfg(test)]
mod proptests;

pub use fundamental::{Fundamental, sampson_distance};
pub use homography::{Homography, symmetric_transfer_error, transfer_error};

use super::VisionError;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

/// A point match between two images: `from` in the first, `to` in the second, in pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Correspondence {
    /// Point in the first image.
    pub from: [f64; 2],
    /// Point in the second image.
    pub to: [f64; 2],
}

/// A geometric model that RANSAC can estimate.
pub trait Model: Sized {
    /// Matches in a minimal sample.
    const SAMPLE_SIZE: usize;
    /// Fits the model to `matches` (a minimal sample or all inliers); `None` when they are degenerate.
    fn fit(matches: &[Correspondence]) -> Option<Self>;
    /// Residual of one match in pixels.
    fn error(&self, c: &Correspondence) -> f64;
    /// Its square (infinite where the residual is undefined): what the scoring loop needs, which a model
    /// can compute without the square root.
    #[inline]
    fn squared_error(&self, c: &Correspondence) -> f64 {
        let e = self.error(c);
        if e.is_finite() { e * e } else { f64::INFINITY }
    }
}

/// RANSAC settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RansacConfig {
    /// Upper bound on samples drawn (degenerate draws count too).
    pub max_iterations: usize,
    /// A match is an inlier when its residual is below this, in pixels.
    pub inlier_threshold_px: f64,
    /// Probability of drawing at least one all-inlier sample, for the adaptive iteration count.
    pub confidence: f64,
    /// Fewest inliers for a model to be accepted.
    pub min_inliers: usize,
    /// Seed of the sampler.
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self { max_iterations: 2000, inlier_threshold_px: 3.0, confidence: 0.999, min_inliers: 8, seed: 0 }
    }
}

/// A robustly estimated model.
#[derive(Debug, Clone, PartialEq)]
pub struct RansacResult<M> {
    /// The model refitted on all inliers.
    pub model: M,
    /// Per input match, whether it is an inlier of `model`.
    pub inliers: Vec<bool>,
    /// Number of `true` entries in `inliers`.
    pub num_inliers: usize,
    /// Samples drawn.
    pub iterations: usize,
}

/// Samples needed to draw one all-inlier sample of size `s` with probability `confidence`.
fn required_iterations(inlier_ratio: f64, s: usize, confidence: f64) -> usize {
    let p_good = inlier_ratio.powi(s as i32);
    if p_good >= 1.0 - 1e-12 {
        return 1;
    }
    if p_good <= 1e-12 {
        return usize::MAX;
    }
    let n = (1.0 - confidence.clamp(0.0, 1.0 - 1e-12)).ln() / (1.0 - p_good).ln();
    n.ceil().max(1.0) as usize
}

/// Matches whose squared errors [`score`] computes at a time, on the stack.
const SCORE_BLOCK: usize = 64;

/// Inlier count and MSAC cost of `model` on `matches`: the inner loop of the search, so it allocates
/// nothing; [`inlier_mask`] gives the inliers of the one model that is returned.
fn score<M: Model>(model: &M, matches: &[Correspondence], t: f64) -> (usize, f64) {
    let t2 = t * t;
    let mut errors = [0.0; SCORE_BLOCK];
    matches.chunks(SCORE_BLOCK).fold((0, 0.0), |sofar, block| {
        // The errors of a block first, a loop without a carried sum that the compiler can vectorise
        // (the homography's is); then summed match by match, in order: the cost does not depend on the block.
        let errors = &mut errors[..block.len()];
        errors.iter_mut().zip(block).for_each(|(e2, c)| *e2 = model.squared_error(c));
        errors.iter().fold(sofar, |(n, cost), &e2| (n + usize::from(e2 < t2), cost + e2.min(t2)))
    })
}

/// Per match, whether it is an inlier of `model` (the same test as [`score`]).
fn inlier_mask<M: Model>(model: &M, matches: &[Correspondence], t: f64) -> Vec<bool> {
    matches.iter().map(|c| model.squared_error(c) < t * t).collect()
}

/// A model with its inlier count and MSAC cost.
type Scored<M> = (M, usize, f64);

/// Refits on the matches near `start` while that lowers the MSAC cost (LO-RANSAC's inner step, Chum et al.
/// 2003): a minimal sample of noisy points gives a rough model whose inlier set misses the true inliers at
/// its edge, so the first refits gather matches within a widened threshold (3t, 2t, 1.5t, then t).
fn local_optimisation<M: Model>(matches: &[Correspondence], t: f64, start: Scored<M>) -> Scored<M> {
    let mut cur = start;
    for widen in [3.0, 2.0, 1.5, 1.0, 1.0] {
        let near: Vec<Correspondence> = matches.iter().filter(|c| cur.0.error(c) < widen * t).copied().collect();
        let Some(refit) = M::fit(&near) else { break };
        let (n, cost) = score(&refit, matches, t);
        if cost < cur.2 {
            cur = (refit, n, cost);
        } else if widen == 1.0 {
            break;
        }
    }
    cur
}

/// Runs seeded RANSAC for model `M` on `matches`.
pub fn ransac<M: Model>(matches: &[Correspondence], config: &RansacConfig) -> Result<RansacResult<M>, VisionError> {
    let s = M::SAMPLE_SIZE;
    let needed = config.min_inliers.max(s);
    if matches.len() < needed {
        return Err(VisionError::TooFewMatches { needed, got: matches.len() });
    }
    let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
    let t = config.inlier_threshold_px;
    let mut best: Option<Scored<M>> = None;
    let mut budget = config.max_iterations;
    let mut iterations = 0;
    let mut sample = Vec::with_capacity(s);
    while iterations < budget.min(config.max_iterations) {
        iterations += 1;
        sample.clear();
        sample.extend(rand::seq::index::sample(&mut rng, matches.len(), s).into_iter().map(|i| matches[i]));
        let Some(model) = M::fit(&sample) else { continue };
        let (n, cost) = score(&model, matches, t);
        // Noisy minimal samples of good matches often score a little worse than the best so far; local
        // optimisation of those near-best candidates too finds the right basin far more reliably. Only
        // candidates with a usable inlier count qualify: where no model has consensus (a reference that
        // does not overlap the live view), every sample is "near" the poor best and optimising them all
        // multiplied the cost of a hopeless search several times over.
        if best.as_ref().is_none_or(|b| cost < b.2 || (n >= needed && 5 * n >= 4 * b.1)) {
            let improved = local_optimisation(matches, t, (model, n, cost));
            if best.as_ref().is_none_or(|b| improved.2 < b.2) {
                budget = required_iterations(improved.1 as f64 / matches.len() as f64, s, config.confidence);
                best = Some(improved);
            }
        }
    }
    let Some((mut model, mut n, _)) = best else {
        return Err(VisionError::NoConsensus { inliers: 0, needed });
    };
    let mut mask = inlier_mask(&model, matches, t);
    // The final least-squares fit on all inliers: a sample's model can score slightly better on the noisy
    // matches themselves, but the refit is the better estimate of the true geometry.
    let inl: Vec<Correspondence> = matches.iter().zip(&mask).filter(|(_, k)| **k).map(|(c, _)| *c).collect();
    if let Some(refit) = M::fit(&inl) {
        let (n2, _) = score(&refit, matches, t);
        if n2 + n / 50 >= n {
            mask = inlier_mask(&refit, matches, t);
            (model, n) = (refit, n2);
        }
    }
    if n < needed {
        return Err(VisionError::NoConsensus { inliers: n, needed });
    }
    Ok(RansacResult { model, inliers: mask, num_inliers: n, iterations })
}

/// Robust homography `to ~ H · from`.
pub fn estimate_homography(
    matches: &[Correspondence],
    config: &RansacConfig,
) -> Result<RansacResult<Homography>, VisionError> {
    ransac(matches, config)
}

/// Robust fundamental matrix with `toᵀ F from = 0`.
pub fn estimate_fundamental(
    matches: &[Correspondence],
    config: &RansacConfig,
) -> Result<RansacResult<Fundamental>, VisionError> {
    ransac(matches, config)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adaptive_count_matches_the_formula() {
        assert_eq!(required_iterations(1.0, 4, 0.99), 1);
        // w = 0.5, s = 4: log(0.01)/log(1 - 1/16) ≈ 71.4.
        assert_eq!(required_iterations(0.5, 4, 0.99), 72);
        assert_eq!(required_iterations(0.0, 4, 0.99), usize::MAX);
    }

    #[test]
    fn too_few_and_all_degenerate_matches_are_errors() {
        let few = vec![Correspondence { from: [0.0, 0.0], to: [1.0, 1.0] }; 3];
        let cfg = RansacConfig::default();
        assert!(matches!(estimate_homography(&few, &cfg), Err(VisionError::TooFewMatches { .. })));
        let line: Vec<_> =
            (0..20).map(|i| Correspondence { from: [i as f64, i as f64], to: [i as f64 + 1.0, i as f64] }).collect();
        let cfg = RansacConfig { max_iterations: 50, ..cfg };
        assert_eq!(estimate_homography(&line, &cfg), Err(VisionError::NoConsensus { inliers: 0, needed: 8 }));
    }
}
