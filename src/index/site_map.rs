//! One site's references: positions in an R*-tree for nearest and radius
//! queries, and per-run index order for reference sequences.

use std::collections::HashMap;

use rstar::RTree;
use rstar::primitives::GeomWithData;

use crate::domain::{Pose, ReferenceId, RunId};

/// What the index keeps of a reference: enough to pair and to find the run
/// neighbours, nothing that pairing does not read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IndexedReference {
    /// The reference.
    pub id: ReferenceId,
    /// Interned run (see [`SiteMap::run_name`]).
    pub run: u32,
    /// Frame index within the run.
    pub index: u64,
    /// Heading, radians in (−π, π].
    pub yaw: f64,
}

type Point = GeomWithData<[f64; 2], IndexedReference>;

/// The pose index of one site.
#[derive(Debug, Default)]
pub struct SiteMap {
    tree: RTree<Point>,
    run_names: Vec<RunId>,
    run_keys: HashMap<RunId, u32>,
    /// Per interned run: (index, id), sorted by index.
    runs: Vec<Vec<(u64, ReferenceId)>>,
}

impl SiteMap {
    /// Builds the index of many references at once (bulk loading is much
    /// faster and gives a better tree than inserting one by one).
    pub fn bulk(references: impl IntoIterator<Item = (ReferenceId, RunId, u64, Pose)>) -> Self {
        let mut map = Self::default();
        let mut points = Vec::new();
        for (id, run, index, pose) in references {
            let entry = map.entry(id, &run, index, &pose);
            map.runs[entry.run as usize].push((index, id));
            points.push(Point::new([pose.x, pose.y], entry));
        }
        for run in &mut map.runs {
            run.sort_unstable_by_key(|(index, _)| *index);
        }
        map.tree = RTree::bulk_load(points);
        map
    }

    fn entry(&mut self, id: ReferenceId, run: &RunId, index: u64, pose: &Pose) -> IndexedReference {
        let key = match self.run_keys.get(run) {
            Some(key) => *key,
            None => {
                let key = u32::try_from(self.run_names.len()).expect("fewer than 2^32 runs per site");
                self.run_names.push(run.clone());
                self.run_keys.insert(run.clone(), key);
                self.runs.push(Vec::new());
                key
            }
        };
        IndexedReference { id, run: key, index, yaw: pose.yaw }
    }

    /// Adds one reference, unless the index has it already (then nothing changes: a replica hears of its
    /// own registrations again from the database, see `storage::map_feed`). Returns whether it was added.
    pub fn insert(&mut self, id: ReferenceId, run: &RunId, index: u64, pose: &Pose) -> bool {
        let entry = self.entry(id, run, index, pose);
        let frames = &mut self.runs[entry.run as usize];
        let at = frames.partition_point(|(i, _)| *i < index);
        if frames[at..].iter().take_while(|(i, _)| *i == index).any(|(_, known)| *known == id) {
            return false;
        }
        frames.insert(at, (index, id));
        self.tree.insert(Point::new([pose.x, pose.y], entry));
        true
    }

    /// Removes every reference of `run`; returns how many there were.
    pub fn remove_run(&mut self, run: &RunId) -> usize {
        let Some(&key) = self.run_keys.get(run) else {
            return 0;
        };
        let frames = std::mem::take(&mut self.runs[key as usize]);
        let doomed: Vec<Point> = self.tree.iter().filter(|p| p.data.run == key).copied().collect();
        for point in &doomed {
            self.tree.remove(point);
        }
        frames.len()
    }

    /// Number of references in the site.
    pub fn len(&self) -> usize {
        self.tree.size()
    }

    /// Whether the site has no references.
    pub fn is_empty(&self) -> bool {
        self.tree.size() == 0
    }

    /// The name of an interned run.
    pub fn run_name(&self, key: u32) -> &RunId {
        &self.run_names[key as usize]
    }

    /// References nearest first, with their squared distance to (x, y).
    pub fn nearest(&self, x: f64, y: f64) -> impl Iterator<Item = (IndexedReference, [f64; 2], f64)> + '_ {
        self.tree.nearest_neighbor_iter_with_distance_2(&[x, y]).map(|(p, d2)| (p.data, *p.geom(), d2))
    }

    /// References within `radius` metres of (x, y), nearest first, at most `limit`.
    pub fn within(&self, x: f64, y: f64, radius: f64, limit: usize) -> Vec<(ReferenceId, f64)> {
        let mut found: Vec<(ReferenceId, f64)> = self
            .tree
            .locate_within_distance([x, y], radius * radius)
            .map(|p| {
                let [px, py] = *p.geom();
                (p.data.id, (px - x).hypot(py - y))
            })
            .collect();
        found.sort_by(|a, b| a.1.total_cmp(&b.1).then(a.0.cmp(&b.0)));
        found.truncate(limit);
        found
    }

    /// The frames of `run` with index in `from ..= to`, in index order.
    pub fn run_frames(&self, run: u32, from: u64, to: u64) -> &[(u64, ReferenceId)] {
        let frames = &self.runs[run as usize];
        let start = frames.partition_point(|(i, _)| *i < from);
        let end = frames.partition_point(|(i, _)| *i <= to);
        &frames[start..end]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(name: &str) -> RunId {
        RunId::parse(name).unwrap()
    }

    fn pose(x: f64, y: f64) -> Pose {
        Pose::new(x, y, 0.0).unwrap()
    }

    #[test]
    fn insert_and_remove_run_keep_tree_and_runs_in_step() {
        let mut map = SiteMap::default();
        for i in 0..5 {
            map.insert(ReferenceId::new_v4(), &run("a"), i, &pose(i as f64, 0.0));
            map.insert(ReferenceId::new_v4(), &run("b"), i, &pose(i as f64, 1.0));
        }
        assert_eq!(map.len(), 10);
        assert_eq!(map.remove_run(&run("a")), 5);
        assert_eq!(map.len(), 5);
        assert!(map.nearest(0.0, 0.0).all(|(e, _, _)| map.run_name(e.run).as_str() == "b"));
        assert_eq!(map.remove_run(&run("a")), 0);
    }

    #[test]
    fn a_reference_inserted_twice_is_indexed_once() {
        let mut map = SiteMap::default();
        let (id, other) = (ReferenceId::new_v4(), ReferenceId::new_v4());
        assert!(map.insert(id, &run("a"), 3, &pose(1.0, 0.0)));
        assert!(map.insert(other, &run("a"), 3, &pose(2.0, 0.0)), "another id at the same index is another reference");
        assert!(!map.insert(id, &run("a"), 3, &pose(1.0, 0.0)));
        assert_eq!(map.len(), 2);
        assert_eq!(map.run_frames(0, 0, 10).len(), 2);
    }

    #[test]
    fn within_returns_nearest_first_and_respects_limit() {
        let map = SiteMap::bulk((0..10).map(|i| (ReferenceId::new_v4(), run("a"), i, pose(i as f64, 0.0))));
        let found = map.within(3.2, 0.0, 1.5, 10);
        let distances: Vec<f64> = found.iter().map(|(_, d)| (d * 10.0).round() / 10.0).collect();
        assert_eq!(distances, vec![0.2, 0.8, 1.2]);
        assert_eq!(map.within(3.2, 0.0, 1.5, 2).len(), 2);
    }

    #[test]
    fn run_frames_are_ordered_whatever_the_insertion_order() {
        let mut map = SiteMap::default();
        for i in [4, 1, 3, 0, 2] {
            map.insert(ReferenceId::new_v4(), &run("a"), i, &pose(i as f64, 0.0));
        }
        let indices: Vec<u64> = map.run_frames(0, 1, 3).iter().map(|(i, _)| *i).collect();
        assert_eq!(indices, vec![1, 2, 3]);
    }
}
