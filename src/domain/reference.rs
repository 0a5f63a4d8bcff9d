//! Sites, runs and the reference images registered in them.

use chrono::{DateTime, Utc};
use uuid::Uuid;

use super::{Camera, Pose, RunId, SiteId};

/// Server-assigned identifier of a reference.
pub type ReferenceId = Uuid;

/// A building, floor or store with its own map frame and reference map.
#[derive(Debug, Clone, PartialEq)]
pub struct Site {
    /// Client-chosen identifier.
    pub id: SiteId,
    /// Human-readable name.
    pub name: String,
    /// When the site was created.
    pub created_at: DateTime<Utc>,
    /// How many references the site holds now.
    pub reference_count: u64,
    /// The robots' camera, when the site was told it: stage 1 then uses the two-view geometry.
    pub camera: Option<Camera>,
}

/// One traversal of a site: references ordered by their index.
#[derive(Debug, Clone, PartialEq)]
pub struct Run {
    /// The site the run belongs to.
    pub site: SiteId,
    /// Client-chosen identifier, unique within the site.
    pub id: RunId,
    /// How many references the run holds.
    pub reference_count: u64,
    /// Smallest frame index in the run.
    pub first_index: u64,
    /// Largest frame index in the run.
    pub last_index: u64,
}

/// Encodings accepted for images.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ImageFormat {
    /// PNG.
    Png,
    /// JPEG.
    Jpeg,
}

impl ImageFormat {
    /// Short name stored in SQL and returned by the API.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Png => "png",
            Self::Jpeg => "jpeg",
        }
    }

    /// The MIME type of the encoding.
    pub fn content_type(self) -> &'static str {
        match self {
            Self::Png => "image/png",
            Self::Jpeg => "image/jpeg",
        }
    }

    /// Parses [`ImageFormat::as_str`] back.
    pub fn from_name(name: &str) -> Option<Self> {
        match name {
            "png" => Some(Self::Png),
            "jpeg" => Some(Self::Jpeg),
            _ => None,
        }
    }
}

/// A reference image registered in a run, with the pose it was taken from.
#[derive(Debug, Clone, PartialEq)]
pub struct Reference {
    /// Server-assigned identifier.
    pub id: ReferenceId,
    /// The site of the run.
    pub site: SiteId,
    /// The run the frame belongs to.
    pub run: RunId,
    /// Frame index within the run; unique per run.
    pub index: u64,
    /// SLAM pose of the camera when the frame was taken.
    pub pose: Pose,
    /// Capture time reported by the robot.
    pub captured_at: DateTime<Utc>,
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Encoding of the stored image.
    pub format: ImageFormat,
    /// Content address of the image blob.
    pub blob_key: String,
    /// Content address of its patch descriptors (`None` when no descriptor model was configured).
    pub descriptor_key: Option<String>,
}

/// What a client supplies to register a reference (the image travels apart).
#[derive(Debug, Clone, PartialEq)]
pub struct NewReference {
    /// Run the frame belongs to.
    pub run: RunId,
    /// Frame index within the run.
    pub index: u64,
    /// Camera pose.
    pub pose: Pose,
    /// Capture time.
    pub captured_at: DateTime<Utc>,
}
