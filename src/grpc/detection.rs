//! `changedet.v1.ChangeDetection`: detection (unary and the robots' stream)
//! and stored changes, each method calling one use case.
//!
//! The stream answers frames one at a time, in order; each result is stored
//! before it is sent, so a client that drops the stream loses nothing it was
//! already answered. A bad frame gets an error answer and the stream goes on;
//! after `limits.max_stream_frames` frames the stream ends with
//! RESOURCE_EXHAUSTED. A watch streams the changes stored from its start on (see `service::watch`).

use std::pin::Pin;
use std::sync::Arc;

use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use super::pb::change_detection_server::ChangeDetection;
use super::{convert, pb};
use crate::domain::Detection;
use crate::domain::Invalid;
use crate::error::Error;
use crate::service::{
    Caller, ChangeFilter, ChangeImage, DetectInput, DetectOptions, DetectionOutcome, Service, WatchFilter,
};

/// The gRPC face of detection.
pub struct ChangeDetectionApi {
    service: Service,
}

impl ChangeDetectionApi {
    /// Serves `service`.
    pub fn new(service: Service) -> Self {
        Self { service }
    }
}

type Reply<T> = Result<Response<T>, Status>;

/// Answers of the robot stream.
pub type DetectStream = Pin<Box<dyn Stream<Item = Result<pb::DetectStreamResponse, Status>> + Send>>;

/// Changes of a watch.
pub type ChangeStream = Pin<Box<dyn Stream<Item = Result<pb::Change, Status>> + Send>>;

/// Converts a request, refusing what cannot be expressed in the service's options.
fn detect_input(m: pb::DetectRequest) -> Result<(String, DetectInput), Error> {
    let o = m.options.unwrap_or_default();
    // proto3 cannot tell an unset string from an empty one: "" means the model's polarity.
    let polarity = o.polarity.filter(|p| !p.is_empty());
    let options = DetectOptions {
        pairing: convert::pairing_overrides(o.pairing),
        warp: o.warp,
        attention: o.attention,
        camera: o.camera,
        uncertainty: o.uncertainty,
        polarity,
        threshold: o.threshold,
        min_region_area_px: o.min_region_area_px,
        return_probability: o.return_probability,
        return_attention: o.return_attention,
    };
    let input = DetectInput {
        pose: m.pose.map(|p| (p.x, p.y, p.yaw)),
        captured_at: m.captured_at,
        image: m.image.into(),
        options,
    };
    Ok((m.site_id, input))
}

fn change(d: Detection) -> pb::Change {
    pb::Change {
        id: d.id.to_string(),
        site_id: d.site.to_string(),
        pose: Some(pb::Pose { x: d.pose.x, y: d.pose.y, yaw: d.pose.yaw }),
        captured_at: d.captured_at.to_rfc3339(),
        created_at: d.created_at.to_rfc3339(),
        width: d.width,
        height: d.height,
        reference: Some(pb::PairedFrame {
            id: d.reference.id.to_string(),
            run_id: d.reference.run.to_string(),
            index: d.reference.index,
            distance_m: d.reference.distance_m,
            yaw_difference_deg: d.reference.yaw_difference_deg,
        }),
        sequence: d.sequence.iter().map(ToString::to_string).collect(),
        warp: d.stages.warp,
        attention: d.stages.attention,
        uncertainty: d.stages.uncertainty,
        polarity: d.polarity.as_str().to_owned(),
        threshold: d.threshold,
        regions: d
            .regions
            .into_iter()
            .map(|r| pb::Region {
                x: r.x,
                y: r.y,
                width: r.width,
                height: r.height,
                area: r.area,
                centroid_x: r.centroid_x,
                centroid_y: r.centroid_y,
                confidence: r.confidence,
            })
            .collect(),
        changed_pixels: d.changed_pixels,
        frame_confidence: d.frame_confidence,
        timings: d.timings.into_iter().map(|t| pb::StageTiming { stage: t.stage, ms: t.ms }).collect(),
        models: d.models.into_iter().map(|m| pb::ModelVersion { kind: m.kind, sha256: m.sha256 }).collect(),
    }
}

fn response(o: DetectionOutcome) -> pb::DetectResponse {
    pb::DetectResponse {
        change: Some(change(o.detection)),
        mask_png: o.mask_png.to_vec(),
        probability_png: o.probability_png.map(|p| p.to_vec()).unwrap_or_default(),
        attention: o.attention.map(|a| pb::AttentionGrid { rows: a.rows, cols: a.cols, cells: a.cells }),
    }
}

async fn detect_one(service: &Service, m: pb::DetectRequest) -> Result<pb::DetectResponse, Error> {
    let (site, input) = detect_input(m)?;
    Ok(response(service.detect(&Caller::anonymous(), &site, input).await?))
}

#[tonic::async_trait]
impl ChangeDetection for ChangeDetectionApi {
    async fn detect(&self, request: Request<pb::DetectRequest>) -> Reply<pb::DetectResponse> {
        Ok(Response::new(detect_one(&self.service, request.into_inner()).await?))
    }

    type DetectStreamStream = DetectStream;

    async fn detect_stream(&self, request: Request<Streaming<pb::DetectRequest>>) -> Reply<DetectStream> {
        let mut frames = request.into_inner();
        let service = self.service.clone();
        let max_frames = service.limits().max_stream_frames;
        let (tx, rx) = tokio::sync::mpsc::channel(1);
        tokio::spawn(async move {
            let mut sequence_number = 0u64;
            while let Some(frame) = frames.next().await {
                let answer = match frame {
                    // The frames could not be read on (one over the transport limit, one that does not
                    // decode, the client gone): the answers end with that status, so a robot still
                    // listening knows that nothing after its last answer was read.
                    Err(status) => {
                        tracing::debug!(%status, "detection stream broken off");
                        Err(status)
                    }
                    Ok(_) if sequence_number >= max_frames => Err(Status::resource_exhausted(format!(
                        "a detection stream takes at most {max_frames} frames (limits.max_stream_frames); open a new one"
                    ))),
                    Ok(m) => {
                        let outcome = match detect_one(&service, m).await {
                            Ok(result) => pb::detect_stream_response::Outcome::Result(result),
                            Err(e) => pb::detect_stream_response::Outcome::Error(convert::item_error(&e)),
                        };
                        Ok(pb::DetectStreamResponse { sequence_number, outcome: Some(outcome) })
                    }
                };
                let last = answer.is_err();
                sequence_number += 1;
                if tx.send(answer).await.is_err() || last {
                    return;
                }
            }
        });
        Ok(Response::new(Box::pin(tokio_stream::wrappers::ReceiverStream::new(rx))))
    }

    async fn list_changes(&self, request: Request<pb::ListChangesRequest>) -> Reply<pb::ListChangesResponse> {
        let m = request.into_inner();
        let filter = ChangeFilter {
            since: Some(m.since),
            until: Some(m.until),
            min_confidence: m.min_confidence,
            x_min: m.x_min,
            x_max: m.x_max,
            y_min: m.y_min,
            y_max: m.y_max,
            page_token: Some(m.page_token),
            limit: Some(m.limit),
        };
        let (changes, next) = self.service.list_changes(&Caller::anonymous(), &m.site_id, &filter).await?;
        Ok(Response::new(pb::ListChangesResponse {
            changes: changes.into_iter().map(change).collect(),
            next_page_token: next.unwrap_or_default(),
        }))
    }

    type WatchChangesStream = ChangeStream;

    async fn watch_changes(&self, request: Request<pb::WatchChangesRequest>) -> Reply<ChangeStream> {
        let m = request.into_inner();
        let filter = WatchFilter {
            after: Some(m.after),
            min_confidence: m.min_confidence,
            x_min: m.x_min,
            x_max: m.x_max,
            y_min: m.y_min,
            y_max: m.y_max,
        };
        let watch = self.service.watch_changes(&Caller::anonymous(), &m.site_id, &filter, None).await?;
        Ok(Response::new(Box::pin(
            watch.map(|item| item.map(|d| change(Arc::unwrap_or_clone(d))).map_err(Status::from)),
        )))
    }

    async fn get_change(&self, request: Request<pb::GetChangeRequest>) -> Reply<pb::Change> {
        let m = request.into_inner();
        let detection = self.service.get_change(&Caller::anonymous(), &m.site_id, &m.change_id).await?;
        Ok(Response::new(change(detection)))
    }

    async fn get_change_image(&self, request: Request<pb::GetChangeImageRequest>) -> Reply<pb::ChangeImage> {
        let m = request.into_inner();
        let which = match m.image.as_str() {
            "mask" => ChangeImage::Mask,
            "probability" => ChangeImage::Probability,
            "overlay" => ChangeImage::Overlay,
            "live" => ChangeImage::Live,
            other => {
                return Err(Error::from(Invalid::new(
                    "image",
                    format!("must be mask, probability, overlay or live, got {other:?}"),
                ))
                .into());
            }
        };
        let detection = self.service.get_change(&Caller::anonymous(), &m.site_id, &m.change_id).await?;
        let (data, content_type) = self.service.change_image(&detection, which).await?;
        Ok(Response::new(pb::ChangeImage { content_type: content_type.to_owned(), data: data.to_vec() }))
    }
}
