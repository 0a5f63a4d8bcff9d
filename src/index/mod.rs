//! The in-memory pose index: for each site, an R*-tree of reference positions
//! and the frame order of every run.
//!
//! Pairing runs on every detection request, so it must not touch SQL: the index
//! answers "which references" from memory and the service then loads just
//! those rows. SQL stays the source of truth; the index is rebuilt from it at
//! start and updated after every committed registration or deletion, this
//! replica's or (PostgreSQL) another's (`storage::map_feed`).

mod pairing;
mod site_map;

pub use pairing::{Pairing, PairingError, PairingParams, PairingRule};
pub use site_map::{IndexedReference, SiteMap};
