//! Reading stored detections ("changes") and their images back.

use bytes::Bytes;
use uuid::Uuid;

use super::png::overlay_png;
use super::{Caller, Service, decode_image};
use crate::domain::{Detection, Invalid, SiteId};
use crate::error::{Error, Result};

/// The images stored or rendered for a change.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ChangeImage {
    /// The change mask.
    Mask,
    /// The change-confidence map.
    Probability,
    /// The live frame with the mask drawn on it.
    Overlay,
    /// The live frame as the robot sent it.
    Live,
}

fn parse_change_id(id: &str) -> Result<Uuid> {
    Uuid::parse_str(id).map_err(|_| Invalid::new("change_id", format!("must be a UUID, got {id:?}")).into())
}

impl Service {
    /// One stored detection.
    pub async fn get_change(&self, _caller: &Caller, site: &str, id: &str) -> Result<Detection> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let id = parse_change_id(id)?;
        self.inner
            .storage
            .db
            .get_detection(&site, id)
            .await?
            .ok_or_else(|| Error::NotFound(format!("change {id} in site {site}")))
    }

    /// One of a change's images and its content type: PNG, except the live frame, in its own encoding.
    pub async fn change_image(
        &self,
        caller: &Caller,
        site: &str,
        id: &str,
        which: ChangeImage,
    ) -> Result<(Bytes, &'static str)> {
        let bytes = self.change_image_bytes(caller, site, id, which).await?;
        let content_type = match image::guess_format(&bytes) {
            Ok(image::ImageFormat::Jpeg) => "image/jpeg",
            _ => "image/png",
        };
        Ok((bytes, content_type))
    }

    async fn change_image_bytes(&self, caller: &Caller, site: &str, id: &str, which: ChangeImage) -> Result<Bytes> {
        let detection = self.get_change(caller, site, id).await?;
        let blobs = &self.inner.storage.blobs;
        let get = |key: String| async move { blobs.get(&key).await.map_err(Error::Internal) };
        match which {
            ChangeImage::Mask => get(detection.mask_key).await,
            ChangeImage::Probability => get(detection.probability_key).await,
            ChangeImage::Live => get(detection.live_key).await,
            ChangeImage::Overlay => {
                let live = get(detection.live_key).await?;
                let mask = get(detection.mask_key).await?;
                let limits = self.inner.limits.clone();
                self.run_cpu(move || {
                    let (_, live) = decode_image(&live, &limits)?;
                    let mask = image::load_from_memory(&mask).map_err(Error::internal)?.into_luma8();
                    overlay_png(&live, &mask)
                })
                .await
            }
        }
    }
}
