//! Fundamental matrices: normalised 8-point fit with rank-2 enforcement, and the Sampson distance.
//!
//! A homography only explains matches on one plane (or under pure rotation). When the reference and live
//! viewpoints are translated in a cluttered scene, the attention stage can verify matches with the epipolar
//! constraint `toᵀ F from = 0` instead, which holds for every static 3-D point.

use super::normalize::{Normal9, accumulate, hartley, hom, mat3, null_vector};
use super::{Correspondence, Model};
use nalgebra::{Matrix3, Vector3};

/// A rank-2 fundamental matrix with `toᵀ F from = 0` for correct matches.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Fundamental(pub Matrix3<f64>);

impl Fundamental {
    /// Normalised 8-point algorithm on all `matches` (at least 8), with the smallest singular value set to
    /// zero; `None` when the matches are degenerate. With more than 8 matches the linear fit is reweighted
    /// (three rounds, weights from the Sampson denominator), so that it minimises the Sampson error rather
    /// than the algebraic one, which matters for weak baselines.
    pub fn fit_eight_point(matches: &[Correspondence]) -> Option<Self> {
        if matches.len() < 8 {
            return None;
        }
        let (tf, pf) = hartley(matches.iter().map(|c| c.from));
        let (tt, pt) = hartley(matches.iter().map(|c| c.to));
        let rounds = if matches.len() > 8 { 4 } else { 1 };
        let mut weights = vec![1.0; matches.len()];
        let mut fnorm = Matrix3::zeros();
        for _ in 0..rounds {
            let mut ata = Normal9::zeros();
            for ((a, b), w) in pf.iter().zip(&pt).zip(&weights) {
                let (x, y, u, v) = (a[0], a[1], b[0], b[1]);
                accumulate(&mut ata, &[u * x, u * y, u, v * x, v * y, v, x, y, 1.0].map(|e| e * w));
            }
            fnorm = rank2(mat3(&null_vector(ata)?))?;
            for ((a, b), w) in pf.iter().zip(&pt).zip(weights.iter_mut()) {
                let c = Correspondence { from: *a, to: *b };
                let den = sampson_denominator(&fnorm, &c);
                *w = 1.0 / den.sqrt().max(1e-6);
            }
        }
        let f = tt.transpose() * fnorm * tf;
        let n = f.norm();
        (n > 1e-300).then(|| Self(f / n))
    }

    /// Epipolar line `F · from` in the `to` image, as `(a, b, c)` with `a x + b y + c = 0`.
    pub fn epipolar_line(&self, from: [f64; 2]) -> Vector3<f64> {
        self.0 * hom(from)
    }
}

/// The closest rank-2 matrix (smallest singular value set to zero), unit Frobenius norm.
fn rank2(f: Matrix3<f64>) -> Option<Matrix3<f64>> {
    let svd = f.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut s = svd.singular_values;
    let min_i = s.imin();
    s[min_i] = 0.0;
    let r = u * Matrix3::from_diagonal(&s) * vt;
    let n = r.norm();
    (n > 1e-300).then(|| r / n)
}

/// `(F from)₁² + (F from)₂² + (Fᵀ to)₁² + (Fᵀ to)₂²`.
fn sampson_denominator(f: &Matrix3<f64>, c: &Correspondence) -> f64 {
    let fx1 = f * hom(c.from);
    let ftx2 = f.transpose() * hom(c.to);
    fx1[0] * fx1[0] + fx1[1] * fx1[1] + ftx2[0] * ftx2[0] + ftx2[1] * ftx2[1]
}

/// Sampson distance in pixels: the first-order approximation of the geometric distance of a match to the
/// epipolar constraint, `|toᵀ F from| / sqrt((F from)₁² + (F from)₂² + (Fᵀ to)₁² + (Fᵀ to)₂²)`.
pub fn sampson_distance(f: &Fundamental, c: &Correspondence) -> f64 {
    let num = hom(c.to).dot(&(f.0 * hom(c.from)));
    let den = sampson_denominator(&f.0, c);
    if den < 1e-300 { f64::INFINITY } else { num.abs() / den.sqrt() }
}

impl Model for Fundamental {
    const SAMPLE_SIZE: usize = 8;

    fn fit(matches: &[Correspondence]) -> Option<Self> {
        Self::fit_eight_point(matches)
    }

    fn error(&self, c: &Correspondence) -> f64 {
        sampson_distance(self, c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn eight_point_fits_exact_two_view_matches_with_rank_two() {
        // Camera 2 = camera 1 translated along x by 0.5 and rotated slightly about y; K = f 500, c (320, 240).
        let k = Matrix3::new(500.0, 0.0, 320.0, 0.0, 500.0, 240.0, 0.0, 0.0, 1.0);
        let (s, c) = (0.05f64.sin(), 0.05f64.cos());
        let r = Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c);
        let t = Vector3::new(0.5, 0.05, 0.1);
        let project = |p: Vector3<f64>| {
            let q = k * p;
            [q[0] / q[2], q[1] / q[2]]
        };
        let mut m = Vec::new();
        for i in 0..20 {
            let p = Vector3::new((i % 5) as f64 - 2.0, (i / 5) as f64 - 1.5, 4.0 + (i * 7 % 11) as f64 * 0.4);
            m.push(Correspondence { from: project(p), to: project(r * p + t) });
        }
        let f = Fundamental::fit(&m).unwrap();
        assert!(f.0.determinant().abs() < 1e-9);
        for c in &m {
            assert!(sampson_distance(&f, c) < 1e-6, "{}", sampson_distance(&f, c));
        }
        let line = f.epipolar_line(m[0].from);
        assert!(line.dot(&hom(m[0].to)).abs() < 1e-6 * line.xy().norm());
    }
}
