//! Identifiers chosen by clients: site and run names.
//!
//! They appear in URLs and in logs, so they are restricted to a small, safe
//! alphabet instead of being escaped everywhere.

use std::fmt;

use super::Invalid;

const MAX_ID_LEN: usize = 64;

fn validate(field: &str, value: &str) -> Result<(), Invalid> {
    if value.is_empty() || value.len() > MAX_ID_LEN {
        return Err(Invalid::new(field, format!("must be 1 to {MAX_ID_LEN} characters, got {}", value.len())));
    }
    let allowed = |c: char| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '-' || c == '_';
    if let Some(bad) = value.chars().find(|c| !allowed(*c)) {
        return Err(Invalid::new(field, format!("may hold only a-z, 0-9, '-' and '_', found {bad:?}")));
    }
    Ok(())
}

macro_rules! client_id {
    ($name:ident, $field:literal, $doc:literal) => {
        #[doc = $doc]
        #[derive(Debug, Clone, PartialEq, Eq, Hash, PartialOrd, Ord, serde::Serialize, serde::Deserialize)]
        #[serde(into = "String", try_from = "String")]
        pub struct $name(String);

        impl TryFrom<String> for $name {
            type Error = Invalid;
            fn try_from(value: String) -> Result<Self, Invalid> {
                Self::parse(&value)
            }
        }

        impl From<$name> for String {
            fn from(id: $name) -> String {
                id.0
            }
        }

        impl $name {
            /// Validates `value` (1–64 characters of `a-z 0-9 - _`).
            pub fn parse(value: &str) -> Result<Self, Invalid> {
                validate($field, value)?;
                Ok(Self(value.to_owned()))
            }

            /// The identifier as text.
            pub fn as_str(&self) -> &str {
                &self.0
            }
        }

        impl fmt::Display for $name {
            fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str(&self.0)
            }
        }
    };
}

client_id!(SiteId, "site_id", "A site (building, floor, store), named by the client.");
client_id!(RunId, "run_id", "A run: one traversal of a site, named by the client.");

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn accepts_safe_names() {
        assert_eq!(SiteId::parse("store-3_b").unwrap().as_str(), "store-3_b");
    }

    #[test]
    fn refuses_empty_long_and_unsafe_names() {
        assert!(SiteId::parse("").is_err());
        assert!(SiteId::parse(&"a".repeat(65)).is_err());
        let err = RunId::parse("Run/1").unwrap_err();
        assert_eq!(err.field, "run_id");
        assert!(err.message.contains("'R'"), "{}", err.message);
    }
}
