//! Minimal owned images for the synchronous CV stages.
//!
//! The pipeline needs only a handful of pixel types (grey and RGB intensities, 2-D flow vectors, boolean
//! masks) and a few operations on them, so a small generic row-major container is cheaper to reason about
//! and to optimise than a general imaging crate.
//!
//! # Coordinates
//!
//! Inside `vision`, the pixel in column `i`, row `j` has its centre at the continuous point `(i, j)`.
//! Callers whose convention puts the centre at `(i + 0.5, j + 0.5)` (the simulator's) only need to shift
//! absolute coordinates by 0.5; flow vectors, being differences, are the same in both.

use super::VisionError;
use rayon::prelude::*;

/// A pixel value that can be blended, which is all that bilinear sampling and blurring need.
pub trait Pixel: Copy + Send + Sync + 'static {
    /// The additive identity.
    fn zero() -> Self;
    /// `self + other * weight`.
    fn add_scaled(self, other: Self, weight: f32) -> Self;
}

impl Pixel for f32 {
    #[inline]
    fn zero() -> Self {
        0.0
    }
    #[inline]
    fn add_scaled(self, other: Self, weight: f32) -> Self {
        self + other * weight
    }
}

impl<const N: usize> Pixel for [f32; N] {
    #[inline]
    fn zero() -> Self {
        [0.0; N]
    }
    #[inline]
    fn add_scaled(mut self, other: Self, weight: f32) -> Self {
        for (a, b) in self.iter_mut().zip(other) {
            *a += b * weight;
        }
        self
    }
}

/// A row-major image of `width × height` pixels of type `T`.
#[derive(Debug, Clone, PartialEq)]
pub struct Image<T> {
    width: usize,
    height: usize,
    data: Vec<T>,
}

/// Grey intensities, nominally in `[0, 1]`.
pub type GrayImage = Image<f32>;
/// Linear RGB intensities, nominally in `[0, 1]`.
pub type RgbImage = Image<[f32; 3]>;
/// Boolean per-pixel mask (`true` = valid / selected).
pub type Mask = Image<bool>;

impl<T: Copy> Image<T> {
    /// An image filled with `value`.
    pub fn new(width: usize, height: usize, value: T) -> Self {
        Self { width, height, data: vec![value; width * height] }
    }

    /// Wraps row-major `data`; fails when its length is not `width * height`.
    pub fn from_vec(width: usize, height: usize, data: Vec<T>) -> Result<Self, VisionError> {
        if data.len() != width * height {
            return Err(VisionError::BufferSize { expected: width * height, got: data.len() });
        }
        Ok(Self { width, height, data })
    }

    /// An image whose pixel `(x, y)` is `f(x, y)`.
    pub fn from_fn(width: usize, height: usize, mut f: impl FnMut(usize, usize) -> T) -> Self {
        let mut data = Vec::with_capacity(width * height);
        for y in 0..height {
            for x in 0..width {
                data.push(f(x, y));
            }
        }
        Self { width, height, data }
    }

    /// Like [`Image::from_fn`], computing rows in parallel.
    pub fn from_fn_par(width: usize, height: usize, f: impl Fn(usize, usize) -> T + Sync) -> Self
    where
        T: Send + Sync + Default,
    {
        let mut data = vec![T::default(); width * height];
        if width > 0 {
            data.par_chunks_mut(width).enumerate().for_each(|(y, row)| {
                for (x, p) in row.iter_mut().enumerate() {
                    *p = f(x, y);
                }
            });
        }
        Self { width, height, data }
    }

    /// Width in pixels.
    #[inline]
    pub fn width(&self) -> usize {
        self.width
    }

    /// Height in pixels.
    #[inline]
    pub fn height(&self) -> usize {
        self.height
    }

    /// Row-major pixels.
    #[inline]
    pub fn data(&self) -> &[T] {
        &self.data
    }

    /// Mutable row-major pixels.
    #[inline]
    pub fn data_mut(&mut self) -> &mut [T] {
        &mut self.data
    }

    /// Consumes the image, returning its row-major pixels.
    pub fn into_vec(self) -> Vec<T> {
        self.data
    }

    /// Pixel at column `x`, row `y` (panics when out of bounds).
    #[inline]
    pub fn get(&self, x: usize, y: usize) -> T {
        self.data[y * self.width + x]
    }

    /// Sets the pixel at column `x`, row `y`.
    #[inline]
    pub fn set(&mut self, x: usize, y: usize, value: T) {
        self.data[y * self.width + x] = value;
    }

    /// Row `y` as a slice.
    #[inline]
    pub fn row(&self, y: usize) -> &[T] {
        &self.data[y * self.width..(y + 1) * self.width]
    }

    /// Applies `f` to every pixel.
    pub fn map<U: Copy>(&self, f: impl Fn(T) -> U) -> Image<U> {
        Image { width: self.width, height: self.height, data: self.data.iter().map(|&p| f(p)).collect() }
    }

    /// Whether the continuous point `(x, y)` lies within the image footprint `[-0.5, w - 0.5] × [-0.5, h - 0.5]`.
    #[inline]
    pub fn contains(&self, x: f32, y: f32) -> bool {
        x >= -0.5 && y >= -0.5 && x <= self.width as f32 - 0.5 && y <= self.height as f32 - 0.5
    }
}

impl<T: Pixel> Image<T> {
    /// Bilinear sample at the continuous point `(x, y)`, clamping to the border (never fails).
    #[inline]
    pub fn sample_clamped(&self, x: f32, y: f32) -> T {
        let xm = (self.width - 1) as f32;
        let ym = (self.height - 1) as f32;
        let x = x.clamp(0.0, xm);
        let y = y.clamp(0.0, ym);
        // Truncation is the floor of the clamped, non-negative coordinates (and 0 for NaN, as before); unlike
        // `f32::floor` it needs no call into libm on the baseline x86-64 target (2 % of a detection's CPU).
        let x0 = x as usize;
        let y0 = y as usize;
        let fx = x - x0 as f32;
        let fy = y - y0 as f32;
        let x1 = (x0 + 1).min(self.width - 1);
        let y1 = (y0 + 1).min(self.height - 1);
        let r0 = y0 * self.width;
        let r1 = y1 * self.width;
        let d = &self.data;
        T::zero()
            .add_scaled(d[r0 + x0], (1.0 - fx) * (1.0 - fy))
            .add_scaled(d[r0 + x1], fx * (1.0 - fy))
            .add_scaled(d[r1 + x0], (1.0 - fx) * fy)
            .add_scaled(d[r1 + x1], fx * fy)
    }

    /// Bilinear sample at `(x, y)`, or `None` when the point is outside the footprint (see [`Image::contains`]).
    #[inline]
    pub fn sample(&self, x: f32, y: f32) -> Option<T> {
        self.contains(x, y).then(|| self.sample_clamped(x, y))
    }
}

impl RgbImage {
    /// Converts an interleaved 8-bit RGB buffer to `[0, 1]` intensities.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self, VisionError> {
        if rgb.len() != width * height * 3 {
            return Err(VisionError::BufferSize { expected: width * height * 3, got: rgb.len() });
        }
        let data = rgb.chunks_exact(3).map(|p| [p[0], p[1], p[2]].map(|c| f32::from(c) / 255.0)).collect();
        Ok(Self { width, height, data })
    }

    /// Luma (Rec. 601 weights) of every pixel.
    pub fn to_gray(&self) -> GrayImage {
        self.map(|[r, g, b]| 0.299 * r + 0.587 * g + 0.114 * b)
    }

    /// Interleaved 8-bit RGB, rounding and clamping to `[0, 255]`.
    pub fn to_rgb8(&self) -> Vec<u8> {
        self.data.iter().flat_map(|p| p.map(|c| (c * 255.0).round().clamp(0.0, 255.0) as u8)).collect()
    }
}

impl Mask {
    /// 8-bit grey: 255 where set, 0 elsewhere.
    pub fn to_gray8(&self) -> Vec<u8> {
        self.data.iter().map(|&m| if m { 255 } else { 0 }).collect()
    }
}

impl GrayImage {
    /// 8-bit grey of values in `[0, 1]` (clamped; 255 = 1).
    pub fn to_unit8(&self) -> Vec<u8> {
        self.data.iter().map(|&v| (v.clamp(0.0, 1.0) * 255.0).round() as u8).collect()
    }

    /// Converts an interleaved 8-bit RGB buffer straight to luma in `[0, 1]`.
    pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> Result<Self, VisionError> {
        Ok(RgbImage::from_rgb8(width, height, rgb)?.to_gray())
    }

    /// Converts an 8-bit grey buffer to `[0, 1]` intensities.
    pub fn from_gray8(width: usize, height: usize, gray: &[u8]) -> Result<Self, VisionError> {
        Self::from_vec(width, height, gray.iter().map(|&c| f32::from(c) / 255.0).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn bilinear_interpolates_a_linear_ramp_exactly() {
        let img = GrayImage::from_fn(8, 6, |x, y| 2.0 * x as f32 + 3.0 * y as f32);
        let v = img.sample(2.25, 3.5).unwrap();
        assert!((v - (4.5 + 10.5)).abs() < 1e-5);
        assert!(img.sample(-0.6, 1.0).is_none());
        assert_eq!(img.sample_clamped(-3.0, 0.0), 0.0);
    }

    #[test]
    fn rgb8_round_trips_and_rejects_bad_lengths() {
        let buf: Vec<u8> = (0..24).map(|i| (i * 10) as u8).collect();
        let img = RgbImage::from_rgb8(4, 2, &buf).unwrap();
        assert_eq!(img.to_rgb8(), buf);
        assert!(RgbImage::from_rgb8(4, 3, &buf).is_err());
        let g = GrayImage::from_rgb8(4, 2, &buf).unwrap();
        assert!((g.get(0, 0) - (0.587 * 10.0 + 0.114 * 20.0) / 255.0).abs() < 1e-6);
    }
}
