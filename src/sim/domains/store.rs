//! "Convenience store": two narrow aisles between shelves stocked with hundreds of small colourful items.
//! The cluttered, high-contrast background is the hardest domain of the paper: a change is one item among
//! many similar ones.

use super::{SiteBuilder, Slot, jitter, small_object, vivid};
use crate::sim::math::Vec3;
use crate::sim::rng::Rng;
use crate::sim::scene::Room;
use crate::sim::texture::{Material, Texture};

/// Builds a store site.
pub(super) fn build(rng: &mut Rng) -> super::Site {
    let len = rng.range(12.0, 15.0);
    let aisle = rng.range(1.1, 1.3);
    let (wall_d, gondola) = (0.45, 0.9);
    let wid = 2.0 * wall_d + 2.0 * aisle + gondola;
    let hgt = rng.range(2.6, 3.0);
    let floor_base = jitter(rng, Vec3::new(0.8, 0.8, 0.78), 0.06);
    let room = Room {
        min: Vec3::new(0.0, 0.0, 0.0),
        max: Vec3::new(len, wid, hgt),
        floor: Material {
            base: floor_base,
            texture: Texture::Tiles { size: rng.range(0.3, 0.45), grout: floor_base * 0.7 },
            seed: rng.next_u64(),
        },
        wall: Material {
            base: jitter(rng, Vec3::new(0.85, 0.85, 0.82), 0.05),
            texture: Texture::Paint,
            seed: rng.next_u64(),
        },
        ceiling: Material::solid(Vec3::splat(0.9)),
    };
    let mut b = SiteBuilder::new(super::Domain::Store, room, 0.6);
    let metal = Material::solid(jitter(rng, Vec3::new(0.75, 0.75, 0.78), 0.08));
    let (x0, x1) = (1.8, len - 1.8);
    let shelf_h = rng.range(1.5, 1.9);
    let levels = rng.int(4, 5);
    let y_aisle1 = wall_d;
    let y_gondola = wall_d + aisle;
    let y_aisle2 = y_gondola + gondola;
    // Shelf faces: (front y, back y); a front below the back faces -y.
    let faces = [
        (y_aisle1, 0.0),
        (y_gondola, y_gondola + gondola / 2.0),
        (y_aisle2, y_aisle2 - gondola / 2.0),
        (wid - wall_d, wid),
    ];
    for &(front, back) in &faces {
        shelf_unit(&mut b, rng, (x0, x1), (front, back), shelf_h, levels, metal);
        // Strip of floor in front of the shelf where boxes may be left.
        let s = (front - back).signum();
        let (ya, yb) = (front + s * 0.02, front + s * 0.3);
        b.site.slots.push(Slot { min: (x0, ya.min(yb)), max: (x1, ya.max(yb)), z: 0.0, clearance: 0.3 });
    }
    let (p1, p2) = (y_aisle1 + aisle / 2.0, y_aisle2 + aisle / 2.0);
    b.site.path = vec![(0.9, p1), (len - 0.9, p1), (len - 0.9, p2), (0.9, p2)];
    let mut x = 1.0;
    while x < len {
        b.site.lamps.push(Vec3::new(x, p1, hgt - 0.05));
        b.site.lamps.push(Vec3::new(x, p2, hgt - 0.05));
        x += 2.5;
    }
    b.site
}

/// One shelf face: back panel, uprights, boards and a row of items on every board.
fn shelf_unit(
    b: &mut SiteBuilder,
    rng: &mut Rng,
    (x0, x1): (f32, f32),
    (front, back): (f32, f32),
    height: f32,
    levels: usize,
    metal: Material,
) {
    let (ylo, yhi) = (front.min(back), front.max(back));
    let s = (front - back).signum();
    let back_panel =
        Material { base: jitter(rng, Vec3::new(0.6, 0.62, 0.66), 0.1), texture: Texture::Paint, seed: rng.next_u64() };
    let (bl, bh) = if s > 0.0 { (back, back + 0.03) } else { (back - 0.03, back) };
    b.fixed_box(Vec3::new(x0, bl, 0.0), Vec3::new(x1, bh, height), back_panel);
    let mut ux = x0;
    while ux <= x1 + 1e-3 {
        b.fixed_box(Vec3::new(ux - 0.02, ylo, 0.0), Vec3::new(ux + 0.02, yhi, height), metal);
        ux += 1.2;
    }
    let gap = (height - 0.1) / levels as f32;
    for l in 0..levels {
        let z = 0.08 + gap * l as f32;
        b.fixed_box(Vec3::new(x0, ylo, z - 0.02), Vec3::new(x1, yhi, z), metal);
        b.site.slots.push(Slot {
            min: (x0 + 0.03, ylo + 0.04),
            max: (x1 - 0.03, yhi - 0.04),
            z,
            clearance: gap - 0.06,
        });
        stock_board(b, rng, (x0, x1), (front, back), z, gap - 0.06);
    }
}

/// Fills a board with a row of items standing near its front edge, leaving random gaps.
fn stock_board(
    b: &mut SiteBuilder,
    rng: &mut Rng,
    (x0, x1): (f32, f32),
    (front, back): (f32, f32),
    z: f32,
    clearance: f32,
) {
    let s = (front - back).signum();
    let depth = (front - back).abs();
    let family = vivid(rng);
    let mut x = x0 + 0.03;
    while x < x1 - 0.35 {
        let y = front - s * rng.range(0.12, depth * 0.5);
        let key = b.site.next_key;
        let mut o = small_object(rng, x, y, z, clearance, key);
        if rng.chance(0.5) {
            o.material.base = jitter(rng, family, 0.1);
        }
        let (lo, _) = o.shape.bounds();
        o.shape = o.shape.translated(Vec3::new(x - lo.x, 0.0, 0.0));
        let (lo, hi) = o.shape.bounds();
        // The next upright at or after the item's left edge.
        let upright = x0 + ((lo.x - 0.02 - x0) / 1.2).ceil() * 1.2;
        if upright - 0.02 < hi.x {
            x = upright + 0.03;
            continue;
        }
        if hi.y < front.max(back) - 0.01 && lo.y > front.min(back) + 0.01 {
            b.site.next_key += 1;
            b.site.clutter.push(o);
        }
        x = hi.x + rng.range(0.01, 0.1);
        if rng.chance(0.25) {
            x += rng.range(0.15, 0.4);
        }
    }
}
