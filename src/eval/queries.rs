//! `queries.jsonl`: one query per line (the evaluation contract).
//! `{"id", "image" (relative to the file's folder), "condition", "request" (metadata), "gt": {"cam_from_world": {...}}}`

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::localizer::Rigid;
use crate::pose::CamFromWorld;
use crate::sensor::RequestMetadata;

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct GroundTruth {
    pub cam_from_world: Rigid,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct QueryRecord {
    pub id: String,
    pub image: String,
    #[serde(default = "default_condition")]
    pub condition: String,
    #[serde(default)]
    pub request: RequestMetadata,
    #[serde(default)]
    pub gt: Option<GroundTruth>,
}

fn default_condition() -> String {
    "default".into()
}

/// A parsed query, with its image path resolved and its ground truth checked.
#[derive(Debug, Clone)]
pub struct Query {
    pub line: usize,
    pub record: QueryRecord,
    pub image_path: PathBuf,
    pub gt: Option<CamFromWorld>,
}

/// A line that could not become a query: its 1-based number and the problem.
#[derive(Debug, Clone, PartialEq)]
pub struct QueryLineError {
    pub line: usize,
    pub problem: String,
}

impl std::fmt::Display for QueryLineError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "line {}: {}", self.line, self.problem)
    }
}

/// Reads every line; bad lines come back as errors beside the good queries.
pub fn read_queries(path: &Path) -> anyhow::Result<(Vec<Query>, Vec<QueryLineError>)> {
    let text = std::fs::read_to_string(path).map_err(|e| anyhow::anyhow!("reading {}: {e}", path.display()))?;
    let dir = path.parent().unwrap_or(Path::new("."));
    let (mut good, mut bad) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        match parse_line(line, dir) {
            Ok((record, image_path, gt)) => good.push(Query { line: i + 1, record, image_path, gt }),
            Err(problem) => bad.push(QueryLineError { line: i + 1, problem }),
        }
    }
    Ok((good, bad))
}

fn parse_line(line: &str, dir: &Path) -> Result<(QueryRecord, PathBuf, Option<CamFromWorld>), String> {
    let record: QueryRecord = serde_json::from_str(line).map_err(|e| format!("not a query record: {e}"))?;
    let image_path = dir.join(&record.image);
    if !image_path.is_file() {
        return Err(format!("image {} does not exist", image_path.display()));
    }
    let gt = match &record.gt {
        None => None,
        Some(g) => {
            let q = g.cam_from_world.rotation_wxyz;
            let norm = q.iter().map(|v| v * v).sum::<f64>().sqrt();
            if norm.is_nan() || (norm - 1.0).abs() > 1e-3 {
                return Err(format!("gt rotation_wxyz has norm {norm}; a unit quaternion is required"));
            }
            Some(CamFromWorld::from_wxyz(q, g.cam_from_world.translation).ok_or("gt pose is not finite")?)
        }
    };
    Ok((record, image_path, gt))
}

/// Camera-centre distance (m) and rotation angle (deg) between an estimate and the truth.
pub fn pose_error(est: &CamFromWorld, gt: &CamFromWorld) -> (f64, f64) {
    let t = (est.centre() - gt.centre()).norm();
    let r = est.rotation.angle_to(&gt.rotation).to_degrees();
    (t, r)
}

/// Removes the named sensors from a request ("gps", "heading", "gravity").
pub fn drop_sensors(req: &mut RequestMetadata, drop: &[String]) -> anyhow::Result<()> {
    for d in drop {
        match d.as_str() {
            "gps" => req.gps = None,
            "heading" => req.heading = None,
            "gravity" => req.gravity = None,
            other => anyhow::bail!("unknown sensor '{other}' to drop; allowed: gps, heading, gravity"),
        }
    }
    Ok(())
}
