//! The four site domains of the paper and the shared site-building tools.
//!
//! A [`Site`] is a reference-state world: the room shell, fixed furniture, movable small objects
//! ("clutter", the candidates for removal and moves), surfaces where new small objects can appear
//! ([`Slot`]s), ceiling lamps and the robot's reference path. Each domain's generator is parametrised by a
//! seed, so one domain yields many distinct sites (dimensions, textures, colours, furniture layout).

mod flooring;
mod hallway;
mod office;
mod store;

use super::math::Vec3;
use super::rng::Rng;
use super::scene::{FIRST_OBJECT_KEY, Object, Room, Scene, Shape};
use super::texture::{Material, Texture};
use serde::{Deserialize, Serialize};

/// The environments of the paper's data set.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Domain {
    /// An open room with a plain patterned floor and few objects (the simplest background).
    Flooring,
    /// Narrow aisles between shelves crowded with small colourful items.
    Store,
    /// Desks, chairs, cabinets and clutter.
    Office,
    /// A long corridor with doors and repetitive texture.
    Hallway,
}

impl Domain {
    /// All domains in a fixed order.
    pub const ALL: [Domain; 4] = [Domain::Flooring, Domain::Store, Domain::Office, Domain::Hallway];

    /// Lower-case name used in paths and the manifest.
    pub fn name(self) -> &'static str {
        match self {
            Domain::Flooring => "flooring",
            Domain::Store => "store",
            Domain::Office => "office",
            Domain::Hallway => "hallway",
        }
    }
}

/// A horizontal rectangle at height `z` on which small objects may stand.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Slot {
    /// Minimum corner (x, y).
    pub min: (f32, f32),
    /// Maximum corner (x, y).
    pub max: (f32, f32),
    /// Height of the supporting surface.
    pub z: f32,
    /// Free height above the surface.
    pub clearance: f32,
}

/// A generated site in its reference state.
#[derive(Debug, Clone)]
pub struct Site {
    /// Which domain generated it.
    pub domain: Domain,
    /// Room shell.
    pub room: Room,
    /// Furniture that never changes.
    pub fixed: Vec<Object>,
    /// Small movable objects present in the reference state.
    pub clutter: Vec<Object>,
    /// Where small objects may be placed.
    pub slots: Vec<Slot>,
    /// Ceiling lamp positions.
    pub lamps: Vec<Vec3>,
    /// Reference path waypoints (x, y) in the map frame.
    pub path: Vec<(f32, f32)>,
    /// Base lamp radiance (domains differ in how much they rely on ceiling lights).
    pub lamp_power: f32,
    /// Next unused object key.
    pub next_key: u32,
}

impl Site {
    /// Generates a site of `domain` from `seed`.
    pub fn generate(domain: Domain, seed: u64) -> Site {
        let mut rng = Rng::new(seed ^ (domain as u64) << 56);
        match domain {
            Domain::Flooring => flooring::build(&mut rng),
            Domain::Store => store::build(&mut rng),
            Domain::Office => office::build(&mut rng),
            Domain::Hallway => hallway::build(&mut rng),
        }
    }

    /// The scene with the given movable objects (the reference clutter, or a changed version of it).
    pub fn scene_with(&self, clutter: &[Object]) -> Scene {
        let mut objects = self.fixed.clone();
        objects.extend_from_slice(clutter);
        Scene::new(self.room, objects, self.lamps.clone())
    }

    /// Distance in the floor plane from `(x, y)` to the reference path.
    pub fn path_distance(&self, x: f32, y: f32) -> f32 {
        self.path.windows(2).map(|w| segment_distance((x, y), w[0], w[1])).fold(f32::INFINITY, f32::min)
    }

    /// Whether `shape` fits: inside the room, clear of fixed furniture and of `others`, and at least
    /// `path_clearance` metres from the reference path in the floor plane.
    pub fn fits(&self, shape: &Shape, others: &[Object], path_clearance: f32) -> bool {
        let (lo, hi) = shape.bounds();
        let r = &self.room;
        let inside = lo.x > r.min.x && lo.y > r.min.y && hi.x < r.max.x && hi.y < r.max.y;
        let cx = 0.5 * (lo.x + hi.x);
        let cy = 0.5 * (lo.y + hi.y);
        let half = 0.5 * (hi.x - lo.x).max(hi.y - lo.y);
        inside
            && self.path_distance(cx, cy) - half >= path_clearance
            && self.fixed.iter().chain(others).all(|o| !overlaps(shape, &o.shape))
    }

    /// A random small object (boxes and cylinders, largest extent 5–30 cm, saturated colours) standing at
    /// `(x, y, z)`, at most `max_h` tall, with a fresh key.
    pub fn small_object(&mut self, rng: &mut Rng, x: f32, y: f32, z: f32, max_h: f32) -> Object {
        let key = self.next_key;
        self.next_key += 1;
        small_object(rng, x, y, z, max_h, key)
    }
}

/// Builds a [`Site`]: collects objects and hands out keys.
pub(crate) struct SiteBuilder {
    pub site: Site,
}

impl SiteBuilder {
    pub fn new(domain: Domain, room: Room, lamp_power: f32) -> Self {
        Self {
            site: Site {
                domain,
                room,
                fixed: Vec::new(),
                clutter: Vec::new(),
                slots: Vec::new(),
                lamps: Vec::new(),
                path: Vec::new(),
                lamp_power,
                next_key: FIRST_OBJECT_KEY,
            },
        }
    }

    /// Adds a fixed box between two corners.
    pub fn fixed_box(&mut self, min: Vec3, max: Vec3, material: Material) {
        let key = self.site.next_key;
        self.site.next_key += 1;
        self.site.fixed.push(Object { shape: Shape::Box { min, max }, material, key });
    }

    /// Adds a fixed vertical cylinder.
    pub fn fixed_cylinder(&mut self, x: f32, y: f32, r: f32, z0: f32, z1: f32, material: Material) {
        let key = self.site.next_key;
        self.site.next_key += 1;
        let shape = Shape::Cylinder { x, y, r, z0, z1 };
        self.site.fixed.push(Object { shape, material, key });
    }

    /// Scatters up to `n` small clutter objects on `slot`, keeping `path_clearance` from the path.
    pub fn scatter(&mut self, rng: &mut Rng, slot: Slot, n: usize, path_clearance: f32) {
        let mut placed = 0;
        for _ in 0..n * 8 {
            if placed == n {
                break;
            }
            let x = rng.range(slot.min.0, slot.max.0);
            let y = rng.range(slot.min.1, slot.max.1);
            let o = self.site.small_object(rng, x, y, slot.z, slot.clearance);
            let (lo, hi) = o.shape.bounds();
            let on_slot = lo.x >= slot.min.0 && hi.x <= slot.max.0 && lo.y >= slot.min.1 && hi.y <= slot.max.1;
            if on_slot && self.site.fits(&o.shape, &self.site.clutter, path_clearance) {
                self.site.clutter.push(o);
                placed += 1;
            }
        }
    }
}

/// A random small object with the given key.
pub fn small_object(rng: &mut Rng, x: f32, y: f32, z: f32, max_h: f32, key: u32) -> Object {
    let base = vivid(rng);
    let texture = match rng.int(0, 3) {
        0 => Texture::Solid,
        1 | 2 => Texture::Label { other: vivid(rng) },
        _ => Texture::Checker { size: rng.range(0.015, 0.04), other: vivid(rng) },
    };
    let material = Material { base, texture, seed: rng.next_u64() };
    // The largest extent is uniform in 5–30 cm (capped by the free height); the other two are 40–100 % of it.
    let size = rng.range(0.05, 0.30);
    let mut dims = [0.0f32; 3].map(|_| size * rng.range(0.4, 1.0));
    dims[rng.int(0, 2)] = size;
    let h = dims[2].min(max_h.max(0.05));
    let shape = if rng.chance(0.4) {
        Shape::Cylinder { x, y, r: 0.5 * dims[0], z0: z, z1: z + h }
    } else {
        let (sx, sy) = (dims[0], dims[1]);
        Shape::Box { min: Vec3::new(x - sx / 2.0, y - sy / 2.0, z), max: Vec3::new(x + sx / 2.0, y + sy / 2.0, z + h) }
    };
    Object { shape, material, key }
}

/// A saturated random colour.
pub fn vivid(rng: &mut Rng) -> Vec3 {
    let hue = rng.range(0.0, 6.0);
    let (s, v) = (rng.range(0.5, 0.95), rng.range(0.45, 0.9));
    let f = hue.fract();
    let (p, q, t) = (v * (1.0 - s), v * (1.0 - s * f), v * (1.0 - s * (1.0 - f)));
    match hue as u32 {
        0 => Vec3::new(v, t, p),
        1 => Vec3::new(q, v, p),
        2 => Vec3::new(p, v, t),
        3 => Vec3::new(p, q, v),
        4 => Vec3::new(t, p, v),
        _ => Vec3::new(v, p, q),
    }
}

/// A muted colour around `c`, varied by up to `amount` per channel.
pub fn jitter(rng: &mut Rng, c: Vec3, amount: f32) -> Vec3 {
    let mut j = |v: f32| (v + rng.range(-amount, amount)).clamp(0.02, 0.95);
    Vec3::new(j(c.x), j(c.y), j(c.z))
}

fn overlaps(a: &Shape, b: &Shape) -> bool {
    let ((al, ah), (bl, bh)) = (a.bounds(), b.bounds());
    al.x < bh.x && bl.x < ah.x && al.y < bh.y && bl.y < ah.y && al.z < bh.z - 1e-4 && bl.z < ah.z - 1e-4
}

fn segment_distance(p: (f32, f32), a: (f32, f32), b: (f32, f32)) -> f32 {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let len2 = (dx * dx + dy * dy).max(1e-12);
    let t = (((p.0 - a.0) * dx + (p.1 - a.1) * dy) / len2).clamp(0.0, 1.0);
    let (qx, qy) = (a.0 + t * dx - p.0, a.1 + t * dy - p.1);
    (qx * qx + qy * qy).sqrt()
}
