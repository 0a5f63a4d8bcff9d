//! Batch registration, shared by the HTTP multipart batch and the gRPC client
//! stream.
//!
//! Items are registered one by one as they arrive (a stream is never held in
//! memory whole), each in its own transaction, and each gets its own outcome:
//! one bad frame does not cost the robot the rest of its run. Items beyond
//! `limits.max_batch_items` are answered `too_many_items` and not stored.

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

    /// The outcomes, in order.
    pub fn finish(self) -> Vec<ItemOutcome> {
        self.outcomes
    }
}
