//! The pose index of every site, kept equal to the stored map by the storage ([`MapIndex`]).
//!
//! The storage applies every committed site creation, registration and run deletion, with PostgreSQL every
//! replica's, in commit order (`storage::map_feed`). Readers (pairing, radius queries) take only a site's
//! read lock and never wait for SQL.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use crate::domain::SiteId;
use crate::error::{Error, Result};
use crate::index::SiteMap;
use crate::storage::{MapEdit, MapIndex, MapSnapshot};

/// One site's index, shared by the requests that read it and the storage that edits it.
pub(super) type SiteIndex = RwLock<SiteMap>;

/// Every site's index.
#[derive(Default)]
pub(super) struct SiteIndexes {
    sites: RwLock<HashMap<SiteId, Arc<SiteIndex>>>,
}

impl SiteIndexes {
    /// The index of an existing site.
    pub fn get(&self, site: &SiteId) -> Result<Arc<SiteIndex>> {
        self.sites
            .read()
            .expect("site index lock poisoned")
            .get(site)
            .cloned()
            .ok_or_else(|| Error::NotFound(format!("site {site}")))
    }

    fn get_or_add(&self, site: &SiteId) -> Arc<SiteIndex> {
        if let Ok(index) = self.get(site) {
            return index;
        }
        self.sites.write().expect("site index lock poisoned").entry(site.clone()).or_default().clone()
    }
}

impl MapIndex for SiteIndexes {
    fn apply(&self, edit: &MapEdit) {
        match edit {
            MapEdit::SiteCreated(site) => drop(self.get_or_add(site)),
            MapEdit::ReferenceAdded { site, id, run, index, pose } => {
                self.get_or_add(site).write().expect("site index lock poisoned").insert(*id, run, *index, pose);
            }
            MapEdit::RunDeleted { site, run } => {
                self.get_or_add(site).write().expect("site index lock poisoned").remove_run(run);
            }
        }
    }

    /// New sites are added first, then each site's map is swapped on its own, so that pairing in other
    /// sites does not wait.
    fn replace(&self, snapshot: MapSnapshot) {
        let mut fresh: HashMap<SiteId, Vec<_>> = snapshot.sites.into_iter().map(|site| (site, Vec::new())).collect();
        for (site, id, run, index, pose) in snapshot.references {
            fresh.entry(site).or_default().push((id, run, index, pose));
        }
        let fresh: Vec<_> = fresh.into_iter().collect();
        let indexes: Vec<_> = fresh.iter().map(|(site, _)| self.get_or_add(site)).collect();
        for (index, (_, references)) in indexes.into_iter().zip(fresh) {
            *index.write().expect("site index lock poisoned") = SiteMap::bulk(references);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::domain::{Pose, RunId};

    fn count(indexes: &SiteIndexes, site: &SiteId) -> Option<usize> {
        indexes.get(site).map(|i| i.read().unwrap().len()).ok()
    }

    #[test]
    fn edits_apply_once_and_a_reload_replaces_each_site_in_place() {
        let indexes = SiteIndexes::default();
        let (lab, annex) = (SiteId::parse("lab").unwrap(), SiteId::parse("annex").unwrap());
        let run = RunId::parse("r").unwrap();
        let added = |index: u64| MapEdit::ReferenceAdded {
            site: lab.clone(),
            id: uuid::Uuid::new_v4(),
            run: run.clone(),
            index,
            pose: Pose::new(index as f64, 0.0, 0.0).unwrap(),
        };
        assert_eq!(count(&indexes, &lab), None);
        let first = added(0);
        for edit in
            [MapEdit::SiteCreated(lab.clone()), first.clone(), first, added(1), MapEdit::SiteCreated(lab.clone())]
        {
            indexes.apply(&edit);
        }
        assert_eq!(count(&indexes, &lab), Some(2));
        let before = Arc::as_ptr(&indexes.get(&lab).unwrap());

        let MapEdit::ReferenceAdded { id, pose, .. } = added(5) else { unreachable!() };
        indexes.replace(MapSnapshot {
            sites: vec![lab.clone(), annex.clone()],
            references: vec![(lab.clone(), id, run.clone(), 5, pose)],
        });
        assert_eq!((count(&indexes, &lab), count(&indexes, &annex)), (Some(1), Some(0)));
        assert_eq!(Arc::as_ptr(&indexes.get(&lab).unwrap()), before, "the same site index, swapped in place");

        indexes.apply(&MapEdit::RunDeleted { site: lab.clone(), run });
        assert_eq!(count(&indexes, &lab), Some(0));
    }
}
