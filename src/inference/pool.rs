//! A fixed pool of ORT sessions of one model.
//!
//! `Session::run` takes `&mut self`, so concurrent requests each need their
//! own session. The pool is created at start (DESIGN §6) and never grows: a
//! caller blocks (on a blocking-pool thread) until a session is free, and the
//! service's admission control bounds how many callers wait.

use std::sync::{Condvar, Mutex};

use ort::session::Session;

/// Sessions of one model.
pub struct SessionPool {
    free: Mutex<Vec<Session>>,
    returned: Condvar,
}

impl SessionPool {
    /// Wraps sessions created by the caller.
    pub fn new(sessions: Vec<Session>) -> Self {
        Self { free: Mutex::new(sessions), returned: Condvar::new() }
    }

    /// Runs `work` with a session, waiting for one to be free. The session goes back to the pool even if
    /// `work` panics (ORT sessions keep no state between runs).
    pub fn with_session<T>(&self, work: impl FnOnce(&mut Session) -> T) -> T {
        let mut free = self.free.lock().expect("session pool lock poisoned");
        let session = loop {
            if let Some(session) = free.pop() {
                break session;
            }
            free = self.returned.wait(free).expect("session pool lock poisoned");
        };
        drop(free);
        let mut lease = Lease { pool: self, session: Some(session) };
        work(lease.session.as_mut().expect("leased session"))
    }
}

struct Lease<'a> {
    pool: &'a SessionPool,
    session: Option<Session>,
}

impl Drop for Lease<'_> {
    fn drop(&mut self) {
        if let Some(session) = self.session.take() {
            self.pool.free.lock().unwrap_or_else(std::sync::PoisonError::into_inner).push(session);
            self.pool.returned.notify_one();
        }
    }
}
