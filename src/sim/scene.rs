//! Scene geometry and ray casting.
//!
//! Everything is analytic: a room shell (the inside of an axis-aligned box: floor, walls, ceiling),
//! axis-aligned boxes and vertical cylinders. This is enough for shelves, desks, doors and small items, and
//! lets a ray be intersected in a few dozen flops; a bounding volume hierarchy (module `bvh`) limits
//! each ray to the few objects near it.

use super::bvh::Bvh;
use super::math::{Vec3, fmax, fmin};
use super::texture::Material;

/// Identity of the floor surface in hit keys.
pub const KEY_FLOOR: u32 = 1;
/// Identity of the ceiling surface in hit keys.
pub const KEY_CEILING: u32 = 2;
/// Identity of the walls in hit keys.
pub const KEY_WALL: u32 = 3;
/// First key available to objects; object keys are stable across scene states, so a moved object keeps it.
pub const FIRST_OBJECT_KEY: u32 = 16;

/// Analytic shape of an object.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Shape {
    /// Axis-aligned box between two corners.
    Box {
        /// Minimum corner.
        min: Vec3,
        /// Maximum corner.
        max: Vec3,
    },
    /// Vertical cylinder with axis through `(x, y)`.
    Cylinder {
        /// Axis position x.
        x: f32,
        /// Axis position y.
        y: f32,
        /// Radius, metres.
        r: f32,
        /// Bottom height.
        z0: f32,
        /// Top height.
        z1: f32,
    },
}

impl Shape {
    /// Axis-aligned bounding box `(min, max)`.
    pub fn bounds(&self) -> (Vec3, Vec3) {
        match *self {
            Shape::Box { min, max } => (min, max),
            Shape::Cylinder { x, y, r, z0, z1 } => (Vec3::new(x - r, y - r, z0), Vec3::new(x + r, y + r, z1)),
        }
    }

    /// The same shape moved by `d`.
    pub fn translated(&self, d: Vec3) -> Shape {
        match *self {
            Shape::Box { min, max } => Shape::Box { min: min + d, max: max + d },
            Shape::Cylinder { x, y, r, z0, z1 } => {
                Shape::Cylinder { x: x + d.x, y: y + d.y, r, z0: z0 + d.z, z1: z1 + d.z }
            }
        }
    }
}

/// A solid object with an appearance and a stable identity.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Object {
    /// Geometry.
    pub shape: Shape,
    /// Appearance.
    pub material: Material,
    /// Stable identity (≥ [`FIRST_OBJECT_KEY`]).
    pub key: u32,
}

/// The room shell: the inside of an axis-aligned box.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Room {
    /// Minimum corner (floor at `min.z = 0`).
    pub min: Vec3,
    /// Maximum corner (ceiling at `max.z`).
    pub max: Vec3,
    /// Floor material.
    pub floor: Material,
    /// Wall material.
    pub wall: Material,
    /// Ceiling material.
    pub ceiling: Material,
}

/// The nearest surface along a ray.
#[derive(Debug, Clone, Copy)]
pub struct Hit {
    /// Ray parameter (camera depth for camera rays).
    pub t: f32,
    /// Surface identity: a `KEY_*` constant for the room or the object's key.
    pub key: u32,
    /// Index of the object in [`Scene::objects`], or `u32::MAX` for the room.
    pub obj: u32,
    /// Unit outward normal.
    pub normal: Vec3,
}

/// A scene state: room, objects and lamp positions, with a bounding volume hierarchy for ray casting.
#[derive(Debug, Clone)]
pub struct Scene {
    /// Room shell.
    pub room: Room,
    /// Objects.
    pub objects: Vec<Object>,
    /// Ceiling lamp positions (point lights).
    pub lamps: Vec<Vec3>,
    bvh: Bvh,
}

impl Scene {
    /// Builds a scene and its ray-casting hierarchy.
    pub fn new(room: Room, objects: Vec<Object>, lamps: Vec<Vec3>) -> Self {
        let bvh = Bvh::new(&objects);
        Self { room, objects, lamps, bvh }
    }

    /// Material of the surface that was hit.
    pub fn material(&self, hit: &Hit) -> &Material {
        match hit.key {
            KEY_FLOOR => &self.room.floor,
            KEY_CEILING => &self.room.ceiling,
            KEY_WALL => &self.room.wall,
            _ => &self.objects[hit.obj as usize].material,
        }
    }

    /// Nearest hit along `o + d t`, `t > 0`; `o` must lie inside the room.
    pub fn intersect(&self, o: Vec3, d: Vec3) -> Hit {
        let mut best = self.room_hit(o, d);
        self.bvh.intersect(&self.objects, o, d, &mut best);
        best
    }

    fn room_hit(&self, o: Vec3, d: Vec3) -> Hit {
        let r = &self.room;
        // Exit distance through each pair of walls; the inside of a box is left through the nearest.
        let exit = |o: f32, d: f32, lo: f32, hi: f32| {
            if d > 0.0 {
                (hi - o) / d
            } else if d < 0.0 {
                (lo - o) / d
            } else {
                f32::INFINITY
            }
        };
        let tx = exit(o.x, d.x, r.min.x, r.max.x);
        let ty = exit(o.y, d.y, r.min.y, r.max.y);
        let tz = exit(o.z, d.z, r.min.z, r.max.z);
        let (t, key, normal) = if tz <= tx && tz <= ty {
            if d.z > 0.0 {
                (tz, KEY_CEILING, Vec3::new(0.0, 0.0, -1.0))
            } else {
                (tz, KEY_FLOOR, Vec3::new(0.0, 0.0, 1.0))
            }
        } else if tx <= ty {
            (tx, KEY_WALL, Vec3::new(-d.x.signum(), 0.0, 0.0))
        } else {
            (ty, KEY_WALL, Vec3::new(0.0, -d.y.signum(), 0.0))
        };
        Hit { t, key, obj: u32::MAX, normal }
    }
}

/// Entry distance and outward normal of a ray hitting a shape from outside.
#[inline]
pub(crate) fn intersect_shape(shape: &Shape, o: Vec3, d: Vec3, inv: Vec3) -> Option<(f32, Vec3)> {
    const EPS: f32 = 1e-4;
    match *shape {
        Shape::Box { min, max } => {
            let (ax, bx) = ((min.x - o.x) * inv.x, (max.x - o.x) * inv.x);
            let (ay, by) = ((min.y - o.y) * inv.y, (max.y - o.y) * inv.y);
            let (az, bz) = ((min.z - o.z) * inv.z, (max.z - o.z) * inv.z);
            let (nx, ny, nz) = (fmin(ax, bx), fmin(ay, by), fmin(az, bz));
            let t0 = fmax(fmax(nx, ny), nz);
            let t1 = fmin(fmin(fmax(ax, bx), fmax(ay, by)), fmax(az, bz));
            if t0 > t1 || t0 <= EPS {
                return None;
            }
            let n = if t0 == nx {
                Vec3::new(-d.x.signum(), 0.0, 0.0)
            } else if t0 == ny {
                Vec3::new(0.0, -d.y.signum(), 0.0)
            } else {
                Vec3::new(0.0, 0.0, -d.z.signum())
            };
            Some((t0, n))
        }
        Shape::Cylinder { x, y, r, z0, z1 } => {
            let (px, py) = (o.x - x, o.y - y);
            let a = d.x * d.x + d.y * d.y;
            let mut best: Option<(f32, Vec3)> = None;
            if a > 1e-12 {
                let b = px * d.x + py * d.y;
                let c = px * px + py * py - r * r;
                let disc = b * b - a * c;
                if disc >= 0.0 {
                    let t = (-b - disc.sqrt()) / a;
                    let z = o.z + d.z * t;
                    if t > EPS && z >= z0 && z <= z1 {
                        let n = Vec3::new((px + d.x * t) / r, (py + d.y * t) / r, 0.0);
                        best = Some((t, n));
                    }
                }
            }
            // Caps: the top one when looking down, the bottom one when looking up.
            let (zc, nz) = if d.z < 0.0 { (z1, 1.0) } else { (z0, -1.0) };
            if d.z.abs() > 1e-12 && (o.z - zc) * nz > 0.0 {
                let t = (zc - o.z) * inv.z;
                let (qx, qy) = (px + d.x * t, py + d.y * t);
                if t > EPS && qx * qx + qy * qy <= r * r && best.is_none_or(|(bt, _)| t < bt) {
                    best = Some((t, Vec3::new(0.0, 0.0, nz)));
                }
            }
            best
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn room() -> Room {
        let m = Material::solid(Vec3::splat(0.5));
        Room { min: Vec3::new(0.0, 0.0, 0.0), max: Vec3::new(10.0, 6.0, 3.0), floor: m, wall: m, ceiling: m }
    }

    #[test]
    fn hierarchy_cast_matches_brute_force() {
        let mut objects = Vec::new();
        for i in 0..40u32 {
            let x = 0.5 + (i % 8) as f32 * 1.2;
            let y = 0.5 + (i / 8) as f32 * 1.1;
            let shape = if i % 3 == 0 {
                Shape::Cylinder { x, y, r: 0.2, z0: 0.0, z1: 0.3 + 0.05 * i as f32 }
            } else {
                Shape::Box {
                    min: Vec3::new(x - 0.3, y - 0.2, 0.1 * (i % 4) as f32),
                    max: Vec3::new(x + 0.3, y + 0.2, 0.5 + 0.04 * i as f32),
                }
            };
            objects.push(Object { shape, material: Material::solid(Vec3::splat(0.3)), key: FIRST_OBJECT_KEY + i });
        }
        let scene = Scene::new(room(), objects.clone(), vec![]);
        let o = Vec3::new(5.1, 3.05, 1.2);
        for k in 0..500 {
            let a = k as f32 * 0.0377;
            let d = Vec3::new(a.cos(), a.sin(), -0.05 - 0.001 * k as f32);
            let h = scene.intersect(o, d);
            let inv = Vec3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
            let brute = objects
                .iter()
                .filter_map(|obj| intersect_shape(&obj.shape, o, d, inv).map(|(t, _)| (t, obj.key)))
                .fold((scene.room_hit(o, d).t, 0), |a, b| if b.0 < a.0 { b } else { a });
            assert!((h.t - brute.0).abs() < 1e-4, "ray {k}");
            if brute.1 != 0 {
                assert_eq!(h.key, brute.1, "ray {k}");
            }
        }
    }
}
