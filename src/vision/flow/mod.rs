//! Dense inverse search optical flow (Kroeger, Timofte, Dai, Van Gool, ECCV 2016).
//!
//! Stage 1 of the pipeline needs a dense live → reference correspondence on CPU within a request's budget.
//! DIS is fast because each patch's Gauss–Newton Hessian comes from the fixed template (inverse search),
//! and accurate enough for viewpoint offsets of a few degrees when run coarse-to-fine:
//!
//! 1. both frames go into factor-2 pyramids; an exhaustive search of the dominant translation on a coarse
//!    level's edges stands in for a caller prior, or replaces one that explains those edges worse (an
//!    addition to DIS: fine indoor textures vanish at the coarsest levels, so a yaw offset of tens of
//!    pixels is otherwise missed, and a prior from descriptor matches can lock onto a repeated texture);
//! 2. at each level, from coarsest to [`DisParams::finest_level`], patches on a regular grid are refined by
//!    inverse-compositional Lucas–Kanade, starting from the coarser level's flow and from the displacement
//!    the homography prior predicts, whichever fits better; the Gauss–Newton step is damped where the
//!    patch is textureless ([`DisParams::min_gradient`]) so it does not drift with sensor noise;
//! 3. weakly textured patches are filled from their grid neighbours, solved to convergence
//!    ([`DisParams::propagation_iterations`]; an addition to DIS, whose walls otherwise keep the flow the
//!    coarser levels or the prior left there);
//! 4. the patch displacements are densified per pixel (residual- and texture-weighted average) and
//!    optionally smoothed by a few variational sweeps.
//!
//! [`dense_flow_guided`] runs the same pyramid from flow fields instead of a homography (offered to every
//! patch, the first seeding the coarsest level, no global search): a later pass, once a first estimate of
//! the scene exists.
//!
//! The defaults were chosen on the project's simulator (`examples/flow_eval`): stopping at level 1
//! (half resolution) and upsampling was both more accurate and 3× faster than refining at full
//! resolution; the grid fill solved to convergence lowered the median error (3.91 → 3.73 px, textured
//! pixels 1.63 → 1.41 px) where a few Jacobi sweeps had not, and anchoring it by how well each patch's fit
//! explains the patch lowered it again (3.31 px, textured 1.30 px); variational refinement did not.
//!
//! Convention: the flow maps each target (live) pixel to the source (reference): `source_xy = target_xy +
//! flow`, pixel centres at integer coordinates (see [`crate::vision::image`]).

mod densify;
mod global;
mod patch;
mod variational;

use super::filter::{gaussian_blur, sobel};
use super::image::{GrayImage, Image};
use super::pyramid::Pyramid;
use super::ransac::Homography;
use super::resize::resize_bilinear;
use densify::{PatchGrid, densify, propagate};
use patch::{Template, axis_origins};
use rayon::prelude::*;

/// Per-pixel displacement `[dx, dy]` from the target grid to the source image.
pub type FlowField = Image<[f32; 2]>;

/// Tuning of [`dense_flow`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DisParams {
    /// Patch side in pixels (at every level).
    pub patch_size: usize,
    /// Distance between patch origins; `patch_size / 2` is 50 % overlap, `patch_size / 4` is 75 %.
    pub patch_stride: usize,
    /// Gauss–Newton iterations per patch.
    pub iterations: usize,
    /// Gradient magnitude (intensity in `[0, 1]` per pixel) below which a patch direction counts as
    /// textureless; damps the Gauss–Newton step and sets the patch confidence.
    pub min_gradient: f32,
    /// Most over-relaxation sweeps per level of the fill of weakly textured patches from their grid
    /// neighbours (0 = off); the fill stops earlier once it has converged.
    pub propagation_iterations: usize,
    /// Most pyramid levels (the coarsest is used first).
    pub max_levels: usize,
    /// A level is built only while its shorter side stays at least this long.
    pub min_level_side: usize,
    /// Finest level refined; the flow is upsampled from there (0 = full resolution).
    pub finest_level: usize,
    /// Gaussian pre-blur of both inputs, pixels (0 = none); suppresses sensor noise.
    pub blur_sigma: f32,
    /// Variational refinement sweeps per level (0 = off).
    pub variational_iterations: usize,
    /// Smoothness weight of the variational refinement.
    pub variational_alpha: f32,
    /// Without a caller prior: radius (pixels at [`DisParams::global_search_level`]) of the exhaustive
    /// translation search that seeds the pyramid instead (0 = off, start from zero flow).
    pub global_search_radius: usize,
    /// Pyramid level of the global translation search (clamped to the coarsest level).
    pub global_search_level: usize,
}

impl Default for DisParams {
    fn default() -> Self {
        Self {
            patch_size: 8,
            patch_stride: 4,
            iterations: 12,
            min_gradient: 0.005,
            propagation_iterations: 30,
            max_levels: 6,
            min_level_side: 16,
            finest_level: 1,
            blur_sigma: 0.8,
            variational_iterations: 0,
            variational_alpha: 0.02,
            global_search_radius: 12,
            global_search_level: 3,
        }
    }
}

/// Flow `f` at level `l + 1` to level `l` of size `w × h`: `2 f(x / 2)`.
fn upsample(flow: &FlowField, w: usize, h: usize, factor: f32) -> FlowField {
    let at = |n: usize| (0..n).map(|i| i as f32 / factor).collect::<Vec<f32>>();
    let mut out = flow.sample_grid(&at(w), &at(h));
    out.data_mut().par_iter_mut().for_each(|f| *f = [f[0] * factor, f[1] * factor]);
    out
}

/// `flow` resampled to `width × height` (pixel centres aligned, as [`resize_bilinear`] resizes the frames
/// a model sees) with its vectors scaled by the size ratio per axis: the flow of a model that ran on
/// resized frames, in pixels of the frames themselves.
pub fn rescale(flow: &FlowField, width: usize, height: usize) -> FlowField {
    if (flow.width(), flow.height()) == (width, height) || flow.width() == 0 || flow.height() == 0 {
        return flow.clone();
    }
    let (sx, sy) = (width as f32 / flow.width() as f32, height as f32 / flow.height() as f32);
    resize_bilinear(flow, width, height).map(|[dx, dy]| [dx * sx, dy * sy])
}

/// Displacement that homography `h` (target → source) predicts at `p`.
fn prior_flow(h: &Homography, p: [f32; 2]) -> Option<[f32; 2]> {
    let q = h.apply([f64::from(p[0]), f64::from(p[1])])?;
    Some([(q[0] - f64::from(p[0])) as f32, (q[1] - f64::from(p[1])) as f32])
}

/// Adds, for a patch centre at one level, the displacements its refinement may start from besides the
/// coarser level's.
type Candidates<'a> = dyn Fn([f32; 2], &mut Vec<[f32; 2]>) + Sync + 'a;

/// One pyramid level: refine patches from `init` (or whichever of the displacements `candidates` adds for
/// the patch centre fits better) and densify.
fn level_flow(
    target: &GrayImage,
    source: &GrayImage,
    init: &FlowField,
    candidates: &Candidates,
    params: &DisParams,
) -> FlowField {
    let p = params.patch_size.min(target.width()).min(target.height()).max(2);
    let xs = axis_origins(target.width(), p, params.patch_stride);
    let ys = axis_origins(target.height(), p, params.patch_stride);
    let (gx, gy) = sobel(target);
    let mut patches: Vec<_> = (0..xs.len() * ys.len())
        .into_par_iter()
        .map_init(Vec::new, |starts, i| {
            let origin = (xs[i % xs.len()], ys[i / xs.len()]);
            let tpl = Template::new(target, &gx, &gy, origin, p, params.min_gradient);
            let c = tpl.centre();
            starts.clear();
            starts.push(init.sample_clamped(c[0], c[1]));
            candidates(c, starts);
            tpl.refine(source, starts, params.iterations)
        })
        .collect();
    propagate(&mut patches, xs.len(), ys.len(), params.propagation_iterations);
    let dense = densify(target, source, &PatchGrid { xs: &xs, ys: &ys, p, patches: &patches });
    variational::refine(target, source, &dense, params.variational_alpha, params.variational_iterations)
}

/// The homography (full resolution) that seeds the pyramid: the caller's `prior` or the global translation,
/// whichever correlates the edges of [`DisParams::global_search_level`] better; `None` when neither exists.
fn seed(tp: &Pyramid, sp: &Pyramid, prior: Option<&Homography>, params: &DisParams) -> Option<Homography> {
    let l = params.global_search_level.min(tp.len() - 1);
    let edges = global::Edges::new(tp.level(l), sp.level(l));
    let s = f64::from(1u32 << l);
    let searched = (params.global_search_radius > 0)
        .then(|| edges.best_translation(params.global_search_radius))
        .flatten()
        .map(|d| Homography::translation(f64::from(d[0]) * s, f64::from(d[1]) * s));
    let candidates: Vec<Homography> = prior.copied().into_iter().chain(searched).collect();
    if candidates.len() < 2 {
        return candidates.into_iter().next();
    }
    let score = |h: &Homography| edges.score(&h.scaled(1.0 / s)).unwrap_or(f32::NEG_INFINITY);
    candidates.into_iter().map(|h| (score(&h), h)).max_by(|a, b| a.0.total_cmp(&b.0)).map(|(_, h)| h)
}

/// A frame with its blurred pyramid, as every coarse-to-fine pass needs it. Built once per frame, it
/// serves both directions and every pass of a request (the calibrated stage 1 makes four DIS calls). The
/// pyramid depends on [`DisParams::blur_sigma`], [`DisParams::max_levels`], [`DisParams::min_level_side`]
/// and [`DisParams::patch_size`] only: the passes that use a frame must agree on those (they may differ
/// in the others, the finest level say). Debug builds check it.
pub struct DisFrame<'a> {
    image: &'a GrayImage,
    pyramid: Pyramid,
    built_for: PyramidShape,
}

/// The settings a [`DisFrame`]'s pyramid was built with.
#[derive(Debug, Clone, Copy, PartialEq)]
struct PyramidShape {
    /// The blur's bits, so that a NaN setting still equals itself.
    blur_sigma_bits: u32,
    max_levels: usize,
    min_side: usize,
}

impl PyramidShape {
    fn of(params: &DisParams) -> Self {
        let min_side = params.min_level_side.max(params.patch_size);
        Self { blur_sigma_bits: params.blur_sigma.to_bits(), max_levels: params.max_levels, min_side }
    }
}

impl<'a> DisFrame<'a> {
    /// `image` blurred and in a pyramid for passes with `params`.
    pub fn new(image: &'a GrayImage, params: &DisParams) -> Self {
        let shape = PyramidShape::of(params);
        let pyramid = Pyramid::build(gaussian_blur(image, params.blur_sigma), shape.max_levels, shape.min_side);
        Self { image, pyramid, built_for: shape }
    }

    /// Both frames of a pair, side by side.
    pub fn pair(a: &'a GrayImage, b: &'a GrayImage, params: &DisParams) -> (Self, Self) {
        rayon::join(|| Self::new(a, params), || Self::new(b, params))
    }

    /// The frame itself, unblurred (the uncertainty's photometric residual reads it).
    pub fn image(&self) -> &'a GrayImage {
        self.image
    }
}

/// A pass's two frames, target (live) and source (reference).
struct Pyramids<'p> {
    target: &'p Pyramid,
    source: &'p Pyramid,
}

impl<'p> Pyramids<'p> {
    /// The pyramids of `target` and `source`, or `None` (the caller's zero flow) when the frames are empty
    /// or of different sizes. A pyramid built for other settings is a caller's bug.
    fn of(target: &'p DisFrame, source: &'p DisFrame, params: &DisParams) -> Option<Self> {
        let shape = PyramidShape::of(params);
        debug_assert!(target.built_for == shape && source.built_for == shape, "a DisFrame built for other settings");
        let (t, s) = (target.image, source.image);
        ((t.width(), t.height()) == (s.width(), s.height()) && t.width() > 0 && t.height() > 0)
            .then_some(Self { target: &target.pyramid, source: &source.pyramid })
    }

    /// Refines from the coarsest level to [`DisParams::finest_level`] and upsamples to full resolution.
    /// `start(level, w, h)` is the flow the coarsest level starts from; `candidates(level, centre, out)`
    /// adds the displacements (at that level) each patch is offered besides the coarser level's.
    fn coarse_to_fine(
        &self,
        params: &DisParams,
        start: impl Fn(usize, usize, usize) -> FlowField,
        candidates: impl Fn(usize, [f32; 2], &mut Vec<[f32; 2]>) + Sync,
    ) -> FlowField {
        let (w, h) = (self.target.level(0).width(), self.target.level(0).height());
        let coarsest = self.target.len() - 1;
        let finest = params.finest_level.min(coarsest);
        let mut flow: Option<FlowField> = None;
        for l in (finest..=coarsest).rev() {
            let (tl, sl) = (self.target.level(l), self.source.level(l));
            let init = match &flow {
                Some(f) => upsample(f, tl.width(), tl.height(), 2.0),
                None => start(l, tl.width(), tl.height()),
            };
            flow = Some(level_flow(tl, sl, &init, &|c, out| candidates(l, c, out), params));
        }
        let flow = flow.expect("at least one level");
        if finest == 0 { flow } else { upsample(&flow, w, h, (1usize << finest) as f32) }
    }
}

/// Dense flow from `target` (live) to `source` (reference): `source_xy = target_xy + flow`.
///
/// `prior`, when given, is a homography taking target pixels to source pixels (full resolution); it seeds
/// the coarsest level and competes with the coarse-to-fine initialisation of every patch, unless a global
/// translation search (see [`DisParams::global_search_radius`]) explains the coarse edges better, in which
/// case the translation takes its place (as it does when there is no prior). Both images must
/// have the same size; otherwise the result is a zero flow of the target's size.
pub fn dense_flow(target: &GrayImage, source: &GrayImage, prior: Option<&Homography>, params: &DisParams) -> FlowField {
    let (target, source) = DisFrame::pair(target, source, params);
    dense_flow_between(&target, &source, prior, params)
}

/// [`dense_flow`] on frames whose pyramids are built already, for settings that agree with those they were
/// built for (see [`DisFrame`]).
pub fn dense_flow_between(
    target: &DisFrame,
    source: &DisFrame,
    prior: Option<&Homography>,
    params: &DisParams,
) -> FlowField {
    let Some(pyramids) = Pyramids::of(target, source, params) else {
        return FlowField::new(target.image().width(), target.image().height(), [0.0, 0.0]);
    };
    let prior = seed(pyramids.target, pyramids.source, prior, params);
    // The prior in each level's pixels, scaled once per level rather than once per patch.
    let at_level: Vec<Option<Homography>> =
        (0..pyramids.target.len()).map(|l| prior.as_ref().map(|hm| hm.scaled(0.5f64.powi(l as i32)))).collect();
    pyramids.coarse_to_fine(
        params,
        |l, lw, lh| match &at_level[l] {
            Some(hm) => {
                FlowField::from_fn_par(lw, lh, |x, y| prior_flow(hm, [x as f32, y as f32]).unwrap_or([0.0, 0.0]))
            }
            None => FlowField::new(lw, lh, [0.0, 0.0]),
        },
        |l, c, out| out.extend(at_level[l].as_ref().and_then(|hm| prior_flow(hm, c))),
    )
}

/// Dense flow like [`dense_flow`], guided by full-resolution flow fields instead of a homography: every
/// patch is also offered each guide's displacement at its centre, and the first guide seeds the coarsest
/// level (no global translation search). A second pass uses it when a first estimate of the scene exists
/// (the calibrated stage 1, [`crate::vision::calibrated`]), so that patches whose coarse-to-fine start was
/// wrong by tens of pixels can still lock onto the right match. The frames are built for `params` (see
/// [`DisFrame`]). Without a guide, or with frames or guides of different sizes, the result is a zero flow
/// of the target's size.
pub fn dense_flow_guided(target: &DisFrame, source: &DisFrame, guides: &[&FlowField], params: &DisParams) -> FlowField {
    let (w, h) = (target.image().width(), target.image().height());
    let sized = |f: &&FlowField| (f.width(), f.height()) == (w, h);
    let pyramids = Pyramids::of(target, source, params).filter(|_| !guides.is_empty() && guides.iter().all(sized));
    let Some(pyramids) = pyramids else {
        return FlowField::new(w, h, [0.0, 0.0]);
    };
    let guide_at = |guide: &FlowField, l: usize, c: [f32; 2]| {
        let scale = (1usize << l) as f32;
        let v = guide.sample_clamped(c[0] * scale, c[1] * scale);
        [v[0] / scale, v[1] / scale]
    };
    pyramids.coarse_to_fine(
        params,
        |l, lw, lh| FlowField::from_fn_par(lw, lh, |x, y| guide_at(guides[0], l, [x as f32, y as f32])),
        |l, c, out| out.extend(guides.iter().map(|g| guide_at(g, l, c))),
    )
}

#[cfg(test)]
mod tests;
