//! Announcing stored changes to the watches of this process, whichever replica stored them.
//!
//! Every watch of a process subscribes to one broadcast channel, [`ChangeFeed`]. What feeds it depends on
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
//! connects afresh and announces [`FeedEvent::Resync`], and every watch reads what it may have missed back
//! from the database (as it does when it falls behind the channel); see `service::watch`.

use std::sync::Arc;
use std::time::Duration;

use sqlx::AnyPool;
use sqlx::postgres::PgListener;
use tokio::sync::broadcast;

use crate::domain::Detection;

/// The PostgreSQL notification channel; the payload is `<schema>/<detection id>`.
pub(super) const CHANNEL: &str = "changedet_changes";

/// The statement that notifies a stored detection (bound: [`CHANNEL`], the detection's id), run in the
/// insert's transaction.
pub(super) const NOTIFY: &str = "SELECT pg_notify($1, current_schema() || '/' || $2)";

/// How many announcements a watch may fall behind before it must re-read from the database.
const CAPACITY: usize = 1024;

/// How long the listener waits between attempts to reconnect.
const RECONNECT_PAUSE: Duration = Duration::from_secs(1);

/// What the watches of a process hear.
#[derive(Debug, Clone)]
pub enum FeedEvent {
    /// A change was stored (by this replica or another).
    Stored(Arc<Detection>),
    /// Announcements may have been lost: re-read what was stored since the last change received.
    Resync,
}

/// The broadcast channel of stored changes and, with PostgreSQL, the task that listens for other replicas'.
#[derive(Clone)]
pub(super) struct ChangeFeed {
    sender: broadcast::Sender<FeedEvent>,
    listener: Option<Arc<tokio::task::AbortHandle>>,
}

impl ChangeFeed {
    /// A feed that only this process's inserts announce to (SQLite).
    pub(super) fn local() -> Self {
        Self { sender: broadcast::channel(CAPACITY).0, listener: None }
    }

    /// A feed announced to by PostgreSQL's notifications: connects a listener to `url` (a failure stops the
    /// start) and reads each notified change through `pool`.
    pub(super) async fn postgres(url: &str, pool: AnyPool) -> Result<Self, sqlx::Error> {
        let listener = listen(url).await?;
        let schema: String = sqlx::query_scalar("SELECT current_schema()::text").fetch_one(&pool).await?;
        let sender = broadcast::channel(CAPACITY).0;
        let relay = Relay { url: url.to_owned(), schema, pool, sender: sender.clone() };
        let task = tokio::spawn(relay.run(listener));
        Ok(Self { sender, listener: Some(Arc::new(task.abort_handle())) })
    }

    /// Whether changes reach the feed through PostgreSQL's notifications rather than from the insert.
    pub(super) fn notified_by_database(&self) -> bool {
        self.listener.is_some()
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
        if let Some(listener) = &self.listener {
            listener.abort();
        }
    }
}

async fn listen(url: &str) -> Result<PgListener, sqlx::Error> {
    let mut listener = PgListener::connect(url).await?;
    // A lost connection is then reported (`Ok(None)`) and replaced by the relay, not re-made silently.
    listener.eager_reconnect(false);
    listener.listen(CHANNEL).await?;
    Ok(listener)
}

/// What the listener task needs besides its connection.
struct Relay {
    url: String,
    /// This deployment's schema: notifications from others are ignored.
    schema: String,
    pool: AnyPool,
    sender: broadcast::Sender<FeedEvent>,
}

impl Relay {
    /// Announces every notified change of this schema until aborted. A lost connection is replaced by a
    /// new listener (not left to reconnect on its own, so that the moment it listens again is known) and
    /// then a [`FeedEvent::Resync`] covers whatever was notified in between.
    async fn run(self, mut listener: PgListener) {
        loop {
            let lost = match listener.try_recv().await {
                Ok(Some(notification)) => {
                    self.announce(notification.payload()).await;
                    continue;
                }
                Ok(None) => "connection lost".to_owned(),
                Err(e) => e.to_string(),
            };
            tracing::warn!(cause = %lost, "the change listener lost PostgreSQL; reconnecting");
            listener = loop {
                tokio::time::sleep(RECONNECT_PAUSE).await;
                match listen(&self.url).await {
                    Ok(listener) => break listener,
                    Err(e) => tracing::debug!(error = %e, "the change listener could not reconnect yet"),
                }
            };
            tracing::info!("the change listener listens again; watches re-read what they may have missed");
            let _ = self.sender.send(FeedEvent::Resync);
        }
    }

    async fn announce(&self, payload: &str) {
        let Some((schema, id)) = payload.rsplit_once('/') else {
            return tracing::warn!(payload, "a change notification without a schema");
        };
        // Another deployment's change, or no watch listens (one opened later wants only what is stored
        // after it).
        if schema != self.schema || self.sender.receiver_count() == 0 {
            return;
        }
        match read_detection(&self.pool, id).await {
            Ok(Some(detection)) => {
                let _ = self.sender.send(FeedEvent::Stored(Arc::new(detection)));
            }
            Ok(None) => tracing::warn!(id, "a notified change is not stored"),
            Err(e) => {
                tracing::warn!(error = %e, "a notified change could not be read; watches re-read");
                let _ = self.sender.send(FeedEvent::Resync);
            }
        }
    }
}

async fn read_detection(pool: &AnyPool, id: &str) -> crate::error::Result<Option<Detection>> {
    let row = sqlx::query("SELECT record FROM detections WHERE id = $1").bind(id).fetch_optional(pool).await?;
    row.as_ref().map(super::detections::detection_from_row).transpose()
}
