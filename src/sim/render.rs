//! The ray caster: shading, adaptive anti-aliasing and sensor noise.
//!
//! One primary ray per pixel centre gives colour, depth and the identity (key) of the visible surface. A
//! second pass supersamples only the pixels whose key or colour differs from a neighbour (object edges,
//! grout lines), which is where aliasing shows, so anti-aliasing costs a fraction of full supersampling.
//! Lighting is ambient + one directional term + unshadowed ceiling lamps. There are deliberately no cast
//! shadows or reflections: a changed object then alters exactly the pixels where it (or what it used to
//! hide) is visible, so the ground-truth mask is exact. Rows render in parallel with rayon; every value is a
//! pure function of the pixel, so the bytes do not depend on the thread count.

use super::camera::{Camera, CameraFrame, Pose2};
use super::math::Vec3;
use super::rng::{hash_normal, hash2};
use super::scene::{Hit, Scene};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

/// Illumination of one run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Lighting {
    /// Ambient radiance (linear RGB).
    pub ambient: [f32; 3],
    /// Unit direction towards the directional light (map frame, z up).
    pub sun_dir: [f32; 3],
    /// Directional radiance (linear RGB).
    pub sun: [f32; 3],
    /// Radiance of each ceiling lamp at 1 m (linear RGB).
    pub lamp: [f32; 3],
    /// Exposure multiplier applied before tone mapping.
    pub exposure: f32,
}

/// Camera sensor imperfections of one run.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Sensor {
    /// Standard deviation of additive per-pixel noise, in 8-bit levels.
    pub noise_std: f32,
    /// Per-channel gain (white balance error).
    pub gain: [f32; 3],
    /// Seed of the noise pattern (mixed with the frame number by the caller).
    pub seed: u64,
}

/// One rendered view.
#[derive(Debug, Clone)]
pub struct RenderedFrame {
    /// Width in pixels.
    pub width: u32,
    /// Height in pixels.
    pub height: u32,
    /// Interleaved 8-bit sRGB-like colour, row-major.
    pub rgb: Vec<u8>,
    /// Camera depth (z) in metres at each pixel centre.
    pub depth: Vec<f32>,
    /// Key of the surface visible at each pixel centre.
    pub keys: Vec<u32>,
}

/// Sub-pixel offsets of the extra anti-aliasing samples: with the centre sample, four samples per edge
/// pixel (three around the centre at 120° steps, radius 0.35 px).
const AA_OFFSETS: [(f32, f32); 3] = [(0.0, -0.35), (-0.303, 0.175), (0.303, 0.175)];
/// Colour difference (sum over channels, display scale) that triggers supersampling.
const AA_CONTRAST: f32 = 0.25;
/// Squared reach of a ceiling lamp, m².
const LAMP_RANGE2: f32 = 36.0;

struct Shader<'a> {
    scene: &'a Scene,
    frame: CameraFrame,
    light: Lighting,
}

impl Shader<'_> {
    /// Display-scale colour (0..1, before sensor effects) of the ray through `(u, v)`, and its hit.
    #[inline]
    fn sample(&self, u: f32, v: f32) -> (Vec3, Hit) {
        let d = self.frame.ray_dir(u, v);
        let hit = self.scene.intersect(self.frame.origin, d);
        let p = self.frame.origin + d * hit.t;
        let n = hit.normal;
        let axis = if n.z.abs() > 0.5 {
            2
        } else if n.x.abs() > 0.5 {
            0
        } else {
            1
        };
        // Objects are textured in their own frame, so a moved object carries its pattern along.
        let (tex_p, rel_z) = if hit.obj == u32::MAX {
            (p, 0.0)
        } else {
            let (lo, hi) = self.scene.objects[hit.obj as usize].shape.bounds();
            (p - lo, (p.z - lo.z) / (hi.z - lo.z).max(1e-6))
        };
        let albedo = self.scene.material(&hit).albedo(tex_p, axis, rel_z);
        let l = &self.light;
        let sun_dir = Vec3::from(l.sun_dir);
        let mut e = Vec3::from(l.ambient) + Vec3::from(l.sun) * n.dot(sun_dir).max(0.0);
        let lamp = Vec3::from(l.lamp);
        for &q in &self.scene.lamps {
            let to = q - p;
            let d2 = to.dot(to);
            let facing = n.dot(to);
            if d2 < LAMP_RANGE2 && facing > 0.0 {
                // Inverse-square falloff, windowed to zero at the lamp's range so far lamps cost nothing.
                let window = 1.0 - d2 * (1.0 / LAMP_RANGE2);
                e = e + lamp * (facing * window * window / (d2.sqrt() * (1.0 + d2)));
            }
        }
        let c = albedo.mul_elem(e) * l.exposure;
        // Cheap tone curve: gamma 2 with a soft shoulder.
        let tone = |x: f32| (x / (1.0 + 0.25 * x)).max(0.0).sqrt().min(1.0);
        (Vec3::new(tone(c.x), tone(c.y), tone(c.z)), hit)
    }
}

/// Renders colour, depth and keys of `scene` from `pose`. With `anti_alias`, edge pixels are supersampled;
/// with a `sensor`, gain and noise are applied (`frame_tag` decorrelates the noise between frames).
pub fn render(
    scene: &Scene,
    camera: &Camera,
    pose: Pose2,
    light: &Lighting,
    anti_alias: bool,
    sensor: Option<(&Sensor, u64)>,
) -> RenderedFrame {
    let (w, h) = (camera.intrinsics.width as usize, camera.intrinsics.height as usize);
    let shader = Shader { scene, frame: camera.frame(pose), light: *light };
    let mut color = vec![Vec3::default(); w * h];
    let mut depth = vec![0f32; w * h];
    let mut keys = vec![0u32; w * h];
    color.par_chunks_mut(w).zip(depth.par_chunks_mut(w)).zip(keys.par_chunks_mut(w)).enumerate().for_each(
        |(j, ((crow, drow), krow))| {
            for i in 0..w {
                let (c, hit) = shader.sample(i as f32 + 0.5, j as f32 + 0.5);
                crow[i] = c;
                drow[i] = hit.t;
                krow[i] = hit.key;
            }
        },
    );
    let mut rgb = vec![0u8; w * h * 3];
    rgb.par_chunks_mut(w * 3).enumerate().for_each(|(j, row)| {
        for i in 0..w {
            let idx = j * w + i;
            let mut c = color[idx];
            if anti_alias && needs_aa(&color, &keys, w, h, i, j) {
                for (du, dv) in AA_OFFSETS {
                    c = c + shader.sample(i as f32 + 0.5 + du, j as f32 + 0.5 + dv).0;
                }
                c = c * (1.0 / (1 + AA_OFFSETS.len()) as f32);
            }
            for (ch, value) in [c.x, c.y, c.z].into_iter().enumerate() {
                let mut level = value * 255.0;
                if let Some((s, tag)) = sensor {
                    let hsh = hash2(hash2(s.seed, tag), (idx * 3 + ch) as u64);
                    level = level * s.gain[ch] + s.noise_std * hash_normal(hsh);
                }
                row[i * 3 + ch] = level.round().clamp(0.0, 255.0) as u8;
            }
        }
    });
    RenderedFrame { width: w as u32, height: h as u32, rgb, depth, keys }
}

/// Keys and depth only (no shading): what is visible from `pose`. Used for the reference-state view of live
/// frames.
pub fn render_keys(scene: &Scene, camera: &Camera, pose: Pose2) -> (Vec<u32>, Vec<f32>) {
    let (w, h) = (camera.intrinsics.width as usize, camera.intrinsics.height as usize);
    let frame = camera.frame(pose);
    let mut keys = vec![0u32; w * h];
    let mut depth = vec![0f32; w * h];
    keys.par_chunks_mut(w).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(j, (krow, drow))| {
        for i in 0..w {
            let hit = scene.intersect(frame.origin, frame.ray_dir(i as f32 + 0.5, j as f32 + 0.5));
            krow[i] = hit.key;
            drow[i] = hit.t;
        }
    });
    (keys, depth)
}

fn needs_aa(color: &[Vec3], keys: &[u32], w: usize, h: usize, i: usize, j: usize) -> bool {
    let idx = j * w + i;
    let (k, c) = (keys[idx], color[idx]);
    let check = |n: usize| {
        let d = color[n] - c;
        keys[n] != k || d.x.abs() + d.y.abs() + d.z.abs() > AA_CONTRAST
    };
    (i > 0 && check(idx - 1))
        || (i + 1 < w && check(idx + 1))
        || (j > 0 && check(idx - w))
        || (j + 1 < h && check(idx + w))
}
