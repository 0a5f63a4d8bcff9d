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

use super::{Caller, RegisterInput, Service};
use crate::domain::{Reference, SiteId};
use crate::error::{Error, Result};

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
}

impl<'a> Batch<'a> {
    /// Starts a batch; fails at once if the site does not exist.
    pub fn start(service: &'a Service, caller: &'a Caller, site: &str) -> Result<Self> {
        service.inner.indexes.get(&SiteId::parse(site)?)?;
        Ok(Self { service, caller, site: site.to_owned(), outcomes: Vec::new() })
    }

    /// The batch's answer once reading stopped, `read` saying how.
    pub fn finish_after(self, read: Result<()>) -> Result<BatchOutcome> {
        match read {
            Err(e) if self.outcomes.is_empty() => Err(e),
            read => Ok(BatchOutcome { items: self.outcomes, aborted: read.err() }),
        }
    }

    /// Registers the next item (or records why it could not even be read).
    pub async fn add(&mut self, item: Result<RegisterInput>) {
        let position = u32::try_from(self.outcomes.len()).unwrap_or(u32::MAX);
        let limit = self.service.limits().max_batch_items;
        let result = if self.outcomes.len() >= limit {
            Err(Error::TooManyItems { limit })
        } else {
            match item {
                Ok(input) => self.service.register_reference(self.caller, &self.site, input).await,
                Err(e) => Err(e),
            }
        };
        self.outcomes.push(ItemOutcome { position, result });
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
