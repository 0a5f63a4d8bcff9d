//! The one error type of the `vision` module.
//!
//! Vision code is pure computation, so its failures are all about the input: wrong buffer sizes, too few
//! or too degenerate correspondences. The service maps them to "invalid argument"-style answers.

use thiserror::Error;

/// What went wrong in a vision computation.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum VisionError {
    /// A pixel buffer does not have `width * height * channels` elements.
    #[error("pixel buffer has {got} elements, expected {expected}")]
    BufferSize {
        /// Elements the dimensions call for.
        expected: usize,
        /// Elements given.
        got: usize,
    },
    /// Two images that must share a size do not.
    #[error("image sizes differ: {a:?} vs {b:?}")]
    SizeMismatch {
        /// First size `(width, height)`.
        a: (usize, usize),
        /// Second size `(width, height)`.
        b: (usize, usize),
    },
    /// Fewer correspondences than the model's minimal sample (or the configured minimum).
    #[error("too few matches: {got}, need at least {needed}")]
    TooFewMatches {
        /// Matches needed.
        needed: usize,
        /// Matches given.
        got: usize,
    },
    /// RANSAC found no model with enough inliers (including when every sample was degenerate).
    #[error("no consensus: best model has {inliers} inliers, need {needed}")]
    NoConsensus {
        /// Inliers of the best model found (0 when none could be fitted).
        inliers: usize,
        /// Inliers required by the configuration.
        needed: usize,
    },
}
