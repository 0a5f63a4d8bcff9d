//! Synchronous computer vision for the change-detection pipeline (DESIGN §2, stages 1 and 2).
//!
//! Stage 1 aligns the matched reference frame onto the live frame: [`flow::dense_flow`] (dense inverse
//! search, Kroeger et al. 2016) gives a live → reference flow field, [`uncertainty`] scores each pixel's
//! correspondence in `[0, 1]` from forward–backward consistency and photometric residual, and [`warp`]
//! resamples the reference onto the live grid. Stage 2 ([`attention`]) matches [`descriptors`] and verifies
//! them with [`ransac`]; stage 4 finds change [`regions`]. [`resize`] adapts frames to the models' sizes.
//!
//! Everything here is plain CPU code (rayon for data parallelism): no async, no I/O, no service types, so
//! it can be called from a blocking pool and tested in isolation.

pub mod attention;
pub mod calibrated;
pub mod descriptors;
mod error;
pub mod filter;
pub mod flow;
pub mod image;
pub mod mnn;
pub mod pyramid;
pub mod ransac;
pub mod regions;
pub mod resize;
pub mod uncertainty;
pub mod warp;

pub use descriptors::DescriptorGrid;
pub use error::VisionError;
pub use flow::{DisParams, FlowField, dense_flow};
pub use image::{GrayImage, Image, Mask, Pixel, RgbImage};
pub use ransac::{Correspondence, Fundamental, Homography, RansacConfig, RansacResult};
