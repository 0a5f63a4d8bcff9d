//! Watching a site's changes: each change stored from now on (by any replica), optionally after those
//! stored since a change the client already has.
//!
//! A watch is a task that forwards the storage's announcements ([`FeedEvent`]) of its site and scope into a
//! bounded channel that the adapter streams out (Server-Sent Events, gRPC `WatchChanges`). Delivery is *at
//! least once* in the order the server stored the changes, and a client resumes without loss by naming the
//! last change it received (`after`, or SSE's `Last-Event-ID`):
//!
//! * It subscribes before it reads anything back, so nothing stored meanwhile falls between the two.
//! * Resuming, and whenever announcements may have been lost (the watch fell more than the channel's
//!   capacity behind, or PostgreSQL's listener reconnected), it reads back from the database every change
//!   stored from [`SETTLE`] before the newest it has delivered; falling behind, it first subscribes afresh,
//!   so that what the old subscription still held is not sent as well.
//! * The margin covers changes that commit out of the order of their storage times: a detection's time
//!   is taken just before its row is written, and the insert may then wait for a connection or a lock
//!   (milliseconds normally; at worst the pool's acquire timeout), and replicas' clocks differ a little.
//!   A change that took longer than the margin to commit reaches the live watches but can be missed by a
//!   watch that resumes after a change stored later. A resumed watch may repeat changes of the margin;
//!   each has its id.
//! * It remembers the ids it delivered lately and does not send them twice.
//!
//! Watches are limited in number ([`crate::config::LimitsConfig::max_watches`]; over it 503 /
//! RESOURCE_EXHAUSTED with a retry hint), not in duration: a dashboard may keep one open for days. They end
//! when the client goes, when the server shuts down (with `unavailable`, so the client resumes on
//! another replica or after the restart) and on a database error while reading back.

use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use tokio::sync::broadcast::error::RecvError;
use tokio::sync::{OwnedSemaphorePermit, Semaphore, mpsc, watch};
use tokio_stream::wrappers::ReceiverStream;
use uuid::Uuid;

use super::changes::{parse_change_id, scope};
use super::{Caller, Service};
use crate::domain::{Detection, Invalid, SiteId};
use crate::error::{Error, Result};
use crate::storage::{Database, DetectionScope, FeedEvent, StoredAfter};

/// How far before the newest change delivered a watch reads back (see the module's docs).
pub const SETTLE: Duration = Duration::from_secs(2);

/// Changes read back from the database per query.
const READ_BACK_PAGE: usize = 200;

/// Changes a watch holds ready for a client that reads slowly; beyond it the watch waits, and falls behind
/// the feed, which it then makes good by reading back.
const BUFFER: usize = 16;

/// Above this many remembered ids, those stored [`SETTLE`] before the newest and delivered more than
/// [`FORGET_AFTER`] ago are forgotten.
const REMEMBERED: usize = 1024;

/// How long a delivered id is remembered at least (a read-back may bring it again for that long).
const FORGET_AFTER: Duration = Duration::from_secs(30);

/// What a watch asks for, as the adapters receive it; every field is optional.
#[derive(Debug, Clone, Default, serde::Deserialize, utoipa::IntoParams)]
#[into_params(parameter_in = Query)]
#[serde(deny_unknown_fields)]
pub struct WatchFilter {
    /// The id of the last change the client has: those stored after it (from 2 s before it, so some may
    /// repeat) come first. SSE's `Last-Event-ID` header, when sent, takes its place.
    pub after: Option<String>,
    /// Frame confidence at least this, in [0, 1].
    pub min_confidence: Option<f64>,
    /// The live pose within this map rectangle, metres: `x_min`, `x_max`, `y_min`, `y_max` (each optional).
    pub x_min: Option<f64>,
    /// See `x_min`.
    pub x_max: Option<f64>,
    /// See `x_min`.
    pub y_min: Option<f64>,
    /// See `x_min`.
    pub y_max: Option<f64>,
}

/// The changes a watch sends, then its end; an error is the last item.
pub type ChangeWatch = ReceiverStream<Result<Arc<Detection>>>;

/// The server's allowance of watches, and the signal that ends them at shutdown.
pub(super) struct Watches {
    permits: Arc<Semaphore>,
    limit: usize,
    retry_after_s: u64,
    closing: watch::Sender<bool>,
}

impl Watches {
    pub(super) fn new(limit: usize, retry_after_s: u64) -> Self {
        Self { permits: Arc::new(Semaphore::new(limit)), limit, retry_after_s, closing: watch::channel(false).0 }
    }

    fn admit(&self) -> Result<OwnedSemaphorePermit> {
        if *self.closing.borrow() {
            return Err(shutting_down());
        }
        self.permits
            .clone()
            .try_acquire_owned()
            .map_err(|_| Error::TooManyWatches { limit: self.limit, retry_after_s: self.retry_after_s })
    }
}

fn shutting_down() -> Error {
    Error::Unavailable("the server is shutting down; watch again, after the last change received".into())
}

impl Service {
    /// Opens a watch of a site's changes in the filter's scope. `last_event_id` (SSE's header) replaces
    /// `filter.after` when present. Refused before anything is sent: an unknown site or `after` change,
    /// a bad filter, no watch left in the allowance, a server shutting down.
    pub async fn watch_changes(
        &self,
        caller: &Caller,
        site: &str,
        filter: &WatchFilter,
        last_event_id: Option<&str>,
    ) -> Result<ChangeWatch> {
        let site = SiteId::parse(site)?;
        self.inner.indexes.get(&site)?;
        let scope = scope(filter.min_confidence, [filter.x_min, filter.x_max, filter.y_min, filter.y_max])?;
        // A malformed cursor is told so whether or not a watch is free; looking it up in the database
        // waits until one is.
        let cursor = match last_event_id.filter(|a| !a.is_empty()) {
            Some(id) => Some(("Last-Event-ID", id)),
            None => filter.after.as_deref().filter(|a| !a.is_empty()).map(|id| ("after", id)),
        }
        .map(|(field, after)| {
            parse_change_id(after)
                .map(|id| (field, id))
                .map_err(|_| Error::from(Invalid::new(field, format!("must be the id of a change, got {after:?}"))))
        })
        .transpose()?;
        let permit = self.inner.watches.admit()?;
        let db = self.inner.storage.db.clone();
        let mut delivered = Delivered::since(crate::domain::now().timestamp_micros());
        let resume = match cursor {
            None => false,
            Some((field, id)) => {
                let last = db
                    .get_detection(&site, id)
                    .await?
                    .ok_or_else(|| Error::NotFound(format!("change {id} in site {site} ({field})")))?;
                delivered = Delivered::since(StoredAfter::at(&last).created_us);
                delivered.first_time(&last);
                true
            }
        };
        let announcements = db.subscribe_changes();
        let closing = self.inner.watches.closing.subscribe();
        let (tx, rx) = mpsc::channel(BUFFER);
        tracing::info!(caller = %caller.identity, %site, resume, "change watch opened");
        let watch = Watch { db, site, scope, delivered, tx, closing, _permit: permit };
        tokio::spawn(watch.run(announcements, resume));
        Ok(ReceiverStream::new(rx))
    }

    /// Ends every watch (at shutdown): each sends `unavailable` and closes; new ones are refused.
    pub fn end_watches(&self) {
        self.inner.watches.closing.send_replace(true);
    }

    /// How many watches are open.
    pub fn open_watches(&self) -> usize {
        self.inner.watches.limit - self.inner.watches.permits.available_permits()
    }
}

/// The ids a watch delivered lately (with their storage times and when they were delivered) and the
/// newest storage time among them.
struct Delivered {
    ids: HashMap<Uuid, (i64, Instant)>,
    newest_us: i64,
    /// Forgetting is tried again only once this many ids are remembered (so not on every delivery of a
    /// burst in which nothing can be forgotten yet).
    prune_at: usize,
}

impl Delivered {
    fn since(newest_us: i64) -> Self {
        Self { ids: HashMap::new(), newest_us, prune_at: REMEMBERED }
    }

    /// Records a change's delivery; false if it was delivered already.
    fn first_time(&mut self, d: &Detection) -> bool {
        self.first_time_of(d.id, StoredAfter::at(d).created_us, Instant::now())
    }

    fn first_time_of(&mut self, id: Uuid, stored_us: i64, now: Instant) -> bool {
        if self.ids.insert(id, (stored_us, now)).is_some() {
            return false;
        }
        self.newest_us = self.newest_us.max(stored_us);
        if self.ids.len() > self.prune_at {
            let floor = self.read_back_from().created_us;
            self.ids.retain(|_, (stored, delivered)| *stored >= floor || now.duration_since(*delivered) < FORGET_AFTER);
            self.prune_at = REMEMBERED.max(2 * self.ids.len());
        }
        true
    }

    /// Where reading back starts: [`SETTLE`] before the newest change delivered (or the watch's start).
    fn read_back_from(&self) -> StoredAfter {
        StoredAfter { created_us: self.newest_us.saturating_sub(SETTLE.as_micros() as i64), id: None }
    }
}

/// One open watch.
struct Watch {
    db: Database,
    site: SiteId,
    scope: DetectionScope,
    delivered: Delivered,
    tx: mpsc::Sender<Result<Arc<Detection>>>,
    /// Set at shutdown.
    closing: watch::Receiver<bool>,
    /// Held for the watch's life: its place in the allowance.
    _permit: OwnedSemaphorePermit,
}

/// Whether a watch goes on after a step.
enum Next {
    Continue,
    End,
}

impl Watch {
    async fn run(mut self, mut announcements: tokio::sync::broadcast::Receiver<FeedEvent>, resume: bool) {
        if resume && matches!(self.read_back().await, Next::End) {
            return self.finish();
        }
        loop {
            let mut closing = self.closing.clone();
            let next = tokio::select! {
                () = shut_down(&mut closing) => Next::End,
                () = self.tx.closed() => Next::End,
                event = announcements.recv() => match event {
                    Ok(FeedEvent::Stored(d)) => self.offer(d).await,
                    Ok(FeedEvent::Resync) | Err(RecvError::Lagged(_)) => {
                        // What the old subscription still holds is in the read-back too.
                        announcements = announcements.resubscribe();
                        self.read_back().await
                    }
                    Err(RecvError::Closed) => Next::End,
                },
            };
            if matches!(next, Next::End) {
                return self.finish();
            }
        }
    }

    /// Ends the watch; at shutdown with `unavailable`, which is not waited for (the client may not be
    /// reading).
    fn finish(&self) {
        if *self.closing.borrow() {
            let _ = self.tx.try_send(Err(shutting_down()));
        }
        tracing::debug!(site = %self.site, "change watch ended");
    }

    /// Sends an announced change if it is the watch's and new to it.
    async fn offer(&mut self, d: Arc<Detection>) -> Next {
        if d.site != self.site || !self.scope.contains(&d) || !self.delivered.first_time(&d) {
            return Next::Continue;
        }
        self.send(Ok(d)).await
    }

    /// Sends what was stored since [`Delivered::read_back_from`] and not delivered yet, oldest first.
    async fn read_back(&mut self) -> Next {
        let mut position = self.delivered.read_back_from();
        loop {
            let page = match self.db.list_stored_after(&self.site, &self.scope, position, READ_BACK_PAGE).await {
                Ok(page) => page,
                Err(e) => {
                    let _ = self.send(Err(e)).await;
                    return Next::End;
                }
            };
            let complete = page.len() < READ_BACK_PAGE;
            for d in page {
                position = StoredAfter::at(&d);
                if self.delivered.first_time(&d) && matches!(self.send(Ok(Arc::new(d))).await, Next::End) {
                    return Next::End;
                }
            }
            if complete {
                return Next::Continue;
            }
        }
    }

    /// Sends one item, unless the server shuts down first.
    async fn send(&self, item: Result<Arc<Detection>>) -> Next {
        let last = item.is_err();
        let mut closing = self.closing.clone();
        tokio::select! {
            sent = self.tx.send(item) => if sent.is_ok() && !last { Next::Continue } else { Next::End },
            () = shut_down(&mut closing) => Next::End,
        }
    }
}

/// Resolves once the server shuts down (or the service is gone).
async fn shut_down(closing: &mut watch::Receiver<bool>) {
    // The guard that `wait_for` returns is not `Send`: dropped here.
    let _ = closing.wait_for(|c| *c).await;
}

#[cfg(test)]
mod tests {
    use super::*;

    const SETTLE_US: i64 = SETTLE.as_micros() as i64;

    #[test]
    fn a_change_is_delivered_once_and_read_back_from_a_margin_before_the_newest() {
        let now = Instant::now();
        let mut delivered = Delivered::since(1_000_000_000);
        assert_eq!(delivered.read_back_from(), StoredAfter { created_us: 1_000_000_000 - SETTLE_US, id: None });
        let (a, b) = (Uuid::from_u128(1), Uuid::from_u128(2));
        assert!(delivered.first_time_of(a, 1_000_500_000, now));
        assert!(!delivered.first_time_of(a, 1_000_500_000, now));
        // One stored out of order (older than the newest) moves nothing back.
        assert!(delivered.first_time_of(b, 999_000_000, now));
        assert_eq!(delivered.read_back_from().created_us, 1_000_500_000 - SETTLE_US);
    }

    #[test]
    fn ids_are_forgotten_once_stored_before_the_margin_and_delivered_long_ago() {
        let start = Instant::now();
        let later = start + FORGET_AFTER;
        let mut delivered = Delivered::since(0);
        let (old, recent_delivery) = (Uuid::from_u128(u128::MAX), Uuid::from_u128(u128::MAX - 1));
        assert!(delivered.first_time_of(old, 0, start));
        // Stored as early, but delivered late (by a read-back): kept while a read-back may bring it again.
        assert!(delivered.first_time_of(recent_delivery, 0, later));
        for i in 0..REMEMBERED as u128 {
            assert!(delivered.first_time_of(Uuid::from_u128(i), 10 * SETTLE_US + i as i64, later));
        }
        assert!(!delivered.ids.contains_key(&old));
        assert!(!delivered.first_time_of(recent_delivery, 0, later));
        assert!(!delivered.first_time_of(Uuid::from_u128(REMEMBERED as u128 - 1), 10 * SETTLE_US, later));
        // Nothing could be forgotten in a burst delivered just now: the next attempt waits for twice as many.
        assert!(delivered.prune_at >= REMEMBERED);
    }
}
