//! Edits of the reference map (sites created, references registered, runs deleted), applied to the pose
//! index of every replica in the order they were committed.
//!
//! Each replica pairs from a pose index in memory ([`MapIndex`], kept by the service). With PostgreSQL
//! several replicas share the database, so an edit committed through one must reach the index of every
//! other. Otherwise a replica would answer 404 for a site created elsewhere, and pair without references
//! registered elsewhere. So:
//!
//! * **Edits are applied by the storage, never by their caller.**
//!   - With SQLite, one process owns the file, and the edit is applied once its transaction has committed,
//!     under one lock with the commit, so in commit order.
//!   - With PostgreSQL, the edit's transaction notifies it on [`MAP_CHANNEL`], with the payload
//!     `<schema>/<edit as JSON>`. PostgreSQL delivers a notification only on commit and, to each listener,
//!     in commit order. Each replica's listener (`storage::feeds`) applies what it hears, its own edits
//!     included, in that order. So every replica's index follows the database's commits.
//! * **A writer returns once its own index has the edit**, so that a client reads its own writes from the
//!   replica it wrote to. With PostgreSQL the writer waits for its notification to come back (one round
//!   trip to the database, [`Applied`]). If the listener is not connected, the writer does not wait, and
//!   the reload that follows the reconnection brings the edit.
//! * **Edits carry what the index keeps**: ids, run, index, pose. Nothing is read back.
//! * **A listener that may have missed edits reloads** every site from the database ([`MapSnapshot`],
//!   [`MapIndex::replace`]) before it applies the next one. That happens at start, after a lost
//!   connection, and after a notification it cannot read.

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock, Weak};
use std::time::Duration;

use serde::{Deserialize, Serialize};
use tokio::sync::oneshot;
use uuid::Uuid;

use crate::domain::{Pose, Reference, RunId, SiteId};

/// The PostgreSQL notification channel of map edits.
pub(super) const MAP_CHANNEL: &str = "changedet_map";

/// How long a writer waits for its own edit to come back through PostgreSQL before it returns anyway.
/// The round trip takes milliseconds; this only bounds a listener that is stuck, for example while it
/// finds out that its connection died.
const APPLIED_TIMEOUT: Duration = Duration::from_secs(5);

/// One committed edit of the reference map.
#[derive(Debug, Clone, PartialEq)]
pub enum MapEdit {
    /// A site was created.
    SiteCreated(SiteId),
    /// A reference was registered.
    ReferenceAdded {
        /// Its site.
        site: SiteId,
        /// The reference.
        id: Uuid,
        /// Its run.
        run: RunId,
        /// Its frame index in the run.
        index: u64,
        /// Where it was taken.
        pose: Pose,
    },
    /// A run and all its references were deleted.
    RunDeleted {
        /// Its site.
        site: SiteId,
        /// The run.
        run: RunId,
    },
}

impl MapEdit {
    /// The edit of a registered reference.
    pub fn added(reference: &Reference) -> Self {
        Self::ReferenceAdded {
            site: reference.site.clone(),
            id: reference.id,
            run: reference.run.clone(),
            index: reference.index,
            pose: reference.pose,
        }
    }
}

/// Every site and every reference's place in the map, as the database holds them.
#[derive(Debug, Default)]
pub struct MapSnapshot {
    /// Every site, with references or not.
    pub sites: Vec<SiteId>,
    /// Every reference: site, id, run, index, pose.
    pub references: Vec<(SiteId, Uuid, RunId, u64, Pose)>,
}

/// A pose index that the storage keeps equal to the stored map ([`super::Database::serve_map_index`]).
pub trait MapIndex: Send + Sync {
    /// Applies one committed edit. After a reload the edits that follow may include some that the reload
    /// already holds; applied in order on top, they end in the stored state provided that adding a
    /// reference the index has, or deleting a run it does not have, changes nothing.
    fn apply(&self, edit: &MapEdit);
    /// Replaces the whole index with what the database holds.
    fn replace(&self, snapshot: MapSnapshot);
}

/// What a process's writers and its listener share: the index they keep, and the writers that wait for
/// their own edits to be applied.
#[derive(Default)]
pub(super) struct MapSink {
    index: OnceLock<Weak<dyn MapIndex>>,
    waiting: Mutex<Waiting>,
}

#[derive(Default)]
struct Waiting {
    /// Whether the listener is connected and its index loaded: only then does an edit come back.
    listening: bool,
    writers: HashMap<Uuid, oneshot::Sender<()>>,
}

impl MapSink {
    /// Makes `index` the one this process keeps; `false` if it keeps one already.
    pub(super) fn attach(&self, index: Weak<dyn MapIndex>) -> bool {
        self.index.set(index).is_ok()
    }

    fn index(&self) -> Option<Arc<dyn MapIndex>> {
        self.index.get().and_then(Weak::upgrade)
    }

    /// Applies a committed edit to the index, and frees the writer that waits for it, if it is this
    /// process's.
    pub(super) fn apply(&self, edit_id: Option<Uuid>, edit: &MapEdit) {
        if let Some(index) = self.index() {
            index.apply(edit);
        }
        if let Some(writer) =
            edit_id.and_then(|id| self.waiting.lock().expect("map sink lock poisoned").writers.remove(&id))
        {
            let _ = writer.send(());
        }
    }

    /// Replaces the index with what the database holds.
    pub(super) fn replace(&self, snapshot: MapSnapshot) {
        if let Some(index) = self.index() {
            index.replace(snapshot);
        }
    }

    /// From now on, edits come back: writers wait for theirs.
    pub(super) fn listening(&self) {
        self.waiting.lock().expect("map sink lock poisoned").listening = true;
    }

    /// The listener lost its connection: no edit will come back until it has reloaded, so every waiting
    /// writer is freed.
    pub(super) fn deaf(&self) {
        let mut waiting = self.waiting.lock().expect("map sink lock poisoned");
        waiting.listening = false;
        waiting.writers.clear();
    }

    /// A writer's wait for edit `id`, taken before its transaction commits; `None` when the edit will not
    /// come back (no index kept, or the listener is not connected).
    pub(super) fn expect(self: &Arc<Self>, id: Uuid) -> Option<Applied> {
        self.index()?;
        let mut waiting = self.waiting.lock().expect("map sink lock poisoned");
        if !waiting.listening {
            return None;
        }
        let (sender, receiver) = oneshot::channel();
        waiting.writers.insert(id, sender);
        Some(Applied { id, receiver, sink: Arc::clone(self) })
    }
}

/// A writer's wait for its edit to be applied; dropping it stops waiting.
pub(super) struct Applied {
    id: Uuid,
    receiver: oneshot::Receiver<()>,
    sink: Arc<MapSink>,
}

impl Applied {
    /// Waits until the edit is applied, the listener is lost, or [`APPLIED_TIMEOUT`] passes.
    pub(super) async fn wait(mut self) {
        let heard = tokio::time::timeout(APPLIED_TIMEOUT, &mut self.receiver).await;
        if heard.is_err() {
            tracing::warn!(edit = %self.id, "a map edit did not come back from PostgreSQL in time; the index may lag");
        }
    }
}

impl Drop for Applied {
    fn drop(&mut self) {
        self.sink.waiting.lock().expect("map sink lock poisoned").writers.remove(&self.id);
    }
}

/// The edit as it travels in a notification. Unknown fields are ignored, so that a later version may add
/// some; an unknown kind of edit cannot be applied, and makes the listener reload.
#[derive(Debug, Serialize, Deserialize)]
#[serde(tag = "event", rename_all = "snake_case")]
enum Wire {
    SiteCreated { edit: Uuid, site: SiteId },
    ReferenceAdded { edit: Uuid, site: SiteId, id: Uuid, run: RunId, index: u64, x: f64, y: f64, yaw: f64 },
    RunDeleted { edit: Uuid, site: SiteId, run: RunId },
}

/// The JSON that [`MAP_CHANNEL`]'s payload carries after the schema, for edit `id`. It holds no `/`
/// (identifiers are `a-z 0-9 - _`, the rest numbers and field names), so the payload splits at its last.
pub(super) fn encode(id: Uuid, edit: &MapEdit) -> String {
    let wire = match edit.clone() {
        MapEdit::SiteCreated(site) => Wire::SiteCreated { edit: id, site },
        MapEdit::ReferenceAdded { site, id: reference, run, index, pose } => {
            Wire::ReferenceAdded { edit: id, site, id: reference, run, index, x: pose.x, y: pose.y, yaw: pose.yaw }
        }
        MapEdit::RunDeleted { site, run } => Wire::RunDeleted { edit: id, site, run },
    };
    serde_json::to_string(&wire).expect("a map edit serialises")
}

/// The edit of a notification's JSON and its id, or why it is not one.
pub(super) fn decode(json: &str) -> Result<(Uuid, MapEdit), String> {
    let wire: Wire = serde_json::from_str(json).map_err(|e| e.to_string())?;
    Ok(match wire {
        Wire::SiteCreated { edit, site } => (edit, MapEdit::SiteCreated(site)),
        Wire::ReferenceAdded { edit, site, id, run, index, x, y, yaw } => {
            let pose = Pose::new(x, y, yaw).map_err(|e| e.to_string())?;
            (edit, MapEdit::ReferenceAdded { site, id, run, index, pose })
        }
        Wire::RunDeleted { edit, site, run } => (edit, MapEdit::RunDeleted { site, run }),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn edits_travel_exactly_and_without_a_slash() {
        let site = SiteId::parse("lab-1").unwrap();
        let run = RunId::parse("run_7").unwrap();
        let edits = [
            MapEdit::SiteCreated(site.clone()),
            MapEdit::ReferenceAdded {
                site: site.clone(),
                id: Uuid::new_v4(),
                run: run.clone(),
                index: u64::MAX,
                pose: Pose::new(0.1 + 0.2, -1e-300, -3.0).unwrap(),
            },
            MapEdit::RunDeleted { site, run },
        ];
        for edit in edits {
            let id = Uuid::new_v4();
            let json = encode(id, &edit);
            assert!(!json.contains('/'), "{json}");
            assert_eq!(decode(&json).unwrap(), (id, edit), "{json}");
        }
    }

    #[test]
    fn what_is_not_an_edit_is_refused_with_the_reason_and_later_fields_are_ignored() {
        let edit = "\"edit\":\"6f1c7c3a-0000-4000-8000-000000000000\"";
        let site_created = format!("{{\"event\":\"site_created\",{edit},\"site\":\"lab\",\"since\":\"v2\"}}");
        assert_eq!(decode(&site_created).unwrap().1, MapEdit::SiteCreated(SiteId::parse("lab").unwrap()));
        let bad_site = format!("{{\"event\":\"site_created\",{edit},\"site\":\"Bad Name\"}}");
        assert!(decode(&bad_site).unwrap_err().contains("a-z"));
        let unknown = format!("{{\"event\":\"site_deleted\",{edit},\"site\":\"lab\"}}");
        assert!(decode(&unknown).unwrap_err().contains("unknown variant"));
        let off_the_map = format!(
            "{{\"event\":\"reference_added\",{edit},\"site\":\"lab\",\"id\":\"6f1c7c3a-0000-4000-8000-000000000001\",\
             \"run\":\"r\",\"index\":1,\"x\":1e300,\"y\":0,\"yaw\":0}}"
        );
        assert!(decode(&off_the_map).unwrap_err().contains("x"), "the pose's own check refuses it");
    }

    struct Counting(Mutex<Vec<MapEdit>>);

    impl MapIndex for Counting {
        fn apply(&self, edit: &MapEdit) {
            self.0.lock().unwrap().push(edit.clone());
        }
        fn replace(&self, _: MapSnapshot) {}
    }

    #[tokio::test]
    async fn a_writer_waits_for_its_own_edit_only_while_the_listener_hears() {
        let sink = Arc::new(MapSink::default());
        let index: Arc<dyn MapIndex> = Arc::new(Counting(Mutex::new(Vec::new())));
        assert!(sink.expect(Uuid::new_v4()).is_none(), "no index kept: nothing to wait for");
        assert!(sink.attach(Arc::downgrade(&index)));
        assert!(!sink.attach(Arc::downgrade(&index)));
        assert!(sink.expect(Uuid::new_v4()).is_none(), "not listening: the edit will not come back");

        sink.listening();
        let id = Uuid::new_v4();
        let applied = sink.expect(id).unwrap();
        let edit = MapEdit::SiteCreated(SiteId::parse("lab").unwrap());
        sink.apply(Some(id), &edit);
        tokio::time::timeout(Duration::from_secs(1), applied.wait()).await.expect("freed by its edit");

        let lost = sink.expect(Uuid::new_v4()).unwrap();
        sink.deaf();
        tokio::time::timeout(Duration::from_secs(1), lost.wait()).await.expect("freed by the lost listener");
        assert!(sink.expect(Uuid::new_v4()).is_none());

        sink.listening();
        drop(sink.expect(Uuid::new_v4()).unwrap());
        assert!(sink.waiting.lock().unwrap().writers.is_empty(), "a dropped wait leaves nothing behind");
    }
}
