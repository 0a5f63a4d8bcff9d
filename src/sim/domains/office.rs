//! "Office room": a block of desks with monitors and chairs in the middle, cabinets and bookshelves along
//! the walls, a carpet floor, and clutter on desks and floor. The robot loops around the desk block.

use super::{SiteBuilder, Slot, jitter, vivid};
use crate::sim::math::Vec3;
use crate::sim::rng::Rng;
use crate::sim::scene::Room;
use crate::sim::texture::{Material, Texture};

/// Builds an office site.
pub(super) fn build(rng: &mut Rng) -> super::Site {
    let (len, wid, hgt) = (rng.range(10.0, 12.0), rng.range(7.5, 9.0), rng.range(2.6, 3.0));
    let room = Room {
        min: Vec3::new(0.0, 0.0, 0.0),
        max: Vec3::new(len, wid, hgt),
        floor: Material {
            base: jitter(rng, Vec3::new(0.35, 0.38, 0.45), 0.1),
            texture: Texture::Carpet { scale: rng.range(0.008, 0.02) },
            seed: rng.next_u64(),
        },
        wall: Material {
            base: jitter(rng, Vec3::new(0.82, 0.8, 0.74), 0.06),
            texture: Texture::Paint,
            seed: rng.next_u64(),
        },
        ceiling: Material::solid(Vec3::splat(0.88)),
    };
    let mut b = SiteBuilder::new(super::Domain::Office, room, 0.55);
    let wood = Material {
        base: jitter(rng, Vec3::new(0.7, 0.55, 0.38), 0.08),
        texture: Texture::Wood { plank: 0.7 },
        seed: rng.next_u64(),
    };
    let dark = Material::solid(Vec3::splat(0.08));
    let chair = Material::solid(jitter(rng, Vec3::new(0.15, 0.18, 0.3), 0.08));
    let cy = wid / 2.0;
    let (dw, dd, top) = (1.2, 0.7, 0.74);
    let n_desks = ((len - 6.0) / dw) as usize;
    let x_start = (len - n_desks as f32 * dw) / 2.0;
    for i in 0..n_desks {
        let x = x_start + i as f32 * dw;
        for side in [-1.0f32, 1.0] {
            let (y0, y1) = if side < 0.0 { (cy - dd, cy) } else { (cy, cy + dd) };
            b.fixed_box(Vec3::new(x + 0.02, y0, top - 0.03), Vec3::new(x + dw - 0.02, y1, top), wood);
            for lx in [x + 0.04, x + dw - 0.08] {
                b.fixed_box(Vec3::new(lx, y0 + 0.05, 0.0), Vec3::new(lx + 0.04, y1 - 0.05, top - 0.03), dark);
            }
            // Monitor near the shared middle edge, facing outwards.
            let (my0, my1) = if side < 0.0 { (cy - 0.18, cy - 0.14) } else { (cy + 0.14, cy + 0.18) };
            b.fixed_box(Vec3::new(x + 0.35, my0, top + 0.08), Vec3::new(x + 0.85, my1, top + 0.4), dark);
            b.fixed_box(Vec3::new(x + 0.57, my0, top), Vec3::new(x + 0.63, my1, top + 0.08), dark);
            let slot = Slot {
                min: (x + 0.05, if side < 0.0 { cy - dd + 0.05 } else { cy + 0.2 }),
                max: (x + dw - 0.05, if side < 0.0 { cy - 0.2 } else { cy + dd - 0.05 }),
                z: top,
                clearance: 0.3,
            };
            b.site.slots.push(slot);
            let n = rng.int(1, 3);
            b.scatter(rng, slot, n, 0.0);
            if rng.chance(0.8) {
                let chy = cy + side * (dd + rng.range(0.2, 0.35));
                let chx = x + dw / 2.0 + rng.range(-0.2, 0.2);
                b.fixed_box(Vec3::new(chx - 0.23, chy - 0.23, 0.42), Vec3::new(chx + 0.23, chy + 0.23, 0.48), chair);
                let by = chy + side * 0.2;
                b.fixed_box(Vec3::new(chx - 0.22, by - 0.03, 0.48), Vec3::new(chx + 0.22, by + 0.03, 0.95), chair);
                b.fixed_cylinder(chx, chy, 0.03, 0.05, 0.42, dark);
                b.fixed_cylinder(chx, chy, 0.25, 0.0, 0.05, dark);
            }
        }
    }
    wall_furniture(&mut b, rng, len, wid);
    let floor = Slot { min: (0.6, 0.7), max: (len - 0.6, wid - 0.7), z: 0.0, clearance: 0.35 };
    b.site.slots.push(floor);
    let n = rng.int(4, 8);
    b.scatter(rng, floor, n, 0.6);
    let m = 2.1;
    b.site.path = vec![(m, cy - 2.0), (len - m, cy - 2.0), (len - m, cy + 2.0), (m, cy + 2.0), (m, cy - 1.4)];
    let mut x = 1.5;
    while x < len {
        for y in [cy - 2.0, cy + 2.0] {
            b.site.lamps.push(Vec3::new(x, y, hgt - 0.05));
        }
        x += 3.0;
    }
    b.site
}

/// Cabinets and bookshelves (with rows of books) along the long walls.
fn wall_furniture(b: &mut SiteBuilder, rng: &mut Rng, len: f32, wid: f32) {
    let cabinet =
        Material { base: jitter(rng, Vec3::new(0.55, 0.56, 0.58), 0.1), texture: Texture::Paint, seed: rng.next_u64() };
    for (y0, y1, front) in [(0.02, 0.47, 0.47), (wid - 0.47, wid - 0.02, wid - 0.47)] {
        let mut x = rng.range(0.8, 1.5);
        while x < len - 1.5 {
            let w = rng.range(0.8, 1.2);
            let h = rng.range(0.9, 2.0);
            b.fixed_box(Vec3::new(x, y0, 0.0), Vec3::new(x + w, y1, h), cabinet);
            if rng.chance(0.5) {
                // Drawer fronts as slightly protruding panels.
                let s = if front < wid / 2.0 { 1.0 } else { -1.0 };
                let (ya, yb) = (front, front + s * 0.015);
                let mut z = 0.1;
                while z + 0.3 < h {
                    b.fixed_box(
                        Vec3::new(x + 0.03, ya.min(yb), z),
                        Vec3::new(x + w - 0.03, ya.max(yb), z + 0.27),
                        cabinet,
                    );
                    z += 0.3;
                }
            } else if h > 1.2 {
                // Open shelf front with books.
                let z = h * 0.55;
                let s = if front < wid / 2.0 { 1.0 } else { -1.0 };
                let mut bx = x + 0.03;
                while bx < x + w - 0.06 {
                    let t = rng.range(0.02, 0.05);
                    let bh = rng.range(0.18, 0.28);
                    let col = Material::solid(vivid(rng) * 0.7);
                    let (ya, yb) = (front + s * 0.01, front - s * 0.2);
                    b.fixed_box(Vec3::new(bx, ya.min(yb), z), Vec3::new(bx + t, ya.max(yb), z + bh), col);
                    bx += t + 0.003;
                }
            }
            x += w + rng.range(0.3, 1.5);
        }
    }
}
