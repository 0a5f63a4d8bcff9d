//! Resampling between the frame size a robot sends and the fixed input sizes of the models.
//!
//! Pixel centres are aligned (`src = (dst + 0.5) · scale − 0.5`), the convention of PyTorch's
//! `interpolate(..., align_corners=False)` that the training side uses, so that what the models see here
//! matches what they were trained on.

use std::borrow::Cow;

use super::image::{Image, Pixel};

fn source_coordinate(dst: usize, scale: f32) -> f32 {
    (dst as f32 + 0.5) * scale - 0.5
}

/// Bilinear resize to `width × height` (a copy when `img` has that size already).
pub fn resize_bilinear<T: Pixel + Default>(img: &Image<T>, width: usize, height: usize) -> Image<T> {
    resized(img, width, height).into_owned()
}

/// `img` at `width × height`: borrowed as it is when it has that size (a model's input built from a frame
/// at the model's size reads the frame itself), resampled otherwise.
pub fn resized<T: Pixel + Default>(img: &Image<T>, width: usize, height: usize) -> Cow<'_, Image<T>> {
    if (img.width(), img.height()) == (width, height) {
        Cow::Borrowed(img)
    } else {
        Cow::Owned(resample(img, width, height))
    }
}

/// [`resize_bilinear`] of an image the caller gives up: returned as it is when it has the size already,
/// so a frame at the models' sizes (a robot's 640×480) is not copied.
pub fn into_size<T: Pixel + Default>(img: Image<T>, width: usize, height: usize) -> Image<T> {
    if let Cow::Owned(resampled) = resized(&img, width, height) { resampled } else { img }
}

/// The bilinear resampling itself.
fn resample<T: Pixel + Default>(img: &Image<T>, width: usize, height: usize) -> Image<T> {
    let sx = img.width() as f32 / width as f32;
    let sy = img.height() as f32 / height as f32;
    let xs: Vec<f32> = (0..width).map(|x| source_coordinate(x, sx)).collect();
    let ys: Vec<f32> = (0..height).map(|y| source_coordinate(y, sy)).collect();
    img.sample_grid(&xs, &ys)
}

/// Nearest-neighbour resize to `width × height` (for masks and labels).
pub fn resize_nearest<T: Copy + Default + Send + Sync>(img: &Image<T>, width: usize, height: usize) -> Image<T> {
    let sx = img.width() as f32 / width as f32;
    let sy = img.height() as f32 / height as f32;
    let pick = |d: usize, s: f32, n: usize| (((d as f32 + 0.5) * s) as usize).min(n - 1);
    Image::from_fn_par(width, height, |x, y| img.get(pick(x, sx, img.width()), pick(y, sy, img.height())))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vision::GrayImage;

    #[test]
    fn bilinear_keeps_a_ramp_and_nearest_keeps_blocks() {
        let ramp = GrayImage::from_fn(8, 4, |x, _| x as f32);
        let half = resize_bilinear(&ramp, 4, 2);
        // Destination pixel 1 covers source pixels 2 and 3: its centre is at 2.5.
        assert!((half.get(1, 0) - 2.5).abs() < 1e-6);
        let blocks = Image::from_fn(2, 2, |x, y| x + 2 * y);
        let up = resize_nearest(&blocks, 4, 4);
        assert_eq!((up.get(1, 1), up.get(2, 1), up.get(3, 3)), (0, 1, 3));
        assert_eq!(resize_bilinear(&ramp, 8, 4), ramp);
    }
}
