//! "Flooring": an open room with a plain patterned floor and few objects, the simplest background of the
//! paper. The robot loops around the middle of the room; small objects lie on the open floor.

use super::{SiteBuilder, Slot, jitter};
use crate::sim::math::Vec3;
use crate::sim::rng::Rng;
use crate::sim::scene::Room;
use crate::sim::texture::{Material, Texture};

/// Builds a flooring site.
pub(super) fn build(rng: &mut Rng) -> super::Site {
    let (len, wid, hgt) = (rng.range(10.0, 14.0), rng.range(7.0, 9.0), rng.range(2.8, 3.2));
    let floor_base = jitter(rng, Vec3::new(0.62, 0.58, 0.52), 0.12);
    let floor_tex = match rng.int(0, 2) {
        0 => Texture::Tiles { size: rng.range(0.3, 0.6), grout: floor_base * 0.6 },
        1 => Texture::Wood { plank: rng.range(0.12, 0.22) },
        _ => Texture::Checker { size: rng.range(0.4, 0.8), other: jitter(rng, floor_base, 0.08) },
    };
    let room = Room {
        min: Vec3::new(0.0, 0.0, 0.0),
        max: Vec3::new(len, wid, hgt),
        floor: Material { base: floor_base, texture: floor_tex, seed: rng.next_u64() },
        wall: Material {
            base: jitter(rng, Vec3::new(0.8, 0.8, 0.75), 0.08),
            texture: Texture::Paint,
            seed: rng.next_u64(),
        },
        ceiling: Material::solid(Vec3::splat(0.85)),
    };
    let mut b = SiteBuilder::new(super::Domain::Flooring, room, 0.5);
    // A few pieces of furniture against the walls and one pillar.
    let cab =
        Material { base: jitter(rng, Vec3::new(0.45, 0.45, 0.5), 0.1), texture: Texture::Paint, seed: rng.next_u64() };
    for _ in 0..rng.int(1, 3) {
        let x = rng.range(1.0, len - 2.5);
        let w = rng.range(0.8, 1.6);
        let h = rng.range(0.7, 1.8);
        if rng.chance(0.5) {
            b.fixed_box(Vec3::new(x, 0.05, 0.0), Vec3::new(x + w, 0.5, h), cab);
        } else {
            b.fixed_box(Vec3::new(x, wid - 0.5, 0.0), Vec3::new(x + w, wid - 0.05, h), cab);
        }
    }
    let pillar = Material { base: Vec3::splat(0.7), texture: Texture::Paint, seed: rng.next_u64() };
    b.fixed_cylinder(len / 2.0, wid / 2.0, rng.range(0.2, 0.35), 0.0, hgt, pillar);
    let inset = 2.0;
    b.site.path = vec![
        (inset, inset),
        (len - inset, inset),
        (len - inset, wid - inset),
        (inset, wid - inset),
        (inset, inset + 0.6),
    ];
    let floor = Slot { min: (0.3, 0.6), max: (len - 0.3, wid - 0.6), z: 0.0, clearance: 0.3 };
    b.site.slots.push(floor);
    let n = rng.int(8, 14);
    b.scatter(rng, floor, n, 0.6);
    let mut x = 1.5;
    while x < len {
        let mut y = 1.5;
        while y < wid {
            b.site.lamps.push(Vec3::new(x, y, hgt - 0.05));
            y += 3.0;
        }
        x += 3.0;
    }
    b.site
}
