//! Loading the configured models into session pools, and running them on
//! `vision` images.
//!
//! Loading checks each file against its contract ([`super::contract`]) before
//! anything is served: a wrong file stops the start with a message naming the
//! configuration key, the file and every mismatch. An empty path leaves that
//! model out; detection then answers 503 / UNAVAILABLE.

use std::path::Path;

use ort::session::Session;
use ort::value::Tensor;
use sha2::{Digest, Sha256};

use super::contract::{
    AlignerContract, DescriptorContract, DetectorContract, ModelKind, Scoring, check_aligner, check_descriptor,
    check_detector, metadata,
};
use super::pool::SessionPool;
use super::runtime::environment;
use crate::config::InferenceConfig;
use crate::vision::attention::Polarity;
use crate::vision::flow::{FlowField, rescale};
use crate::vision::resize::{resize_bilinear, resized};
use crate::vision::{DescriptorGrid, GrayImage, Mask, RgbImage};

/// What a loaded model is, for `/readyz`, logs and detection results.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize, utoipa::ToSchema, PartialEq)]
pub struct ModelInfo {
    /// `changedet.kind`.
    pub kind: String,
    /// File it was loaded from.
    pub path: String,
    /// SHA-256 of the file, hex: the model's identity.
    pub sha256: String,
    /// `changedet.arch`, for change detectors.
    pub arch: Option<String>,
    /// `changedet.training`, as the file carries it.
    pub training: Option<String>,
    /// Sessions in the pool.
    pub sessions: usize,
}

/// A checked model and its sessions.
struct Loaded {
    info: ModelInfo,
    pool: SessionPool,
}

fn create_session(bytes: &[u8], intra_threads: usize) -> Result<Session, String> {
    let env = environment().ok_or("the ONNX Runtime environment is not initialised")?;
    let mut builder = Session::builder(env).map_err(|e| e.to_string())?;
    // ONNX Runtime's intra-op threads busy-wait for more work after every run by default. Between the two
    // CNNs of a detection the Rust stages run on rayon's threads, and on a 2-core machine the spinning
    // threads took a core from them: attention 79 → 50 ms, p50 297 → 245 ms with spinning off
    // (benches/README.md, ninth session); the CNNs themselves got no slower.
    builder = builder.with_config_entry("session.intra_op.allow_spinning", "0").map_err(|e| e.to_string())?;
    if intra_threads > 0 {
        builder = builder.with_intra_threads(intra_threads).map_err(|e| e.to_string())?;
    }
    builder.commit_from_memory(bytes).map_err(|e| e.to_string())
}

fn load<C>(
    key: &str,
    path: &str,
    kind: ModelKind,
    check: fn(&Session) -> Result<C, Vec<String>>,
    config: &InferenceConfig,
) -> Result<(Loaded, C), String> {
    let refuse = |why: String| format!("{key} = {path:?}: {why}");
    let bytes = std::fs::read(Path::new(path)).map_err(|e| refuse(format!("cannot read the model file ({e})")))?;
    let first = create_session(&bytes, config.intra_threads)
        .map_err(|e| refuse(format!("ONNX Runtime cannot load it as a model ({e})")))?;
    let contract = check(&first).map_err(|problems| {
        refuse(format!("not a {} model of contract version 1: {}", kind.as_str(), problems.join("; ")))
    })?;
    let meta = metadata(&first).map_err(refuse)?;
    let mut sessions = vec![first];
    for _ in 1..config.sessions_per_model {
        sessions.push(create_session(&bytes, config.intra_threads).map_err(refuse)?);
    }
    let info = ModelInfo {
        kind: kind.as_str().to_owned(),
        path: path.to_owned(),
        sha256: hex::encode(Sha256::digest(&bytes)),
        arch: meta.get("changedet.arch").cloned(),
        training: meta.get("changedet.training").cloned(),
        sessions: sessions.len(),
    };
    tracing::info!(kind = %info.kind, path, sha256 = %info.sha256, sessions = info.sessions, "model loaded");
    Ok((Loaded { info, pool: SessionPool::new(sessions) }, contract))
}

/// Planar NCHW float32 of one RGB image, each plane written once (no zero-filled buffer first).
fn planar(image: &RgbImage) -> Vec<f32> {
    let pixels = image.data();
    let mut out = Vec::with_capacity(3 * pixels.len());
    for c in 0..3 {
        out.extend(pixels.iter().map(|p| p[c]));
    }
    out
}

/// One RGB image as the `1 × 3 × h × w` input of a model of `kind`, resized to `w × h` first unless it has
/// that size already: the descriptor model's input is the pipeline's working size, so its frames are read
/// as they are instead of through a 3.7 MB copy (640×480).
fn image_tensor(image: &RgbImage, (w, h): (usize, usize), kind: ModelKind) -> Result<Tensor<f32>, String> {
    Tensor::from_array(([1usize, 3, h, w], planar(&resized(image, w, h)))).map_err(run_error(kind))
}

fn run_error(kind: ModelKind) -> impl Fn(ort::Error) -> String {
    move |e| format!("running the {} model: {e}", kind.as_str())
}

/// The patch-descriptor model.
pub struct PatchDescriptor {
    loaded: Loaded,
    input: (usize, usize),
    stride: usize,
    dim: usize,
}

impl PatchDescriptor {
    /// What was loaded.
    pub fn info(&self) -> &ModelInfo {
        &self.loaded.info
    }

    /// Input (width, height) the frame is resized to.
    pub fn input_size(&self) -> (usize, usize) {
        self.input
    }

    /// Descriptors of `image`, resized to the model's input first.
    pub fn describe(&self, image: &RgbImage) -> Result<DescriptorGrid, String> {
        let (w, h) = self.input;
        let input = image_tensor(image, (w, h), ModelKind::PatchDescriptor)?;
        let (rows, cols) = (h / self.stride, w / self.stride);
        let values = self.loaded.pool.with_session(|session| {
            let outputs = session.run(ort::inputs!["image" => input]).map_err(run_error(ModelKind::PatchDescriptor))?;
            let (_, data) =
                outputs["descriptors"].try_extract_tensor::<f32>().map_err(run_error(ModelKind::PatchDescriptor))?;
            Ok::<_, String>(data.to_vec())
        })?;
        DescriptorGrid::from_channel_major(rows, cols, self.dim, self.stride, &values).map_err(|e| e.to_string())
    }
}

/// The masked change detector.
pub struct ChangeDetector {
    loaded: Loaded,
    input: (usize, usize),
    attention_grid: (usize, usize),
    polarity: Polarity,
    scoring: Scoring,
}

impl ChangeDetector {
    /// What was loaded.
    pub fn info(&self) -> &ModelInfo {
        &self.loaded.info
    }

    /// Attention grid (rows, columns) the model takes.
    pub fn attention_grid(&self) -> (usize, usize) {
        self.attention_grid
    }

    /// Polarity the model was trained with.
    pub fn polarity(&self) -> Polarity {
        self.polarity
    }

    /// Default scoring (uncertainty product and thresholds), chosen on validation data.
    pub fn scoring(&self) -> Scoring {
        self.scoring
    }

    /// Change probability at the model's input size. `live` and `reference` (already warped) are resized to
    /// it; `attention` must be `attention_grid` in size.
    pub fn predict(&self, live: &RgbImage, reference: &RgbImage, attention: &Mask) -> Result<GrayImage, String> {
        let kind = ModelKind::ChangeDetector;
        let (w, h) = self.input;
        let (rows, cols) = self.attention_grid;
        if (attention.height(), attention.width()) != (rows, cols) {
            return Err(format!(
                "attention grid is {}x{}, the model takes {rows}x{cols}",
                attention.height(),
                attention.width()
            ));
        }
        let (live, reference) = (image_tensor(live, (w, h), kind)?, image_tensor(reference, (w, h), kind)?);
        let mask: Vec<f32> = attention.data().iter().map(|&b| if b { 1.0 } else { 0.0 }).collect();
        let attention = Tensor::from_array(([1usize, 1, rows, cols], mask)).map_err(run_error(kind))?;
        let prob = self.loaded.pool.with_session(|session| {
            let outputs = session
                .run(ort::inputs!["live" => live, "reference" => reference, "attention" => attention])
                .map_err(run_error(kind))?;
            let (_, data) = outputs["change_prob"].try_extract_tensor::<f32>().map_err(run_error(kind))?;
            Ok::<_, String>(data.to_vec())
        })?;
        GrayImage::from_vec(w, h, prob).map_err(|e| e.to_string())
    }
}

/// A learned stage-1 aligner, used instead of DIS when configured (DESIGN §3 `aligner`).
pub struct Aligner {
    loaded: Loaded,
    input: (usize, usize),
}

impl Aligner {
    /// What was loaded.
    pub fn info(&self) -> &ModelInfo {
        &self.loaded.info
    }

    /// Flow `live` → `reference` (`reference_xy = live_xy + flow`) and its uncertainty in `[0, 1]`, at the
    /// size of `live`. Both frames are resized to the model's input; the flow is rescaled from its pixels
    /// to `live`'s, and an uncertainty that is not a number counts as 1 (no reliable correspondence).
    pub fn align(&self, live: &RgbImage, reference: &RgbImage) -> Result<(FlowField, GrayImage), String> {
        let kind = ModelKind::Aligner;
        let (w, h) = self.input;
        let (source, target) = (image_tensor(reference, (w, h), kind)?, image_tensor(live, (w, h), kind)?);
        let (flow, uncertainty) = self.loaded.pool.with_session(|session| {
            let outputs = session.run(ort::inputs!["source" => source, "target" => target]).map_err(run_error(kind))?;
            let (_, flow) = outputs["flow"].try_extract_tensor::<f32>().map_err(run_error(kind))?;
            let (_, uncertainty) = outputs["uncertainty"].try_extract_tensor::<f32>().map_err(run_error(kind))?;
            Ok::<_, String>((flow.to_vec(), uncertainty.to_vec()))
        })?;
        let n = w * h;
        if (flow.len(), uncertainty.len()) != (2 * n, n) {
            return Err(format!(
                "the aligner returned {} flow and {} uncertainty values for a {w}x{h} input",
                flow.len(),
                uncertainty.len()
            ));
        }
        let flow = FlowField::from_vec(w, h, (0..n).map(|i| [flow[i], flow[n + i]]).collect());
        let uncertainty = GrayImage::from_vec(
            w,
            h,
            uncertainty.iter().map(|&u| if u.is_nan() { 1.0 } else { u.clamp(0.0, 1.0) }).collect(),
        );
        let (flow, uncertainty) = (flow.map_err(|e| e.to_string())?, uncertainty.map_err(|e| e.to_string())?);
        Ok((rescale(&flow, live.width(), live.height()), resize_bilinear(&uncertainty, live.width(), live.height())))
    }
}

/// The models the service runs; each may be absent (not configured).
#[derive(Default)]
pub struct Models {
    /// Stage 2 (and the stage 1 prior).
    pub descriptor: Option<PatchDescriptor>,
    /// Stage 3.
    pub detector: Option<ChangeDetector>,
    /// Stage 1 instead of DIS.
    pub aligner: Option<Aligner>,
}

impl Models {
    /// Loads and checks every configured model.
    pub fn load(config: &InferenceConfig) -> Result<Self, String> {
        let configured = |path: &str| !path.trim().is_empty();
        let descriptor = configured(&config.descriptor_model)
            .then(|| {
                let key = "inference.descriptor_model";
                let (loaded, contract) =
                    load(key, &config.descriptor_model, ModelKind::PatchDescriptor, check_descriptor, config)?;
                let DescriptorContract { input, stride, dim } = contract;
                Ok::<_, String>(PatchDescriptor { loaded, input, stride, dim })
            })
            .transpose()?;
        let detector = configured(&config.detector_model)
            .then(|| {
                let key = "inference.detector_model";
                let (loaded, contract) =
                    load(key, &config.detector_model, ModelKind::ChangeDetector, check_detector, config)?;
                let DetectorContract { input, attention_grid, polarity, scoring } = contract;
                Ok::<_, String>(ChangeDetector { loaded, input, attention_grid, polarity, scoring })
            })
            .transpose()?;
        let aligner = configured(&config.aligner_model)
            .then(|| {
                let key = "inference.aligner_model";
                let (loaded, AlignerContract { input }) =
                    load(key, &config.aligner_model, ModelKind::Aligner, check_aligner, config)?;
                Ok::<_, String>(Aligner { loaded, input })
            })
            .transpose()?;
        Ok(Self { descriptor, detector, aligner })
    }

    /// What is loaded: descriptor, detector, aligner, those present.
    pub fn infos(&self) -> Vec<ModelInfo> {
        let descriptor = self.descriptor.as_ref().map(PatchDescriptor::info);
        let detector = self.detector.as_ref().map(ChangeDetector::info);
        let aligner = self.aligner.as_ref().map(Aligner::info);
        [descriptor, detector, aligner].into_iter().flatten().cloned().collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::InferenceConfig;
    use crate::inference::testing::{ALIGNER_FIXTURE, inference_config};

    /// A model input is channel-planar (all red values, then green, then blue, each row-major), taken as is
    /// at the model's size and resized otherwise.
    #[test]
    fn an_image_becomes_a_planar_tensor_resized_only_when_its_size_differs() {
        let image = RgbImage::from_fn(3, 2, |x, y| [x as f32, y as f32, 10.0 + (x + 3 * y) as f32]);
        let kind = ModelKind::ChangeDetector;
        let tensor = image_tensor(&image, (3, 2), kind).unwrap();
        let (shape, values) = tensor.extract_tensor();
        assert_eq!(&**shape, &[1, 3, 2, 3]);
        let expected = [0., 1., 2., 0., 1., 2., 0., 0., 0., 1., 1., 1., 10., 11., 12., 13., 14., 15.];
        assert_eq!(values, &expected);
        let halved = image_tensor(&RgbImage::from_fn(6, 4, |_, _| [0.25, 0.5, 1.0]), (3, 2), kind).unwrap();
        let (shape, values) = halved.extract_tensor();
        assert_eq!(&**shape, &[1, 3, 2, 3]);
        assert!(values.chunks(6).zip([0.25, 0.5, 1.0]).all(|(plane, v)| plane.iter().all(|&x| x == v)), "{values:?}");
    }

    /// Every shipped model loads through ort, fits its contract and computes what the contract says.
    #[test]
    fn the_shipped_models_fit_their_contracts_and_run() {
        let config = inference_config();
        let models = Models::load(&config).unwrap();
        let descriptor = models.descriptor.as_ref().unwrap();
        assert_eq!((descriptor.input, descriptor.stride, descriptor.dim), ((640, 480), 16, 128));
        let detector = models.detector.as_ref().unwrap();
        assert_eq!((detector.input, detector.attention_grid), ((512, 384), (30, 40)));
        assert_eq!(models.infos().len(), 2);

        let image = RgbImage::from_fn(320, 240, |x, y| [(x % 7) as f32 / 7.0, (y % 5) as f32 / 5.0, 0.5]);
        let grid = descriptor.describe(&image).unwrap();
        assert_eq!((grid.rows(), grid.cols(), grid.dim()), (30, 40, 128));
        for cell in 0..grid.len() {
            let norm: f32 = grid.cell(cell).iter().map(|v| v * v).sum::<f32>().sqrt();
            assert!((norm - 1.0).abs() < 1e-3, "cell {cell} has norm {norm}");
        }
        let prob = detector.predict(&image, &image, &Mask::new(40, 30, true)).unwrap();
        assert_eq!((prob.width(), prob.height()), (512, 384));
        assert!(prob.data().iter().all(|p| (0.0..=1.0).contains(p)));
        assert!(detector.predict(&image, &image, &Mask::new(40, 20, true)).is_err());

        // The float32 detector the default is quantised from fits the same contract.
        let float = Models::load(&InferenceConfig {
            descriptor_model: String::new(),
            detector_model: "models/change_detector.onnx".into(),
            ..config
        })
        .unwrap();
        let float = float.detector.as_ref().unwrap();
        assert_eq!(
            (float.input, float.attention_grid, float.polarity),
            (detector.input, detector.attention_grid, detector.polarity)
        );
        // (Their outputs agree on real frames, not on this synthetic pattern, which lies far outside the
        // int8 model's calibrated ranges: tests/detection.rs runs the default on simulator frames.)
        assert!(float.predict(&image, &image, &Mask::new(40, 30, true)).is_ok());
    }

    fn aligner_only(path: &str) -> InferenceConfig {
        InferenceConfig {
            descriptor_model: String::new(),
            detector_model: String::new(),
            aligner_model: path.into(),
            ..inference_config()
        }
    }

    /// A configured aligner is checked like the other models, and what it returns comes back at the frame's
    /// size: the flow in the frame's pixels, the uncertainty resized.
    #[test]
    fn a_configured_aligner_is_checked_and_its_flow_rescaled_to_the_frame() {
        let models = Models::load(&aligner_only(ALIGNER_FIXTURE)).unwrap();
        let aligner = models.aligner.as_ref().unwrap();
        assert_eq!(aligner.input, (320, 240));
        assert_eq!(models.infos().iter().map(|m| m.kind.as_str()).collect::<Vec<_>>(), ["aligner"]);

        let reference = RgbImage::from_fn(640, 480, |x, y| [x as f32 / 640.0, y as f32 / 480.0, 0.5]);
        let live = RgbImage::from_fn(640, 480, |x, y| {
            let p = reference.get(x, y);
            if (100..200).contains(&x) && (100..200).contains(&y) { [p[0] + 0.1, p[1] + 0.1, 0.6] } else { p }
        });
        let (flow, uncertainty) = aligner.align(&live, &reference).unwrap();
        assert_eq!((flow.width(), flow.height(), uncertainty.width(), uncertainty.height()), (640, 480, 640, 480));
        // (4, −2) px of the 320×240 input are (8, −4) px of the 640×480 frame.
        assert!(flow.data().iter().all(|f| (f[0] - 8.0).abs() < 1e-4 && (f[1] + 4.0).abs() < 1e-4));
        assert!((uncertainty.get(150, 150) - 0.4).abs() < 1e-3, "{}", uncertainty.get(150, 150));
        assert!(uncertainty.get(400, 300) < 1e-4, "{}", uncertainty.get(400, 300));

        // Another kind of model given as the aligner is refused, naming the key and each mismatch.
        let err = Models::load(&aligner_only("models/change_detector.onnx")).err().unwrap();
        for needle in
            ["inference.aligner_model", "changedet.kind is \"change_detector\"", "input \"source\" is missing"]
        {
            assert!(err.contains(needle), "{err:?} does not mention {needle:?}");
        }
    }
}
