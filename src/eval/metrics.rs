//! Pixel-wise precision, recall and F1 of change masks, per frame and pooled
//! over a domain (the paper pools over each test domain).

use serde::Serialize;

/// Pixel counts of one comparison.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Counts {
    /// Changed in both.
    pub tp: u64,
    /// Predicted, not changed.
    pub fp: u64,
    /// Changed, not predicted.
    pub fn_: u64,
}

impl Counts {
    /// Compares a predicted mask with the ground truth (both row-major, same length, `true` = change).
    pub fn compare(predicted: impl IntoIterator<Item = bool>, truth: impl IntoIterator<Item = bool>) -> Self {
        let mut c = Self::default();
        for (p, t) in predicted.into_iter().zip(truth) {
            c.tp += u64::from(p && t);
            c.fp += u64::from(p && !t);
            c.fn_ += u64::from(!p && t);
        }
        c
    }

    /// `tp / (tp + fp)`, 0 when nothing was predicted.
    pub fn precision(&self) -> f64 {
        ratio(self.tp, self.tp + self.fp)
    }

    /// `tp / (tp + fn)`, 0 when nothing changed.
    pub fn recall(&self) -> f64 {
        ratio(self.tp, self.tp + self.fn_)
    }

    /// Harmonic mean of precision and recall; `None` when there is nothing to score (no change, none predicted).
    pub fn f1(&self) -> Option<f64> {
        if self.tp + self.fp + self.fn_ == 0 {
            return None;
        }
        let (p, r) = (self.precision(), self.recall());
        Some(if p + r == 0.0 { 0.0 } else { 2.0 * p * r / (p + r) })
    }
}

impl std::ops::Add for Counts {
    type Output = Self;

    fn add(self, other: Self) -> Self {
        Self { tp: self.tp + other.tp, fp: self.fp + other.fp, fn_: self.fn_ + other.fn_ }
    }
}

fn ratio(a: u64, b: u64) -> f64 {
    if b == 0 { 0.0 } else { a as f64 / b as f64 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn counts_and_scores() {
        let c = Counts::compare([true, true, false, false, true], [true, false, true, false, true]);
        assert_eq!(c, Counts { tp: 2, fp: 1, fn_: 1 });
        assert!((c.precision() - 2.0 / 3.0).abs() < 1e-12 && (c.recall() - 2.0 / 3.0).abs() < 1e-12);
        assert!((c.f1().unwrap() - 2.0 / 3.0).abs() < 1e-12);
        assert_eq!(Counts::default().f1(), None);
        assert_eq!(Counts { tp: 0, fp: 3, fn_: 0 }.f1(), Some(0.0));
        assert_eq!((c + c).tp, 4);
    }
}
