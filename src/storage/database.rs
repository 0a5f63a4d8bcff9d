//! The SQL connection pool: engine chosen by URL, migrations at start.

use std::path::Path;

use anyhow::Context;
use sqlx::any::{AnyPoolOptions, AnyRow};
use sqlx::{AnyPool, Row};

use super::feeds::{FeedEvent, Feeds};
use super::map_feed::MapIndex;

static SQLITE_MIGRATIONS: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/sqlite");
static POSTGRES_MIGRATIONS: sqlx::migrate::Migrator = sqlx::migrate!("./migrations/postgres");

/// Which SQL engine the URL selected.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Engine {
    /// Embedded SQLite (WAL mode).
    Sqlite,
    /// PostgreSQL.
    Postgres,
}

/// A migrated connection pool, and the feeds that announce the changes and map edits it stores.
#[derive(Clone)]
pub struct Database {
    pub(super) pool: AnyPool,
    pub(super) feed: Feeds,
}

impl Database {
    /// Connects to `url` and applies the engine's migrations.
    pub async fn connect(url: &str, max_connections: u32) -> anyhow::Result<Self> {
        sqlx::any::install_default_drivers();
        let (engine, url) = if url.starts_with("sqlite:") {
            (Engine::Sqlite, sqlite_url(url)?)
        } else {
            (Engine::Postgres, url.to_owned())
        };
        let pool = AnyPoolOptions::new()
            .max_connections(max_connections)
            .acquire_timeout(std::time::Duration::from_secs(10))
            .after_connect(move |conn, _| {
                Box::pin(async move {
                    if engine == Engine::Sqlite {
                        for pragma in [
                            "PRAGMA journal_mode = WAL",
                            "PRAGMA synchronous = NORMAL",
                            "PRAGMA foreign_keys = ON",
                            "PRAGMA busy_timeout = 10000",
                        ] {
                            sqlx::query(pragma).execute(&mut *conn).await?;
                        }
                    }
                    Ok(())
                })
            })
            .connect(&url)
            .await
            .with_context(|| format!("connecting to the database ({})", redact(&url)))?;
        let migrator = match engine {
            Engine::Sqlite => &SQLITE_MIGRATIONS,
            Engine::Postgres => &POSTGRES_MIGRATIONS,
        };
        migrator.run(&pool).await.context("applying database migrations")?;
        let feed = match engine {
            Engine::Sqlite => Feeds::local(),
            Engine::Postgres => Feeds::postgres(&url, pool.clone())
                .await
                .with_context(|| format!("listening for stored changes ({})", redact(&url)))?,
        };
        Ok(Self { pool, feed })
    }

    /// Every change stored from now on, by this process or (PostgreSQL) by any replica.
    pub fn subscribe_changes(&self) -> tokio::sync::broadcast::Receiver<FeedEvent> {
        self.feed.subscribe()
    }

    /// Keeps `index` equal to the stored map from now on (see [`super::map_feed`]): loads it, then applies
    /// every committed site creation, registration and run deletion (with PostgreSQL, every replica's, and
    /// starts relaying their changes too). Returns once it is loaded. One index per database.
    pub async fn serve_map_index(&self, index: std::sync::Weak<dyn MapIndex>) -> crate::error::Result<()> {
        self.feed.serve_map_index(index, &self.pool).await
    }

    /// A trivial round trip, for readiness.
    pub async fn ping(&self) -> Result<(), sqlx::Error> {
        let row: AnyRow = sqlx::query("SELECT 1").fetch_one(&self.pool).await?;
        row.try_get::<i32, _>(0).map(|_| ()).or_else(|_| row.try_get::<i64, _>(0).map(|_| ()))
    }

    /// Closes every connection (at shutdown).
    pub async fn close(&self) {
        self.feed.stop();
        self.pool.close().await;
    }
}

/// Makes SQLite create the file (and its directory) if missing.
fn sqlite_url(url: &str) -> anyhow::Result<String> {
    let path = url.trim_start_matches("sqlite://").trim_start_matches("sqlite:");
    let path = path.split('?').next().unwrap_or_default();
    if !path.is_empty() && path != ":memory:" {
        if let Some(dir) = Path::new(path).parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).with_context(|| format!("creating database directory {}", dir.display()))?;
        }
    }
    Ok(if url.contains("mode=") {
        url.to_owned()
    } else if url.contains('?') {
        format!("{url}&mode=rwc")
    } else {
        format!("{url}?mode=rwc")
    })
}

/// The URL without its password, for error messages.
fn redact(url: &str) -> String {
    match (url.find("://"), url.rfind('@')) {
        (Some(scheme_end), Some(at)) if at > scheme_end => format!("{}://***@{}", &url[..scheme_end], &url[at + 1..]),
        _ => url.to_owned(),
    }
}

/// Whether an error says the database cannot be reached or cannot serve now, as opposed to a fault in
/// the request or in the service: the connection broke or was refused, the pool had none to give, the
/// server is shutting down, starting or out of resources, or (SQLite) the file stayed locked, full or
/// unreadable. A client should retry these later (503 / UNAVAILABLE), not report a bug.
pub fn is_unavailable(e: &sqlx::Error) -> bool {
    match e {
        sqlx::Error::PoolTimedOut
        | sqlx::Error::PoolClosed
        | sqlx::Error::Io(_)
        | sqlx::Error::Tls(_)
        | sqlx::Error::WorkerCrashed => true,
        sqlx::Error::Database(db) => {
            let sqlite = db.try_downcast_ref::<sqlx::sqlite::SqliteError>().is_some();
            db.code().is_some_and(|code| if sqlite { sqlite_unavailable(&code) } else { postgres_unavailable(&code) })
        }
        _ => false,
    }
}

/// PostgreSQL SQLSTATEs of a server that cannot serve now or of work worth retrying: class 08 (connection
/// exception), 53 (insufficient resources: disk full, out of memory, too many connections), 57P01–57P05
/// (shutting down, crashed, not yet accepting connections, …), 57014 (a statement cancelled or timed out),
/// 40001 and 40P01 (serialisation failure, deadlock), 25006 (a write reached a read-only standby, as after
/// a failover), and 55000, with which a database that refuses connections (`ALLOW_CONNECTIONS false`)
/// answers the login (the service's own statements use nothing else that raises it: no sequences).
fn postgres_unavailable(sqlstate: &str) -> bool {
    sqlstate.starts_with("08")
        || sqlstate.starts_with("53")
        || sqlstate.starts_with("57P")
        || matches!(sqlstate, "57014" | "40001" | "40P01" | "25006" | "55000")
}

/// SQLite extended result codes whose primary code (the low byte) is BUSY (5), LOCKED (6), READONLY (8: the
/// file or its directory not writable), IOERR (10), FULL (13) or CANTOPEN (14).
fn sqlite_unavailable(code: &str) -> bool {
    code.parse::<u32>().is_ok_and(|c| matches!(c & 0xff, 5 | 6 | 8 | 10 | 13 | 14))
}

/// Whether an error is a violation of a unique constraint.
pub(super) fn is_unique_violation(e: &sqlx::Error) -> bool {
    matches!(e, sqlx::Error::Database(db) if db.is_unique_violation())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn codes_of_a_database_that_cannot_serve_now_are_told_from_faults() {
        for sqlstate in
            ["08006", "08001", "53300", "53100", "57P01", "57P03", "57014", "40001", "40P01", "25006", "55000"]
        {
            assert!(postgres_unavailable(sqlstate), "{sqlstate}");
        }
        for sqlstate in ["23505", "42P01", "22P02", "22021", "23503"] {
            assert!(!postgres_unavailable(sqlstate), "{sqlstate}");
        }
        for code in ["5", "517", "6", "8", "10", "266", "13", "14"] {
            assert!(sqlite_unavailable(code), "{code}");
        }
        for code in ["1", "19", "2067", "787", "11"] {
            assert!(!sqlite_unavailable(code), "{code}");
        }
    }

    #[test]
    fn sqlite_urls_create_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let url = format!("sqlite://{}/sub/db.sqlite", dir.path().display());
        assert!(sqlite_url(&url).unwrap().ends_with("?mode=rwc"));
        assert!(dir.path().join("sub").is_dir());
        assert_eq!(sqlite_url("sqlite::memory:?cache=shared").unwrap(), "sqlite::memory:?cache=shared&mode=rwc");
    }

    #[test]
    fn passwords_are_redacted() {
        assert_eq!(redact("postgres://u:secret@host/db"), "postgres://***@host/db");
        assert_eq!(redact("sqlite://data/x.db"), "sqlite://data/x.db");
    }
}
