//! API keys: `Authorization: Bearer KEY` or `x-api-key: KEY`.
//!
//! Keys are kept only as SHA-256 digests and compared in constant time (`subtle`), so neither
//! a timing side channel nor a memory dump of the key table reveals them; they are never
//! logged: a request is tagged with the key's *name* only.

use std::path::Path;

use http::HeaderMap;
use sha2::{Digest, Sha256};
use subtle::ConstantTimeEq;

use super::error::ApiError;

#[derive(Clone)]
struct KeyEntry {
    name: String,
    digest: [u8; 32],
}

/// The set of accepted keys; empty means authentication is off.
#[derive(Clone, Default)]
pub struct ApiKeys {
    keys: Vec<KeyEntry>,
}

/// Who made a request, for logs and per-key rate limits.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Caller {
    Anonymous,
    Key(String),
}

impl std::fmt::Debug for ApiKeys {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ApiKeys").field("names", &self.keys.iter().map(|k| &k.name).collect::<Vec<_>>()).finish()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum KeyFileError {
    #[error("cannot read API keys file {path}: {source}")]
    Read { path: String, source: std::io::Error },
    #[error("API keys file line {line}: {problem} (allowed: `KEY` or `NAME KEY`, KEY of 16 to 512 visible ASCII characters; `#` starts a comment)")]
    Line { line: usize, problem: String },
    #[error("API keys file {0} has no key; remove --api-keys-file to run without authentication")]
    Empty(String),
}

const MIN_KEY_LEN: usize = 16;
const MAX_KEY_LEN: usize = 512;

fn digest(key: &[u8]) -> [u8; 32] {
    Sha256::digest(key).into()
}

impl ApiKeys {
    pub fn disabled() -> Self {
        Self::default()
    }

    pub fn is_enabled(&self) -> bool {
        !self.keys.is_empty()
    }

    /// One key per line, optionally preceded by a name: `NAME KEY`. Blank lines and `#` comments
    /// are skipped. Unnamed keys are called `key-<line>`.
    pub fn parse(text: &str) -> Result<Self, KeyFileError> {
        let mut keys = Vec::new();
        for (i, raw) in text.lines().enumerate() {
            let line_no = i + 1;
            let line = raw.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let parts: Vec<&str> = line.split_whitespace().collect();
            let (name, key) = match parts.as_slice() {
                [key] => (format!("key-{line_no}"), *key),
                [name, key] => (name.to_string(), *key),
                _ => return Err(KeyFileError::Line { line: line_no, problem: format!("{} fields", parts.len()) }),
            };
            if !(MIN_KEY_LEN..=MAX_KEY_LEN).contains(&key.len()) {
                return Err(KeyFileError::Line { line: line_no, problem: format!("key of {} characters", key.len()) });
            }
            if !key.bytes().all(|b| b.is_ascii_graphic()) {
                return Err(KeyFileError::Line { line: line_no, problem: "key has non-visible or non-ASCII characters".into() });
            }
            keys.push(KeyEntry { name, digest: digest(key.as_bytes()) });
        }
        Ok(Self { keys })
    }

    pub fn from_file(path: &Path) -> Result<Self, KeyFileError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| KeyFileError::Read { path: path.display().to_string(), source })?;
        let keys = Self::parse(&text)?;
        if !keys.is_enabled() {
            return Err(KeyFileError::Empty(path.display().to_string()));
        }
        Ok(keys)
    }

    /// True if some key is in both sets (admin keys must not double as user keys).
    pub fn shares_a_key_with(&self, other: &ApiKeys) -> bool {
        self.keys.iter().any(|a| other.keys.iter().any(|b| bool::from(a.digest.ct_eq(&b.digest))))
    }

    pub fn names(&self) -> Vec<String> {
        self.keys.iter().map(|k| k.name.clone()).collect()
    }

    /// Checks a presented key against every entry without early exit, so the time taken does
    /// not depend on which entry (if any) matched.
    fn lookup(&self, presented: &[u8]) -> Option<&str> {
        let d = digest(presented);
        let mut found: Option<&str> = None;
        for k in &self.keys {
            if bool::from(k.digest.ct_eq(&d)) {
                found = Some(&k.name);
            }
        }
        found
    }

    /// Authenticates a request from its headers (HTTP) or metadata (gRPC, same names).
    pub fn authenticate(&self, headers: &HeaderMap) -> Result<Caller, ApiError> {
        if !self.is_enabled() {
            return Ok(Caller::Anonymous);
        }
        let presented = presented_key(headers)?;
        match presented {
            None => Err(ApiError::unauthenticated(
                "missing API key: send `Authorization: Bearer <key>` or `x-api-key: <key>`",
            )),
            Some(key) => match self.lookup(key) {
                Some(name) => Ok(Caller::Key(name.to_string())),
                None => Err(ApiError::unauthenticated("invalid API key")),
            },
        }
    }
}

fn presented_key(headers: &HeaderMap) -> Result<Option<&[u8]>, ApiError> {
    if let Some(v) = headers.get("x-api-key") {
        return Ok(Some(v.as_bytes()));
    }
    let Some(v) = headers.get(http::header::AUTHORIZATION) else { return Ok(None) };
    let v = v.as_bytes();
    const BEARER: &[u8] = b"bearer ";
    if v.len() > BEARER.len() && v[..BEARER.len()].eq_ignore_ascii_case(BEARER) {
        Ok(Some(trim_ascii(&v[BEARER.len()..])))
    } else {
        Err(ApiError::unauthenticated("unsupported Authorization scheme: use `Authorization: Bearer <key>`"))
    }
}

fn trim_ascii(b: &[u8]) -> &[u8] {
    let start = b.iter().position(|c| !c.is_ascii_whitespace()).unwrap_or(b.len());
    let end = b.iter().rposition(|c| !c.is_ascii_whitespace()).map_or(start, |e| e + 1);
    &b[start..end]
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::server::error::ErrorKind;

    const K1: &str = "k1-0123456789abcdef";
    const K2: &str = "k2-0123456789abcdef";

    fn keys() -> ApiKeys {
        ApiKeys::parse(&format!("# comment\n\nalice {K1}\n{K2}\n")).unwrap()
    }

    fn headers(name: &str, value: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        h.insert(http::HeaderName::from_bytes(name.as_bytes()).unwrap(), value.parse().unwrap());
        h
    }

    #[test]
    fn bearer_and_x_api_key() {
        let k = keys();
        assert_eq!(k.authenticate(&headers("authorization", &format!("Bearer {K1}"))).unwrap(), Caller::Key("alice".into()));
        assert_eq!(k.authenticate(&headers("authorization", &format!("bearer  {K2} "))).unwrap(), Caller::Key("key-4".into()));
        assert_eq!(k.authenticate(&headers("x-api-key", K1)).unwrap(), Caller::Key("alice".into()));
    }

    #[test]
    fn missing_wrong_and_prefix_keys_are_rejected() {
        let k = keys();
        let e = k.authenticate(&HeaderMap::new()).unwrap_err();
        assert_eq!(e.kind, ErrorKind::Unauthenticated);
        assert!(e.message.contains("missing API key"));
        assert!(k.authenticate(&headers("x-api-key", "k1-0123456789abcdeX")).is_err());
        assert!(k.authenticate(&headers("x-api-key", &K1[..K1.len() - 1])).is_err());
        assert!(k.authenticate(&headers("authorization", &format!("Basic {K1}"))).is_err());
        // The error never echoes the presented key.
        let e = k.authenticate(&headers("x-api-key", "not-a-key-but-secret")).unwrap_err();
        assert!(!e.message.contains("secret"));
    }

    #[test]
    fn disabled_lets_everyone_in() {
        assert_eq!(ApiKeys::disabled().authenticate(&HeaderMap::new()).unwrap(), Caller::Anonymous);
    }

    #[test]
    fn key_file_errors_name_the_line() {
        assert!(matches!(ApiKeys::parse("short"), Err(KeyFileError::Line { line: 1, .. })));
        assert!(matches!(ApiKeys::parse("a b c"), Err(KeyFileError::Line { line: 1, .. })));
        let dbg = format!("{:?}", keys());
        assert!(!dbg.contains(K1), "Debug must not print keys: {dbg}");
    }
}
