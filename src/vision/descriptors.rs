//! Dense patch descriptors on a regular grid, as the patch-descriptor model
//! returns them, and their compact storage form.
//!
//! Reference descriptors are computed once, at registration, and kept as blobs
//! (DESIGN §2 stage 2), so their encoding is a stable format: the magic
//! `CDD1`, then rows, columns, dimension and stride as little-endian `u32`,
//! then `rows · columns · dim` IEEE half floats, cell-major (all `dim` values
//! of cell (0,0), then cell (0,1), ...). Half precision keeps a 30×40×128
//! grid at 300 KiB; descriptors are unit vectors, so the rounding error
//! (≤ 2⁻¹¹ relative) does not change which neighbour is nearest in practice.

use half::f16;
use half::slice::{HalfBitsSliceExt, HalfFloatSliceExt};

use super::VisionError;

const MAGIC: &[u8; 4] = b"CDD1";
const HEADER_BYTES: usize = 4 + 4 * 4;

/// A grid of `rows × cols` descriptors of `dim` values each, cell-major.
#[derive(Debug, Clone, PartialEq)]
pub struct DescriptorGrid {
    rows: usize,
    cols: usize,
    dim: usize,
    /// Pixels between cell centres of the image the grid describes.
    stride: usize,
    data: Vec<f32>,
}

impl DescriptorGrid {
    /// Wraps cell-major values.
    pub fn new(rows: usize, cols: usize, dim: usize, stride: usize, data: Vec<f32>) -> Result<Self, VisionError> {
        let expected = rows * cols * dim;
        if data.len() != expected || stride == 0 {
            return Err(VisionError::BufferSize { expected, got: data.len() });
        }
        Ok(Self { rows, cols, dim, stride, data })
    }

    /// Converts a channel-major `[dim, rows, cols]` tensor (a model's NCHW output for one image).
    pub fn from_channel_major(
        rows: usize,
        cols: usize,
        dim: usize,
        stride: usize,
        chw: &[f32],
    ) -> Result<Self, VisionError> {
        let expected = rows * cols * dim;
        if chw.len() != expected {
            return Err(VisionError::BufferSize { expected, got: chw.len() });
        }
        let cells = rows * cols;
        let mut data = vec![0.0; expected];
        for (cell, out) in data.chunks_exact_mut(dim).enumerate() {
            for (d, value) in out.iter_mut().enumerate() {
                *value = chw[d * cells + cell];
            }
        }
        Self::new(rows, cols, dim, stride, data)
    }

    /// Grid rows.
    pub fn rows(&self) -> usize {
        self.rows
    }

    /// Grid columns.
    pub fn cols(&self) -> usize {
        self.cols
    }

    /// Values per descriptor.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Number of cells.
    pub fn len(&self) -> usize {
        self.rows * self.cols
    }

    /// Whether the grid has no cells.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// All values, cell-major.
    pub fn as_slice(&self) -> &[f32] {
        &self.data
    }

    /// The descriptor of cell `index` (row-major).
    pub fn cell(&self, index: usize) -> &[f32] {
        &self.data[index * self.dim..(index + 1) * self.dim]
    }

    /// Centre of cell `index` in pixels of the described image.
    pub fn centre(&self, index: usize) -> [f64; 2] {
        let (row, col) = (index / self.cols, index % self.cols);
        let half = self.stride as f64 / 2.0;
        [(col * self.stride) as f64 + half, (row * self.stride) as f64 + half]
    }

    /// The inverse of [`DescriptorGrid::centre`]: where pixel `p` lies in grid coordinates (`[column, row]`,
    /// cell centres at integers).
    pub fn grid_position(&self, p: [f64; 2]) -> [f64; 2] {
        let (stride, half) = (self.stride as f64, self.stride as f64 / 2.0);
        [(p[0] - half) / stride, (p[1] - half) / stride]
    }

    /// Whether two grids can be matched against each other.
    pub fn same_layout(&self, other: &Self) -> bool {
        (self.rows, self.cols, self.dim, self.stride) == (other.rows, other.cols, other.dim, other.stride)
    }

    /// The storage form (see the module docs).
    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_BYTES + self.data.len() * 2);
        out.extend_from_slice(MAGIC);
        for value in [self.rows, self.cols, self.dim, self.stride] {
            out.extend_from_slice(&(value as u32).to_le_bytes());
        }
        for &value in &self.data {
            out.extend_from_slice(&f16::from_f32(value).to_le_bytes());
        }
        out
    }

    /// Reads the storage form back; `None` when the bytes are not one.
    pub fn decode(bytes: &[u8]) -> Option<Self> {
        if bytes.len() < HEADER_BYTES || &bytes[..4] != MAGIC {
            return None;
        }
        let field = |i: usize| u32::from_le_bytes(bytes[4 + 4 * i..8 + 4 * i].try_into().expect("4 bytes")) as usize;
        let (rows, cols, dim, stride) = (field(0), field(1), field(2), field(3));
        let values = &bytes[HEADER_BYTES..];
        if values.len() != rows.checked_mul(cols)?.checked_mul(dim)?.checked_mul(2)? {
            return None;
        }
        // Slice conversion: vectorised where the CPU converts halves (F16C), 21 grids per detection.
        let bits: Vec<u16> = values.chunks_exact(2).map(|b| u16::from_le_bytes([b[0], b[1]])).collect();
        let mut data = vec![0.0f32; bits.len()];
        bits.reinterpret_cast::<f16>().convert_to_f32_slice(&mut data);
        Self::new(rows, cols, dim, stride, data).ok()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_major_is_transposed_and_storage_round_trips() {
        // dim 2, 1×3 grid: channel 0 = [1,2,3], channel 1 = [4,5,6].
        let grid = DescriptorGrid::from_channel_major(1, 3, 2, 16, &[1.0, 2.0, 3.0, 4.0, 5.0, 6.0]).unwrap();
        assert_eq!(grid.cell(1), &[2.0, 5.0]);
        assert_eq!(grid.centre(2), [40.0, 8.0]);
        assert_eq!(grid.grid_position([40.0, 8.0]), [2.0, 0.0]);
        let back = DescriptorGrid::decode(&grid.encode()).unwrap();
        assert_eq!(back, grid);
        let mut truncated = grid.encode();
        truncated.pop();
        assert!(DescriptorGrid::decode(&truncated).is_none());
        assert!(DescriptorGrid::decode(b"nope").is_none());
    }

    #[test]
    fn decoding_rounds_each_value_to_the_nearest_half() {
        let data: Vec<f32> = (0..3 * 5 * 16).map(|i| ((i as f32) * 0.618_034).sin() * 0.3).collect();
        let grid = DescriptorGrid::new(3, 5, 16, 16, data.clone()).unwrap();
        let back = DescriptorGrid::decode(&grid.encode()).unwrap();
        for (got, want) in back.as_slice().iter().zip(&data) {
            assert_eq!(*got, f16::from_f32(*want).to_f32());
        }
    }
}
