//! Decoded reference descriptor grids kept between detections.
//!
//! Every detection matches the live frame against the 2T + 1 references of its sequence, whose descriptors
//! were stored (half precision) at registration. A robot's consecutive frames pair with overlapping
//! sequences, so without a cache nearly every request read and decoded the same 21 blobs again (≈ 10 ms of
//! a detection, benches/README.md, ninth session). Descriptor blobs are content-addressed and never
//! rewritten, so an entry never goes stale: a key names one content for good.
//!
//! The cache holds at most `capacity` grids (`[attention] reference_grid_cache`) and drops the least
//! recently used one beyond that; capacity 0 keeps nothing.

use std::collections::HashMap;
use std::sync::{Arc, Mutex};

use crate::vision::DescriptorGrid;

/// A bounded, least-recently-used map from descriptor blob key to decoded grid.
pub struct GridCache {
    capacity: usize,
    state: Mutex<State>,
}

#[derive(Default)]
struct State {
    /// Grid and the tick of its last use.
    grids: HashMap<String, (Arc<DescriptorGrid>, u64)>,
    tick: u64,
}

impl GridCache {
    /// A cache of at most `capacity` grids.
    pub fn new(capacity: usize) -> Self {
        Self { capacity, state: Mutex::new(State::default()) }
    }

    /// The grid stored under `key`, if cached (it becomes the most recently used).
    pub fn get(&self, key: &str) -> Option<Arc<DescriptorGrid>> {
        let mut state = self.lock();
        state.tick += 1;
        let tick = state.tick;
        state.grids.get_mut(key).map(|(grid, used)| {
            *used = tick;
            Arc::clone(grid)
        })
    }

    /// Keeps `grid` under `key`, dropping the least recently used grid when the cache is full.
    pub fn insert(&self, key: &str, grid: Arc<DescriptorGrid>) {
        if self.capacity == 0 {
            return;
        }
        let mut state = self.lock();
        state.tick += 1;
        let tick = state.tick;
        if !state.grids.contains_key(key) && state.grids.len() >= self.capacity {
            // A linear scan: the capacity is a few hundred and this runs once per decoded blob.
            let oldest = state.grids.iter().min_by_key(|(_, (_, used))| *used).map(|(k, _)| k.clone());
            if let Some(oldest) = oldest {
                state.grids.remove(&oldest);
            }
        }
        state.grids.insert(key.to_owned(), (grid, tick));
    }

    #[cfg(test)]
    fn len(&self) -> usize {
        self.lock().grids.len()
    }

    fn lock(&self) -> std::sync::MutexGuard<'_, State> {
        // A panic while holding the lock leaves the map consistent (every operation is one insert or remove).
        self.state.lock().unwrap_or_else(std::sync::PoisonError::into_inner)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn grid(value: f32) -> Arc<DescriptorGrid> {
        Arc::new(DescriptorGrid::new(1, 1, 2, 16, vec![value, 0.0]).unwrap())
    }

    #[test]
    fn the_least_recently_used_grid_goes_first() {
        let cache = GridCache::new(2);
        cache.insert("a", grid(1.0));
        cache.insert("b", grid(0.5));
        assert!(cache.get("a").is_some(), "a is now more recent than b");
        cache.insert("c", grid(0.25));
        assert_eq!(cache.len(), 2);
        assert!(cache.get("b").is_none());
        assert_eq!(cache.get("a").unwrap().cell(0), &[1.0, 0.0]);
        assert_eq!(cache.get("c").unwrap().cell(0), &[0.25, 0.0]);
        // Inserting a key already held replaces it without evicting another.
        cache.insert("c", grid(0.75));
        assert_eq!(cache.len(), 2);
        assert_eq!(cache.get("c").unwrap().cell(0), &[0.75, 0.0]);
        assert!(cache.get("a").is_some());
    }

    #[test]
    fn capacity_zero_keeps_nothing() {
        let cache = GridCache::new(0);
        cache.insert("a", grid(1.0));
        assert_eq!(cache.len(), 0);
        assert!(cache.get("a").is_none());
    }
}
