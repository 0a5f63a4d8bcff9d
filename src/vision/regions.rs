//! Stage 4's geometry: connected change regions of a thresholded map.
//!
//! Regions are 8-connected components of the pixels whose score reaches the threshold, labelled by a
//! breadth-first flood fill; each gets its bounding box, area, centroid and a confidence (the largest score
//! inside it: the evidence for the most certain pixel of the region).

use super::image::{GrayImage, Mask};

/// One connected region.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize, utoipa::ToSchema)]
pub struct Region {
    /// Leftmost column.
    pub x: u32,
    /// Topmost row.
    pub y: u32,
    /// Bounding box width, pixels.
    pub width: u32,
    /// Bounding box height, pixels.
    pub height: u32,
    /// Pixels in the region.
    pub area: u32,
    /// Mean column of its pixels.
    pub centroid_x: f64,
    /// Mean row of its pixels.
    pub centroid_y: f64,
    /// Largest score inside it, in `[0, 1]`.
    pub confidence: f64,
}

/// The regions of `score ≥ threshold` with at least `min_area` pixels, largest first, and the mask of the
/// pixels that belong to a kept region.
pub fn regions(score: &GrayImage, threshold: f32, min_area: usize) -> (Vec<Region>, Mask) {
    let (w, h) = (score.width(), score.height());
    let above: Vec<bool> = score.data().iter().map(|&s| s >= threshold).collect();
    let mut label = vec![0u32; w * h];
    let mut kept = Mask::new(w, h, false);
    let mut found = Vec::new();
    let mut queue = Vec::new();
    let mut next = 0u32;
    for start in 0..w * h {
        if !above[start] || label[start] != 0 {
            continue;
        }
        next += 1;
        label[start] = next;
        queue.clear();
        queue.push(start);
        let mut head = 0;
        while head < queue.len() {
            let p = queue[head];
            head += 1;
            let (px, py) = (p % w, p / w);
            for ny in py.saturating_sub(1)..=(py + 1).min(h - 1) {
                for nx in px.saturating_sub(1)..=(px + 1).min(w - 1) {
                    let q = ny * w + nx;
                    if above[q] && label[q] == 0 {
                        label[q] = next;
                        queue.push(q);
                    }
                }
            }
        }
        if queue.len() >= min_area.max(1) {
            found.push(describe(&queue, w, score));
            for &p in &queue {
                kept.data_mut()[p] = true;
            }
        }
    }
    found.sort_by(|a, b| b.area.cmp(&a.area).then(a.y.cmp(&b.y)).then(a.x.cmp(&b.x)));
    (found, kept)
}

fn describe(pixels: &[usize], w: usize, score: &GrayImage) -> Region {
    let (mut x0, mut y0, mut x1, mut y1) = (usize::MAX, usize::MAX, 0, 0);
    let (mut sx, mut sy, mut best) = (0.0, 0.0, 0.0f32);
    for &p in pixels {
        let (x, y) = (p % w, p / w);
        (x0, y0, x1, y1) = (x0.min(x), y0.min(y), x1.max(x), y1.max(y));
        sx += x as f64;
        sy += y as f64;
        best = best.max(score.data()[p]);
    }
    let n = pixels.len() as f64;
    Region {
        x: x0 as u32,
        y: y0 as u32,
        width: (x1 - x0 + 1) as u32,
        height: (y1 - y0 + 1) as u32,
        area: pixels.len() as u32,
        centroid_x: sx / n,
        centroid_y: sy / n,
        confidence: f64::from(best),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_pixels_connect_small_specks_drop_and_boxes_are_tight() {
        let mut score = GrayImage::new(10, 8, 0.0);
        for (x, y, s) in [(1, 1, 0.9), (2, 2, 0.6), (3, 3, 0.7), (8, 6, 0.95)] {
            score.set(x, y, s);
        }
        let (found, mask) = regions(&score, 0.5, 2);
        assert_eq!(found.len(), 1, "{found:?}");
        let r = &found[0];
        assert_eq!((r.x, r.y, r.width, r.height, r.area), (1, 1, 3, 3, 3));
        assert!((r.centroid_x - 2.0).abs() < 1e-9 && (r.confidence - 0.9).abs() < 1e-6);
        assert!(mask.get(2, 2) && !mask.get(8, 6));
        let (all, _) = regions(&score, 0.5, 1);
        assert_eq!(all.len(), 2);
    }
}
