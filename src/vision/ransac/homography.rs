//! Planar homographies: normalised DLT fit and transfer error.
//!
//! The aligner's global prior and the attention stage's geometric verification both fit a homography to
//! matched points; the DLT on Hartley-normalised points is the standard linear estimator, least-squares on
//! all inliers for the refits. A minimal sample of four points has one exact solution, which RANSAC needs
//! hundreds of times per reference: it is solved directly as the 8×8 linear system with `h₃₃ = 1`
//! ([`Homography::fit_four`]) instead of by the 9×9 eigen-decomposition of the DLT.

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
        let (q, w) = self.project(p);
        if at_infinity(w) { None } else { Some(q) }
    }

    /// `H · p` divided by its third coordinate, and that coordinate, computed without a branch (the
    /// quotient is meaningless where [`at_infinity`] holds): RANSAC's scoring loop then computes two
    /// matches per vector instruction, which halved the divisions' share of RANSAC.
    #[inline]
    fn project(&self, [x, y]: [f64; 2]) -> ([f64; 2], f64) {
        let m = &self.0;
        let w = m[(2, 0)] * x + m[(2, 1)] * y + m[(2, 2)];
        let px = (m[(0, 0)] * x + m[(0, 1)] * y + m[(0, 2)]) / w;
        let py = (m[(1, 0)] * x + m[(1, 1)] * y + m[(1, 2)]) / w;
        ([px, py], w)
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
            for row in &dlt_rows(*a, *b) {
                accumulate(&mut ata, row);
            }
        }
        let hn = mat3(&null_vector(ata)?);
        let h = tt.try_inverse()? * hn * tf;
        Some(Self(h).normalized())
    }

    /// The exact homography through four correspondences (normalised, then the 8×8 system with `h₃₃ = 1`
    /// solved by Gaussian elimination with partial pivoting); `None` when the system is singular (three
    /// collinear points, or the points' centroid mapped to infinity, which no camera pair does).
    pub fn fit_four(sample: &[Correspondence; 4]) -> Option<Self> {
        let (tf, pf) = hartley(sample.iter().map(|c| c.from));
        let (tt, pt) = hartley(sample.iter().map(|c| c.to));
        // With h₃₃ = 1 each DLT row `r · h = 0` becomes `r[..8] · h[..8] = −r[8]`.
        let mut a = [[0.0f64; 9]; 8];
        for (i, (p, q)) in pf.iter().zip(&pt).enumerate() {
            for (k, mut row) in dlt_rows(*p, *q).into_iter().enumerate() {
                row[8] = -row[8];
                a[2 * i + k] = row;
            }
        }
        let h = solve8(a)?;
        let hn = mat3(&[h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], 1.0]);
        Some(Self(tt.try_inverse()? * hn * tf).normalized())
    }
}

/// The two rows of the DLT system `A h = 0` that the match `from → to` contributes (row-major `h`).
fn dlt_rows(from: [f64; 2], to: [f64; 2]) -> [[f64; 9]; 2] {
    let ([x, y], [u, v]) = (from, to);
    [[-x, -y, -1.0, 0.0, 0.0, 0.0, u * x, u * y, u], [0.0, 0.0, 0.0, -x, -y, -1.0, v * x, v * y, v]]
}

/// Solves the 8×8 system whose augmented rows are `a` (last column = right-hand side).
fn solve8(mut a: [[f64; 9]; 8]) -> Option<[f64; 8]> {
    for col in 0..8 {
        let pivot = (col..8).max_by(|&i, &j| a[i][col].abs().total_cmp(&a[j][col].abs()))?;
        // Normalised coordinates are O(1), so an absolute tolerance separates singular from regular.
        if a[pivot][col].abs() < 1e-10 {
            return None;
        }
        a.swap(col, pivot);
        let (upper, lower) = a.split_at_mut(col + 1);
        let pivot_row = &upper[col];
        for row in lower {
            let f = row[col] / pivot_row[col];
            for (x, p) in row[col..].iter_mut().zip(&pivot_row[col..]) {
                *x -= f * p;
            }
        }
    }
    let mut h = [0.0; 8];
    for row in (0..8).rev() {
        let known: f64 = (row + 1..8).map(|k| a[row][k] * h[k]).sum();
        h[row] = (a[row][8] - known) / a[row][row];
    }
    Some(h)
}

/// Forward transfer error `|H · from − to|` in pixels (infinite when `from` maps to infinity).
pub fn transfer_error(h: &Homography, c: &Correspondence) -> f64 {
    squared_transfer_error(h, c).sqrt()
}

/// Whether a projected point's third coordinate `w` puts it at (near) infinity.
#[inline]
fn at_infinity(w: f64) -> bool {
    w.abs() < 1e-12
}

/// Its square, without the root: what RANSAC's scoring loop compares with the squared threshold; the point
/// at infinity is chosen by a select, not a branch ([`Homography::project`]).
#[inline]
fn squared_transfer_error(h: &Homography, c: &Correspondence) -> f64 {
    let ([px, py], w) = h.project(c.from);
    let e2 = (px - c.to[0]).powi(2) + (py - c.to[1]).powi(2);
    if at_infinity(w) { f64::INFINITY } else { e2 }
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
        match <&[Correspondence; 4]>::try_from(matches) {
            Ok(_) if has_collinear_triple(matches) => None,
            Ok(sample) => Self::fit_four(sample),
            Err(_) => Self::fit_dlt(matches),
        }
    }

    fn error(&self, c: &Correspondence) -> f64 {
        transfer_error(self, c)
    }

    #[inline]
    fn squared_error(&self, c: &Correspondence) -> f64 {
        squared_transfer_error(self, c)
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
    fn the_four_point_solver_agrees_with_the_dlt() {
        let h = Homography(Matrix3::new(0.9, -0.08, 30.0, 0.06, 1.05, -12.0, -2e-4, 1e-4, 1.0));
        for pts in [
            [[10.0, 20.0], [600.0, 30.0], [580.0, 450.0], [40.0, 470.0]],
            [[300.0, 200.0], [330.0, 205.0], [320.0, 260.0], [290.0, 250.0]],
        ] {
            let m: [Correspondence; 4] = pts.map(|p| corr(&h, p));
            let (four, dlt) = (Homography::fit_four(&m).unwrap(), Homography::fit_dlt(&m).unwrap());
            assert!((four.0 - dlt.0).norm() < 1e-8, "{four:?} vs {dlt:?}");
            assert!((four.0 - h.0).norm() < 1e-8);
        }
        // Three collinear points leave the system singular.
        let line = [[0.0, 0.0], [10.0, 10.0], [20.0, 20.0], [5.0, 40.0]].map(|p| corr(&h, p));
        assert!(Homography::fit_four(&line).is_none());
    }

    #[test]
    fn the_squared_error_is_the_square_of_the_transfer_error() {
        let h = Homography(Matrix3::new(0.9, -0.08, 30.0, 0.06, 1.05, -12.0, -2e-4, 1e-4, 1.0));
        for (from, to) in [([10.0, 20.0], [40.0, 5.0]), ([600.0, 400.0], [580.0, 420.0])] {
            let c = Correspondence { from, to };
            assert!((h.squared_error(&c) - transfer_error(&h, &c).powi(2)).abs() < 1e-9);
        }
        // A point on the line at infinity.
        let at_infinity = Homography(Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 1.0, 0.0, 0.0));
        let c = Correspondence { from: [0.0, 5.0], to: [0.0, 0.0] };
        assert_eq!((at_infinity.squared_error(&c), transfer_error(&at_infinity, &c)), (f64::INFINITY, f64::INFINITY));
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
