//! The pose index of every site, kept in step with SQL.
//!
//! Each site has a write gate held across "commit the row, update the index",
//! so that a registration and a run deletion of the same site cannot
//! interleave and leave the index disagreeing with the database. Readers
//! (pairing, radius queries) take only the inner read lock and never wait for
//! SQL.

use std::collections::HashMap;
use std::sync::{Arc, RwLock};

use crate::domain::SiteId;
use crate::error::{Error, Result};
use crate::index::SiteMap;
use crate::storage::Database;

/// One site's index and its write gate.
#[derive(Default)]
pub(super) struct SiteIndex {
    /// Serialises mutations of the site.
    pub writer: tokio::sync::Mutex<()>,
    /// The index itself.
    pub map: RwLock<SiteMap>,
}

/// Every site's index.
pub(super) struct SiteIndexes {
    sites: RwLock<HashMap<SiteId, Arc<SiteIndex>>>,
}

impl SiteIndexes {
    /// Rebuilds every site's index from SQL.
    pub async fn load(db: &Database) -> Result<Self> {
        let mut grouped: HashMap<SiteId, Vec<_>> = HashMap::new();
        for site in db.list_sites().await? {
            grouped.entry(site.id).or_default();
        }
        for (site, id, run, index, pose) in db.all_poses().await? {
            grouped.entry(site).or_default().push((id, run, index, pose));
        }
        let sites = grouped
            .into_iter()
            .map(|(site, refs)| {
                let index = SiteIndex { writer: tokio::sync::Mutex::new(()), map: RwLock::new(SiteMap::bulk(refs)) };
                (site, Arc::new(index))
            })
            .collect();
        Ok(Self { sites: RwLock::new(sites) })
    }

    /// The index of an existing site.
    pub fn get(&self, site: &SiteId) -> Result<Arc<SiteIndex>> {
        self.sites
            .read()
            .expect("site index lock poisoned")
            .get(site)
            .cloned()
            .ok_or_else(|| Error::NotFound(format!("site {site}")))
    }

    /// Adds the empty index of a new site.
    pub fn add_site(&self, site: SiteId) {
        self.sites.write().expect("site index lock poisoned").entry(site).or_default();
    }
}
