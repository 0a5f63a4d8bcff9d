//! "Hallway": a long corridor with doors on both sides, a tiled wainscot and floor, and regularly spaced
//! ceiling lamps. The repetitive texture makes places look alike, which stresses pairing and alignment.

use super::{SiteBuilder, Slot, jitter};
use crate::sim::math::Vec3;
use crate::sim::rng::Rng;
use crate::sim::scene::Room;
use crate::sim::texture::{Material, Texture};

/// Builds a hallway site.
pub(super) fn build(rng: &mut Rng) -> super::Site {
    let (len, wid, hgt) = (rng.range(26.0, 32.0), rng.range(2.2, 2.8), rng.range(2.5, 2.8));
    let floor_base = jitter(rng, Vec3::new(0.55, 0.52, 0.48), 0.1);
    let room = Room {
        min: Vec3::new(0.0, 0.0, 0.0),
        max: Vec3::new(len, wid, hgt),
        floor: Material {
            base: floor_base,
            texture: Texture::Tiles { size: rng.range(0.25, 0.4), grout: floor_base * 0.55 },
            seed: rng.next_u64(),
        },
        wall: Material {
            base: jitter(rng, Vec3::new(0.85, 0.83, 0.78), 0.05),
            texture: Texture::Paint,
            seed: rng.next_u64(),
        },
        ceiling: Material::solid(Vec3::splat(0.9)),
    };
    let mut b = SiteBuilder::new(super::Domain::Hallway, room, 0.7);
    let wainscot = Material {
        base: jitter(rng, Vec3::new(0.5, 0.55, 0.6), 0.12),
        texture: Texture::Tiles { size: rng.range(0.1, 0.2), grout: Vec3::splat(0.75) },
        seed: rng.next_u64(),
    };
    let ws_h = rng.range(0.8, 1.1);
    b.fixed_box(Vec3::new(0.0, 0.0, 0.0), Vec3::new(len, 0.02, ws_h), wainscot);
    b.fixed_box(Vec3::new(0.0, wid - 0.02, 0.0), Vec3::new(len, wid, ws_h), wainscot);
    let door = Material {
        base: jitter(rng, Vec3::new(0.55, 0.38, 0.22), 0.1),
        texture: Texture::Wood { plank: 0.9 },
        seed: rng.next_u64(),
    };
    let frame = Material::solid(jitter(rng, Vec3::new(0.3, 0.3, 0.32), 0.08));
    let handle = Material::solid(Vec3::splat(0.8));
    let spacing = rng.range(2.8, 3.6);
    let mut x = rng.range(1.5, 2.5);
    let mut side = rng.chance(0.5);
    while x < len - 1.5 {
        let (wall, s) = if side { (0.0, 1.0) } else { (wid, -1.0) };
        let y = |d: f32| {
            if s > 0.0 { (wall, wall + d) } else { (wall - d, wall) }
        };
        let (ya, yb) = y(0.04);
        b.fixed_box(Vec3::new(x, ya, 0.0), Vec3::new(x + 0.9, yb, 2.05), door);
        let (fa, fb) = y(0.06);
        b.fixed_box(Vec3::new(x - 0.08, fa, 0.0), Vec3::new(x, fb, 2.13), frame);
        b.fixed_box(Vec3::new(x + 0.9, fa, 0.0), Vec3::new(x + 0.98, fb, 2.13), frame);
        b.fixed_box(Vec3::new(x, fa, 2.05), Vec3::new(x + 0.9, fb, 2.13), frame);
        let (ha, hb) = y(0.1);
        b.fixed_box(Vec3::new(x + 0.75, ha, 0.95), Vec3::new(x + 0.85, hb, 1.0), handle);
        x += spacing * rng.range(0.8, 1.2);
        side = if rng.chance(0.7) { !side } else { side };
    }
    // Occasional bins and extinguishers against the walls.
    let bin = Material::solid(jitter(rng, Vec3::new(0.3, 0.35, 0.3), 0.1));
    let red = Material::solid(Vec3::new(0.75, 0.08, 0.06));
    let mut x = rng.range(3.0, 6.0);
    while x < len - 2.0 {
        let (y, mat, r, h) = if rng.chance(0.5) { (0.25, bin, 0.2, 0.6) } else { (wid - 0.12, red, 0.08, 0.55) };
        let shape = crate::sim::scene::Shape::Cylinder { x, y, r, z0: 0.0, z1: h };
        if b.site.fits(&shape, &[], 0.0) {
            b.fixed_cylinder(x, y, r, 0.0, h, mat);
        }
        x += rng.range(4.0, 8.0);
    }
    let c = wid / 2.0;
    b.site.path = vec![(0.8, c), (len - 1.0, c)];
    for (y0, y1) in [(0.08, c - 0.6), (c + 0.6, wid - 0.08)] {
        let slot = Slot { min: (0.5, y0), max: (len - 0.5, y1), z: 0.0, clearance: 0.4 };
        b.site.slots.push(slot);
        let n = rng.int(3, 6);
        b.scatter(rng, slot, n, 0.6);
    }
    let mut x = 1.5;
    while x < len {
        b.site.lamps.push(Vec3::new(x, c, hgt - 0.05));
        x += 3.0;
    }
    b.site
}
