//! A COLMAP database holding our keypoints and verified matches, as hloc's `triangulation.py`
//! writes it: cameras and images with the ids of the input model, keypoints in COLMAP's pixel
//! convention, and each pair's matches as a CALIBRATED two-view geometry (already verified
//! against the known poses, so COLMAP's own verification is not run). The schema is COLMAP's,
//! created by `colmap database_creator`; this only fills it.

use std::path::Path;

use rusqlite::{params, Connection};

use crate::map::colmap::Camera;

/// COLMAP's `kMaxNumImages`: pair ids are `id1 · 2147483647 + id2` with id1 < id2.
const MAX_IMAGE_ID: i64 = 2_147_483_647;
/// `TwoViewGeometry::CALIBRATED`.
const CALIBRATED: i64 = 2;

pub struct DbImage<'a> {
    pub id: u32,
    pub name: &'a str,
    pub camera_id: u32,
    pub keypoints: Vec<[f32; 2]>,
}

pub fn pair_id(a: u32, b: u32) -> i64 {
    let (a, b) = (a.min(b) as i64, a.max(b) as i64);
    a * MAX_IMAGE_ID + b
}

fn blob<T: bytemuck::Pod>(v: &[T]) -> Vec<u8> {
    bytemuck::cast_slice(v).to_vec()
}

/// Fills an empty COLMAP database. `matches` are (image id a, image id b, [(keypoint in a,
/// keypoint in b)]); the order within a pair is swapped where COLMAP's pair id needs a < b.
pub fn fill(path: &Path, cameras: &[&Camera], images: &[DbImage], matches: &[(u32, u32, Vec<(u32, u32)>)]) -> rusqlite::Result<()> {
    let mut db = Connection::open(path)?;
    let tx = db.transaction()?;
    for c in cameras {
        tx.execute(
            "INSERT INTO cameras (camera_id, model, width, height, params, prior_focal_length) VALUES (?1, ?2, ?3, ?4, ?5, 1)",
            params![c.id as i64, c.model.colmap_id() as i64, c.width as i64, c.height as i64, blob(&c.params)],
        )?;
    }
    for im in images {
        tx.execute("INSERT INTO images (image_id, name, camera_id) VALUES (?1, ?2, ?3)", params![im.id as i64, im.name, im.camera_id as i64])?;
        tx.execute("INSERT INTO keypoints (image_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)", params![im.id as i64, im.keypoints.len() as i64, blob(&im.keypoints)])?;
    }
    let zero3 = blob(&[0f64; 9]);
    for (a, b, m) in matches {
        let data: Vec<u32> = if a < b { m.iter().flat_map(|&(i, j)| [i, j]).collect() } else { m.iter().flat_map(|&(i, j)| [j, i]).collect() };
        let id = pair_id(*a, *b);
        let rows = m.len() as i64;
        tx.execute("INSERT INTO matches (pair_id, rows, cols, data) VALUES (?1, ?2, 2, ?3)", params![id, rows, blob(&data)])?;
        tx.execute(
            "INSERT INTO two_view_geometries (pair_id, rows, cols, data, config, F, E, H, qvec, tvec) VALUES (?1, ?2, 2, ?3, ?4, ?5, ?5, ?5, ?6, ?7)",
            params![id, rows, blob(&data), CALIBRATED, zero3, blob(&[1f64, 0.0, 0.0, 0.0]), blob(&[0f64; 3])],
        )?;
    }
    tx.commit()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pair_ids_are_colmaps() {
        // COLMAP: image_ids_to_pair_id(1, 2) = 2147483649, symmetric.
        assert_eq!(pair_id(1, 2), 2_147_483_649);
        assert_eq!(pair_id(2, 1), pair_id(1, 2));
    }
}
