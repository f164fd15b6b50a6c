//! The set of served maps: loading (strict, tolerant, reload), choosing the map of a request, and
//! what the server says about each map.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use serde::{Deserialize, Serialize};

use super::LocalizeError;
use crate::geodesy::Geodetic;
use crate::map::{LoadOptions, Map};
use crate::sensor::validate::ValidGps;

/// A map and what the server says about it.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct MapSummary {
    pub id: String,
    pub name: String,
    pub version: String,
    pub origin: Geodetic,
    pub num_images: usize,
    pub num_points: usize,
    /// Centre of the reference cameras' x-y box, and the radius that covers it (m).
    pub coverage_center: Geodetic,
    pub coverage_radius_m: f64,
}

/// A bundle the tolerant loader refused, and why (for logs, `/readyz` and metrics).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct MapLoadFailure {
    /// The bundle folder.
    pub dir: PathBuf,
    /// The manifest's map id, when the manifest itself could be read.
    pub map_id: Option<String>,
    pub error: String,
}

/// One loaded bundle with what every query reads of it.
pub struct LoadedMap {
    pub map: Map,
    /// The manifest's sha256 prefix; the manifest lists every file's sha256, so the version
    /// changes whenever any byte of the bundle does.
    pub version: String,
    /// Principal axes of the reference images (the retrieval gate's input).
    pub axes: Vec<Vector3<f64>>,
    /// The last sub-maps' packed descriptors (a reloaded map starts with an empty one).
    pub submaps: super::submap_cache::SubmapCache,
}

impl LoadedMap {
    fn load(dir: &Path, opts: &LoadOptions) -> anyhow::Result<Self> {
        let map = Map::load(dir, opts).map_err(|e| anyhow::anyhow!("{e}"))?;
        let manifest_sha = crate::map::build::file_sha256(&dir.join("manifest.json"))?;
        let version = manifest_sha[..12.min(manifest_sha.len())].to_string();
        let axes = map.images().iter().map(|i| i.axis).collect();
        Ok(Self { map, version, axes, submaps: Default::default() })
    }

    fn summary(&self) -> MapSummary {
        let man = self.map.manifest();
        let [x0, y0, x1, y1] = man.coverage_xy;
        let centre = Vector3::new((x0 + x1) / 2.0, (y0 + y1) / 2.0, 0.0);
        MapSummary {
            id: man.map_id.clone(),
            name: man.name.clone(),
            version: self.version.clone(),
            origin: man.origin,
            num_images: man.num_images,
            num_points: man.num_points,
            coverage_center: self.map.enu_frame().to_geodetic(&centre),
            coverage_radius_m: ((x1 - x0).hypot(y1 - y0)) / 2.0,
        }
    }
}

/// The served maps, all built with the served feature model.
pub struct MapSet {
    maps: Vec<LoadedMap>,
    /// Bundles found but refused by the tolerant load (empty for the strict ones).
    failures: Vec<MapLoadFailure>,
    /// Where the maps came from, so that a reload can read it again.
    dir: Option<PathBuf>,
}

/// How bundles are checked as they load.
pub struct LoadPolicy<'a> {
    pub options: LoadOptions,
    /// sha256 of the feature model the queue runs; every map must have been built with it,
    /// since point descriptors from another network do not match this one's query features.
    pub served_model_sha256: &'a str,
}

impl MapSet {
    /// Exactly these bundles; any failure (including a duplicate id) is an error.
    pub fn load(dirs: &[PathBuf], policy: &LoadPolicy) -> anyhow::Result<Self> {
        if dirs.is_empty() {
            anyhow::bail!("no map bundles given");
        }
        let (maps, failures) = load_each(dirs, policy);
        if let Some(f) = failures.first() {
            anyhow::bail!("map {}: {}", f.dir.display(), f.error);
        }
        Ok(Self { maps, failures, dir: None })
    }

    /// Every bundle at or below `dir`; strict as [`MapSet::load`], or tolerant: a bundle that
    /// fails is logged, skipped and kept in `failures`, and only "none loads" is an error.
    pub fn load_dir(dir: &Path, policy: &LoadPolicy, tolerant: bool) -> anyhow::Result<Self> {
        let dirs = find_bundles(dir)?;
        if dirs.is_empty() {
            anyhow::bail!("no map bundle (a folder with manifest.json) under {}", dir.display());
        }
        let (maps, failures) = load_each(&dirs, policy);
        for f in &failures {
            tracing::error!(bundle = %f.dir.display(), map = f.map_id.as_deref().unwrap_or("?"), error = %f.error, "map bundle refused");
        }
        let dir = Some(dir.to_path_buf());
        match (tolerant, failures.is_empty(), maps.is_empty()) {
            (_, true, _) => Ok(Self { maps, failures, dir }),
            (true, false, false) => Ok(Self { maps, failures, dir }),
            (true, false, true) => anyhow::bail!("no map bundle under {} could be loaded: {}", dir_name(&dir), describe(&failures)),
            // Strict: a bad new bundle can never silently drop a map that is being served.
            (false, false, _) => anyhow::bail!("{} of {} bundles failed: {}", failures.len(), dirs.len(), describe(&failures)),
        }
    }

    pub fn dir(&self) -> Option<&Path> {
        self.dir.as_deref()
    }

    pub fn failures(&self) -> &[MapLoadFailure] {
        &self.failures
    }

    pub fn summaries(&self) -> Vec<MapSummary> {
        self.maps.iter().map(LoadedMap::summary).collect()
    }

    /// Ids of the maps whose coverage intersects the circle.
    pub fn coverage(&self, lat: f64, lon: f64, radius_m: f64) -> Vec<String> {
        let Ok(g) = Geodetic::new(lat, lon, 0.0) else { return Vec::new() };
        self.maps.iter().filter(|m| m.map.covers(&g, radius_m.max(0.0))).map(|m| m.map.id().to_string()).collect()
    }

    /// The request's map: by id, else the one whose coverage holds the GPS fix, else the only one.
    /// `Ok(None)` is "no coverage" (a result, not an error). `radius_m` is the GPS gate radius.
    pub fn select(&self, id: Option<&str>, gps: Option<(&ValidGps, f64)>) -> Result<Option<&LoadedMap>, LocalizeError> {
        let ids = || self.maps.iter().map(|m| m.map.id()).collect::<Vec<_>>().join(", ");
        let covers = |m: &LoadedMap| gps.is_none_or(|(g, r)| m.map.covers(&g.position, r));
        if let Some(id) = id {
            let m = self.maps.iter().find(|m| m.map.id() == id).ok_or_else(|| LocalizeError::UnknownMap { id: id.to_string(), available: ids() })?;
            return Ok(covers(m).then_some(m));
        }
        if gps.is_none() {
            return match self.maps.as_slice() {
                [only] => Ok(Some(only)),
                _ => Err(LocalizeError::validation("map", "missing, and there is no GPS to choose a map by", format!("one of: {}", ids()))),
            };
        }
        let hits: Vec<&LoadedMap> = self.maps.iter().filter(|m| covers(m)).collect();
        match hits.as_slice() {
            [] => Ok(None),
            [one] => Ok(Some(one)),
            _ => Err(LocalizeError::validation(
                "map",
                format!("the GPS position is covered by several maps: {}", hits.iter().map(|m| m.map.id()).collect::<Vec<_>>().join(", ")),
                "one of those map ids",
            )),
        }
    }

    pub fn cached_submaps(&self) -> usize {
        self.maps.iter().map(|m| m.submaps.len()).sum()
    }

    pub fn by_id(&self, id: &str) -> Option<&LoadedMap> {
        self.maps.iter().find(|m| m.map.id() == id)
    }

    /// The first map (warm-up and tests).
    pub fn first(&self) -> &LoadedMap {
        &self.maps[0]
    }
}

/// Loads every bundle it can; a bundle that fails (I/O, checksum, schema, a duplicate id, a
/// different feature model) is reported in the second list instead of failing the others.
fn load_each(dirs: &[PathBuf], policy: &LoadPolicy) -> (Vec<LoadedMap>, Vec<MapLoadFailure>) {
    let mut maps: Vec<LoadedMap> = Vec::new();
    let mut failures = Vec::new();
    for dir in dirs {
        let map_id = crate::map::bundle::read_manifest(dir).ok().map(|m| m.map_id);
        let fail = |error: String| MapLoadFailure { dir: dir.clone(), map_id: map_id.clone(), error };
        match LoadedMap::load(dir, &policy.options) {
            Err(e) => failures.push(fail(format!("{e:#}"))),
            Ok(m) if maps.iter().any(|o| o.map.id() == m.map.id()) => {
                failures.push(fail(format!("another bundle already has the map id '{}'", m.map.id())))
            }
            Ok(m) if m.map.manifest().feature_model_sha256 != policy.served_model_sha256 => failures.push(fail(format!(
                "built with feature model {}, but the served model is {}; rebuild the map",
                m.map.manifest().feature_model_sha256,
                policy.served_model_sha256
            ))),
            Ok(m) => maps.push(m),
        }
    }
    (maps, failures)
}

fn describe(failures: &[MapLoadFailure]) -> String {
    failures.iter().map(|f| format!("{}: {}", f.dir.display(), f.error)).collect::<Vec<_>>().join("; ")
}

fn dir_name(dir: &Option<PathBuf>) -> String {
    dir.as_deref().map(|d| d.display().to_string()).unwrap_or_default()
}

/// Bundles (folders holding `manifest.json`) at or below `dir`, sorted.
pub fn find_bundles(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    if dir.join("manifest.json").is_file() {
        return Ok(vec![dir.to_path_buf()]);
    }
    let entries = std::fs::read_dir(dir).map_err(|e| anyhow::anyhow!("reading maps folder {}: {e}", dir.display()))?;
    let mut subdirs: Vec<PathBuf> = entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_dir()).collect();
    subdirs.sort();
    let mut out = Vec::new();
    for d in subdirs {
        out.extend(find_bundles(&d)?);
    }
    Ok(out)
}
