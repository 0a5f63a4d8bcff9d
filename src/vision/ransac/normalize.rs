//! Hartley normalisation and the least-squares null vector shared by the DLT and the 8-point algorithm.
//!
//! Both estimators solve `A h = 0` for a 9-vector. Pixel coordinates make `A` badly conditioned (entries
//! from 1 to 10⁵), so points are first moved to their centroid and scaled to mean distance √2 (Hartley,
//! "In defense of the eight-point algorithm", 1997); the 9×9 normal matrix is then safe to solve in `f64`.

use nalgebra::{Matrix3, SMatrix, SymmetricEigen, Vector3};

/// 9×9 normal matrix `AᵀA`.
pub(crate) type Normal9 = SMatrix<f64, 9, 9>;

/// The similarity `T` that maps `points` to zero centroid and mean distance √2, and the mapped points.
pub(crate) fn hartley(points: impl Iterator<Item = [f64; 2]> + Clone) -> (Matrix3<f64>, Vec<[f64; 2]>) {
    let n = points.clone().count().max(1) as f64;
    let (sx, sy) = points.clone().fold((0.0, 0.0), |(a, b), p| (a + p[0], b + p[1]));
    let (cx, cy) = (sx / n, sy / n);
    let mean_d = points.clone().map(|p| ((p[0] - cx).powi(2) + (p[1] - cy).powi(2)).sqrt()).sum::<f64>() / n;
    let s = if mean_d > 1e-12 { std::f64::consts::SQRT_2 / mean_d } else { 1.0 };
    let t = Matrix3::new(s, 0.0, -s * cx, 0.0, s, -s * cy, 0.0, 0.0, 1.0);
    let mapped = points.map(|p| [s * (p[0] - cx), s * (p[1] - cy)]).collect();
    (t, mapped)
}

/// Adds the outer product `r rᵀ` of one DLT row to the normal matrix.
#[inline]
pub(crate) fn accumulate(ata: &mut Normal9, r: &[f64; 9]) {
    for i in 0..9 {
        for j in i..9 {
            ata[(i, j)] += r[i] * r[j];
        }
    }
}

/// Unit vector minimising `|A h|` given the upper triangle of `AᵀA`, or `None` when the null space is more
/// than one-dimensional (a degenerate configuration).
pub(crate) fn null_vector(mut ata: Normal9) -> Option<[f64; 9]> {
    for i in 0..9 {
        for j in 0..i {
            ata[(i, j)] = ata[(j, i)];
        }
    }
    let eig = SymmetricEigen::new(ata);
    let mut order: Vec<usize> = (0..9).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
    let max = eig.eigenvalues[order[8]].abs().max(1e-300);
    if eig.eigenvalues[order[1]].abs() < 1e-10 * max {
        return None;
    }
    let v = eig.eigenvectors.column(order[0]);
    Some(std::array::from_fn(|i| v[i]))
}

/// Row-major 3×3 matrix from a 9-vector.
pub(crate) fn mat3(h: &[f64; 9]) -> Matrix3<f64> {
    Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8])
}

/// Homogeneous 3-vector of a point.
#[inline]
pub(crate) fn hom(p: [f64; 2]) -> Vector3<f64> {
    Vector3::new(p[0], p[1], 1.0)
}
