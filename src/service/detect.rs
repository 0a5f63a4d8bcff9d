//! The detection use case: pair the live pose, load the reference frame and
//! the sequence's descriptors, run the pipeline on the blocking pool, store
//! the live frame, mask and confidence map as blobs and the result as one row.

use std::sync::Arc;
use std::time::Instant;

use bytes::Bytes;
use uuid::Uuid;

use super::png::{mask_png, unit_png};
use super::references::{parse_pose, parse_time};
use super::{Caller, PairingOverrides, Service, decode_image};
use crate::domain::{Camera, Detection, Invalid, ModelVersion, PairedFrame, SiteId, StageSwitches};
use crate::error::{Error, Result};
use crate::pipeline::{Settings, Timings, Views, detect, prepare};
use crate::vision::DescriptorGrid;
use crate::vision::attention::Polarity;

/// Default smallest change region, pixels: specks below it are noise.
pub const DEFAULT_MIN_REGION_AREA: u32 = 16;
/// Largest accepted `min_region_area_px`.
pub const MAX_MIN_REGION_AREA: u32 = 1 << 20;

/// Per-request options; every field is optional.
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::ToSchema)]
#[serde(deny_unknown_fields)]
pub struct DetectOptions {
    /// Pairing overrides, including T (`sequence_half_length`).
    #[serde(default)]
    pub pairing: PairingOverrides,
    /// Stage 1 (warping); default on.
    pub warp: Option<bool>,
    /// Stage 2 (attention mask); default on.
    pub attention: Option<bool>,
    /// Stage 1's use of the site's camera (the two-view geometry of the two poses); default: on where the
    /// site has a camera. `true` where it cannot be used (a site without one, `warp` false, a server whose
    /// stage 1 is a learned aligner) is `invalid_argument`.
    pub camera: Option<bool>,
    /// Stage 4's product with the alignment certainty; default: the model's (`changedet.uncertainty_product`,
    /// chosen on its validation data; on when the model does not say).
    pub uncertainty: Option<bool>,
    /// Attention polarity, `inliers`, `unexplained`, `disagreement` or `none`; default: the one the model
    /// was trained with. A name, checked with the other options (an unknown one is `invalid_argument` on
    /// both protocols).
    #[schema(value_type = Option<Polarity>, example = "disagreement")]
    pub polarity: Option<String>,
    /// Threshold on the change confidence, in (0, 1); default: the model's for the scoring in use.
    pub threshold: Option<f32>,
    /// Smallest region kept, pixels (default 16).
    pub min_region_area_px: Option<u32>,
    /// Return the confidence map as a PNG.
    #[serde(default)]
    pub return_probability: bool,
    /// Return the attention grid.
    #[serde(default)]
    pub return_attention: bool,
}

/// A detection request as the adapters receive it.
#[derive(Debug, Clone)]
pub struct DetectInput {
    /// Live pose; `None` when the client sent none.
    pub pose: Option<(f64, f64, f64)>,
    /// RFC 3339 capture time.
    pub captured_at: String,
    /// Encoded live frame.
    pub image: Bytes,
    /// Options.
    pub options: DetectOptions,
}

/// The attention grid, row-major, 1 = attended.
#[derive(Debug, Clone, PartialEq, serde::Serialize, utoipa::ToSchema)]
pub struct AttentionGrid {
    /// Grid rows.
    pub rows: u32,
    /// Grid columns.
    pub cols: u32,
    /// `rows × cols` values, 0 or 1.
    pub cells: Vec<u8>,
}

/// The answer to a detection request.
#[derive(Debug, Clone)]
pub struct DetectionOutcome {
    /// The stored result.
    pub detection: Detection,
    /// The change mask.
    pub mask_png: Bytes,
    /// The confidence map, when asked for.
    pub probability_png: Option<Bytes>,
    /// The attention grid, when asked for.
    pub attention: Option<AttentionGrid>,
}

/// What the store holds for a frame of the reference sequence.
enum StoredFrame {
    /// Its descriptors, computed at registration, already decoded ([`super::grid_cache::GridCache`]).
    Cached(Arc<DescriptorGrid>),
    /// Its descriptors, computed at registration: the blob key and its bytes.
    Descriptors(String, Bytes),
    /// Only its image (registered while no descriptor model was configured).
    Image(Bytes),
}

/// Checks the options' values; returns the polarity they ask for (`None`: the model's).
fn validate(options: &DetectOptions) -> Result<Option<Polarity>> {
    if let Some(t) = options.threshold
        && !(t > 0.0 && t < 1.0)
    {
        return Err(Invalid::new("options.threshold", format!("must be in (0, 1), got {t}")).into());
    }
    if let Some(a) = options.min_region_area_px
        && !(1..=MAX_MIN_REGION_AREA).contains(&a)
    {
        return Err(Invalid::new(
            "options.min_region_area_px",
            format!("must be in 1..={MAX_MIN_REGION_AREA}, got {a}"),
        )
        .into());
    }
    options
        .polarity
        .as_deref()
        .map(|p| {
            Polarity::from_name(p).ok_or_else(|| {
                Invalid::new("options.polarity", format!("must be {}, got {p:?}", Polarity::names())).into()
            })
        })
        .transpose()
}

impl Service {
    /// The site's camera where stage 1 is to use it: not switched off, the site has one, the warp is on and
    /// DIS aligns (a learned aligner replaces stage 1 whole). `options.camera: true` where it cannot be
    /// used is refused, so that a client never believes it was: `invalid_argument` where the options
    /// themselves rule it out, `no_camera` where the site or the server lacks what it needs.
    async fn camera_for(
        &self,
        site: &SiteId,
        options: &DetectOptions,
        learned_aligner: bool,
    ) -> Result<Option<Camera>> {
        // Where the camera cannot be used: no camera, or the refusal (made only then) where it was insisted on.
        let unusable = |refusal: &dyn Fn() -> Error| match options.camera {
            Some(true) => Err(refusal()),
            _ => Ok(None),
        };
        if options.camera == Some(false) {
            return Ok(None);
        }
        if options.warp == Some(false) {
            let why = "needs stage 1, which options.warp false switches off";
            return unusable(&|| Invalid::new("options.camera", why).into());
        }
        // Past the options' own consistency, what is missing is the state a camera needs.
        if learned_aligner {
            let why = "this server's stage 1 is its learned aligner (inference.aligner_model), which takes no camera";
            return unusable(&|| Error::NoCamera(why.into()));
        }
        match self.inner.storage.db.site_camera(site).await? {
            None => {
                unusable(&|| Error::NoCamera(format!("site {site} has no camera; create the site with one to use it")))
            }
            camera => Ok(camera),
        }
    }

    /// Runs detection on one live frame and stores the result; counted in the metrics by outcome, with
    /// the stored result's stage timings.
    pub async fn detect(&self, caller: &Caller, site: &str, input: DetectInput) -> Result<DetectionOutcome> {
        let result = self.detect_and_store(caller, site, input).await;
        match &result {
            Ok(outcome) => {
                let timings = outcome.detection.timings.iter().map(|t| (t.stage.as_str(), t.ms));
                self.inner.metrics.record_detection("stored", timings);
            }
            Err(e) => self.inner.metrics.record_detection(e.code(), []),
        }
        result
    }

    async fn detect_and_store(&self, caller: &Caller, site: &str, input: DetectInput) -> Result<DetectionOutcome> {
        let started = Instant::now();
        let models = self.inner.models.clone();
        let (Some(_), Some(detector)) = (&models.descriptor, &models.detector) else {
            return Err(Error::Unavailable(
                "models not loaded: detection needs inference.descriptor_model and inference.detector_model".into(),
            ));
        };
        let site_id = SiteId::parse(site)?;
        let captured_at = parse_time("captured_at", &input.captured_at)?;
        let requested_polarity = validate(&input.options)?;
        let options = input.options;
        let mut timings = Timings::default();
        let pairing_start = Instant::now();
        let live_pose = parse_pose(input.pose)?;
        let camera = self.camera_for(&site_id, &options, models.aligner.is_some()).await?;
        let paired = self.pair(caller, site, input.pose, &options.pairing).await?;
        let reference = &paired.matched.reference;
        if let Some(c) = &camera {
            let what = format!("the paired reference {}", reference.id);
            c.check_view("options.camera", &what, reference.width, reference.height)?;
        }
        timings.since("pairing", pairing_start);

        let load_start = Instant::now();
        let blobs = &self.inner.storage.blobs;
        let reference_bytes = blobs.get(&paired.matched.reference.blob_key).await.map_err(Error::Internal)?;
        let mut sequence_blobs = Vec::with_capacity(paired.sequence.len());
        for frame in &paired.sequence {
            sequence_blobs.push(match &frame.reference.descriptor_key {
                Some(key) => match self.inner.grids.get(key) {
                    Some(grid) => StoredFrame::Cached(grid),
                    None => StoredFrame::Descriptors(key.clone(), blobs.get(key).await.map_err(Error::Internal)?),
                },
                None => StoredFrame::Image(blobs.get(&frame.reference.blob_key).await.map_err(Error::Internal)?),
            });
        }
        timings.since("load", load_start);

        let matched = paired.sequence.iter().position(|f| f.reference.id == paired.matched.reference.id).unwrap_or(0);
        let stages = StageSwitches {
            warp: options.warp.unwrap_or(true),
            attention: options.attention.unwrap_or(true),
            uncertainty: options.uncertainty.unwrap_or(detector.scoring().uncertainty_product),
        };
        let polarity =
            if stages.attention { requested_polarity.unwrap_or(detector.polarity()) } else { Polarity::None };
        let settings = Settings {
            stages: StageSwitches { attention: polarity != Polarity::None, ..stages },
            polarity,
            threshold: options.threshold.unwrap_or(detector.scoring().threshold(stages.uncertainty)),
            min_region_area: options.min_region_area_px.unwrap_or(DEFAULT_MIN_REGION_AREA) as usize,
            matched,
            attention: self.inner.attention,
            views: camera.map(|camera| Views { camera, live: live_pose, reference: paired.matched.reference.pose }),
        };
        let limits = self.inner.limits.clone();
        let image = input.image.clone();
        let return_probability = options.return_probability;
        let cpu_models = models.clone();
        let service = self.clone();
        let (checked, detected, mask_bytes, probability_bytes, timings) = self
            .run_cpu(move || {
                let (descriptor, detector) = (
                    cpu_models.descriptor.as_ref().expect("checked above"),
                    cpu_models.detector.as_ref().expect("checked above"),
                );
                let mut timings = timings;
                // The two frames are decoded side by side: each decoder runs on one core.
                let (live, reference) = timings.time("decode", || {
                    rayon::join(|| decode_image(&image, &limits), || decode_image(&reference_bytes, &limits))
                });
                let ((checked, live), (_, reference)) = (live?, reference?);
                if let Some(views) = &settings.views {
                    views.camera.check_view("image", "the live frame", checked.width, checked.height)?;
                }
                let internal = |e: String| Error::internal(anyhow::anyhow!(e));
                let sequence = timings.time("reference_descriptors", || {
                    sequence_blobs
                        .iter()
                        .map(|stored| match stored {
                            StoredFrame::Cached(grid) => Ok(Arc::clone(grid)),
                            StoredFrame::Descriptors(key, bytes) => {
                                let grid = DescriptorGrid::decode(bytes).map(Arc::new).ok_or_else(|| {
                                    Error::internal(anyhow::anyhow!("stored descriptors are corrupt"))
                                })?;
                                service.inner.grids.insert(key, Arc::clone(&grid));
                                Ok(grid)
                            }
                            StoredFrame::Image(bytes) => {
                                let (_, rgb) = decode_image(bytes, &limits)?;
                                descriptor.describe(&rgb).map(Arc::new).map_err(internal)
                            }
                        })
                        .collect::<Result<Vec<_>>>()
                })?;
                let aligner = cpu_models.aligner.as_ref();
                let prepared = prepare(descriptor, aligner, live, reference, &sequence, &settings, &mut timings)
                    .map_err(internal)?;
                let size = (checked.width as usize, checked.height as usize);
                let detected = detect(detector, &prepared, size, &settings, &mut timings).map_err(internal)?;
                let (mask_bytes, probability_bytes) = timings
                    .time("encode", || rayon::join(|| mask_png(&detected.mask), || unit_png(&detected.confidence)));
                Ok((checked, detected, mask_bytes?, probability_bytes?, timings))
            })
            .await?;

        let store_start = Instant::now();
        let (live_key, mask_key, probability_key) = tokio::try_join!(
            blobs.put_image(input.image),
            blobs.put_image(mask_bytes.clone()),
            blobs.put_image(probability_bytes.clone())
        )
        .map_err(Error::Internal)?;
        let frame_confidence = detected.regions.iter().map(|r| r.confidence).fold(0.0, f64::max);
        let mut timings = timings;
        let mut detection = Detection {
            id: Uuid::new_v4(),
            site: site_id,
            pose: live_pose,
            captured_at,
            created_at: crate::domain::now(),
            width: checked.width,
            height: checked.height,
            reference: PairedFrame {
                id: paired.matched.reference.id,
                run: paired.matched.reference.run.clone(),
                index: paired.matched.reference.index,
                distance_m: paired.matched.distance_m,
                yaw_difference_deg: paired.matched.yaw_difference_deg,
            },
            sequence: paired.sequence.iter().map(|f| f.reference.id).collect(),
            stages: settings.stages,
            polarity: settings.polarity,
            threshold: settings.threshold,
            changed_pixels: detected.mask.data().iter().filter(|&&m| m).count() as u64,
            frame_confidence,
            regions: detected.regions,
            timings: Vec::new(),
            models: models.infos().into_iter().map(|m| ModelVersion { kind: m.kind, sha256: m.sha256 }).collect(),
            live_key,
            mask_key,
            probability_key,
        };
        timings.since("store", store_start);
        timings.since("total", started);
        detection.timings = timings.0;
        self.inner.storage.db.insert_detection(&detection).await?;
        tracing::info!(caller = %caller.identity, site = %detection.site, id = %detection.id, regions = detection.regions.len(),
            frame_confidence, total_ms = started.elapsed().as_millis() as u64, "detection");
        let attention = options.return_attention.then(|| AttentionGrid {
            rows: detected.attention.height() as u32,
            cols: detected.attention.width() as u32,
            cells: detected.attention.data().iter().map(|&b| u8::from(b)).collect(),
        });
        Ok(DetectionOutcome {
            detection,
            mask_png: mask_bytes,
            probability_png: return_probability.then_some(probability_bytes),
            attention,
        })
    }
}
