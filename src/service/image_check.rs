//! Checking image bytes before anything is stored: format from the magic
//! bytes, dimensions from the header (so a decompression bomb is refused before
//! any large allocation), then a full decode under allocation limits (so
//! truncated or corrupt data is refused too). The decoded pixels are what
//! the models then see.
//!
//! The JPEG decoder fills what a truncated scan leaves out with grey instead
//! of failing, so a JPEG must also end its last scan with the end-of-image
//! marker: a cut-off upload would otherwise be stored as a reference, and a
//! live frame half grey reads as a change.

use std::io::Cursor;

use image::{ImageFormat as Codec, ImageReader, Limits};

use crate::config::LimitsConfig;
use crate::domain::ImageFormat;
use crate::error::{Error, Result};
use crate::vision::RgbImage;

/// What the check learnt about a valid image.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckedImage {
    /// Encoding.
    pub format: ImageFormat,
    /// Width, pixels.
    pub width: u32,
    /// Height, pixels.
    pub height: u32,
}

/// Validates encoded image bytes against the limits and decodes them to RGB in `[0, 1]`.
pub fn decode_image(bytes: &[u8], limits: &LimitsConfig) -> Result<(CheckedImage, RgbImage)> {
    if bytes.is_empty() {
        return Err(Error::BadImage("the image is empty".into()));
    }
    if bytes.len() > limits.max_image_bytes {
        return Err(Error::PayloadTooLarge {
            what: format!("image of {} bytes", bytes.len()),
            limit: limits.max_image_bytes,
        });
    }
    let (codec, format) = match image::guess_format(bytes) {
        Ok(Codec::Png) => (Codec::Png, ImageFormat::Png),
        Ok(Codec::Jpeg) => (Codec::Jpeg, ImageFormat::Jpeg),
        Ok(other) => return Err(Error::UnsupportedImageFormat(format!("{other:?}").to_lowercase())),
        Err(_) => return Err(Error::BadImage("the bytes are neither PNG nor JPEG".into())),
    };
    let (width, height) = ImageReader::with_format(Cursor::new(bytes), codec)
        .into_dimensions()
        .map_err(|e| Error::BadImage(e.to_string()))?;
    let too_large = |limit: String| Error::ImageTooLarge { width, height, limit };
    if width > limits.max_image_width {
        return Err(too_large(format!("width {}", limits.max_image_width)));
    }
    if height > limits.max_image_height {
        return Err(too_large(format!("height {}", limits.max_image_height)));
    }
    if u64::from(width) * u64::from(height) > limits.max_image_pixels {
        return Err(too_large(format!("{} pixels", limits.max_image_pixels)));
    }
    if format == ImageFormat::Jpeg && !jpeg_is_complete(bytes) {
        return Err(Error::BadImage("the JPEG is truncated: its last scan has no end-of-image marker".into()));
    }
    let mut reader = ImageReader::with_format(Cursor::new(bytes), codec);
    let mut decode_limits = Limits::default();
    decode_limits.max_image_width = Some(limits.max_image_width);
    decode_limits.max_image_height = Some(limits.max_image_height);
    // 16-bit RGBA is the widest layout either decoder produces.
    decode_limits.max_alloc = Some(u64::from(width) * u64::from(height) * 8 + (1 << 20));
    reader.limits(decode_limits);
    let decoded = reader.decode().map_err(|e| Error::BadImage(e.to_string()))?.into_rgb8();
    let rgb = RgbImage::from_rgb8(width as usize, height as usize, decoded.as_raw()).map_err(Error::internal)?;
    Ok((CheckedImage { format, width, height }, rgb))
}

/// Whether an end-of-image marker (`FF D9`) follows the last start-of-scan
/// marker (`FF DA`). Inside a scan's entropy-coded data a `FF` byte is only
/// ever followed by `00` or a restart marker, so neither pair can occur there.
fn jpeg_is_complete(bytes: &[u8]) -> bool {
    let Some(last_scan) = bytes.windows(2).rposition(|w| w == [0xFF, 0xDA]) else { return false };
    bytes[last_scan..].windows(2).any(|w| w == [0xFF, 0xD9])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::config::Config;

    fn png(width: u32, height: u32) -> Vec<u8> {
        let mut out = Cursor::new(Vec::new());
        image::RgbImage::new(width, height).write_to(&mut out, Codec::Png).unwrap();
        out.into_inner()
    }

    #[test]
    fn accepts_a_small_png() {
        let (checked, rgb) = decode_image(&png(64, 48), &Config::defaults().limits).unwrap();
        assert_eq!((rgb.width(), rgb.height()), (64, 48));
        assert_eq!((checked.format, checked.width, checked.height), (ImageFormat::Png, 64, 48));
    }

    #[test]
    fn refuses_garbage_truncated_and_other_formats() {
        let limits = Config::defaults().limits;
        assert!(matches!(decode_image(b"hello", &limits), Err(Error::BadImage(_))));
        let png = png(64, 48);
        assert!(matches!(decode_image(&png[..png.len() - 20], &limits), Err(Error::BadImage(_))));
        assert!(matches!(decode_image(b"GIF89a\x01\x00\x01\x00", &limits), Err(Error::UnsupportedImageFormat(_))));
    }

    #[test]
    fn refuses_a_truncated_jpeg_that_the_decoder_would_fill_in() {
        let limits = Config::defaults().limits;
        let noise = image::RgbImage::from_fn(160, 120, |x, y| {
            image::Rgb([(x * 7 + y * 13) as u8, (x * y) as u8, (x ^ y) as u8])
        });
        let mut out = Cursor::new(Vec::new());
        noise.write_to(&mut out, Codec::Jpeg).unwrap();
        let jpeg = out.into_inner();
        assert!(decode_image(&jpeg, &limits).is_ok());
        for cut in [jpeg.len() / 2, jpeg.len() - 2] {
            match decode_image(&jpeg[..cut], &limits) {
                Err(Error::BadImage(message)) => assert!(message.contains("truncated"), "{message}"),
                other => panic!("{cut} of {} bytes: {other:?}", jpeg.len()),
            }
        }
    }

    #[test]
    fn refuses_bytes_over_the_limit() {
        let mut limits = Config::defaults().limits;
        limits.max_image_bytes = 10;
        assert!(matches!(decode_image(&png(4, 4), &limits), Err(Error::PayloadTooLarge { .. })));
    }
}
