//! Use cases on sites.

use super::{Caller, Service};
use crate::domain::{Camera, Invalid, Site, SiteId};
use crate::error::{Error, Result};

const MAX_SITE_NAME_LEN: usize = 200;

impl Service {
    /// Creates a site, with its robots' camera when given (checked: [`Camera::validate`]).
    pub async fn create_site(&self, caller: &Caller, id: &str, name: &str, camera: Option<Camera>) -> Result<Site> {
        let id = SiteId::parse(id)?;
        let camera = camera.map(Camera::validate).transpose()?;
        let name = name.trim();
        if name.chars().count() > MAX_SITE_NAME_LEN {
            return Err(Invalid::new("name", format!("must be at most {MAX_SITE_NAME_LEN} characters")).into());
        }
        // A name is shown on dashboards; a control character has no place there, and PostgreSQL cannot
        // store U+0000 at all (SQLite can), so both refuse them alike.
        if let Some((at, c)) = name.chars().enumerate().find(|(_, c)| c.is_control()) {
            let found = format!("U+{:04X} at character {}", u32::from(c), at + 1);
            return Err(Invalid::new("name", format!("must not contain control characters, found {found}")).into());
        }
        let site = Site {
            name: if name.is_empty() { id.to_string() } else { name.to_owned() },
            id,
            created_at: crate::domain::now(),
            reference_count: 0,
            camera,
        };
        self.inner.storage.db.insert_site(&site).await?;
        tracing::info!(caller = %caller.identity, site = %site.id, camera = site.camera.is_some(), "site created");
        Ok(site)
    }

    /// One site.
    pub async fn get_site(&self, _caller: &Caller, id: &str) -> Result<Site> {
        let id = SiteId::parse(id)?;
        self.inner.storage.db.get_site(&id).await?.ok_or_else(|| Error::NotFound(format!("site {id}")))
    }

    /// Every site.
    pub async fn list_sites(&self, _caller: &Caller) -> Result<Vec<Site>> {
        self.inner.storage.db.list_sites().await
    }
}
