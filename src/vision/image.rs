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

/// Where a bilinear sample reads along one axis: the two neighbouring pixels and the fraction towards the
/// second, for a coordinate clamped to `[0, len − 1]`.
#[derive(Debug, Clone, Copy)]
struct Taps {
    first: usize,
    second: usize,
    fraction: f32,
}

impl Taps {
    #[inline]
    fn at(coordinate: f32, len: usize) -> Self {
        let c = coordinate.clamp(0.0, (len - 1) as f32);
        // Truncation is the floor of the clamped, non-negative coordinate (and 0 for NaN, as before); unlike
        // `f32::floor` it needs no call into libm on the baseline x86-64 target (2 % of a detection's CPU).
        let first = c as usize;
        Self { first, second: (first + 1).min(len - 1), fraction: c - first as f32 }
    }
}

impl<T: Pixel> Image<T> {
    /// Bilinear sample at the continuous point `(x, y)`, clamping to the border (never fails).
    #[inline]
    pub fn sample_clamped(&self, x: f32, y: f32) -> T {
        self.sample_taps(Taps::at(x, self.width), Taps::at(y, self.height))
    }

    #[inline]
    fn sample_taps(&self, x: Taps, y: Taps) -> T {
        let (fx, fy) = (x.fraction, y.fraction);
        let (r0, r1) = (y.first * self.width, y.second * self.width);
        let d = &self.data;
        T::zero()
            .add_scaled(d[r0 + x.first], (1.0 - fx) * (1.0 - fy))
            .add_scaled(d[r0 + x.second], fx * (1.0 - fy))
            .add_scaled(d[r1 + x.first], (1.0 - fx) * fy)
            .add_scaled(d[r1 + x.second], fx * fy)
    }

    /// The image of [`Image::sample_clamped`] at every `(xs[i], ys[j])` (`xs.len() × ys.len()`, rows in
    /// parallel): each axis's neighbours and fractions are found once per column and once per row instead
    /// of once per pixel, which is what resizing and flow upsampling need.
    pub fn sample_grid(&self, xs: &[f32], ys: &[f32]) -> Self
    where
        T: Default,
    {
        let columns: Vec<Taps> = xs.iter().map(|&x| Taps::at(x, self.width)).collect();
        let rows: Vec<Taps> = ys.iter().map(|&y| Taps::at(y, self.height)).collect();
        let mut data = vec![T::default(); xs.len() * ys.len()];
        if !xs.is_empty() {
            data.par_chunks_mut(xs.len()).zip(&rows).for_each(|(out, &y)| {
                for (o, &x) in out.iter_mut().zip(&columns) {
                    *o = self.sample_taps(x, y);
                }
            });
        }
        Self { width: xs.len(), height: ys.len(), data }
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
    /// Bilinear samples of the `width × height` block at `(left, top)` displaced by `u`, row-major into
    /// `out` (`width × height` values), as [`Image::sample_clamped`] gives them.
    ///
    /// The displacement is the same for every pixel of the block, so are its bilinear weights: where the
    /// block and its right and lower neighbours lie inside the image, rows are read directly with the four
    /// weights computed once (DIS's patches and its densification sample this way; per-pixel clamping and
    /// `floor` had been a fifth of stage 1's time); elsewhere each pixel is sampled with clamping.
    pub fn sample_shifted_block(
        &self,
        (left, top): (usize, usize),
        (width, height): (usize, usize),
        u: [f32; 2],
        out: &mut [f32],
    ) {
        let (shift_x, shift_y) = (u[0].floor(), u[1].floor());
        let (x0, y0) = (left as f32 + shift_x, top as f32 + shift_y);
        let inside =
            |origin: f32, extent: usize, len: usize| origin >= 0.0 && origin + extent as f32 <= len as f32 - 1.0;
        if inside(x0, width, self.width) && inside(y0, height, self.height) {
            let (fx, fy) = (u[0] - shift_x, u[1] - shift_y);
            let weights = [(1.0 - fx) * (1.0 - fy), fx * (1.0 - fy), (1.0 - fx) * fy, fx * fy];
            let (x0, y0) = (x0 as usize, y0 as usize);
            for (y, row) in out.chunks_exact_mut(width).enumerate() {
                let upper = &self.row(y0 + y)[x0..=x0 + width];
                let lower = &self.row(y0 + y + 1)[x0..=x0 + width];
                for (x, v) in row.iter_mut().enumerate() {
                    *v = upper[x] * weights[0]
                        + upper[x + 1] * weights[1]
                        + lower[x] * weights[2]
                        + lower[x + 1] * weights[3];
                }
            }
            return;
        }
        for (y, row) in out.chunks_exact_mut(width).enumerate() {
            let sy = (top + y) as f32 + u[1];
            for (x, v) in row.iter_mut().enumerate() {
                *v = self.sample_clamped((left + x) as f32 + u[0], sy);
            }
        }
    }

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
    fn sampling_a_grid_is_sampling_each_of_its_points() {
        let img = RgbImage::from_fn(7, 5, |x, y| [x as f32 * 0.3, (x * y) as f32 * 0.1, ((x + 2 * y) % 3) as f32]);
        let xs = [-1.0, 0.0, 0.25, 2.5, 5.99, 6.0, 9.0, f32::NAN];
        let ys = [-0.5, 1.75, 3.0, 4.0, 4.5];
        let grid = img.sample_grid(&xs, &ys);
        assert_eq!((grid.width(), grid.height()), (xs.len(), ys.len()));
        for (j, &y) in ys.iter().enumerate() {
            for (i, &x) in xs.iter().enumerate() {
                // Bit for bit (a NaN coordinate gives NaN either way).
                let bits = |p: [f32; 3]| p.map(f32::to_bits);
                assert_eq!(bits(grid.get(i, j)), bits(img.sample_clamped(x, y)), "at ({x}, {y})");
            }
        }
        assert_eq!(img.sample_grid(&[], &ys).data().len(), 0);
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
