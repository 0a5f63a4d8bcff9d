//! Separable filters: box and Gaussian blur, Sobel gradients.
//!
//! Flow estimation needs smoothed images (pyramids, robust residuals) and image gradients (the Lucas–Kanade
//! Hessian), at every pyramid level of two 640×480 frames per request, so the filters are separable,
//! clamp at the border (no dark halo that the flow would try to follow) and run rows in parallel.

use super::image::{GrayImage, Image, Pixel};
use rayon::prelude::*;

/// Convolves rows then columns with the same odd-length symmetric `kernel`, clamping at the border.
pub fn convolve_separable<T: Pixel>(img: &Image<T>, kernel: &[f32]) -> Image<T> {
    let (w, h) = (img.width(), img.height());
    if w == 0 || h == 0 {
        return img.clone();
    }
    let r = (kernel.len() / 2) as isize;
    let mut tmp = vec![T::zero(); w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, out)| {
        let row = img.row(y);
        for (x, o) in out.iter_mut().enumerate() {
            let mut acc = T::zero();
            for (k, &kv) in kernel.iter().enumerate() {
                let xi = (x as isize + k as isize - r).clamp(0, w as isize - 1) as usize;
                acc = acc.add_scaled(row[xi], kv);
            }
            *o = acc;
        }
    });
    let mut out = vec![T::zero(); w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, o)| {
        for (k, &kv) in kernel.iter().enumerate() {
            let yi = (y as isize + k as isize - r).clamp(0, h as isize - 1) as usize;
            let src = &tmp[yi * w..(yi + 1) * w];
            for (d, &s) in o.iter_mut().zip(src) {
                *d = d.add_scaled(s, kv);
            }
        }
    });
    Image::from_vec(w, h, out).expect("same size")
}

/// Mean over a `(2 radius + 1)²` window.
pub fn box_blur<T: Pixel>(img: &Image<T>, radius: usize) -> Image<T> {
    let n = 2 * radius + 1;
    convolve_separable(img, &vec![1.0 / n as f32; n])
}

/// Normalised Gaussian kernel of standard deviation `sigma`, radius `ceil(3 sigma)`.
pub fn gaussian_kernel(sigma: f32) -> Vec<f32> {
    let r = (3.0 * sigma).ceil().max(1.0) as i32;
    let k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f32 / (2.0 * sigma * sigma)).exp()).collect();
    let s: f32 = k.iter().sum();
    k.into_iter().map(|v| v / s).collect()
}

/// Gaussian blur of standard deviation `sigma` pixels (`sigma <= 0` returns a copy).
pub fn gaussian_blur<T: Pixel>(img: &Image<T>, sigma: f32) -> Image<T> {
    if sigma <= 0.0 {
        return img.clone();
    }
    convolve_separable(img, &gaussian_kernel(sigma))
}

/// Sobel gradients `(d/dx, d/dy)`, scaled by 1/8 so that they are intensity change per pixel.
pub fn sobel(img: &GrayImage) -> (GrayImage, GrayImage) {
    let (w, h) = (img.width(), img.height());
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    if w > 0 && h > 0 {
        gx.par_chunks_mut(w).zip(gy.par_chunks_mut(w)).enumerate().for_each(|(y, (ox, oy))| {
            let up = img.row(y.saturating_sub(1));
            let mid = img.row(y);
            let dn = img.row((y + 1).min(h - 1));
            for x in 0..w {
                let l = x.saturating_sub(1);
                let r = (x + 1).min(w - 1);
                ox[x] = ((up[r] - up[l]) + 2.0 * (mid[r] - mid[l]) + (dn[r] - dn[l])) / 8.0;
                oy[x] = ((dn[l] - up[l]) + 2.0 * (dn[x] - up[x]) + (dn[r] - up[r])) / 8.0;
            }
        });
    }
    (Image::from_vec(w, h, gx).expect("same size"), Image::from_vec(w, h, gy).expect("same size"))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blurs_preserve_constants_and_sobel_measures_slope() {
        let c = GrayImage::new(9, 7, 0.25);
        assert!(gaussian_blur(&c, 1.5).data().iter().all(|v| (v - 0.25).abs() < 1e-6));
        assert!(box_blur(&c, 2).data().iter().all(|v| (v - 0.25).abs() < 1e-6));
        let ramp = GrayImage::from_fn(9, 7, |x, y| 0.1 * x as f32 - 0.05 * y as f32);
        let (gx, gy) = sobel(&ramp);
        assert!((gx.get(4, 3) - 0.1).abs() < 1e-6, "{}", gx.get(4, 3));
        assert!((gy.get(4, 3) + 0.05).abs() < 1e-6);
    }

    #[test]
    fn gaussian_kernel_is_normalised_and_symmetric() {
        let k = gaussian_kernel(1.2);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(k.len() % 2, 1);
        assert!((k[0] - k[k.len() - 1]).abs() < 1e-9);
    }
}
