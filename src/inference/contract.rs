//! The model contracts of DESIGN §3, checked when a model is loaded.
//!
//! A model that does not fit is refused at start with every mismatch named
//! (wrong `changedet.kind`, a missing input, a shape that disagrees with the
//! metadata), instead of failing on the first request or, worse, running with
//! tensors it silently misreads.

use std::collections::BTreeMap;

use ort::session::Session;
use ort::value::{TensorElementType, ValueType};

use crate::vision::attention::Polarity;

/// What a model file is for.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ModelKind {
    /// Patch descriptors for stage 2 (and the homography prior of stage 1).
    PatchDescriptor,
    /// The masked CSCDNet of stage 3.
    ChangeDetector,
    /// An optional learned replacement of stage 1's DIS alignment (flow and uncertainty).
    Aligner,
}

impl ModelKind {
    /// The value of `changedet.kind`.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::PatchDescriptor => "patch_descriptor",
            Self::ChangeDetector => "change_detector",
            Self::Aligner => "aligner",
        }
    }

    fn inputs(self) -> &'static [&'static str] {
        match self {
            Self::PatchDescriptor => &["image"],
            Self::ChangeDetector => &["live", "reference", "attention"],
            Self::Aligner => &["source", "target"],
        }
    }

    fn output(self) -> &'static str {
        match self {
            Self::PatchDescriptor => "descriptors",
            Self::ChangeDetector => "change_prob",
            Self::Aligner => "flow",
        }
    }
}

/// The contract version this build understands.
pub const CONTRACT_VERSION: &str = "1";

/// Probability threshold when the model carries none.
pub const DEFAULT_THRESHOLD: f32 = 0.5;

/// How the service scores a detector's probability unless a request says otherwise: both choices are
/// made on the model's validation data (training/changedet_training/train_detector.py) and carried in
/// its metadata, so a model whose alignment certainty hides its changes can ship without the product.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Scoring {
    /// Multiply the probability by the alignment certainty (`changedet.uncertainty_product`; the paper's
    /// Hadamard product, so on when the key is absent).
    pub uncertainty_product: bool,
    /// Threshold on probability × certainty (`changedet.threshold`; 0.5 when absent).
    pub threshold: f32,
    /// Threshold on the probability alone (`changedet.threshold_without_uncertainty`; `threshold` when
    /// absent).
    pub threshold_without_uncertainty: f32,
}

impl Scoring {
    /// The threshold for a score with or without the uncertainty product.
    pub fn threshold(&self, uncertainty_product: bool) -> f32 {
        if uncertainty_product { self.threshold } else { self.threshold_without_uncertainty }
    }
}

/// What the service needs to know to feed a checked patch descriptor.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorContract {
    /// Input (width, height).
    pub input: (usize, usize),
    /// Pixels per grid cell.
    pub stride: usize,
    /// Descriptor length.
    pub dim: usize,
}

/// What the service needs to know to feed a checked change detector.
#[derive(Debug, Clone, PartialEq)]
pub struct DetectorContract {
    /// Input (width, height).
    pub input: (usize, usize),
    /// Attention grid (rows, columns).
    pub attention_grid: (usize, usize),
    /// The polarity the model was trained with.
    pub polarity: Polarity,
    /// Default scoring, chosen on validation data.
    pub scoring: Scoring,
}

/// What the service needs to know to feed a checked aligner.
#[derive(Debug, Clone, PartialEq)]
pub struct AlignerContract {
    /// Input (width, height); the flow is in pixels of this size.
    pub input: (usize, usize),
}

/// Reads every `changedet.*` key of a session's metadata.
pub fn metadata(session: &Session) -> Result<BTreeMap<String, String>, String> {
    let meta = session.metadata().map_err(|e| format!("reading metadata: {e}"))?;
    let keys = meta.custom_keys().map_err(|e| format!("reading metadata keys: {e}"))?;
    Ok(keys
        .into_iter()
        .filter(|k| k.starts_with("changedet."))
        .filter_map(|k| meta.custom(&k).map(|v| (k, v)))
        .collect())
}

struct Checker {
    meta: BTreeMap<String, String>,
    problems: Vec<String>,
}

impl Checker {
    fn text(&mut self, key: &str) -> Option<String> {
        let value = self.meta.get(key).cloned();
        if value.is_none() {
            self.problems.push(format!("metadata {key} is missing"));
        }
        value
    }

    /// An optional probability in (0, 1); `Err` (and a problem) when present but not one.
    fn optional_probability(&mut self, key: &str) -> Result<Option<f32>, ()> {
        let Some(raw) = self.meta.get(key).cloned() else { return Ok(None) };
        match raw.parse::<f32>() {
            Ok(v) if v > 0.0 && v < 1.0 => Ok(Some(v)),
            _ => {
                self.problems.push(format!("{key} = {raw:?} is not a number in (0, 1)"));
                Err(())
            }
        }
    }

    /// The detector's default scoring (see [`Scoring`] for the keys and their defaults).
    fn scoring(&mut self) -> Option<Scoring> {
        let threshold = self.optional_probability("changedet.threshold");
        let without = self.optional_probability("changedet.threshold_without_uncertainty");
        let product = match self.meta.get("changedet.uncertainty_product").map(String::as_str) {
            None | Some("true") => Ok(true),
            Some("false") => Ok(false),
            Some(other) => {
                self.problems.push(format!("changedet.uncertainty_product = {other:?} is not true or false"));
                Err(())
            }
        };
        let threshold = threshold.ok()?.unwrap_or(DEFAULT_THRESHOLD);
        Some(Scoring {
            uncertainty_product: product.ok()?,
            threshold,
            threshold_without_uncertainty: without.ok()?.unwrap_or(threshold),
        })
    }

    fn number(&mut self, key: &str) -> Option<usize> {
        let raw = self.text(key)?;
        match raw.parse::<usize>() {
            Ok(n) if n > 0 => Some(n),
            _ => {
                self.problems.push(format!("metadata {key} = {raw:?} is not a positive integer"));
                None
            }
        }
    }

    /// Checks that `name` is a float32 tensor whose fixed dimensions equal `expected` (`None` = dynamic
    /// or not known, accepted as is; the batch dimension is never checked).
    fn tensor(&mut self, role: &str, name: &str, dtype: Option<&ValueType>, expected: [Option<i64>; 4]) {
        let Some(dtype) = dtype else {
            self.problems.push(format!("{role} {name:?} is missing"));
            return;
        };
        let (Some(ty), Some(shape)) = (dtype.tensor_type(), dtype.tensor_shape()) else {
            self.problems.push(format!("{role} {name:?} is not a tensor"));
            return;
        };
        if ty != TensorElementType::Float32 {
            self.problems.push(format!("{role} {name:?} has element type {ty:?}, expected float32"));
        }
        let dims: Vec<i64> = shape.iter().copied().collect();
        if dims.len() != 4 {
            self.problems.push(format!("{role} {name:?} has shape {dims:?}, expected 4 dimensions (NCHW)"));
            return;
        }
        for (axis, (&got, want)) in dims.iter().zip(expected).enumerate().skip(1) {
            if let Some(want) = want
                && got >= 0
                && got != want
            {
                self.problems.push(format!("{role} {name:?} has shape {dims:?}: dimension {axis} should be {want}"));
            }
        }
    }
}

fn outlet<'a>(outlets: &'a [ort::value::Outlet], name: &str) -> Option<&'a ValueType> {
    outlets.iter().find(|o| o.name() == name).map(|o| o.dtype())
}

/// The checks every kind shares; returns the checker and the metadata's input (width, height).
fn begin(session: &Session, expected: ModelKind) -> Result<(Checker, Option<usize>, Option<usize>), Vec<String>> {
    let meta = metadata(session).map_err(|e| vec![e])?;
    let mut c = Checker { meta, problems: Vec::new() };
    if let Some(kind) = c.text("changedet.kind")
        && kind != expected.as_str()
    {
        c.problems.push(format!("changedet.kind is {kind:?}, expected {:?}", expected.as_str()));
    }
    if let Some(version) = c.text("changedet.version")
        && version != CONTRACT_VERSION
    {
        c.problems.push(format!("changedet.version is {version:?}, this build reads version {CONTRACT_VERSION}"));
    }
    for outlet in session.inputs() {
        if !expected.inputs().contains(&outlet.name()) {
            c.problems.push(format!(
                "unexpected input {:?} (a {} takes {:?})",
                outlet.name(),
                expected.as_str(),
                expected.inputs()
            ));
        }
    }
    let height = c.number("changedet.input_height");
    let width = c.number("changedet.input_width");
    Ok((c, width, height))
}

fn finish<T>(c: Checker, contract: Option<T>) -> Result<T, Vec<String>> {
    match contract {
        Some(contract) if c.problems.is_empty() => Ok(contract),
        _ => Err(c.problems),
    }
}

/// Checks a loaded model against the patch-descriptor contract; the error lists every mismatch.
pub fn check_descriptor(session: &Session) -> Result<DescriptorContract, Vec<String>> {
    let kind = ModelKind::PatchDescriptor;
    let (mut c, width, height) = begin(session, kind)?;
    let (h, w) = (height.map(|v| v as i64), width.map(|v| v as i64));
    let stride = c.number("changedet.stride");
    let dim = c.number("changedet.dim");
    c.tensor("input", "image", outlet(session.inputs(), "image"), [None, Some(3), h, w]);
    let cells = |side: Option<i64>| side.zip(stride).map(|(s, k)| s / k as i64);
    c.tensor(
        "output",
        kind.output(),
        outlet(session.outputs(), kind.output()),
        [None, dim.map(|d| d as i64), cells(h), cells(w)],
    );
    let contract = match (width, height, stride, dim) {
        (Some(w), Some(h), Some(stride), Some(dim)) if w % stride == 0 && h % stride == 0 => {
            Some(DescriptorContract { input: (w, h), stride, dim })
        }
        (Some(_), Some(_), Some(stride), Some(_)) => {
            c.problems.push(format!("input size is not a multiple of changedet.stride = {stride}"));
            None
        }
        _ => None,
    };
    finish(c, contract)
}

/// Checks a loaded model against the change-detector contract; the error lists every mismatch.
pub fn check_detector(session: &Session) -> Result<DetectorContract, Vec<String>> {
    let kind = ModelKind::ChangeDetector;
    let (mut c, width, height) = begin(session, kind)?;
    let (h, w) = (height.map(|v| v as i64), width.map(|v| v as i64));
    c.text("changedet.arch");
    let grid = c.text("changedet.attention_grid").and_then(|g| {
        let parsed = g.split_once('x').and_then(|(r, k)| Some((r.parse().ok()?, k.parse().ok()?)));
        if parsed.is_none() {
            c.problems.push(format!("changedet.attention_grid = {g:?} is not ROWSxCOLS"));
        }
        parsed
    });
    let polarity = c.text("changedet.polarity").and_then(|p| {
        let parsed = Polarity::from_name(&p);
        if parsed.is_none() {
            c.problems.push(format!("changedet.polarity = {p:?} is not {}", Polarity::names()));
        }
        parsed
    });
    let scoring = c.scoring();
    for name in ["live", "reference"] {
        c.tensor("input", name, outlet(session.inputs(), name), [None, Some(3), h, w]);
    }
    let (gr, gc) = grid.map_or((None, None), |(r, k): (usize, usize)| (Some(r as i64), Some(k as i64)));
    c.tensor("input", "attention", outlet(session.inputs(), "attention"), [None, Some(1), gr, gc]);
    c.tensor("output", kind.output(), outlet(session.outputs(), kind.output()), [None, Some(1), h, w]);
    let contract = match (width, height, grid, polarity, scoring) {
        (Some(w), Some(h), Some(attention_grid), Some(polarity), Some(scoring)) => {
            Some(DetectorContract { input: (w, h), attention_grid, polarity, scoring })
        }
        _ => None,
    };
    finish(c, contract)
}

/// Checks a loaded model against the aligner contract; the error lists every mismatch.
pub fn check_aligner(session: &Session) -> Result<AlignerContract, Vec<String>> {
    let kind = ModelKind::Aligner;
    let (mut c, width, height) = begin(session, kind)?;
    let (h, w) = (height.map(|v| v as i64), width.map(|v| v as i64));
    for name in kind.inputs() {
        c.tensor("input", name, outlet(session.inputs(), name), [None, Some(3), h, w]);
    }
    c.tensor("output", kind.output(), outlet(session.outputs(), kind.output()), [None, Some(2), h, w]);
    c.tensor("output", "uncertainty", outlet(session.outputs(), "uncertainty"), [None, Some(1), h, w]);
    let contract = width.zip(height).map(|input| AlignerContract { input });
    finish(c, contract)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scoring(pairs: &[(&str, &str)]) -> (Option<Scoring>, Vec<String>) {
        let meta = pairs.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect();
        let mut c = Checker { meta, problems: Vec::new() };
        (c.scoring(), c.problems)
    }

    #[test]
    fn a_detector_without_scoring_keys_gets_the_papers_product_at_one_half() {
        let (s, problems) = scoring(&[]);
        assert!(problems.is_empty());
        let s = s.unwrap();
        assert!(s.uncertainty_product);
        assert_eq!((s.threshold(true), s.threshold(false)), (DEFAULT_THRESHOLD, DEFAULT_THRESHOLD));
    }

    #[test]
    fn validation_can_choose_the_probability_alone_with_its_own_threshold() {
        let (s, problems) = scoring(&[
            ("changedet.threshold", "0.02"),
            ("changedet.threshold_without_uncertainty", "0.9"),
            ("changedet.uncertainty_product", "false"),
        ]);
        assert!(problems.is_empty());
        let s = s.unwrap();
        assert!(!s.uncertainty_product);
        assert_eq!((s.threshold(true), s.threshold(false)), (0.02, 0.9));
        // One threshold serves both scorings when only it is given.
        let (s, _) = scoring(&[("changedet.threshold", "0.3")]);
        assert_eq!(s.unwrap().threshold(false), 0.3);
    }

    #[test]
    fn malformed_scoring_keys_are_each_named() {
        let (s, problems) = scoring(&[
            ("changedet.threshold", "1.5"),
            ("changedet.threshold_without_uncertainty", "x"),
            ("changedet.uncertainty_product", "yes"),
        ]);
        assert!(s.is_none());
        assert_eq!(problems.len(), 3, "{problems:?}");
        assert!(problems[0].contains("changedet.threshold = \"1.5\""), "{problems:?}");
        assert!(problems[1].contains("changedet.threshold_without_uncertainty"), "{problems:?}");
        assert!(problems[2].contains("is not true or false"), "{problems:?}");
    }
}
