//! Admission control (DESIGN §6): CPU-heavy work (decoding, vision, inference) runs on at most
//! `workers` blocking threads at once, and a request that cannot get one within `wait` is refused
//! with [`Error::Overloaded`] (HTTP 503 with `Retry-After`, gRPC `RESOURCE_EXHAUSTED` with a
//! `retry-after` entry) rather than queued until its timeout. The wait bounds the queue: at an arrival
//! rate λ at most λ · wait requests are waiting, and each learns within `wait` whether it will run.

use std::time::{Duration, Instant};

use tokio::sync::{Semaphore, SemaphorePermit};

use crate::error::{Error, Result};

/// The CPU workers and the admission rule.
pub struct Admission {
    slots: Semaphore,
    workers: usize,
    wait: Duration,
    retry_after_s: u64,
}

impl Admission {
    /// `workers` concurrent CPU tasks (at least 1); a task waits at most `wait` for one; refusals
    /// suggest retrying after `retry_after_s` seconds.
    pub fn new(workers: usize, wait: Duration, retry_after_s: u64) -> Self {
        let workers = workers.max(1);
        Self { slots: Semaphore::new(workers), workers, wait, retry_after_s }
    }

    /// The retry hint of a refusal, seconds.
    pub fn retry_after_s(&self) -> u64 {
        self.retry_after_s
    }

    /// A worker slot, or `Overloaded` once `wait` has passed with every worker busy.
    pub async fn admit(&self) -> Result<SemaphorePermit<'_>> {
        let started = Instant::now();
        let permit = if self.wait.is_zero() {
            self.slots.try_acquire().ok()
        } else {
            tokio::time::timeout(self.wait, self.slots.acquire()).await.ok().transpose().map_err(Error::internal)?
        };
        permit.ok_or_else(|| Error::Overloaded {
            workers: self.workers,
            waited_ms: started.elapsed().as_millis() as u64,
            retry_after_s: self.retry_after_s,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_task_that_finds_every_worker_busy_past_the_wait_is_refused_with_a_retry_hint() {
        let admission = Admission::new(1, Duration::from_millis(30), 2);
        let held = admission.admit().await.expect("a free worker admits");
        let refused = admission.admit().await.expect_err("the only worker is busy");
        match refused {
            Error::Overloaded { workers: 1, waited_ms, retry_after_s: 2 } => assert!(waited_ms >= 30),
            other => panic!("expected Overloaded, got {other:?}"),
        }
        drop(held);
        let _again = admission.admit().await.expect("a released worker admits again");
    }

    #[tokio::test]
    async fn a_task_waits_for_a_worker_freed_within_the_wait() {
        let admission = std::sync::Arc::new(Admission::new(1, Duration::from_secs(5), 1));
        let held = admission.admit().await.unwrap();
        let waiter = tokio::spawn({
            let admission = admission.clone();
            async move { admission.admit().await.map(|_| ()) }
        });
        tokio::time::sleep(Duration::from_millis(20)).await;
        drop(held);
        waiter.await.unwrap().expect("admitted once the worker is free");
    }

    #[tokio::test]
    async fn zero_wait_refuses_at_once_when_busy() {
        let admission = Admission::new(2, Duration::ZERO, 1);
        let _a = admission.admit().await.unwrap();
        let _b = admission.admit().await.unwrap();
        assert!(matches!(admission.admit().await, Err(Error::Overloaded { workers: 2, .. })));
    }
}
