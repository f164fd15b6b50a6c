//! The localization core as the transports see it. The server holds one `Arc<dyn Engine>`,
//! shared by HTTP and gRPC, so that both protocols go through exactly the same pipeline
//! (and so that a hot reload can swap the engine atomically).

use serde::{Deserialize, Serialize};

pub use crate::localizer::MapLoadFailure;
use crate::localizer::{LocalizeError, LocalizeResult};
use crate::sensor::ValidatedRequest;
pub use crate::fusion::Window;

/// A WGS84 position.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoPoint {
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
}

/// One loaded map, as `GET /v1/maps` and `ListMaps` report it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapInfo {
    pub id: String,
    pub name: String,
    /// The bundle's content version (checksum prefix).
    pub version: String,
    /// The map frame's East-North-Up origin.
    pub origin: GeoPoint,
    pub num_images: u32,
    pub num_points: u32,
    pub coverage_center: GeoPoint,
    pub coverage_radius_m: f64,
}

/// What the server needs from the localizer. Implemented by `localizer::Localizer`.
pub trait Engine: Send + Sync + 'static {
    /// Blocking and CPU-bound: the server calls it on the blocking pool, with the metadata it
    /// validated before admission. Returns `Overloaded` at once when the localizer's own queue
    /// is full. A frame with odometry is fused with `window` (a stream's; or, `stateless`, one
    /// resumed from the request's `fusion_state`, answered with the next state).
    fn localize(&self, image: &[u8], req: &ValidatedRequest, window: &mut Window, stateless: bool) -> Result<LocalizeResult, LocalizeError>;
    fn maps(&self) -> Vec<MapInfo>;
    /// Ids of the maps whose coverage intersects the circle.
    fn coverage(&self, latitude: f64, longitude: f64, radius_m: f64) -> Vec<String>;
    /// What a map viewer draws of map `id`, at most `max_points` points; `None` for an unknown id.
    fn scene(&self, id: &str, max_points: usize) -> Option<crate::map::scene::MapScene>;
    /// One real inference, for start-up and deep health checks. Blocking.
    fn warm_up(&self) -> Result<(), LocalizeError>;
    /// Requests waiting in the localizer's feature queue, when it reports it.
    fn queue_depth(&self) -> Option<usize> {
        None
    }
    /// Feature-network runs so far by batch size (element i: runs of i frames), when batched.
    fn batch_size_counts(&self) -> Option<Vec<u64>> {
        None
    }
    /// Bundles that were found but refused when this engine was loaded.
    fn map_failures(&self) -> Vec<MapLoadFailure> {
        Vec::new()
    }
    /// Blocking: a new engine over the map bundles as they are on disk now, loaded and
    /// validated beside this one (which keeps serving). None when this engine cannot reload.
    fn reload(&self) -> Option<anyhow::Result<std::sync::Arc<dyn Engine>>> {
        None
    }
}


fn geo_point(g: &crate::geodesy::Geodetic) -> GeoPoint {
    GeoPoint { latitude: g.latitude, longitude: g.longitude, altitude: g.altitude }
}

impl From<&crate::localizer::MapSummary> for MapInfo {
    fn from(m: &crate::localizer::MapSummary) -> Self {
        Self {
            id: m.id.clone(),
            name: m.name.clone(),
            version: m.version.clone(),
            origin: geo_point(&m.origin),
            num_images: u32::try_from(m.num_images).unwrap_or(u32::MAX),
            num_points: u32::try_from(m.num_points).unwrap_or(u32::MAX),
            coverage_center: geo_point(&m.coverage_center),
            coverage_radius_m: m.coverage_radius_m,
        }
    }
}

impl Engine for crate::localizer::Localizer {
    fn localize(&self, image: &[u8], req: &ValidatedRequest, window: &mut Window, stateless: bool) -> Result<LocalizeResult, LocalizeError> {
        crate::localizer::Localizer::localize_in_sequence(self, image, req.clone(), &Default::default(), window, stateless)
    }
    fn maps(&self) -> Vec<MapInfo> {
        crate::localizer::Localizer::maps(self).iter().map(MapInfo::from).collect()
    }
    fn coverage(&self, latitude: f64, longitude: f64, radius_m: f64) -> Vec<String> {
        crate::localizer::Localizer::coverage(self, latitude, longitude, radius_m)
    }
    fn scene(&self, id: &str, max_points: usize) -> Option<crate::map::scene::MapScene> {
        crate::localizer::Localizer::scene(self, id, max_points)
    }
    fn warm_up(&self) -> Result<(), LocalizeError> {
        crate::localizer::Localizer::warm_up(self)
    }
    fn queue_depth(&self) -> Option<usize> {
        Some(self.queue().in_flight())
    }
    fn batch_size_counts(&self) -> Option<Vec<u64>> {
        Some(crate::localizer::Localizer::batch_size_counts(self))
    }
    fn map_failures(&self) -> Vec<MapLoadFailure> {
        crate::localizer::Localizer::map_failures(self).to_vec()
    }
    fn reload(&self) -> Option<anyhow::Result<std::sync::Arc<dyn Engine>>> {
        let dir = self.maps_dir()?;
        Some(self.reload_maps_dir(dir).map(|l| std::sync::Arc::new(l) as std::sync::Arc<dyn Engine>))
    }
}

/// The production engine: every map bundle at or below `dir`, with `cfg`. A bundle that fails
/// its checks is refused (logged, and reported by `map_failures`); an error only when no
/// bundle loads.
pub fn localizer_engine(dir: &std::path::Path, cfg: crate::localizer::LocalizerConfig) -> anyhow::Result<std::sync::Arc<dyn Engine>> {
    let l = crate::localizer::Localizer::from_maps_dir_tolerant(dir, cfg)?;
    Ok(std::sync::Arc::new(l))
}
