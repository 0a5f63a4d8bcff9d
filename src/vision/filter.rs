//! Separable filters: box and Gaussian blur, Sobel gradients.
//!
//! Flow estimation needs smoothed images (pyramids, robust residuals) and image gradients (the Lucas–Kanade
//! Hessian), at every pyramid level of two 640×480 frames per request, so the filters are separable,
//! clamp at the border (no dark halo that the flow would try to follow) and run rows in parallel.

use super::image::{GrayImage, Image, Pixel};
use rayon::prelude::*;

/// Convolves rows then columns with the same odd-length symmetric `kernel`, clamping at the border.
pub fn convolve_separable<T: Pixel>(img: &Image<T>, kernel: &[f32]) -> Image<T> {
    convolve_separable_every(img, kernel, 1)
}

/// [`convolve_separable`], keeping only every `step`-th pixel of every `step`-th row
/// (`ceil(w / step) × ceil(h / step)`, pixel `(x, y)` from `(step x, step y)`): a pyramid level computes
/// only the pixels it keeps, each exactly as the full convolution would.
pub fn convolve_separable_every<T: Pixel>(img: &Image<T>, kernel: &[f32], step: usize) -> Image<T> {
    assert!(step > 0, "a step of at least one pixel");
    let (w, h) = (img.width(), img.height());
    let (out_w, out_h) = (w.div_ceil(step), h.div_ceil(step));
    if w == 0 || h == 0 {
        return Image::from_vec(out_w, out_h, Vec::new()).expect("empty");
    }
    let r = kernel.len() / 2;
    let mut tmp = vec![T::zero(); out_w * h];
    tmp.par_chunks_mut(out_w).enumerate().for_each(|(y, out)| convolve_row(img.row(y), kernel, step, out));
    let mut out = vec![T::zero(); out_w * out_h];
    out.par_chunks_mut(out_w).enumerate().for_each(|(y, o)| {
        for (k, &kv) in kernel.iter().enumerate() {
            let yi = (step * y + k).saturating_sub(r).min(h - 1);
            let src = &tmp[yi * out_w..(yi + 1) * out_w];
            for (d, &s) in o.iter_mut().zip(src) {
                *d = d.add_scaled(s, kv);
            }
        }
    });
    Image::from_vec(out_w, out_h, out).expect("same size")
}

/// One row of [`convolve_separable_every`]: `out[x]` is the kernel centred on `row[step x]`. Pixels whose
/// taps all lie inside the row are summed tap by tap over the whole run (a loop the compiler vectorises),
/// the few at the ends with clamped taps; both add the taps in kernel order, so the sums are identical.
fn convolve_row<T: Pixel>(row: &[T], kernel: &[f32], step: usize, out: &mut [T]) {
    let (w, r) = (row.len(), kernel.len() / 2);
    let clamped = |x: usize| {
        kernel
            .iter()
            .enumerate()
            .fold(T::zero(), |acc, (k, &kv)| acc.add_scaled(row[(x + k).saturating_sub(r).min(w - 1)], kv))
    };
    // Outputs x with r ≤ step x and step x + r < w.
    let first = r.div_ceil(step).min(out.len());
    let end = if w > r { ((w - r - 1) / step + 1).clamp(first, out.len()) } else { first };
    for (x, o) in out.iter_mut().enumerate().filter(|(x, _)| !(first..end).contains(x)) {
        *o = clamped(step * x);
    }
    let inner = &mut out[first..end];
    if inner.is_empty() {
        return;
    }
    for (k, &kv) in kernel.iter().enumerate() {
        let taps = &row[step * first + k - r..];
        if step == 1 {
            inner.iter_mut().zip(taps).for_each(|(o, &v)| *o = o.add_scaled(v, kv));
        } else {
            inner.iter_mut().zip(taps.iter().step_by(step)).for_each(|(o, &v)| *o = o.add_scaled(v, kv));
        }
    }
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

    /// Rows then columns, every tap clamped, summed in kernel order: the definition the fast paths keep.
    fn clamped_convolution(img: &GrayImage, kernel: &[f32]) -> GrayImage {
        let (w, h, r) = (img.width() as isize, img.height() as isize, kernel.len() as isize / 2);
        let tap = |i: isize, k: usize, len: isize| (i + k as isize - r).clamp(0, len - 1) as usize;
        let rows = GrayImage::from_fn(img.width(), img.height(), |x, y| {
            kernel.iter().enumerate().fold(0.0, |acc, (k, &kv)| acc + img.get(tap(x as isize, k, w), y) * kv)
        });
        GrayImage::from_fn(img.width(), img.height(), |x, y| {
            kernel.iter().enumerate().fold(0.0, |acc, (k, &kv)| acc + rows.get(x, tap(y as isize, k, h)) * kv)
        })
    }

    #[test]
    fn the_convolution_and_its_subsampled_form_are_exactly_the_clamped_definition() {
        let texture = |x: usize, y: usize| ((x * 37 + y * 91) % 23) as f32 / 23.0 + 0.01 * x as f32;
        for (w, h) in [(1, 1), (2, 3), (4, 5), (7, 2), (9, 8), (64, 33), (65, 34)] {
            let img = GrayImage::from_fn(w, h, texture);
            for kernel in [gaussian_kernel(0.8), vec![1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0]] {
                let full = clamped_convolution(&img, &kernel);
                assert_eq!(convolve_separable(&img, &kernel).data(), full.data(), "{w}×{h}, {} taps", kernel.len());
                let half = convolve_separable_every(&img, &kernel, 2);
                assert_eq!((half.width(), half.height()), (w.div_ceil(2), h.div_ceil(2)));
                let kept = GrayImage::from_fn(half.width(), half.height(), |x, y| full.get(2 * x, 2 * y));
                assert_eq!(half.data(), kept.data(), "{w}×{h}, {} taps, every second pixel", kernel.len());
            }
        }
    }

    #[test]
    fn gaussian_kernel_is_normalised_and_symmetric() {
        let k = gaussian_kernel(1.2);
        assert!((k.iter().sum::<f32>() - 1.0).abs() < 1e-6);
        assert_eq!(k.len() % 2, 1);
        assert!((k[0] - k[k.len() - 1]).abs() < 1e-9);
    }
}
