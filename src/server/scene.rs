//! `GET /v1/maps/{id}/scene` bodies: built one at a time, and the last one kept.
//!
//! A scene is tens of milliseconds of CPU for a million-point map and goes around admission
//! control (it is not a localization), so at most one is built at once, on the blocking pool,
//! leaving the other cores to localizations. The last body is kept by (map, version, limit):
//! every viewer of the same map after the first gets it without work, and a reload (a new
//! version) never serves a stale one.

use std::sync::{Arc, Mutex};

use axum::body::Bytes;

use super::engine::Engine;

type Key = (String, String, usize);

#[derive(Default)]
pub struct SceneCache {
    build: tokio::sync::Mutex<()>,
    last: Mutex<Option<(Key, Bytes)>>,
}

impl SceneCache {
    fn cached(&self, key: &Key) -> Option<Bytes> {
        let last = self.last.lock().unwrap_or_else(|e| e.into_inner());
        last.as_ref().filter(|(k, _)| k == key).map(|(_, b)| b.clone())
    }

    /// The JSON body of map `id` (at `version`) with at most `max_points` points; `Ok(None)` for
    /// a map the engine does not have.
    pub async fn get(&self, engine: Arc<dyn Engine>, id: String, version: String, max_points: usize) -> Result<Option<Bytes>, String> {
        let key = (id, version, max_points);
        if let Some(b) = self.cached(&key) {
            return Ok(Some(b));
        }
        let _one = self.build.lock().await;
        // Built by the request this one waited for.
        if let Some(b) = self.cached(&key) {
            return Ok(Some(b));
        }
        let id = key.0.clone();
        let built = tokio::task::spawn_blocking(move || engine.scene(&id, max_points).map(|s| serde_json::to_vec(&s)))
            .await
            .map_err(|e| format!("building the scene: {e}"))?;
        let Some(bytes) = built.transpose().map_err(|e| format!("writing the scene: {e}"))? else { return Ok(None) };
        let bytes = Bytes::from(bytes);
        *self.last.lock().unwrap_or_else(|e| e.into_inner()) = Some((key, bytes.clone()));
        Ok(Some(bytes))
    }
}
