//! Batch registration, shared by the HTTP multipart batch and the gRPC client
//! stream.
//!
//! Items are registered one by one as they arrive (a stream is never held in
//! memory whole), each in its own transaction, and each gets its own outcome:
//! one bad frame does not cost the robot the rest of its run. Items beyond
//! `limits.max_batch_items` are answered `too_many_items` and not stored.
//!
//! A form or stream that breaks off part-way (a malformed part, a body over
//! its limit, a message over the transport limit) cannot be read on, but the
//! items before the break are stored: once one item has been answered the
//! batch is answered too, with those items' outcomes and the break as
//! `aborted`, so that the client knows what to resend. A break before the
//! first item refuses the request as a whole (nothing was stored).
//!
//! A batch that runs long is such a break too. It has a [`TimeLimit`] a little shorter than the request's:
//! once it has passed, the batch reads no further item, an item waiting for a CPU worker or for its site's
//! writer gives up (not stored), and the batch answers with what it stored, before the transport's own
//! time limit would cut it off with a bare 503 that hides what was stored.

use std::time::Duration;

use tokio::time::Instant;

use super::{Caller, RegisterInput, Service};
use crate::domain::{Reference, SiteId};
use crate::error::{Error, Result};

/// When a batch must stop: a deadline, and the limit it came from (for the message).
#[derive(Debug, Clone, Copy)]
pub struct TimeLimit {
    deadline: Instant,
    limit: Duration,
}

impl TimeLimit {
    /// `limit` from now.
    pub fn starting_now(limit: Duration) -> Self {
        Self { deadline: Instant::now() + limit, limit }
    }

    /// The part of a request's time `limit` a batch may use: all but a tenth of it (at most a second), in
    /// which to answer with what it stored before the transport's limit cuts the request off.
    pub fn leaving_time_to_answer(limit: Duration) -> Duration {
        limit - (limit / 10).min(Duration::from_secs(1))
    }

    /// `work` within `limit` when there is one.
    pub async fn maybe<T>(limit: Option<&TimeLimit>, work: impl Future<Output = Result<T>>) -> Result<T> {
        match limit {
            Some(limit) => limit.within(work).await,
            None => work.await,
        }
    }

    /// Whether the deadline has passed.
    pub fn passed(&self) -> bool {
        Instant::now() >= self.deadline
    }

    /// What is said of what the deadline stopped.
    pub fn error(&self) -> Error {
        Error::Unavailable(format!(
            "the batch ran out of its time limit of {:.1} s; nothing after the last item answered was stored",
            self.limit.as_secs_f64()
        ))
    }

    /// `work`'s result, or [`TimeLimit::error`] if the deadline comes first (`work` is then dropped); past
    /// the deadline, `work` is not started at all (a timer polls its future once before it looks at the clock).
    pub async fn within<T>(&self, work: impl Future<Output = Result<T>>) -> Result<T> {
        if self.passed() {
            return Err(self.error());
        }
        tokio::time::timeout_at(self.deadline, work).await.unwrap_or_else(|_| Err(self.error()))
    }
}

/// The outcome of one item.
#[derive(Debug)]
pub struct ItemOutcome {
    /// Position of the item in the batch, from 0.
    pub position: u32,
    /// The stored reference or why it was refused.
    pub result: Result<Reference>,
}

/// A batch in progress for one site.
pub struct Batch<'a> {
    service: &'a Service,
    caller: &'a Caller,
    site: String,
    outcomes: Vec<ItemOutcome>,
    time: TimeLimit,
}

impl<'a> Batch<'a> {
    /// Starts a batch that must end within `time` (see [`Service::batch_time_limit`]); fails at once if the
    /// site does not exist.
    pub fn start(service: &'a Service, caller: &'a Caller, site: &str, time: TimeLimit) -> Result<Self> {
        service.inner.indexes.get(&SiteId::parse(site)?)?;
        Ok(Self { service, caller, site: site.to_owned(), outcomes: Vec::new(), time })
    }

    /// The batch's time limit, which the adapters' reads of the next item are bounded by too.
    pub fn time_limit(&self) -> TimeLimit {
        self.time
    }

    /// The batch's answer once reading stopped, `read` saying how.
    pub fn finish_after(self, read: Result<()>) -> Result<BatchOutcome> {
        match read {
            Err(e) if self.outcomes.is_empty() => Err(e),
            read => Ok(BatchOutcome { items: self.outcomes, aborted: read.err() }),
        }
    }

    /// Registers the next item (or records why it could not even be read); `false` once the batch is out
    /// of time, when the adapter must stop reading and finish with [`TimeLimit::error`].
    pub async fn add(&mut self, item: Result<RegisterInput>) -> bool {
        let position = u32::try_from(self.outcomes.len()).unwrap_or(u32::MAX);
        let limit = self.service.limits().max_batch_items;
        let result = if self.time.passed() {
            Err(self.time.error())
        } else if self.outcomes.len() >= limit {
            Err(Error::TooManyItems { limit })
        } else {
            match item {
                Ok(input) => {
                    self.service.register_reference_within(self.caller, &self.site, input, Some(&self.time)).await
                }
                Err(e) => Err(e),
            }
        };
        self.outcomes.push(ItemOutcome { position, result });
        !self.time.passed()
    }
}

impl Service {
    /// The time limit of a batch whose request arrived now: the server's (`server.request_timeout_s` less
    /// the time to answer), or the client's own deadline less its time to answer when that is sooner.
    pub fn batch_time_limit(&self, client_deadline: Option<Duration>) -> TimeLimit {
        let server = self.inner.batch_time_limit;
        let client = client_deadline.map(TimeLimit::leaving_time_to_answer);
        TimeLimit::starting_now(client.map_or(server, |c| c.min(server)))
    }
}

/// A batch's answer.
#[derive(Debug)]
pub struct BatchOutcome {
    /// One outcome per item read, in order.
    pub items: Vec<ItemOutcome>,
    /// Why the form or stream could not be read past the last item, when it broke off.
    pub aborted: Option<Error>,
}
