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

#[cfg(test)]
mod tests {
    use std::sync::atomic::{AtomicUsize, Ordering};

    use super::*;
    use crate::fusion::Window;
    use crate::localizer::{LocalizeError, LocalizeResult};
    use crate::map::scene::{scene, MapScene};
    use crate::map::Map;
    use crate::sensor::ValidatedRequest;
    use crate::server::engine::MapInfo;

    /// The demo map's scenes, counting how often one is built; it serves nothing else.
    struct Counting {
        map: Map,
        built: AtomicUsize,
    }

    impl Engine for Counting {
        fn localize(&self, _: &[u8], _: &ValidatedRequest, _: &mut Window, _: bool) -> Result<LocalizeResult, LocalizeError> {
            unreachable!("scenes only")
        }
        fn maps(&self) -> Vec<MapInfo> {
            Vec::new()
        }
        fn coverage(&self, _: f64, _: f64, _: f64) -> Vec<String> {
            Vec::new()
        }
        fn scene(&self, id: &str, max_points: usize) -> Option<MapScene> {
            self.built.fetch_add(1, Ordering::SeqCst);
            (id == "lund").then(|| scene(&self.map, "v", max_points))
        }
        fn warm_up(&self) -> Result<(), LocalizeError> {
            Ok(())
        }
    }

    #[tokio::test]
    async fn a_kept_body_is_reused_only_for_the_same_map_version_and_limit() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("maps/lund");
        let engine = Arc::new(Counting { map: Map::load(&dir, &Default::default()).unwrap(), built: AtomicUsize::new(0) });
        let cache = SceneCache::default();
        let get = |version: &str, max: usize| cache.get(engine.clone(), "lund".into(), version.into(), max);
        let first = get("a", 100).await.unwrap().unwrap();
        assert_eq!(get("a", 100).await.unwrap().unwrap(), first);
        assert_eq!(engine.built.load(Ordering::SeqCst), 1, "the same key was built twice");
        get("a", 50).await.unwrap().unwrap();
        get("b", 50).await.unwrap().unwrap();
        assert_eq!(engine.built.load(Ordering::SeqCst), 3, "another limit or version must be rebuilt");
        assert!(cache.get(engine.clone(), "nowhere".into(), "a".into(), 50).await.unwrap().is_none());
    }
}
