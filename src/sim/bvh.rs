//! Bounding volume hierarchy over a scene's objects.
//!
//! Built with binned surface-area-heuristic splits, traversed near child first with early exit. A uniform
//! grid was tried first and lost: rays down a 30 m corridor spent most of their time stepping through empty
//! cells, and shelf boards spanning the whole store sat in every cell. Long boxes are cut into pieces of at
//! most a metre so that one board does not inflate the bounds of every node holding the items on it.

use super::math::{Vec3, fmax, fmin};
use super::scene::{Hit, Object, Shape, intersect_shape};

/// A hierarchy node: a leaf holds `count > 0` primitives from `start`; an inner node has its children at
/// `start` and `start + 1`.
#[derive(Debug, Clone, Copy)]
struct Node {
    min: Vec3,
    max: Vec3,
    start: u32,
    count: u32,
}

/// Most primitives in a leaf.
const LEAF_SIZE: usize = 4;
/// Boxes longer than this are cut into pieces for the hierarchy, so that a 10 m shelf board does not
/// inflate the bounds of every node holding the items on it.
const MAX_PIECE: f32 = 1.0;

/// The hierarchy: nodes and the primitives its leaves refer to.
#[derive(Debug, Clone)]
pub(crate) struct Bvh {
    nodes: Vec<Node>,
    /// Leaf contents: a shape (a piece of a long object) and the index of its object.
    prims: Vec<(Shape, u32)>,
}

impl Bvh {
    /// Builds the hierarchy over `objects`.
    pub fn new(objects: &[Object]) -> Self {
        let mut prims = Vec::with_capacity(objects.len());
        for (i, o) in objects.iter().enumerate() {
            split_long(o.shape, i as u32, &mut prims);
        }
        let empty = Node { min: Vec3::default(), max: Vec3::default(), start: 0, count: 0 };
        let mut nodes = vec![empty];
        if !prims.is_empty() {
            build(&mut nodes, 0, &mut prims, 0);
        }
        Self { nodes, prims }
    }

    /// Replaces `best` by the nearest object hit along `o + d t` that is nearer than it.
    pub fn intersect(&self, objects: &[Object], o: Vec3, d: Vec3, best: &mut Hit) {
        if self.prims.is_empty() {
            return;
        }
        let inv = Vec3::new(1.0 / d.x, 1.0 / d.y, 1.0 / d.z);
        let mut stack = [(0u32, 0f32); 64];
        let mut sp = 0;
        let mut node = 0usize;
        loop {
            let n = &self.nodes[node];
            if n.count > 0 {
                for &(shape, obj) in &self.prims[n.start as usize..(n.start + n.count) as usize] {
                    if let Some((t, normal)) = intersect_shape(&shape, o, d, inv)
                        && t < best.t
                    {
                        let key = objects[obj as usize].key;
                        *best = Hit { t, key, obj, normal };
                    }
                }
            } else {
                let (l, r) = (n.start as usize, n.start as usize + 1);
                let tl = slab(&self.nodes[l], o, inv, best.t);
                let tr = slab(&self.nodes[r], o, inv, best.t);
                match (tl, tr) {
                    (Some(a), Some(b)) => {
                        let (near, far, tfar) = if a <= b { (l, r, b) } else { (r, l, a) };
                        stack[sp] = (far as u32, tfar);
                        sp += 1;
                        node = near;
                        continue;
                    }
                    (Some(_), None) => {
                        node = l;
                        continue;
                    }
                    (None, Some(_)) => {
                        node = r;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            // Pop the next subtree that can still hold a nearer hit.
            loop {
                if sp == 0 {
                    return;
                }
                sp -= 1;
                if stack[sp].1 < best.t {
                    node = stack[sp].0 as usize;
                    break;
                }
            }
        }
    }
}

/// Adds `shape` to `prims`, cut along x and y into pieces of at most [`MAX_PIECE`] if it is a long box.
fn split_long(shape: Shape, obj: u32, prims: &mut Vec<(Shape, u32)>) {
    let Shape::Box { min, max } = shape else {
        prims.push((shape, obj));
        return;
    };
    let nx = ((max.x - min.x) / MAX_PIECE).ceil().max(1.0) as usize;
    let ny = ((max.y - min.y) / MAX_PIECE).ceil().max(1.0) as usize;
    let (sx, sy) = ((max.x - min.x) / nx as f32, (max.y - min.y) / ny as f32);
    for j in 0..ny {
        for i in 0..nx {
            let lo = Vec3::new(min.x + sx * i as f32, min.y + sy * j as f32, min.z);
            let hi = Vec3::new(
                if i + 1 == nx { max.x } else { lo.x + sx },
                if j + 1 == ny { max.y } else { lo.y + sy },
                max.z,
            );
            prims.push((Shape::Box { min: lo, max: hi }, obj));
        }
    }
}

/// A bounding box under construction.
#[derive(Debug, Clone, Copy)]
struct Aabb {
    min: Vec3,
    max: Vec3,
}

impl Aabb {
    const EMPTY: Aabb = Aabb { min: Vec3::splat(f32::INFINITY), max: Vec3::splat(f32::NEG_INFINITY) };

    fn grow(self, lo: Vec3, hi: Vec3) -> Aabb {
        Aabb {
            min: Vec3::new(self.min.x.min(lo.x), self.min.y.min(lo.y), self.min.z.min(lo.z)),
            max: Vec3::new(self.max.x.max(hi.x), self.max.y.max(hi.y), self.max.z.max(hi.z)),
        }
    }

    /// Half the surface area.
    fn area(self) -> f32 {
        let e = self.max - self.min;
        e.x * e.y + e.y * e.z + e.z * e.x
    }
}

fn centre(p: &(Shape, u32), axis: usize) -> f32 {
    let (a, b) = p.0.bounds();
    0.5 * (a.axis(axis) + b.axis(axis))
}

/// Makes `nodes[at]` cover `prims` (which start at `offset` in the hierarchy's list) and splits it
/// recursively.
fn build(nodes: &mut Vec<Node>, at: usize, prims: &mut [(Shape, u32)], offset: u32) {
    let (mut bounds, mut centres) = (Aabb::EMPTY, Aabb::EMPTY);
    for p in prims.iter() {
        let (a, b) = p.0.bounds();
        let c = (a + b) * 0.5;
        bounds = bounds.grow(a, b);
        centres = centres.grow(c, c);
    }
    nodes[at] = Node { min: bounds.min, max: bounds.max, start: offset, count: prims.len() as u32 };
    if prims.len() <= LEAF_SIZE {
        return;
    }
    let mid = sah_partition(prims, centres);
    let child = nodes.len();
    nodes[at].start = child as u32;
    nodes[at].count = 0;
    nodes.extend([nodes[at]; 2]);
    let (left, right) = prims.split_at_mut(mid);
    build(nodes, child, left, offset);
    build(nodes, child + 1, right, offset + mid as u32);
}

/// Partitions `prims` by the best of 12 binned surface-area-heuristic splits over the three axes and
/// returns the size of the first part (the median split on the widest axis if no split separates them).
fn sah_partition(prims: &mut [(Shape, u32)], centres: Aabb) -> usize {
    const BINS: usize = 12;
    let mut best: Option<(f32, usize, f32)> = None;
    for axis in 0..3 {
        let (c0, c1) = (centres.min.axis(axis), centres.max.axis(axis));
        if c1 - c0 < 1e-6 {
            continue;
        }
        let mut bins = [(Aabb::EMPTY, 0usize); BINS];
        for p in prims.iter() {
            let i = (((centre(p, axis) - c0) / (c1 - c0) * BINS as f32) as usize).min(BINS - 1);
            let (a, b) = p.0.bounds();
            bins[i] = (bins[i].0.grow(a, b), bins[i].1 + 1);
        }
        let merge = |range: &[(Aabb, usize)]| {
            range
                .iter()
                .filter(|e| e.1 > 0)
                .fold((Aabb::EMPTY, 0), |acc, e| (acc.0.grow(e.0.min, e.0.max), acc.1 + e.1))
        };
        for split in 1..BINS {
            let (l, r) = (merge(&bins[..split]), merge(&bins[split..]));
            if l.1 == 0 || r.1 == 0 {
                continue;
            }
            let cost = l.0.area() * l.1 as f32 + r.0.area() * r.1 as f32;
            if best.is_none_or(|b| cost < b.0) {
                best = Some((cost, axis, c0 + (c1 - c0) * split as f32 / BINS as f32));
            }
        }
    }
    if let Some((_, axis, at)) = best {
        let mut i = 0;
        for j in 0..prims.len() {
            if centre(&prims[j], axis) < at {
                prims.swap(i, j);
                i += 1;
            }
        }
        if i > 0 && i < prims.len() {
            return i;
        }
    }
    let ext = centres.max - centres.min;
    let axis = if ext.x >= ext.y && ext.x >= ext.z {
        0
    } else if ext.y >= ext.z {
        1
    } else {
        2
    };
    let mid = prims.len() / 2;
    prims.select_nth_unstable_by(mid, |a, b| centre(a, axis).total_cmp(&centre(b, axis)));
    mid
}

/// Entry distance of a ray into a node's box, if it enters before `t_max`.
#[inline]
fn slab(n: &Node, o: Vec3, inv: Vec3, t_max: f32) -> Option<f32> {
    let (ax, bx) = ((n.min.x - o.x) * inv.x, (n.max.x - o.x) * inv.x);
    let (ay, by) = ((n.min.y - o.y) * inv.y, (n.max.y - o.y) * inv.y);
    let (az, bz) = ((n.min.z - o.z) * inv.z, (n.max.z - o.z) * inv.z);
    let near = fmax(fmax(fmax(fmin(ax, bx), fmin(ay, by)), fmin(az, bz)), 0.0);
    let far = fmin(fmin(fmin(fmax(ax, bx), fmax(ay, by)), fmax(az, bz)), t_max);
    (near <= far).then_some(near)
}
