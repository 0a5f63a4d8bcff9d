//! PNG renderings of detection results: the mask, the confidence map and an
//! overlay of the mask on the live frame for dashboards.

use std::io::Cursor;

use bytes::Bytes;

use crate::error::{Error, Result};
use crate::vision::{GrayImage, Mask, RgbImage};

fn encode(image: impl Into<image::DynamicImage>) -> Result<Bytes> {
    let mut out = Cursor::new(Vec::new());
    image.into().write_to(&mut out, image::ImageFormat::Png).map_err(Error::internal)?;
    Ok(out.into_inner().into())
}

fn gray(width: usize, height: usize, pixels: Vec<u8>) -> Result<Bytes> {
    let image = image::GrayImage::from_raw(width as u32, height as u32, pixels)
        .ok_or_else(|| Error::internal(anyhow::anyhow!("grey buffer does not fit {width}x{height}")))?;
    encode(image)
}

/// 8-bit mask: 255 where a change region is, 0 elsewhere.
pub fn mask_png(mask: &Mask) -> Result<Bytes> {
    gray(mask.width(), mask.height(), mask.to_gray8())
}

/// 8-bit map of values in `[0, 1]` (255 = 1).
pub fn unit_png(map: &GrayImage) -> Result<Bytes> {
    gray(map.width(), map.height(), map.to_unit8())
}

/// The live frame with change pixels tinted red (half opacity).
pub fn overlay_png(live: &RgbImage, mask: &image::GrayImage) -> Result<Bytes> {
    if (live.width() as u32, live.height() as u32) != mask.dimensions() {
        return Err(Error::internal(anyhow::anyhow!("stored mask does not match the live frame")));
    }
    let tinted = RgbImage::from_fn_par(live.width(), live.height(), |x, y| {
        let p = live.get(x, y);
        if mask.get_pixel(x as u32, y as u32)[0] > 127 { [0.5 + 0.5 * p[0], 0.5 * p[1], 0.5 * p[2]] } else { p }
    });
    let rgb = image::RgbImage::from_raw(live.width() as u32, live.height() as u32, tinted.to_rgb8())
        .ok_or_else(|| Error::internal(anyhow::anyhow!("overlay buffer size")))?;
    encode(rgb)
}
