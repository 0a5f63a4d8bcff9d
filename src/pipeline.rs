//! Stages 1–4 of detection on decoded frames (DESIGN §2): synchronous, run on
//! the service's blocking pool. The stages are composed here, once, so that
//! the service and `changedet preprocess` compute exactly the same thing.
//!
//! Everything runs at the descriptor model's input size (the *working size*,
//! 640×480 for the shipped model); the change detector's input is resized from
//! it and its probability back to it, and the final confidence map is resized
//! to the live frame's own size for the mask and regions.
//!
//! Post-processing multiplies the change probability by the alignment
//! *certainty* `1 − u`: DESIGN §2 writes `prob · uncertainty`, but with
//! `u = 1` meaning "no reliable correspondence" that would keep exactly the
//! badly aligned pixels; the paper's intent (suppress changes where the warp
//! cannot be trusted) is the product with `1 − u`.
//!
//! Whatever the product, a live pixel whose correspondence leaves the reference
//! has confidence 0: the reference has nothing there to differ from, so no
//! change can be claimed. The paper's product does the same through its
//! certainty (0 out of view), but the shipped detectors score without the
//! product, and on unseen store sites the detector fired on those pixels
//! (`docs/results.md`, twenty-fourth session).

use std::borrow::Borrow;
use std::time::Instant;

use crate::domain::{Camera, Pose, StageSwitches, StageTiming};
use crate::inference::{Aligner, ChangeDetector, PatchDescriptor};
use crate::vision::attention::{AttentionParams, Polarity, ReferenceMatch, combine, match_reference, match_sequence};
use crate::vision::calibrated::{self, CalibratedParams};
use crate::vision::flow::{DisFrame, DisParams, dense_flow};
use crate::vision::regions::{Region, regions};
use crate::vision::resize::{into_size, resize_nearest};
use crate::vision::uncertainty::{UncertaintyParams, align, align_between};
use crate::vision::warp::warp;
use crate::vision::{DescriptorGrid, GrayImage, Mask, RgbImage};

/// How one detection runs.
#[derive(Debug, Clone, Copy)]
pub struct Settings {
    /// Stage switches.
    pub stages: StageSwitches,
    /// Polarity of the attention mask (ignored when attention is off).
    pub polarity: Polarity,
    /// Threshold on the change confidence.
    pub threshold: f32,
    /// Smallest region kept, pixels of the live frame.
    pub min_region_area: usize,
    /// Position of the matched frame in the sequence.
    pub matched: usize,
    /// Stage 2's matching (`[attention]` of the configuration).
    pub attention: AttentionParams,
    /// The site's camera and the two poses, when the site has a camera: stage 1 then refines DIS with the
    /// two-view geometry ([`calibrated::align`]).
    pub views: Option<Views>,
}

/// What stage 1 knows of the two views when the site's camera is known.
#[derive(Debug, Clone, Copy)]
pub struct Views {
    /// The site's camera.
    pub camera: Camera,
    /// The live frame's SLAM pose.
    pub live: Pose,
    /// The matched reference's SLAM pose.
    pub reference: Pose,
}

/// What stages 1–2 produce: the inputs of the change detector.
pub struct Prepared {
    /// Live frame at the working size.
    pub live: RgbImage,
    /// Reference warped onto the live view (black where it has no correspondence), working size.
    pub warped: RgbImage,
    /// Alignment uncertainty in `[0, 1]`, working size; only computed when the settings ask for the
    /// certainty product and the reference is warped (`None` otherwise: DIS then runs one direction only,
    /// since the backward flow serves nothing but the uncertainty).
    pub uncertainty: Option<GrayImage>,
    /// Where the warped reference has content (the correspondence stays inside the reference), working
    /// size; `None` without warping, when the reference is used as it is.
    pub seen: Option<Mask>,
    /// Attention over the descriptor grid, in the requested polarity.
    pub attention: Mask,
    /// Live descriptors.
    pub live_grid: DescriptorGrid,
    /// Matches of the sequence frames that took part (empty when attention is off).
    pub matches: Vec<ReferenceMatch>,
}

impl Prepared {
    /// The attention mask in another polarity, from the same matches.
    pub fn attention_with(&self, polarity: Polarity) -> Mask {
        combine(&self.live_grid, &self.matches, polarity)
    }
}

/// What the whole pipeline produces.
pub struct Detected {
    /// Change confidence per live pixel, in `[0, 1]`.
    pub confidence: GrayImage,
    /// Pixels of kept regions.
    pub mask: Mask,
    /// Regions, largest first.
    pub regions: Vec<Region>,
    /// Attention over the descriptor grid.
    pub attention: Mask,
}

/// Accumulates per-stage wall times.
#[derive(Default)]
pub struct Timings(pub Vec<StageTiming>);

impl Timings {
    /// Runs `work` and records its time under `stage`.
    pub fn time<T>(&mut self, stage: &str, work: impl FnOnce() -> T) -> T {
        let start = Instant::now();
        let out = work();
        self.since(stage, start);
        out
    }

    /// Records the time from `start` to now under `stage`.
    pub fn since(&mut self, stage: &str, start: Instant) {
        self.0.push(StageTiming { stage: stage.to_owned(), ms: start.elapsed().as_secs_f64() * 1e3 });
    }
}

/// Stages 1 and 2: live descriptors, matching against the sequence, the attention mask, alignment and warp.
/// Alignment is DIS seeded with the matched reference's homography, refined with the two-view geometry
/// where the settings carry the camera ([`Views`]), or the learned `aligner` when given.
pub fn prepare<G: Borrow<DescriptorGrid> + Sync>(
    descriptor: &PatchDescriptor,
    aligner: Option<&Aligner>,
    live: RgbImage,
    reference: RgbImage,
    sequence: &[G],
    settings: &Settings,
    timings: &mut Timings,
) -> Result<Prepared, String> {
    let (w, h) = descriptor.input_size();
    // Taken by value: frames already at the working size (a robot's 640×480) are used without a copy.
    let (live, reference) = (into_size(live, w, h), into_size(reference, w, h));
    let live_grid = timings.time("descriptors", || descriptor.describe(&live))?;
    let attending = settings.stages.attention && settings.polarity != Polarity::None;
    let params =
        AttentionParams { agreement: attending && settings.polarity == Polarity::Disagreement, ..settings.attention };
    let (matches, prior) = timings.time("attention", || {
        if attending {
            let found = match_sequence(&live_grid, sequence, settings.matched, &params);
            let prior = found.get(settings.matched).and_then(|m| m.as_ref()).and_then(|m| m.homography);
            (found.into_iter().flatten().collect::<Vec<ReferenceMatch>>(), prior)
        } else {
            let prior = sequence
                .get(settings.matched)
                .map(G::borrow)
                .filter(|r| r.same_layout(&live_grid))
                .and_then(|r| match_reference(&live_grid, r, &params).homography);
            (Vec::new(), prior)
        }
    });
    let polarity = if attending { settings.polarity } else { Polarity::None };
    let attention = combine(&live_grid, &matches, polarity);
    let (warped, uncertainty, seen) = if settings.stages.warp {
        let wanted = settings.stages.uncertainty;
        let (dis, params) = (DisParams::default(), UncertaintyParams::default());
        let (flow, uncertainty) = match (aligner, &settings.views) {
            (Some(model), _) => timings
                .time("alignment", || model.align(&live, &reference).map(|(flow, u)| (flow, wanted.then_some(u))))?,
            // With the camera known, DIS's pass ("alignment", both directions whatever the certainty
            // product: the geometry is fitted where they agree) is refined with the two-view geometry.
            (None, Some(views)) => {
                // The frames' pyramids, built here, serve the geometry's guided passes too.
                let start = Instant::now();
                let gray = (live.to_gray(), reference.to_gray());
                let frames = DisFrame::pair(&gray.0, &gray.1, &dis);
                let first = align_between(&frames.0, &frames.1, prior.as_ref(), &dis, &params);
                timings.since("alignment", start);
                let first = first.map_err(|e| e.to_string())?;
                let refined = timings.time("geometry", || {
                    let camera = views.camera.for_frames(w, h);
                    let (poses, calibrated) =
                        ((views.live.into(), views.reference.into()), CalibratedParams::default());
                    calibrated::align(&camera, (&frames.0, &frames.1), first, poses, &dis, &params, &calibrated, wanted)
                });
                (refined.flow, refined.uncertainty)
            }
            (None, None) => timings.time("alignment", || {
                let (live, reference) = (live.to_gray(), reference.to_gray());
                if wanted {
                    let alignment = align(&live, &reference, prior.as_ref(), &dis, &params);
                    alignment.map(|a| (a.flow, Some(a.uncertainty))).map_err(|e| e.to_string())
                } else {
                    Ok((dense_flow(&live, &reference, prior.as_ref(), &dis), None))
                }
            })?,
        };
        // Black where the correspondence leaves the reference: `warp` leaves those pixels at zero.
        let warped = timings.time("warp", || warp(&reference, &flow)).map_err(|e| e.to_string())?;
        // A correspondence that leaves the reference is never reliable, whatever the aligner says (DIS
        // already says so; a learned aligner need not).
        let uncertainty = uncertainty
            .map(|u| GrayImage::from_fn_par(w, h, |x, y| if warped.valid.get(x, y) { u.get(x, y) } else { 1.0 }));
        (warped.image, uncertainty, Some(warped.valid))
    } else {
        (reference, None, None)
    };
    Ok(Prepared { live, warped, uncertainty, seen, attention, live_grid, matches })
}

/// Stages 3 and 4: the change detector and post-processing, at the live frame's `size`. The probability is
/// multiplied by the alignment certainty wherever `prepare` computed the uncertainty, and is 0 wherever the
/// warped reference has no content.
pub fn detect(
    detector: &ChangeDetector,
    prepared: &Prepared,
    size: (usize, usize),
    settings: &Settings,
    timings: &mut Timings,
) -> Result<Detected, String> {
    let (w, h) = (prepared.live.width(), prepared.live.height());
    let (rows, cols) = detector.attention_grid();
    let attention = resize_nearest(&prepared.attention, cols, rows);
    let prob = timings.time("detector", || detector.predict(&prepared.live, &prepared.warped, &attention))?;
    timings.time("postprocess", || {
        let prob = into_size(prob, w, h);
        // Without warping there is neither, and the probability is the confidence as it is.
        let confidence = match (&prepared.uncertainty, &prepared.seen) {
            (None, None) => prob,
            (uncertainty, seen) => GrayImage::from_fn_par(w, h, |x, y| {
                if seen.as_ref().is_some_and(|seen| !seen.get(x, y)) {
                    return 0.0;
                }
                prob.get(x, y) * uncertainty.as_ref().map_or(1.0, |u| 1.0 - u.get(x, y))
            }),
        };
        let confidence = into_size(confidence, size.0, size.1);
        let (regions, mask) = regions(&confidence, settings.threshold, settings.min_region_area);
        Ok(Detected { confidence, mask, regions, attention: prepared.attention.clone() })
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::InferenceConfig;
    use crate::inference::Models;
    use crate::inference::testing::{ALIGNER_FIXTURE, inference_config};

    /// With a learned aligner configured, stage 1 is its flow and its uncertainty: the warp follows the
    /// fixture's constant (8, −4) px at the working size, and identical frames are certain wherever the
    /// correspondence stays inside the reference.
    #[test]
    fn a_configured_aligner_replaces_dis() {
        let aligner_model = ALIGNER_FIXTURE.into();
        let config = InferenceConfig { detector_model: String::new(), aligner_model, ..inference_config() };
        let models = Models::load(&config).unwrap();
        let descriptor = models.descriptor.as_ref().unwrap();
        let pattern = |x: usize, y: usize| ((x * 7 + y * 3) % 11) as f32 / 11.0;
        let frame = RgbImage::from_fn(640, 480, |x, y| [x as f32 / 640.0, y as f32 / 480.0, pattern(x, y)]);
        let settings = settings_without_attention(true, true);
        let mut timings = Timings::default();
        let prepared = prepare(
            descriptor,
            models.aligner.as_ref(),
            frame.clone(),
            frame.clone(),
            &[] as &[DescriptorGrid],
            &settings,
            &mut timings,
        )
        .unwrap();
        assert!(timings.0.iter().any(|t| t.stage == "alignment"));
        let uncertainty = prepared.uncertainty.as_ref().expect("the settings ask for the certainty product");
        for (x, y) in [(100, 100), (300, 200), (631, 479)] {
            let (got, want) = (prepared.warped.get(x, y), frame.get(x + 8, y - 4));
            assert!(got.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-4), "{got:?} vs {want:?} at {x},{y}");
            assert_eq!(uncertainty.get(x, y), 0.0, "at {x},{y}");
        }
        // The correspondence leaves the reference: no reference content there, and no certainty.
        for (x, y) in [(632, 100), (100, 3)] {
            assert_eq!(prepared.warped.get(x, y), [0.0; 3], "at {x},{y}");
            assert_eq!(uncertainty.get(x, y), 1.0, "at {x},{y}");
        }
    }

    /// Random grey blocks of 6 px, shifted `dx` px left: texture everywhere, no repetition.
    fn blocks(dx: usize) -> RgbImage {
        let block = |x: usize, y: usize| ((x / 6).wrapping_mul(73_856_093) ^ (y / 6).wrapping_mul(19_349_663)) % 97;
        RgbImage::from_fn(640, 480, |x, y| [block(x + dx, y) as f32 / 96.0; 3])
    }

    /// Settings with attention off and the given switches of stage 1.
    fn settings_without_attention(warp: bool, uncertainty: bool) -> Settings {
        Settings {
            stages: StageSwitches { warp, attention: false, uncertainty },
            polarity: Polarity::None,
            threshold: 0.5,
            min_region_area: 1,
            matched: 0,
            attention: AttentionParams::default(),
            views: None,
        }
    }

    /// Without the certainty product DIS runs forward only: the same warp as with it, and no uncertainty;
    /// without warping there is none either.
    #[test]
    fn the_uncertainty_is_computed_only_for_the_certainty_product() {
        let config = InferenceConfig { detector_model: String::new(), ..inference_config() };
        let models = Models::load(&config).unwrap();
        let descriptor = models.descriptor.as_ref().unwrap();
        let (live, reference) = (blocks(0), blocks(3));
        let run = |warp: bool, uncertainty: bool| {
            let settings = settings_without_attention(warp, uncertainty);
            let none: &[DescriptorGrid] = &[];
            prepare(descriptor, None, live.clone(), reference.clone(), none, &settings, &mut Timings::default())
                .unwrap()
        };
        let (with, without) = (run(true, true), run(true, false));
        assert!(with.uncertainty.is_some());
        assert!(without.uncertainty.is_none());
        assert_eq!(with.warped, without.warped);
        // The warp really moved the reference: it matches the live frame, not the reference itself.
        let error = |a: &RgbImage| (100..540).map(|x| (a.get(x, 240)[0] - live.get(x, 240)[0]).abs()).sum::<f32>();
        assert!(
            error(&without.warped) < 0.1 * error(&reference),
            "{} vs {}",
            error(&without.warped),
            error(&reference)
        );
        assert!(run(false, true).uncertainty.is_none());
    }

    /// Where the correspondence leaves the reference, the confidence is 0 with or without the certainty
    /// product (whose certainty is 0 there anyway), although the detector's probability there is not;
    /// elsewhere nothing changes.
    #[test]
    fn no_change_is_claimed_where_the_reference_has_no_content() {
        let models = Models::load(&inference_config()).unwrap();
        let (descriptor, detector) = (models.descriptor.as_ref().unwrap(), models.detector.as_ref().unwrap());
        // The live frame sees 12 px further right than the reference: its last columns are out of view.
        let (live, reference) = (blocks(12), blocks(0));
        for uncertainty in [false, true] {
            let settings = settings_without_attention(true, uncertainty);
            let none: &[DescriptorGrid] = &[];
            let mut timings = Timings::default();
            let mut prepared =
                prepare(descriptor, None, live.clone(), reference.clone(), none, &settings, &mut timings).unwrap();
            let seen = prepared.seen.clone().expect("the reference was warped");
            let unseen: Vec<(usize, usize)> =
                (0..480).flat_map(|y| (0..640).map(move |x| (x, y))).filter(|&(x, y)| !seen.get(x, y)).collect();
            assert!(unseen.len() >= 480 * 8, "only {} pixels out of view", unseen.len());
            assert!(unseen.iter().all(|&(x, _)| x >= 620), "out of view away from the right border");
            let with = detect(detector, &prepared, (640, 480), &settings, &mut timings).unwrap().confidence;
            prepared.seen = None;
            let without = detect(detector, &prepared, (640, 480), &settings, &mut timings).unwrap().confidence;
            assert!(unseen.iter().all(|&(x, y)| with.get(x, y) == 0.0), "uncertainty product {uncertainty}");
            // The product's certainty is 0 there already; the detector's probability alone is not.
            let claimed = unseen.iter().filter(|&&(x, y)| without.get(x, y) > 0.0).count();
            assert_eq!(claimed > 0, !uncertainty, "{claimed} pixels with the uncertainty product {uncertainty}");
            assert!(
                (0..480).all(|y| (0..640).filter(|&x| seen.get(x, y)).all(|x| with.get(x, y) == without.get(x, y)))
            );
        }
    }
}
