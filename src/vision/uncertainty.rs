//! Per-pixel alignment uncertainty in `[0, 1]` (1 = no reliable correspondence).
//!
//! The paper multiplies CSCDNet's change probability by PDCNet's uncertainty (§III-E) so that badly
//! aligned pixels do not become false changes. Without a learned uncertainty, two classical cues stand in:
//!
//! * forward–backward consistency `e_fb(x) = |f(x) + b(x + f(x))|`: occlusions, out-of-view areas and
//!   wrong matches break the round trip;
//! * the photometric residual after warping, mean-normalised over a small window (robust to the lighting
//!   differences between runs) and averaged over it (robust to sensor noise).
//!
//! They are combined as independent soft failures:
//! `u = 1 − exp(−(e_fb / τ_fb)²) · exp(−(r / τ_r)²)`, and pixels whose correspondence leaves the
//! reference get `u = 1`.
//!
//! Optionally (`tau_texture > 0`) a third factor `1 − exp(−(g / τ_g)²)`, with `g` the window-averaged
//! gradient magnitude of the target, marks textureless areas as uncertain too: both cues above are
//! blind there (any flow is consistent and photometrically perfect on a plain wall).

use super::VisionError;
use super::filter::{box_blur, sobel};
use super::flow::{DisFrame, DisParams, FlowField, dense_flow_between};
use super::image::{GrayImage, Image, Mask};
use super::ransac::Homography;
use super::warp::warp;

/// Soft thresholds of [`uncertainty`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct UncertaintyParams {
    /// Forward–backward error (pixels) at which the consistency factor drops to `1/e`.
    pub tau_fb_px: f32,
    /// Windowed residual (intensities in `[0, 1]`) at which the photometric factor drops to `1/e`.
    pub tau_residual: f32,
    /// Radius of the normalisation and averaging window of the residual.
    pub window_radius: usize,
    /// Window-averaged gradient magnitude (intensity per pixel) below which a pixel counts as textureless
    /// (0 = no texture factor).
    pub tau_texture: f32,
}

impl Default for UncertaintyParams {
    fn default() -> Self {
        Self { tau_fb_px: 1.5, tau_residual: 0.06, window_radius: 3, tau_texture: 0.0 }
    }
}

/// `|f(x) + b(x + f(x))|` per target pixel, `INFINITY` where `x + f(x)` leaves the backward field.
pub fn forward_backward_error(forward: &FlowField, backward: &FlowField) -> GrayImage {
    GrayImage::from_fn_par(forward.width(), forward.height(), |x, y| forward_backward_error_at(forward, backward, x, y))
}

/// [`forward_backward_error`] at one pixel.
fn forward_backward_error_at(forward: &FlowField, backward: &FlowField, x: usize, y: usize) -> f32 {
    let f = forward.get(x, y);
    match backward.sample(x as f32 + f[0], y as f32 + f[1]) {
        Some(b) => ((f[0] + b[0]).powi(2) + (f[1] + b[1]).powi(2)).sqrt(),
        None => f32::INFINITY,
    }
}

/// Window-averaged absolute difference between the target and the warped source, each with its local mean
/// removed, and the mask of where the warp is valid: elsewhere the residual is computed but means
/// nothing, and it is not marked (the caller combines the two in the pass it makes anyway).
pub fn photometric_residual(
    target: &GrayImage,
    source: &GrayImage,
    flow: &FlowField,
    radius: usize,
) -> Result<(GrayImage, Mask), VisionError> {
    if (target.width(), target.height()) != (flow.width(), flow.height()) {
        return Err(VisionError::SizeMismatch {
            a: (target.width(), target.height()),
            b: (flow.width(), flow.height()),
        });
    }
    let warped = warp(source, flow)?;
    let (wm, tm) = (box_blur(&warped.image, radius), box_blur(target, radius));
    let diff = Image::from_fn_par(target.width(), target.height(), |x, y| {
        ((warped.image.get(x, y) - wm.get(x, y)) - (target.get(x, y) - tm.get(x, y))).abs()
    });
    Ok((box_blur(&diff, radius), warped.valid))
}

/// Uncertainty per target pixel from the forward (target → source) and backward (source → target) flows.
/// The consistency error is taken per pixel in the same pass as the combination (one image fewer to
/// write and read: this runs several times per detection on a site with a camera).
pub fn uncertainty(
    target: &GrayImage,
    source: &GrayImage,
    forward: &FlowField,
    backward: &FlowField,
    params: &UncertaintyParams,
) -> Result<GrayImage, VisionError> {
    let (res, valid) = photometric_residual(target, source, forward, params.window_radius)?;
    let texture = (params.tau_texture > 0.0).then(|| {
        let (gx, gy) = sobel(target);
        let mag = Image::from_fn_par(target.width(), target.height(), |x, y| gx.get(x, y).hypot(gy.get(x, y)));
        box_blur(&mag, params.window_radius)
    });
    Ok(Image::from_fn_par(target.width(), target.height(), |x, y| {
        let (e, r) = (forward_backward_error_at(forward, backward, x, y), res.get(x, y));
        if !valid.get(x, y) || !e.is_finite() || !r.is_finite() {
            return 1.0;
        }
        let textured = texture.as_ref().map_or(1.0, |t| 1.0 - (-(t.get(x, y) / params.tau_texture).powi(2)).exp());
        1.0 - (-(e / params.tau_fb_px).powi(2)).exp() * (-(r / params.tau_residual).powi(2)).exp() * textured
    }))
}

/// Stage 1's output: the live → reference flow, the reverse flow and the uncertainty.
#[derive(Debug, Clone, PartialEq)]
pub struct Alignment {
    /// Target (live) → source (reference) flow.
    pub flow: FlowField,
    /// Source → target flow, used for the consistency check.
    pub backward: FlowField,
    /// Per target pixel, in `[0, 1]`.
    pub uncertainty: GrayImage,
}

/// Computes both flows in parallel (the backward one seeded with the inverse prior) and the uncertainty.
pub fn align(
    target: &GrayImage,
    source: &GrayImage,
    prior: Option<&Homography>,
    dis: &DisParams,
    params: &UncertaintyParams,
) -> Result<Alignment, VisionError> {
    let (target, source) = DisFrame::pair(target, source, dis);
    align_between(&target, &source, prior, dis, params)
}

/// [`align`] on frames whose pyramids are built already for `dis` (both directions share them).
pub fn align_between(
    target: &DisFrame,
    source: &DisFrame,
    prior: Option<&Homography>,
    dis: &DisParams,
    params: &UncertaintyParams,
) -> Result<Alignment, VisionError> {
    let (t, s) = (target.image(), source.image());
    if (t.width(), t.height()) != (s.width(), s.height()) {
        return Err(VisionError::SizeMismatch { a: (t.width(), t.height()), b: (s.width(), s.height()) });
    }
    let inverse = prior.and_then(Homography::inverse);
    let (flow, backward) = rayon::join(
        || dense_flow_between(target, source, prior, dis),
        || dense_flow_between(source, target, inverse.as_ref(), dis),
    );
    let uncertainty = uncertainty(t, s, &flow, &backward, params)?;
    Ok(Alignment { flow, backward, uncertainty })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn flat_images_are_certain_unless_the_texture_factor_is_on() {
        let img = GrayImage::new(32, 24, 0.4);
        let zero = FlowField::new(32, 24, [0.0, 0.0]);
        let plain = uncertainty(&img, &img, &zero, &zero, &UncertaintyParams::default()).unwrap();
        assert!(plain.data().iter().all(|&u| u < 1e-6));
        let params = UncertaintyParams { tau_texture: 0.01, ..UncertaintyParams::default() };
        let textured = uncertainty(&img, &img, &zero, &zero, &params).unwrap();
        assert!(textured.data().iter().all(|&u| u > 0.999));
        // A correspondence leaving the source is always fully uncertain.
        let out = FlowField::new(32, 24, [40.0, 0.0]);
        let u = uncertainty(&img, &img, &out, &zero, &UncertaintyParams::default()).unwrap();
        assert!(u.data().iter().all(|&v| v == 1.0));
    }
}
