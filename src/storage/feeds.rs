//! Announcing what was stored, whichever replica stored it: changes to the watches of this process, and
//! edits of the reference map to its pose index (see [`super::map_feed`]).
//!
//! Every watch of a process subscribes to one broadcast channel of [`Feeds`]. What feeds it depends on
//! the engine:
//!
//! * SQLite (one process owns the file): the insert announces the change once its statement has committed.
//! * PostgreSQL (replicas share the database): the insert's transaction also calls
//!   `pg_notify('changedet_changes', '<schema>/<id>')`, which PostgreSQL delivers to every listening
//!   connection only when the transaction commits, so no replica hears of a change that is not stored.
//!   Each replica's listener reads the record back and announces it. Channels belong to the database, not
//!   to a schema, so the payload names the schema and a listener ignores other schemas' changes (several
//!   deployments, or the tests, sharing one database).
//!
//! Notifications are not stored: one sent while a listener's connection is down is lost. The listener then
//! connects afresh, reloads the pose index, and announces [`FeedEvent::Resync`]; every watch then reads
//! what it may have missed back from the database (as it does when it falls behind the channel; see
//! `service::watch`). One listening connection per replica serves both channels. A connection that dies
//! without a reset is found by a query after [`PROBE_AFTER`] of silence, and replaced the same way.

use std::sync::{Arc, Mutex, Weak};
use std::time::Duration;

use sqlx::postgres::PgListener;
use sqlx::{Any, AnyConnection, AnyPool, Transaction};
use tokio::sync::{broadcast, mpsc, oneshot};
use uuid::Uuid;

use super::map_feed::{self, MAP_CHANNEL, MapEdit, MapIndex, MapSink};
use crate::domain::Detection;
use crate::error::Error;

type Result<T> = crate::error::Result<T>;

/// The PostgreSQL notification channel of stored changes; the payload is `<schema>/<detection id>`.
const CHANGE_CHANNEL: &str = "changedet_changes";

/// The statement that notifies what a transaction stores (bound: the channel, and the detection's id or
/// the map edit's JSON), run in that transaction.
const NOTIFY: &str = "SELECT pg_notify($1, current_schema() || '/' || $2)";

/// How many announcements a watch may fall behind before it must re-read from the database.
const CAPACITY: usize = 1024;

/// How long the listener waits between attempts to reconnect.
const RECONNECT_PAUSE: Duration = Duration::from_secs(1);

/// How long the listener may hear nothing before it checks that its connection still answers. A connection
/// that died without a reset (a partition, a firewall or NAT that forgot it) looks like a quiet database,
/// for as long as TCP takes to give up (hours), while changes and map edits go unheard.
const PROBE_AFTER: Duration = Duration::from_secs(10);

/// How long that check may take before the connection is taken for dead and replaced.
const PROBE_TIMEOUT: Duration = Duration::from_secs(5);

/// What the watches of a process hear.
#[derive(Debug, Clone)]
pub enum FeedEvent {
    /// A change was stored (by this replica or another).
    Stored(Arc<Detection>),
    /// Announcements may have been lost: re-read what was stored since the last change received.
    Resync,
}

/// The broadcast channel of stored changes, the pose index that map edits go to and, with PostgreSQL, the
/// task that listens for every replica's.
#[derive(Clone)]
pub(super) struct Feeds {
    sender: broadcast::Sender<FeedEvent>,
    map: Arc<MapSink>,
    /// With SQLite: held across an edit's commit and its application, so that edits are applied in commit
    /// order (SQLite commits one writer at a time anyway).
    commit_order: Arc<tokio::sync::Mutex<()>>,
    postgres: Option<Arc<Listening>>,
}

/// The PostgreSQL listener: connected at start, running once the pose index is attached.
struct Listening {
    /// The relay and its connection, until they start.
    idle: Mutex<Option<(Relay, PgListener)>>,
    running: Mutex<Option<tokio::task::AbortHandle>>,
}

impl Feeds {
    /// Feeds that only this process's writes announce to (SQLite).
    pub(super) fn local() -> Self {
        Self {
            sender: broadcast::channel(CAPACITY).0,
            map: Arc::default(),
            commit_order: Arc::default(),
            postgres: None,
        }
    }

    /// Feeds announced to by PostgreSQL's notifications: connects a listener to `url` (a failure stops the
    /// start); it reads each notified change through `pool`. It runs from [`Feeds::serve_map_index`] on.
    pub(super) async fn postgres(url: &str, pool: AnyPool) -> std::result::Result<Self, sqlx::Error> {
        let listener = listen(url).await?;
        let schema: String = sqlx::query_scalar("SELECT current_schema()::text").fetch_one(&pool).await?;
        let sender = broadcast::channel(CAPACITY).0;
        let map = Arc::<MapSink>::default();
        let relay = Relay { url: url.to_owned(), schema, pool, sender: sender.clone(), map: map.clone() };
        let listening = Listening { idle: Mutex::new(Some((relay, listener))), running: Mutex::new(None) };
        Ok(Self { sender, map, commit_order: Arc::default(), postgres: Some(Arc::new(listening)) })
    }

    /// Keeps `index` equal to the stored map from now on: loads it from `pool` and, with PostgreSQL, starts
    /// the listener, which applies every replica's edits and relays their changes. Returns once `index` is
    /// loaded.
    pub(super) async fn serve_map_index(&self, index: Weak<dyn MapIndex>, pool: &AnyPool) -> Result<()> {
        if !self.map.attach(index) {
            return Err(Error::internal(anyhow::anyhow!("a database keeps one map index")));
        }
        let Some(postgres) = &self.postgres else {
            self.map.replace(super::references::map_snapshot(pool).await?);
            return Ok(());
        };
        let (relay, listener) = postgres.idle.lock().expect("listener lock poisoned").take().expect("attached once");
        let (loaded, is_loaded) = oneshot::channel();
        let task = tokio::spawn(relay.run(listener, loaded));
        *postgres.running.lock().expect("listener lock poisoned") = Some(task.abort_handle());
        is_loaded.await.map_err(|_| Error::internal(anyhow::anyhow!("the map listener ended before it loaded")))?
    }

    /// Whether changes reach the feed through PostgreSQL's notifications rather than from the insert.
    pub(super) fn notified_by_database(&self) -> bool {
        self.postgres.is_some()
    }

    /// In `tx`, the insert's transaction, notifies every replica's feed of a stored change (PostgreSQL).
    pub(super) async fn notify_change(&self, tx: &mut AnyConnection, id: Uuid) -> std::result::Result<(), sqlx::Error> {
        notify(tx, CHANGE_CHANNEL, &id.to_string()).await
    }

    /// Commits `tx`, the transaction that made `edit`, and returns once this process's pose index has it
    /// (with PostgreSQL: unless the listener is disconnected, or the edit does not come back in time). With
    /// SQLite the edit is applied here. With PostgreSQL `tx` also notifies it, and the listener applies it
    /// when it hears it back, in commit order with every other replica's edits (see [`super::map_feed`]).
    ///
    /// Commit and application run in a task of their own, so that a caller that goes away in between
    /// cannot leave an edit committed and not applied.
    pub(super) async fn commit_map_edit(&self, tx: Transaction<'static, Any>, edit: MapEdit) -> Result<()> {
        let feeds = self.clone();
        tokio::spawn(async move { feeds.commit_and_apply(tx, &edit).await }).await.map_err(Error::internal)?
    }

    async fn commit_and_apply(&self, mut tx: Transaction<'static, Any>, edit: &MapEdit) -> Result<()> {
        if self.postgres.is_none() {
            let _in_order = self.commit_order.lock().await;
            tx.commit().await?;
            self.map.apply(None, edit);
            return Ok(());
        }
        let id = Uuid::new_v4();
        notify(&mut tx, MAP_CHANNEL, &map_feed::encode(id, edit)).await?;
        let applied = self.map.expect(id);
        tx.commit().await?;
        if let Some(applied) = applied {
            applied.wait().await;
        }
        Ok(())
    }

    /// Announces a change stored by this process.
    pub(super) fn announce(&self, detection: &Detection) {
        // No watch listening is no error.
        let _ = self.sender.send(FeedEvent::Stored(Arc::new(detection.clone())));
    }

    /// A new subscription: every event announced from now on.
    pub(super) fn subscribe(&self) -> broadcast::Receiver<FeedEvent> {
        self.sender.subscribe()
    }

    /// Stops the listener (at shutdown).
    pub(super) fn stop(&self) {
        if let Some(task) =
            self.postgres.as_ref().and_then(|p| p.running.lock().expect("listener lock poisoned").take())
        {
            task.abort();
        }
    }
}

async fn notify(tx: &mut AnyConnection, channel: &str, payload: &str) -> std::result::Result<(), sqlx::Error> {
    sqlx::query(NOTIFY).bind(channel).bind(payload).execute(tx).await.map(drop)
}

async fn listen(url: &str) -> std::result::Result<PgListener, sqlx::Error> {
    let mut listener = PgListener::connect(url).await?;
    // A lost connection is then reported (`Ok(None)`) and replaced by the relay, not re-made silently.
    listener.eager_reconnect(false);
    listener.listen_all([CHANGE_CHANNEL, MAP_CHANNEL]).await?;
    Ok(listener)
}

/// Whether the listener's connection answers a query within [`PROBE_TIMEOUT`]; the error says why not.
/// (Notifications that arrive meanwhile are buffered by the listener, not lost.)
async fn answers(listener: &mut PgListener) -> std::result::Result<(), String> {
    match tokio::time::timeout(PROBE_TIMEOUT, sqlx::query("SELECT 1").execute(&mut *listener)).await {
        Ok(Ok(_)) => Ok(()),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err(format!("no answer to a liveness check in {} s", PROBE_TIMEOUT.as_secs())),
    }
}

/// What the listener task needs besides its connection.
struct Relay {
    url: String,
    /// This deployment's schema: notifications from others are ignored.
    schema: String,
    pool: AnyPool,
    sender: broadcast::Sender<FeedEvent>,
    map: Arc<MapSink>,
}

/// Frees every writer waiting for an edit when the relay ends (aborted at shutdown, or a bug): no edit
/// comes back after that.
struct DeafOnExit(Arc<MapSink>);

impl Drop for DeafOnExit {
    fn drop(&mut self) {
        self.0.deaf();
    }
}

impl Relay {
    /// Loads the pose index (and says so through `loaded`, or why not), then applies every notified map
    /// edit and announces every notified change of this schema until aborted. A lost connection is replaced
    /// by a new listener (not left to reconnect on its own, so that the moment it listens again is known);
    /// the index is then reloaded and a [`FeedEvent::Resync`] covers whatever was notified in between.
    async fn run(self, mut listener: PgListener, loaded: oneshot::Sender<Result<()>>) {
        let _deaf = DeafOnExit(self.map.clone());
        // Changes are read back in a task of their own, so that map edits never wait behind those reads.
        let (changes, notified) = mpsc::channel(CAPACITY);
        tokio::spawn(announce_changes(self.pool.clone(), self.sender.clone(), notified));
        let first = self.reload().await;
        let failed = first.is_err();
        let _ = loaded.send(first);
        if failed {
            return;
        }
        loop {
            let lost = self.relay_until_lost(&mut listener, &changes).await;
            self.map.deaf();
            tracing::warn!(cause = %lost, "the database listener lost PostgreSQL; reconnecting");
            listener = self.reconnect().await;
            tracing::info!(
                "the database listener listens again; the pose index is reloaded, watches re-read what they may have missed"
            );
            let _ = self.sender.send(FeedEvent::Resync);
        }
    }

    /// Relays notifications until the connection is lost; returns why.
    async fn relay_until_lost(&self, listener: &mut PgListener, changes: &mpsc::Sender<String>) -> String {
        loop {
            // Cancelling the wait is safe: sqlx takes a message off the socket only once it is whole.
            match tokio::time::timeout(PROBE_AFTER, listener.try_recv()).await {
                Ok(Ok(Some(notification))) if notification.channel() == MAP_CHANNEL => {
                    if let Err(e) = self.apply_map_edit(notification.payload()).await {
                        return format!("the pose index could not be reloaded: {e}");
                    }
                }
                Ok(Ok(Some(notification))) => self.pass_on_change(notification.payload(), changes),
                Ok(Ok(None)) => return "connection lost".to_owned(),
                Ok(Err(e)) => return e.to_string(),
                Err(_quiet) => {
                    if let Err(lost) = answers(listener).await {
                        return lost;
                    }
                }
            }
        }
    }

    /// A new listener, once one could connect and the pose index was reloaded after it did.
    async fn reconnect(&self) -> PgListener {
        loop {
            tokio::time::sleep(RECONNECT_PAUSE).await;
            let listener = match listen(&self.url).await {
                Ok(listener) => listener,
                Err(e) => {
                    tracing::debug!(error = %e, "the database listener could not reconnect yet");
                    continue;
                }
            };
            match self.reload().await {
                Ok(()) => return listener,
                Err(e) => tracing::debug!(error = %e, "the pose index could not be reloaded yet"),
            }
        }
    }

    /// Replaces the pose index with what the database holds; from then on, writers wait for their edits.
    async fn reload(&self) -> Result<()> {
        self.map.replace(super::references::map_snapshot(&self.pool).await?);
        self.map.listening();
        Ok(())
    }

    /// Whose a payload is.
    fn addressee<'p>(&self, payload: &'p str) -> Addressee<'p> {
        match payload.rsplit_once('/') {
            Some((schema, rest)) if schema == self.schema => Addressee::Us(rest),
            Some(_) => Addressee::Others,
            None => Addressee::Nobody,
        }
    }

    /// Hands a notified change of this schema to [`announce_changes`]; if that has fallen too far behind,
    /// the watches read back instead.
    fn pass_on_change(&self, payload: &str, changes: &mpsc::Sender<String>) {
        let id = match self.addressee(payload) {
            Addressee::Us(id) => id,
            Addressee::Nobody => return tracing::warn!(payload, "a change notification without a schema"),
            Addressee::Others => return,
        };
        // No watch listens: one opened later wants only what is stored after it.
        if self.sender.receiver_count() == 0 {
            return;
        }
        if let Err(mpsc::error::TrySendError::Full(_)) = changes.try_send(id.to_owned()) {
            tracing::warn!("notified changes arrive faster than they are read; watches re-read");
            let _ = self.sender.send(FeedEvent::Resync);
        }
    }

    /// Applies a notified map edit of this schema. One that cannot be read (a later version's kind of edit,
    /// say) cannot be applied: the index is reloaded instead.
    async fn apply_map_edit(&self, payload: &str) -> Result<()> {
        let decoded = match self.addressee(payload) {
            Addressee::Us(json) => map_feed::decode(json),
            Addressee::Nobody => Err("no schema".to_owned()),
            Addressee::Others => return Ok(()),
        };
        match decoded {
            Ok((id, edit)) => {
                self.map.apply(Some(id), &edit);
                Ok(())
            }
            Err(e) => {
                tracing::warn!(payload, error = %e, "a map notification could not be read; the pose index reloads");
                self.reload().await
            }
        }
    }
}

/// Reads each notified change back and announces it to the watches, until the relay ends.
async fn announce_changes(pool: AnyPool, sender: broadcast::Sender<FeedEvent>, mut ids: mpsc::Receiver<String>) {
    while let Some(id) = ids.recv().await {
        match read_detection(&pool, &id).await {
            Ok(Some(detection)) => {
                let _ = sender.send(FeedEvent::Stored(Arc::new(detection)));
            }
            Ok(None) => tracing::warn!(id, "a notified change is not stored"),
            Err(e) => {
                tracing::warn!(error = %e, "a notified change could not be read; watches re-read");
                let _ = sender.send(FeedEvent::Resync);
            }
        }
    }
}

/// Whose a notification is: this deployment's (what follows its schema), another's (channels are the
/// database's, schemas are not), or nobody's (no schema at all).
enum Addressee<'p> {
    Us(&'p str),
    Others,
    Nobody,
}

async fn read_detection(pool: &AnyPool, id: &str) -> Result<Option<Detection>> {
    let row = sqlx::query("SELECT record FROM detections WHERE id = $1").bind(id).fetch_optional(pool).await?;
    row.as_ref().map(super::detections::detection_from_row).transpose()
}
