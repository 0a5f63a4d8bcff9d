//! Planar homographies: normalised DLT fit and transfer error.
//!
//! The aligner's global prior and the attention stage's geometric verification both fit a homography to
//! matched points; the DLT on Hartley-normalised points is the standard linear estimator, exact on four
//! points and least-squares on all inliers for the final refit.

use super::normalize::{Normal9, accumulate, hartley, mat3, null_vector};
use super::{Correspondence, Model};
use nalgebra::Matrix3;

/// A 3×3 projective map of the plane taking `from` points to `to` points: `to ~ H · from`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Homography(pub Matrix3<f64>);

impl Homography {
    /// The identity map.
    pub fn identity() -> Self {
        Self(Matrix3::identity())
    }

    /// A pure translation by `(tx, ty)`.
    pub fn translation(tx: f64, ty: f64) -> Self {
        Self(Matrix3::new(1.0, 0.0, tx, 0.0, 1.0, ty, 0.0, 0.0, 1.0))
    }

    /// Scales so that `H[2,2] = 1` where possible (else to unit Frobenius norm).
    pub fn normalized(self) -> Self {
        let m = self.0;
        if m[(2, 2)].abs() > 1e-12 { Self(m / m[(2, 2)]) } else { Self(m / m.norm()) }
    }

    /// Image of `p`, or `None` when it maps to (near) infinity.
    #[inline]
    pub fn apply(&self, p: [f64; 2]) -> Option<[f64; 2]> {
        let m = &self.0;
        let w = m[(2, 0)] * p[0] + m[(2, 1)] * p[1] + m[(2, 2)];
        if w.abs() < 1e-12 {
            return None;
        }
        let x = (m[(0, 0)] * p[0] + m[(0, 1)] * p[1] + m[(0, 2)]) / w;
        let y = (m[(1, 0)] * p[0] + m[(1, 1)] * p[1] + m[(1, 2)]) / w;
        Some([x, y])
    }

    /// The inverse map, or `None` when `H` is singular.
    pub fn inverse(&self) -> Option<Self> {
        self.0.try_inverse().map(|m| Self(m).normalized())
    }

    /// The map in coordinates scaled by `s` (e.g. `0.5` for the next pyramid level): `S H S⁻¹`.
    pub fn scaled(&self, s: f64) -> Self {
        let sm = Matrix3::new(s, 0.0, 0.0, 0.0, s, 0.0, 0.0, 0.0, 1.0);
        let si = Matrix3::new(1.0 / s, 0.0, 0.0, 0.0, 1.0 / s, 0.0, 0.0, 0.0, 1.0);
        Self(sm * self.0 * si).normalized()
    }

    /// Normalised DLT on all `matches` (at least 4); `None` when they are degenerate.
    pub fn fit_dlt(matches: &[Correspondence]) -> Option<Self> {
        if matches.len() < 4 {
            return None;
        }
        let (tf, pf) = hartley(matches.iter().map(|c| c.from));
        let (tt, pt) = hartley(matches.iter().map(|c| c.to));
        let mut ata = Normal9::zeros();
        for (a, b) in pf.iter().zip(&pt) {
            let (x, y, u, v) = (a[0], a[1], b[0], b[1]);
            accumulate(&mut ata, &[-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u]);
            accumulate(&mut ata, &[0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]);
        }
        let hn = mat3(&null_vector(ata)?);
        let h = tt.try_inverse()? * hn * tf;
        Some(Self(h).normalized())
    }
}

/// Forward transfer error `|H · from − to|` in pixels (infinite when `from` maps to infinity).
pub fn transfer_error(h: &Homography, c: &Correspondence) -> f64 {
    match h.apply(c.from) {
        Some(p) => ((p[0] - c.to[0]).powi(2) + (p[1] - c.to[1]).powi(2)).sqrt(),
        None => f64::INFINITY,
    }
}

/// Symmetric transfer error: the mean of the forward error and the backward error `|H⁻¹ · to − from|`.
pub fn symmetric_transfer_error(h: &Homography, h_inv: &Homography, c: &Correspondence) -> f64 {
    let back = Correspondence { from: c.to, to: c.from };
    0.5 * (transfer_error(h, c) + transfer_error(h_inv, &back))
}

/// Twice the signed area of the triangle `a b c`, relative to the squared longest side.
fn collinearity(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    let cross = (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0]);
    let d2 = |p: [f64; 2], q: [f64; 2]| (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2);
    let longest = d2(a, b).max(d2(b, c)).max(d2(a, c));
    if longest < 1e-12 { 0.0 } else { cross.abs() / longest }
}

/// Whether any three of the sample's points are (nearly) collinear in either image.
fn has_collinear_triple(sample: &[Correspondence]) -> bool {
    let n = sample.len();
    for i in 0..n {
        for j in i + 1..n {
            for k in j + 1..n {
                let (a, b, c) = (&sample[i], &sample[j], &sample[k]);
                if collinearity(a.from, b.from, c.from) < 1e-3 || collinearity(a.to, b.to, c.to) < 1e-3 {
                    return true;
                }
            }
        }
    }
    false
}

impl Model for Homography {
    const SAMPLE_SIZE: usize = 4;

    fn fit(matches: &[Correspondence]) -> Option<Self> {
        if matches.len() == Self::SAMPLE_SIZE && has_collinear_triple(matches) {
            return None;
        }
        Self::fit_dlt(matches)
    }

    fn error(&self, c: &Correspondence) -> f64 {
        transfer_error(self, c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn corr(h: &Homography, p: [f64; 2]) -> Correspondence {
        Correspondence { from: p, to: h.apply(p).unwrap() }
    }

    #[test]
    fn dlt_recovers_an_exact_homography_from_four_points() {
        let h = Homography(Matrix3::new(1.1, 0.05, 12.0, -0.03, 0.95, -7.0, 1e-4, -2e-4, 1.0));
        let pts = [[10.0, 20.0], [600.0, 30.0], [580.0, 450.0], [40.0, 470.0]];
        let m: Vec<_> = pts.iter().map(|&p| corr(&h, p)).collect();
        let est = Homography::fit(&m).unwrap();
        for p in [[100.0, 100.0], [320.0, 240.0], [639.0, 479.0]] {
            assert!(transfer_error(&est, &corr(&h, p)) < 1e-6);
        }
        let inv = est.inverse().unwrap();
        assert!(symmetric_transfer_error(&est, &inv, &m[0]) < 1e-6);
    }

    #[test]
    fn collinear_samples_are_rejected() {
        let h = Homography::translation(3.0, 4.0);
        let pts = [[0.0, 0.0], [10.0, 10.0], [20.0, 20.0], [5.0, 40.0]];
        let m: Vec<_> = pts.iter().map(|&p| corr(&h, p)).collect();
        assert!(Homography::fit(&m).is_none());
    }

    #[test]
    fn scaling_commutes_with_pyramid_levels() {
        let h = Homography(Matrix3::new(1.02, 0.01, 8.0, 0.0, 0.99, -4.0, 1e-5, 0.0, 1.0));
        let half = h.scaled(0.5);
        let p = [200.0, 150.0];
        let q = h.apply(p).unwrap();
        let qh = half.apply([p[0] / 2.0, p[1] / 2.0]).unwrap();
        assert!((qh[0] * 2.0 - q[0]).abs() < 1e-9 && (qh[1] * 2.0 - q[1]).abs() < 1e-9);
    }
}
