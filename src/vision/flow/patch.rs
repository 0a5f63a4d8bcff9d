//! Patch grid and inverse-compositional Lucas–Kanade refinement of one patch (DIS's "inverse search").
//!
//! The template is the target (live) patch, so its gradients and the 2×2 Gauss–Newton Hessian are computed
//! once per patch and reused by every iteration; each iteration only resamples the source at the current
//! displacement. Patch means are subtracted from both sides (DIS's normalisation), which makes the fit
//! insensitive to the illumination offsets between robot runs.

use crate::vision::image::GrayImage;

/// Origins of overlapping patches along one axis of length `len`: `0, s, 2s, …` plus `len − p` so that the
/// last pixels are covered too.
pub(super) fn axis_origins(len: usize, p: usize, s: usize) -> Vec<usize> {
    if len <= p {
        return vec![0];
    }
    let last = len - p;
    let mut v: Vec<usize> = (0..=last).step_by(s.max(1)).collect();
    if v.last() != Some(&last) {
        v.push(last);
    }
    v
}

/// Indices of the patches on an axis (origins `origins`, size `p`) that cover coordinate `x`.
#[inline]
pub(super) fn covering(origins: &[usize], p: usize, x: usize) -> std::ops::Range<usize> {
    let start = origins.partition_point(|&o| o + p <= x);
    let end = origins.partition_point(|&o| o <= x);
    start..end
}

/// The result of refining one patch.
#[derive(Debug, Clone, Copy)]
pub(super) struct PatchFlow {
    /// Displacement target → source.
    pub u: [f32; 2],
    /// Mean of the template patch.
    pub mean_t: f32,
    /// Mean of the source patch at `u`.
    pub mean_s: f32,
    /// Texture confidence in `[0, 1)`: `λ_min / (λ_min + λ)` of the Hessian and the damping `λ`.
    pub confidence: f32,
    /// Mean squared mean-normalised residual of the patch at `u` (intensities in `[0, 1]`).
    pub residual: f32,
}

/// Precomputed template data of one patch.
pub(super) struct Template {
    ox: usize,
    oy: usize,
    p: usize,
    values: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    mean: f32,
    /// Inverse of the damped 2×2 Hessian `[a + λ, b; b, c + λ]`.
    inv_hessian: [f32; 3],
    confidence: f32,
}

impl Template {
    /// Gathers the `p × p` patch at `(ox, oy)` of `target` and its gradients `(gx, gy)`. `min_gradient` is
    /// the gradient magnitude (intensity per pixel) below which a direction counts as textureless: the
    /// Hessian is damped by `λ = p² · min_gradient²`, so noise-only patches barely move and patches on a
    /// straight edge slide only across it.
    pub fn new(
        target: &GrayImage,
        gx: &GrayImage,
        gy: &GrayImage,
        (ox, oy): (usize, usize),
        p: usize,
        min_gradient: f32,
    ) -> Self {
        let p = p.min(target.width() - ox).min(target.height() - oy);
        let n = p * p;
        let (mut values, mut vx, mut vy) = (Vec::with_capacity(n), Vec::with_capacity(n), Vec::with_capacity(n));
        for y in oy..oy + p {
            values.extend_from_slice(&target.row(y)[ox..ox + p]);
            vx.extend_from_slice(&gx.row(y)[ox..ox + p]);
            vy.extend_from_slice(&gy.row(y)[ox..ox + p]);
        }
        let nf = n as f32;
        let mean = values.iter().sum::<f32>() / nf;
        // Mean normalisation removes the constant component of the Jacobian too.
        let (mx, my) = (vx.iter().sum::<f32>() / nf, vy.iter().sum::<f32>() / nf);
        vx.iter_mut().for_each(|v| *v -= mx);
        vy.iter_mut().for_each(|v| *v -= my);
        let (mut a, mut b, mut c) = (0.0f32, 0.0f32, 0.0f32);
        for (x, y) in vx.iter().zip(&vy) {
            a += x * x;
            b += x * y;
            c += y * y;
        }
        let lambda = (nf * min_gradient * min_gradient).max(1e-12);
        let lambda_min = 0.5 * (a + c - ((a - c).powi(2) + 4.0 * b * b).sqrt());
        let confidence = lambda_min.max(0.0) / (lambda_min.max(0.0) + lambda);
        let (a, c) = (a + lambda, c + lambda);
        let det = a * c - b * b;
        let inv_hessian = [c / det, -b / det, a / det];
        Self { ox, oy, p, values, gx: vx, gy: vy, mean, inv_hessian, confidence }
    }

    /// Centre of the patch.
    pub fn centre(&self) -> [f32; 2] {
        let h = (self.p as f32 - 1.0) / 2.0;
        [self.ox as f32 + h, self.oy as f32 + h]
    }

    /// Samples the source at displacement `u` into `buf` ([`GrayImage::sample_shifted_block`]); returns
    /// its mean.
    fn sample(&self, source: &GrayImage, u: [f32; 2], buf: &mut [f32]) -> f32 {
        source.sample_shifted_block((self.ox, self.oy), (self.p, self.p), u, buf);
        buf.iter().sum::<f32>() / buf.len() as f32
    }

    /// Mean squared mean-normalised residual of the samples in `buf` with mean `mean_s`.
    fn cost(&self, buf: &[f32], mean_s: f32) -> f32 {
        let d = mean_s - self.mean;
        self.values.iter().zip(buf).map(|(t, s)| (s - t - d).powi(2)).sum::<f32>() / buf.len() as f32
    }

    /// Refines the best of `candidates` by at most `iterations` Gauss–Newton steps. Falls back to that
    /// candidate when the refinement raises the residual or moves farther than the patch size.
    pub fn refine(&self, source: &GrayImage, candidates: &[[f32; 2]], iterations: usize) -> PatchFlow {
        let mut buf = vec![0.0f32; self.values.len()];
        let mut start = (candidates[0], f32::INFINITY, 0.0);
        for &c in candidates {
            let m = self.sample(source, c, &mut buf);
            let cost = self.cost(&buf, m);
            if cost < start.1 {
                start = (c, cost, m);
            }
        }
        let (u0, cost0, mean0) = start;
        let [ia, ib, ic] = self.inv_hessian;
        let mut u = u0;
        for _ in 0..iterations {
            let mean_s = self.sample(source, u, &mut buf);
            let d = mean_s - self.mean;
            let (mut bx, mut by) = (0.0f32, 0.0f32);
            for (((s, t), gx), gy) in buf.iter().zip(&self.values).zip(&self.gx).zip(&self.gy) {
                let r = s - t - d;
                bx += gx * r;
                by += gy * r;
            }
            let dx = ia * bx + ib * by;
            let dy = ib * bx + ic * by;
            u = [u[0] - dx, u[1] - dy];
            if dx * dx + dy * dy < 1e-4 {
                break;
            }
        }
        let mean_s_final = self.sample(source, u, &mut buf);
        let cost = self.cost(&buf, mean_s_final);
        let moved = ((u[0] - u0[0]).powi(2) + (u[1] - u0[1]).powi(2)).sqrt();
        if cost <= cost0 && moved <= self.p as f32 && u[0].is_finite() && u[1].is_finite() {
            PatchFlow { u, mean_t: self.mean, mean_s: mean_s_final, confidence: self.confidence, residual: cost }
        } else {
            PatchFlow { u: u0, mean_t: self.mean, mean_s: mean0, confidence: self.confidence, residual: cost0 }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::filter::sobel;

    #[test]
    fn origins_cover_the_axis_and_covering_finds_them() {
        let o = axis_origins(30, 8, 4);
        assert_eq!(o, vec![0, 4, 8, 12, 16, 20, 22]);
        assert_eq!(covering(&o, 8, 0), 0..1);
        assert_eq!(covering(&o, 8, 9), 1..3);
        assert_eq!(covering(&o, 8, 29), 6..7);
    }

    #[test]
    fn refines_a_subpixel_shift_with_an_intensity_offset() {
        let f = |x: f32, y: f32| 0.5 + 0.2 * (0.3 * x).sin() * (0.25 * y).cos() + 0.1 * (0.11 * x * y).sin();
        let t = GrayImage::from_fn(40, 40, |x, y| f(x as f32, y as f32));
        let s = GrayImage::from_fn(40, 40, |x, y| f(x as f32 - 1.3, y as f32 + 0.6) + 0.05);
        let (gx, gy) = sobel(&t);
        let tpl = Template::new(&t, &gx, &gy, (16, 16), 8, 0.002);
        let r = tpl.refine(&s, &[[0.0, 0.0]], 30);
        assert!((r.u[0] - 1.3).abs() < 0.05 && (r.u[1] + 0.6).abs() < 0.05, "{:?}", r.u);
        assert!(r.confidence > 0.5);
        // A flat patch stays where it starts and reports no confidence.
        let flat = GrayImage::new(40, 40, 0.5);
        let (fx, fy) = sobel(&flat);
        let r = Template::new(&flat, &fx, &fy, (16, 16), 8, 0.01).refine(&s, &[[0.5, 0.5]], 30);
        assert_eq!((r.u, r.confidence), ([0.5, 0.5], 0.0));
    }

    /// Inside the source the rows are read with the patch's four weights, at the border pixel by pixel
    /// with clamping; both agree with bilinear sampling of each pixel, up to the rounding of `origin + u`.
    #[test]
    fn sampling_a_patch_agrees_with_sampling_each_pixel() {
        let source = GrayImage::from_fn(40, 30, |x, y| ((x * 7 + y * 13) % 17) as f32 / 17.0 + 0.01 * (x * y) as f32);
        let (gx, gy) = sobel(&source);
        let shifts =
            [[0.0, 0.0], [1.25, -0.75], [-3.6, 2.3], [5.999, 0.001], [-20.0, 4.5], [12.4, 9.8], [f32::NAN, 1.0]];
        for origin in [(0, 0), (10, 8), (31, 21), (32, 22)] {
            let tpl = Template::new(&source, &gx, &gy, origin, 8, 0.002);
            for u in shifts {
                let mut buf = vec![0.0; tpl.values.len()];
                let mean = tpl.sample(&source, u, &mut buf);
                let mut k = 0;
                for y in 0..tpl.p {
                    for x in 0..tpl.p {
                        let [px, py] = [(tpl.ox + x) as f32 + u[0], (tpl.oy + y) as f32 + u[1]];
                        let want = source.sample_clamped(px, py);
                        assert!(
                            (buf[k] - want).abs() < 1e-4 || (buf[k].is_nan() && want.is_nan()),
                            "{} vs {want} at {x},{y} of {origin:?}, u {u:?}",
                            buf[k]
                        );
                        k += 1;
                    }
                }
                let sum: f32 = buf.iter().sum();
                assert!((mean - sum / buf.len() as f32).abs() < 1e-5 || mean.is_nan());
            }
        }
    }
}
