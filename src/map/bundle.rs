//! The on-disk map bundle and the loaded, validated, memory-mapped [`Map`].
//!
//! A bundle is a directory (see `maps/README.md`):
//! - `manifest.json`: format version, id, name, origin, counts, build parameters, checksums;
//! - `images.json`: COLMAP id and file name of every reference image;
//! - `images.safetensors`: cameras, poses, centres, principal axes, CSR image → point ids;
//! - `points.safetensors`: xyz (f32), descriptor (f16 × 64), observation count, colour;
//! - `global.safetensors`: the VLAD codebook and one global descriptor per image (f16);
//! - `keypoints.safetensors` (version 2): every reference's XFeat keypoints (xy, descriptor,
//!   score) and the point each observes, from which the point descriptors were averaged.
//!
//! Version-1 bundles (no keypoints) still load; [`Map::image_keypoints`] is then `None`.
//!
//! Loading memory-maps the safetensors files and validates *everything* before a `Map` exists, so a
//! bad bundle is refused whole. Per-point arrays stay in the page cache (zero copy); images are
//! decoded into owned structs (they are few and touched by every query).

use std::collections::BTreeMap;
use std::ops::Range;
use std::path::{Path, PathBuf};

use half::f16;
use nalgebra::{UnitQuaternion, Vector3};
use rstar::primitives::GeomWithData;
use rstar::RTree;
use safetensors::{tensor::TensorView, Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::geodesy::{EnuFrame, Geodetic};
use crate::pose::camera::{Camera, CameraModel};

pub const FORMAT_NAME: &str = "sensloc-map";
/// Bumped on any incompatible change; loaders refuse versions newer than theirs.
pub const FORMAT_VERSION: u32 = 2;
/// Dimension of XFeat descriptors.
pub const DESCRIPTOR_DIM: usize = 64;
/// Longest camera parameter vector (OPENCV); shorter models are zero-padded on disk.
const MAX_PARAMS: usize = 8;

pub const FILE_MANIFEST: &str = "manifest.json";
pub const FILE_IMAGES_JSON: &str = "images.json";
pub const FILE_IMAGES: &str = "images.safetensors";
pub const FILE_POINTS: &str = "points.safetensors";
pub const FILE_GLOBAL: &str = "global.safetensors";
pub const FILE_KEYPOINTS: &str = "keypoints.safetensors";
/// `keypoint_point` of a keypoint that observes no 3D point.
pub const NO_POINT: u32 = u32::MAX;

#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    pub format: String,
    pub format_version: u32,
    pub map_id: String,
    pub name: String,
    /// WGS84 origin of the map's local ENU frame.
    pub origin: Geodetic,
    pub num_cameras: usize,
    pub num_images: usize,
    pub num_points: usize,
    pub num_observations: usize,
    pub descriptor_dim: usize,
    pub vlad_clusters: usize,
    /// Keypoints over all images (version 2; absent when the bundle holds none).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub num_keypoints: Option<usize>,
    /// Axis-aligned x-y box of the reference camera centres, map metres: [min_x, min_y, max_x, max_y].
    pub coverage_xy: [f64; 4],
    pub feature_model_sha256: String,
    /// Build parameters and statistics (free-form; written by `map build`).
    pub build: serde_json::Value,
    /// sha256 (hex) of every file except the manifest.
    pub files: BTreeMap<String, String>,
}

#[derive(Debug, thiserror::Error)]
pub enum BundleError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: not a sensloc map manifest: {what}")]
    Manifest { path: PathBuf, what: String },
    #[error("{path}: map format version {found} is newer than this sensloc supports ({supported}); upgrade sensloc")]
    NewerVersion { path: PathBuf, found: u32, supported: u32 },
    #[error("{path}: sha256 mismatch (manifest {expected}, file {found}): the file is damaged or was changed after the build")]
    Checksum { path: PathBuf, expected: String, found: String },
    #[error("{path}: {what}")]
    Safetensors { path: PathBuf, what: String },
    #[error("{path}: tensor `{name}`: {what}")]
    Tensor { path: PathBuf, name: &'static str, what: String },
    #[error("invalid map: {0}")]
    Invalid(String),
    #[error("cannot write bundle {path}: {what}")]
    Write { path: PathBuf, what: String },
}

type Result<T> = std::result::Result<T, BundleError>;

/// A reference image as stored in the map frame.
#[derive(Debug, Clone, PartialEq)]
pub struct MapImage {
    /// The image's id in the source COLMAP model.
    pub colmap_id: u32,
    pub name: String,
    /// Index into [`Map::cameras`].
    pub camera: usize,
    /// cam_from_world: X_cam = R X_world + t.
    pub rotation: UnitQuaternion<f64>,
    pub translation: Vector3<f64>,
    /// Camera centre in the map frame, −Rᵀt.
    pub centre: Vector3<f64>,
    /// Principal (optical) axis in the map frame, Rᵀ (0, 0, 1).
    pub axis: Vector3<f64>,
}

impl MapImage {
    pub fn new(colmap_id: u32, name: String, camera: usize, rotation: UnitQuaternion<f64>, translation: Vector3<f64>) -> Self {
        let rt = rotation.inverse();
        let centre = -(rt * translation);
        let axis = rt * Vector3::z();
        Self { colmap_id, name, camera, rotation, translation, centre, axis }
    }
}

/// Everything a bundle holds, owned; what the builder and the synthetic generator produce.
#[derive(Debug, Clone)]
pub struct MapContents {
    pub map_id: String,
    pub name: String,
    pub origin: Geodetic,
    pub cameras: Vec<Camera>,
    pub images: Vec<MapImage>,
    /// CSR image → point indices: points of image i are `point_ids[offsets[i]..offsets[i+1]]`.
    pub image_point_offsets: Vec<u64>,
    pub image_point_ids: Vec<u32>,
    pub point_xyz: Vec<[f32; 3]>,
    /// `num_points × 64`, L2-normalised before rounding to f16.
    pub point_descriptors: Vec<f16>,
    pub point_num_obs: Vec<u32>,
    pub point_rgb: Vec<[u8; 3]>,
    /// `k × 64` VLAD cluster centres.
    pub vlad_centroids: Vec<f32>,
    /// `num_images × k·64`.
    pub image_global: Vec<f16>,
    pub feature_model_sha256: String,
    pub build: serde_json::Value,
    /// Per-reference keypoints (version 2); `None` writes a bundle without them.
    pub keypoints: Option<KeypointArrays>,
}

/// Every reference's keypoints, CSR by image: those of image i are `offsets[i]..offsets[i+1]`.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct KeypointArrays {
    pub offsets: Vec<u64>,
    /// Original-image pixels, COLMAP convention.
    pub xy: Vec<[f32; 2]>,
    /// `len × 64`, L2-normalised before rounding.
    pub descriptors: Vec<f16>,
    /// Detection score in [0, 1].
    pub scores: Vec<f32>,
    /// The 3D point each observes, or [`NO_POINT`].
    pub points: Vec<u32>,
}

/// One reference's keypoints in a loaded map.
#[derive(Debug, Clone, Copy)]
pub struct ImageKeypoints<'a> {
    pub xy: &'a [[f32; 2]],
    pub descriptors: &'a [f16],
    pub scores: &'a [f32],
    pub points: &'a [u32],
}

impl ImageKeypoints<'_> {
    pub fn len(&self) -> usize {
        self.xy.len()
    }
    pub fn is_empty(&self) -> bool {
        self.xy.is_empty()
    }
    pub fn descriptor(&self, k: usize) -> &[f16] {
        &self.descriptors[k * DESCRIPTOR_DIM..(k + 1) * DESCRIPTOR_DIM]
    }
}

#[derive(Serialize, Deserialize)]
struct ImageEntry {
    id: u32,
    name: String,
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> BundleError + '_ {
    move |source| BundleError::Io { path: path.to_path_buf(), source }
}

fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

/// A map id is used in URLs and file names: `[a-z0-9_-]{1,64}`.
pub fn valid_map_id(id: &str) -> bool {
    !id.is_empty() && id.len() <= 64 && id.bytes().all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_' || b == b'-')
}

// ---------------------------------------------------------------------------------------------
// Writing

struct Owned {
    dtype: Dtype,
    shape: Vec<usize>,
    bytes: Vec<u8>,
}

impl safetensors::View for &Owned {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> std::borrow::Cow<'_, [u8]> {
        std::borrow::Cow::Borrowed(&self.bytes)
    }
    fn data_len(&self) -> usize {
        self.bytes.len()
    }
}

fn owned<T: bytemuck::Pod>(dtype: Dtype, shape: Vec<usize>, data: &[T]) -> Owned {
    Owned { dtype, shape, bytes: bytemuck::cast_slice(data).to_vec() }
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = path.with_extension("partial");
    std::fs::write(&tmp, bytes).map_err(io_err(&tmp))?;
    std::fs::rename(&tmp, path).map_err(io_err(path))
}

fn safetensors_bytes(path: &Path, tensors: Vec<(&str, Owned)>) -> Result<Vec<u8>> {
    let views: Vec<(&str, &Owned)> = tensors.iter().map(|(n, t)| (*n, t)).collect();
    safetensors::serialize(views, None).map_err(|e| BundleError::Write { path: path.to_path_buf(), what: e.to_string() })
}

impl MapContents {
    /// Checks the owned arrays' shapes (the loader re-checks everything from disk).
    fn check_shapes(&self) -> std::result::Result<(), String> {
        let (n, p) = (self.images.len(), self.point_xyz.len());
        let k = self.vlad_centroids.len() / DESCRIPTOR_DIM;
        if self.image_point_offsets.len() != n + 1 {
            return Err(format!("image_point_offsets has {} entries for {n} images", self.image_point_offsets.len()));
        }
        if self.point_descriptors.len() != p * DESCRIPTOR_DIM || self.point_num_obs.len() != p || self.point_rgb.len() != p {
            return Err("per-point arrays disagree in length".into());
        }
        if k == 0 || self.vlad_centroids.len() != k * DESCRIPTOR_DIM || self.image_global.len() != n * k * DESCRIPTOR_DIM {
            return Err("VLAD codebook / global descriptors have the wrong size".into());
        }
        if !valid_map_id(&self.map_id) {
            return Err(format!("map id {:?} must match [a-z0-9_-]{{1,64}}", self.map_id));
        }
        if let Some(k) = &self.keypoints {
            let len = k.xy.len();
            if k.offsets.len() != n + 1 || k.descriptors.len() != len * DESCRIPTOR_DIM || k.scores.len() != len || k.points.len() != len {
                return Err("keypoint arrays disagree in length".into());
            }
        }
        Ok(())
    }

    /// Writes the bundle into `dir` (created if needed). Every file is written to a temporary name
    /// and renamed; the manifest goes last, so a crash leaves either the old manifest (whose
    /// checksums then refuse the new files) or a complete new bundle.
    pub fn write(&self, dir: &Path) -> Result<Manifest> {
        self.check_shapes().map_err(|what| BundleError::Write { path: dir.to_path_buf(), what })?;
        std::fs::create_dir_all(dir).map_err(io_err(dir))?;
        let (n, p, c) = (self.images.len(), self.point_xyz.len(), self.cameras.len());
        let k = self.vlad_centroids.len() / DESCRIPTOR_DIM;
        let mut files = BTreeMap::new();

        let entries: Vec<ImageEntry> = self.images.iter().map(|i| ImageEntry { id: i.colmap_id, name: i.name.clone() }).collect();
        let json = serde_json::to_vec_pretty(&entries).map_err(|e| BundleError::Write { path: dir.to_path_buf(), what: e.to_string() })?;
        files.insert(FILE_IMAGES_JSON.to_string(), sha256_hex(&json));
        write_atomic(&dir.join(FILE_IMAGES_JSON), &json)?;

        let mut params = vec![0.0f64; c * MAX_PARAMS];
        for (i, cam) in self.cameras.iter().enumerate() {
            params[i * MAX_PARAMS..i * MAX_PARAMS + cam.params.len()].copy_from_slice(&cam.params);
        }
        let q: Vec<f64> = self.images.iter().flat_map(|i| {
            let q = i.rotation.quaternion();
            [q.w, q.i, q.j, q.k]
        }).collect();
        let v3 = |f: &dyn Fn(&MapImage) -> Vector3<f64>| -> Vec<f64> { self.images.iter().flat_map(|i| { let v = f(i); [v.x, v.y, v.z] }).collect() };
        let tensors = vec![
            ("camera_model_id", owned(Dtype::I32, vec![c], &self.cameras.iter().map(|c| c.model.colmap_id()).collect::<Vec<_>>())),
            ("camera_size", owned(Dtype::U32, vec![c, 2], &self.cameras.iter().flat_map(|c| [c.width, c.height]).collect::<Vec<_>>())),
            ("camera_params", owned(Dtype::F64, vec![c, MAX_PARAMS], &params)),
            ("image_camera", owned(Dtype::U32, vec![n], &self.images.iter().map(|i| i.camera as u32).collect::<Vec<_>>())),
            ("image_cam_from_world_q", owned(Dtype::F64, vec![n, 4], &q)),
            ("image_cam_from_world_t", owned(Dtype::F64, vec![n, 3], &v3(&|i| i.translation))),
            ("image_center", owned(Dtype::F64, vec![n, 3], &v3(&|i| i.centre))),
            ("image_axis", owned(Dtype::F64, vec![n, 3], &v3(&|i| i.axis))),
            ("image_point_offsets", owned(Dtype::U64, vec![n + 1], &self.image_point_offsets)),
            ("image_point_ids", owned(Dtype::U32, vec![self.image_point_ids.len()], &self.image_point_ids)),
        ];
        let path = dir.join(FILE_IMAGES);
        let bytes = safetensors_bytes(&path, tensors)?;
        files.insert(FILE_IMAGES.to_string(), sha256_hex(&bytes));
        write_atomic(&path, &bytes)?;

        let tensors = vec![
            ("point_xyz", owned(Dtype::F32, vec![p, 3], &self.point_xyz)),
            ("point_descriptor", owned(Dtype::F16, vec![p, DESCRIPTOR_DIM], &self.point_descriptors)),
            ("point_num_obs", owned(Dtype::U32, vec![p], &self.point_num_obs)),
            ("point_rgb", owned(Dtype::U8, vec![p, 3], &self.point_rgb)),
        ];
        let path = dir.join(FILE_POINTS);
        let bytes = safetensors_bytes(&path, tensors)?;
        files.insert(FILE_POINTS.to_string(), sha256_hex(&bytes));
        write_atomic(&path, &bytes)?;
        drop(bytes);

        let tensors = vec![
            ("vlad_centroids", owned(Dtype::F32, vec![k, DESCRIPTOR_DIM], &self.vlad_centroids)),
            ("image_global", owned(Dtype::F16, vec![n, k * DESCRIPTOR_DIM], &self.image_global)),
        ];
        let path = dir.join(FILE_GLOBAL);
        let bytes = safetensors_bytes(&path, tensors)?;
        files.insert(FILE_GLOBAL.to_string(), sha256_hex(&bytes));
        write_atomic(&path, &bytes)?;

        if let Some(kp) = &self.keypoints {
            let len = kp.xy.len();
            let tensors = vec![
                ("keypoint_offsets", owned(Dtype::U64, vec![n + 1], &kp.offsets)),
                ("keypoint_xy", owned(Dtype::F32, vec![len, 2], &kp.xy)),
                ("keypoint_descriptor", owned(Dtype::F16, vec![len, DESCRIPTOR_DIM], &kp.descriptors)),
                ("keypoint_score", owned(Dtype::F32, vec![len], &kp.scores)),
                ("keypoint_point", owned(Dtype::U32, vec![len], &kp.points)),
            ];
            let path = dir.join(FILE_KEYPOINTS);
            let bytes = safetensors_bytes(&path, tensors)?;
            files.insert(FILE_KEYPOINTS.to_string(), sha256_hex(&bytes));
            write_atomic(&path, &bytes)?;
        } else {
            // A stale keypoint file of an earlier build must not be read as this bundle's.
            let _ = std::fs::remove_file(dir.join(FILE_KEYPOINTS));
        }

        let mut cov = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for i in &self.images {
            cov = [cov[0].min(i.centre.x), cov[1].min(i.centre.y), cov[2].max(i.centre.x), cov[3].max(i.centre.y)];
        }
        if n == 0 {
            cov = [0.0; 4];
        }
        let manifest = Manifest {
            format: FORMAT_NAME.into(),
            format_version: FORMAT_VERSION,
            map_id: self.map_id.clone(),
            name: self.name.clone(),
            origin: self.origin,
            num_cameras: c,
            num_images: n,
            num_points: p,
            num_observations: self.image_point_ids.len(),
            descriptor_dim: DESCRIPTOR_DIM,
            vlad_clusters: k,
            num_keypoints: self.keypoints.as_ref().map(|k| k.xy.len()),
            coverage_xy: cov,
            feature_model_sha256: self.feature_model_sha256.clone(),
            build: self.build.clone(),
            files,
        };
        let json = serde_json::to_vec_pretty(&manifest).map_err(|e| BundleError::Write { path: dir.to_path_buf(), what: e.to_string() })?;
        write_atomic(&dir.join(FILE_MANIFEST), &json)?;
        Ok(manifest)
    }
}

// ---------------------------------------------------------------------------------------------
// Loading

#[derive(Debug, Clone, Copy)]
pub struct LoadOptions {
    /// Check every file's sha256 against the manifest (default). Off for very large maps.
    pub verify_checksums: bool,
}

impl Default for LoadOptions {
    fn default() -> Self {
        Self { verify_checksums: true }
    }
}

/// A file's bytes in memory the process owns, 8-byte aligned for the zero-copy casts.
///
/// Maps are read, not memory-mapped: with a mapping, an in-place edit of a served file would
/// change answers under an unchanged `map_version`, and a truncation would kill the process
/// with SIGBUS on the next read. Read once and checksummed, the served bytes are exactly the
/// ones the version names, whatever happens to the files afterwards.
struct AlignedBytes {
    words: Vec<u64>,
    len: usize,
}

impl AlignedBytes {
    fn zeroed(len: usize) -> Self {
        Self { words: vec![0u64; len.div_ceil(8)], len }
    }
    fn copy_from(bytes: &[u8]) -> Self {
        let mut a = Self::zeroed(bytes.len());
        a.bytes_mut().copy_from_slice(bytes);
        a
    }
    fn read(path: &Path) -> Result<Self> {
        use std::io::Read as _;
        let mut file = std::fs::File::open(path).map_err(io_err(path))?;
        let len = file.metadata().map_err(io_err(path))?.len();
        let len = usize::try_from(len).map_err(|_| BundleError::Io { path: path.to_path_buf(), source: std::io::Error::other("file larger than the address space") })?;
        let mut a = Self::zeroed(len);
        file.read_exact(a.bytes_mut()).map_err(io_err(path))?;
        // A file that grew while it was read is being written: refuse rather than serve half.
        if file.read(&mut [0u8; 1]).map_err(io_err(path))? != 0 {
            return Err(BundleError::Io { path: path.to_path_buf(), source: std::io::Error::other("the file grew while it was read (being written?)") });
        }
        Ok(a)
    }
    fn bytes_mut(&mut self) -> &mut [u8] {
        &mut bytemuck::cast_slice_mut::<u64, u8>(&mut self.words)[..self.len]
    }
}

impl std::ops::Deref for AlignedBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        &bytemuck::cast_slice::<u64, u8>(&self.words)[..self.len]
    }
}

/// A loaded, fully validated map. Per-point arrays are zero-copy views into the files' bytes,
/// read into memory at load (see `AlignedBytes`).
pub struct Map {
    dir: PathBuf,
    manifest: Manifest,
    frame: EnuFrame,
    images_bytes: AlignedBytes,
    points_bytes: AlignedBytes,
    global_bytes: AlignedBytes,
    keypoints_bytes: Option<AlignedBytes>,
    /// What the load checks derived: cameras, images, array ranges and the spatial index.
    arrays: Checked,
}

impl std::fmt::Debug for Map {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Map").field("dir", &self.dir).field("map_id", &self.manifest.map_id).field("num_images", &self.arrays.images.len()).field("num_points", &self.manifest.num_points).finish()
    }
}

/// A tensor's byte range within its file, after checking dtype and shape.
fn tensor_range(path: &Path, st: &SafeTensors, base: &[u8], name: &'static str, dtype: Dtype, shape: &[usize]) -> Result<Range<usize>> {
    let t: TensorView = st.tensor(name).map_err(|_| BundleError::Tensor { path: path.to_path_buf(), name, what: "missing".into() })?;
    if t.dtype() != dtype {
        return Err(BundleError::Tensor { path: path.to_path_buf(), name, what: format!("dtype {:?}, expected {dtype:?}", t.dtype()) });
    }
    if t.shape() != shape {
        return Err(BundleError::Tensor { path: path.to_path_buf(), name, what: format!("shape {:?}, expected {shape:?} (from the manifest counts)", t.shape()) });
    }
    let start = t.data().as_ptr() as usize - base.as_ptr() as usize;
    let range = start..start + t.data().len();
    // Zero-copy casts need natural alignment; the buffer base is 8-byte aligned.
    let align = dtype.bitsize().div_ceil(8).max(1);
    if !start.is_multiple_of(align) {
        return Err(BundleError::Tensor { path: path.to_path_buf(), name, what: format!("data at byte {start} is not {align}-byte aligned") });
    }
    Ok(range)
}

fn cast<T: bytemuck::Pod>(bytes: &[u8]) -> &[T] {
    // Alignment and length were checked in `tensor_range`; an empty tensor casts to an empty slice.
    bytemuck::try_cast_slice(bytes).unwrap_or(&[])
}

fn parse_st<'a>(path: &Path, bytes: &'a [u8]) -> Result<SafeTensors<'a>> {
    SafeTensors::deserialize(bytes).map_err(|e| BundleError::Safetensors { path: path.to_path_buf(), what: format!("not a valid safetensors file: {e}") })
}

fn verify(path: &Path, bytes: &[u8], manifest: &Manifest, name: &str) -> Result<()> {
    let expected = manifest.files.get(name).ok_or_else(|| BundleError::Manifest { path: path.to_path_buf(), what: format!("no checksum listed for {name}") })?;
    let found = sha256_hex(bytes);
    if !found.eq_ignore_ascii_case(expected) {
        return Err(BundleError::Checksum { path: path.to_path_buf(), expected: expected.clone(), found });
    }
    Ok(())
}

fn invalid(what: String) -> BundleError {
    BundleError::Invalid(what)
}

pub fn read_manifest(dir: &Path) -> Result<Manifest> {
    let path = dir.join(FILE_MANIFEST);
    let meta = std::fs::metadata(&path).map_err(io_err(&path))?;
    if meta.len() > 64 << 20 {
        return Err(BundleError::Manifest { path, what: format!("{} bytes is too large for a manifest", meta.len()) });
    }
    let text = std::fs::read(&path).map_err(io_err(&path))?;
    parse_manifest(&path, &text)
}

/// [`read_manifest`] on bytes in memory; `path` only names the source in errors.
pub fn parse_manifest(path: &Path, text: &[u8]) -> Result<Manifest> {
    let path = path.to_path_buf();
    if text.len() > 64 << 20 {
        return Err(BundleError::Manifest { path, what: format!("{} bytes is too large for a manifest", text.len()) });
    }
    let v: serde_json::Value = serde_json::from_slice(&text).map_err(|e| BundleError::Manifest { path: path.clone(), what: e.to_string() })?;
    // Check the version before the full schema: a newer format may have changed other fields.
    if v.get("format").and_then(|f| f.as_str()) != Some(FORMAT_NAME) {
        return Err(BundleError::Manifest { path, what: format!("\"format\" must be \"{FORMAT_NAME}\"") });
    }
    let version = v.get("format_version").and_then(|f| f.as_u64()).ok_or_else(|| BundleError::Manifest { path: path.clone(), what: "missing integer \"format_version\"".into() })?;
    if version > FORMAT_VERSION as u64 {
        return Err(BundleError::NewerVersion { path, found: version.min(u32::MAX as u64) as u32, supported: FORMAT_VERSION });
    }
    if version == 0 {
        return Err(BundleError::Manifest { path, what: "format_version 0 is not a released version".into() });
    }
    let m: Manifest = serde_json::from_value(v).map_err(|e| BundleError::Manifest { path: path.clone(), what: e.to_string() })?;
    if !valid_map_id(&m.map_id) {
        return Err(BundleError::Manifest { path, what: format!("map_id {:?} must match [a-z0-9_-]{{1,64}}", m.map_id) });
    }
    if m.descriptor_dim != DESCRIPTOR_DIM || m.vlad_clusters == 0 || m.vlad_clusters > 4096 {
        return Err(BundleError::Manifest { path, what: format!("descriptor_dim must be {DESCRIPTOR_DIM} and vlad_clusters in 1..=4096") });
    }
    if m.num_points > u32::MAX as usize || m.num_images > u32::MAX as usize {
        return Err(BundleError::Manifest { path, what: "num_points and num_images must fit in u32".into() });
    }
    Geodetic::new(m.origin.latitude, m.origin.longitude, m.origin.altitude).map_err(|e| BundleError::Manifest { path, what: format!("origin: {e}") })?;
    Ok(m)
}

/// Copies a bundle (its manifest and every file the manifest lists) into `to`, created if needed.
pub fn copy_bundle(from: &Path, to: &Path) -> Result<()> {
    let m = read_manifest(from)?;
    std::fs::create_dir_all(to).map_err(io_err(to))?;
    for f in m.files.keys().map(String::as_str).chain([FILE_MANIFEST]) {
        std::fs::copy(from.join(f), to.join(f)).map_err(io_err(&from.join(f)))?;
    }
    Ok(())
}

/// The bundle's files by role; the paths only name them in errors.
struct BundlePaths {
    names: PathBuf,
    images: PathBuf,
    points: PathBuf,
    global: PathBuf,
    keypoints: PathBuf,
}

impl BundlePaths {
    fn in_dir(dir: &Path) -> Self {
        BundlePaths { names: dir.join(FILE_IMAGES_JSON), images: dir.join(FILE_IMAGES), points: dir.join(FILE_POINTS), global: dir.join(FILE_GLOBAL), keypoints: dir.join(FILE_KEYPOINTS) }
    }
}

/// Byte ranges of the keypoint tensors.
struct KeypointRanges {
    offsets: Range<usize>,
    xy: Range<usize>,
    desc: Range<usize>,
    scores: Range<usize>,
    points: Range<usize>,
}

/// What the checks derive from the files: owned cameras and images, and byte ranges of the
/// validated arrays within their files.
struct Checked {
    cameras: Vec<Camera>,
    images: Vec<MapImage>,
    offsets: Range<usize>,
    point_ids: Range<usize>,
    xyz: Range<usize>,
    desc: Range<usize>,
    num_obs: Range<usize>,
    rgb: Range<usize>,
    centroids: Range<usize>,
    global: Range<usize>,
    keypoints: Option<KeypointRanges>,
    /// x-y of camera centres → image index.
    spatial: RTree<GeomWithData<[f64; 2], u32>>,
}

/// Every load check after the manifest: checksums, images.json, and the three safetensors files
/// against the manifest counts. The safetensors buffers must be 8-byte aligned (an mmap is).
#[allow(clippy::too_many_arguments)]
fn check_arrays(m: &Manifest, paths: &BundlePaths, names_bytes: &[u8], images_bytes: &[u8], points_bytes: &[u8], global_bytes: &[u8], keypoints_bytes: Option<&[u8]>, opts: &LoadOptions) -> Result<Checked> {
    let (c, n, p, o, k) = (m.num_cameras, m.num_images, m.num_points, m.num_observations, m.vlad_clusters);
    let (names_path, ip, pp, gp) = (&paths.names, &paths.images, &paths.points, &paths.global);
    if opts.verify_checksums {
        verify(&names_path, &names_bytes, &m, FILE_IMAGES_JSON)?;
        verify(&ip, &images_bytes, &m, FILE_IMAGES)?;
        verify(&pp, &points_bytes, &m, FILE_POINTS)?;
        verify(&gp, &global_bytes, &m, FILE_GLOBAL)?;
    }
    let entries: Vec<ImageEntry> = serde_json::from_slice(&names_bytes).map_err(|e| BundleError::Manifest { path: names_path.clone(), what: e.to_string() })?;
    if entries.len() != n {
        return Err(invalid(format!("images.json lists {} images, the manifest {n}", entries.len())));
    }

    // images.safetensors
    let st = parse_st(&ip, &images_bytes)?;
    let b: &[u8] = &images_bytes;
    let r_model = tensor_range(&ip, &st, b, "camera_model_id", Dtype::I32, &[c])?;
    let r_size = tensor_range(&ip, &st, b, "camera_size", Dtype::U32, &[c, 2])?;
    let r_params = tensor_range(&ip, &st, b, "camera_params", Dtype::F64, &[c, MAX_PARAMS])?;
    let r_icam = tensor_range(&ip, &st, b, "image_camera", Dtype::U32, &[n])?;
    let r_q = tensor_range(&ip, &st, b, "image_cam_from_world_q", Dtype::F64, &[n, 4])?;
    let r_t = tensor_range(&ip, &st, b, "image_cam_from_world_t", Dtype::F64, &[n, 3])?;
    let r_c = tensor_range(&ip, &st, b, "image_center", Dtype::F64, &[n, 3])?;
    let r_a = tensor_range(&ip, &st, b, "image_axis", Dtype::F64, &[n, 3])?;
    let offsets = tensor_range(&ip, &st, b, "image_point_offsets", Dtype::U64, &[n + 1])?;
    let point_ids = tensor_range(&ip, &st, b, "image_point_ids", Dtype::U32, &[o])?;

    let mut cameras = Vec::with_capacity(c);
    let (models, sizes, params) = (cast::<i32>(&b[r_model]), cast::<[u32; 2]>(&b[r_size]), cast::<[f64; MAX_PARAMS]>(&b[r_params]));
    for i in 0..c {
        let model = CameraModel::from_colmap_id(models[i]).ok_or_else(|| invalid(format!("camera {i}: unknown model id {}; supported: {}", models[i], CameraModel::supported_names())))?;
        let [w, h] = sizes[i];
        let pr = &params[i][..model.num_params()];
        if w == 0 || h == 0 || !pr.iter().all(|v| v.is_finite()) {
            return Err(invalid(format!("camera {i}: size {w}x{h} or parameters {pr:?} invalid")));
        }
        cameras.push(Camera { model, width: w, height: h, params: pr.to_vec() });
    }

    let (icam, qs, ts, cs, axs) = (cast::<u32>(&b[r_icam]), cast::<[f64; 4]>(&b[r_q]), cast::<[f64; 3]>(&b[r_t]), cast::<[f64; 3]>(&b[r_c]), cast::<[f64; 3]>(&b[r_a]));
    let mut images = Vec::with_capacity(n);
    for (i, e) in entries.into_iter().enumerate() {
        let cam = icam[i] as usize;
        if cam >= c {
            return Err(invalid(format!("image {i} ({}): camera index {cam} ≥ {c} cameras", e.name)));
        }
        let all = qs[i].iter().chain(&ts[i]).chain(&cs[i]).chain(&axs[i]);
        if !all.into_iter().all(|v| v.is_finite()) {
            return Err(invalid(format!("image {i} ({}): non-finite pose, centre or axis", e.name)));
        }
        let q = nalgebra::Quaternion::new(qs[i][0], qs[i][1], qs[i][2], qs[i][3]);
        if (q.norm() - 1.0).abs() > 1e-6 {
            return Err(invalid(format!("image {i} ({}): rotation quaternion norm {} is not 1", e.name, q.norm())));
        }
        // Keep the stored bits when already unit, so a bundle round-trips exactly.
        let rot = if (q.norm() - 1.0).abs() < 1e-15 { UnitQuaternion::new_unchecked(q) } else { UnitQuaternion::new_normalize(q) };
        let img = MapImage::new(e.id, e.name, cam, rot, Vector3::from(ts[i]));
        // Centre and axis are stored for readers of the files; they must agree with the pose.
        let (dc, da) = ((img.centre - Vector3::from(cs[i])).norm(), (img.axis - Vector3::from(axs[i])).norm());
        if dc > 1e-6 * (1.0 + img.centre.norm()) || da > 1e-6 {
            return Err(invalid(format!("image {i} ({}): stored centre/axis disagree with the pose by {dc:.3e} m / {da:.3e}", img.name)));
        }
        images.push(img);
    }

    let offs = cast::<u64>(&b[offsets.clone()]);
    if offs.first() != Some(&0) || offs.last().copied() != Some(o as u64) || offs.windows(2).any(|w| w[0] > w[1]) {
        return Err(invalid(format!("image_point_offsets must rise from 0 to num_observations ({o})")));
    }

    // points.safetensors
    let stp = parse_st(&pp, &points_bytes)?;
    let bp: &[u8] = &points_bytes;
    let xyz = tensor_range(&pp, &stp, bp, "point_xyz", Dtype::F32, &[p, 3])?;
    let desc = tensor_range(&pp, &stp, bp, "point_descriptor", Dtype::F16, &[p, DESCRIPTOR_DIM])?;
    let num_obs = tensor_range(&pp, &stp, bp, "point_num_obs", Dtype::U32, &[p])?;
    let rgb = tensor_range(&pp, &stp, bp, "point_rgb", Dtype::U8, &[p, 3])?;

    // Observation counts must be exactly what the CSR implies.
    let mut counted = vec![0u32; p];
    for &id in cast::<u32>(&b[point_ids.clone()]) {
        let slot = counted.get_mut(id as usize).ok_or_else(|| invalid(format!("image_point_ids holds point {id} ≥ {p} points")))?;
        *slot += 1;
    }
    if counted.as_slice() != cast::<u32>(&bp[num_obs.clone()]) {
        return Err(invalid("point_num_obs disagrees with the image → point lists".into()));
    }
    drop(counted);
    if let Some(i) = cast::<f32>(&bp[xyz.clone()]).iter().position(|v| !v.is_finite()) {
        return Err(invalid(format!("point {}: non-finite coordinate", i / 3)));
    }
    check_descriptors(cast::<u16>(&bp[desc.clone()]), "point_descriptor")?;

    // global.safetensors
    let stg = parse_st(&gp, &global_bytes)?;
    let bg: &[u8] = &global_bytes;
    let centroids = tensor_range(&gp, &stg, bg, "vlad_centroids", Dtype::F32, &[k, DESCRIPTOR_DIM])?;
    let global = tensor_range(&gp, &stg, bg, "image_global", Dtype::F16, &[n, k * DESCRIPTOR_DIM])?;
    if !cast::<f32>(&bg[centroids.clone()]).iter().all(|v| v.is_finite()) {
        return Err(invalid("vlad_centroids: non-finite value".into()));
    }
    if cast::<u16>(&bg[global.clone()]).iter().any(|&h| h & 0x7c00 == 0x7c00) {
        return Err(invalid("image_global: non-finite value".into()));
    }

    let keypoints = match (m.num_keypoints, keypoints_bytes) {
        (None, _) => None,
        (Some(_), None) => return Err(BundleError::Io { path: paths.keypoints.clone(), source: std::io::Error::new(std::io::ErrorKind::NotFound, "the manifest lists keypoints but the file is missing") }),
        (Some(len), Some(kb)) => {
            if opts.verify_checksums {
                verify(&paths.keypoints, kb, m, FILE_KEYPOINTS)?;
            }
            let csr = (cast::<u64>(&b[offsets.clone()]), cast::<u32>(&b[point_ids.clone()]));
            Some(check_keypoints(&paths.keypoints, kb, len, &images, &cameras, p, csr)?)
        }
    };

    let spatial = RTree::bulk_load(images.iter().enumerate().map(|(i, im)| GeomWithData::new([im.centre.x, im.centre.y], i as u32)).collect());
    Ok(Checked { cameras, images, offsets, point_ids, xyz, desc, num_obs, rgb, centroids, global, keypoints, spatial })
}

/// keypoints.safetensors: shapes, CSR offsets, positions inside their image, unit descriptors,
/// scores in [0, 1], and the points they observe exactly the image's own point list.
fn check_keypoints(path: &Path, kb: &[u8], len: usize, images: &[MapImage], cameras: &[Camera], p: usize, (img_offs, img_ids): (&[u64], &[u32])) -> Result<KeypointRanges> {
    let n = images.len();
    let st = parse_st(path, kb)?;
    let r = KeypointRanges {
        offsets: tensor_range(path, &st, kb, "keypoint_offsets", Dtype::U64, &[n + 1])?,
        xy: tensor_range(path, &st, kb, "keypoint_xy", Dtype::F32, &[len, 2])?,
        desc: tensor_range(path, &st, kb, "keypoint_descriptor", Dtype::F16, &[len, DESCRIPTOR_DIM])?,
        scores: tensor_range(path, &st, kb, "keypoint_score", Dtype::F32, &[len])?,
        points: tensor_range(path, &st, kb, "keypoint_point", Dtype::U32, &[len])?,
    };
    let offs = cast::<u64>(&kb[r.offsets.clone()]);
    if offs.first() != Some(&0) || offs.last().copied() != Some(len as u64) || offs.windows(2).any(|w| w[0] > w[1]) {
        return Err(invalid(format!("keypoint_offsets must rise from 0 to num_keypoints ({len})")));
    }
    let (xy, scores, points) = (cast::<[f32; 2]>(&kb[r.xy.clone()]), cast::<f32>(&kb[r.scores.clone()]), cast::<u32>(&kb[r.points.clone()]));
    if let Some(k) = scores.iter().position(|s| !(0.0..=1.0).contains(s)) {
        return Err(invalid(format!("keypoint {k}: score {} outside [0, 1]", scores[k])));
    }
    check_descriptors(cast::<u16>(&kb[r.desc.clone()]), "keypoint_descriptor")?;
    for (i, im) in images.iter().enumerate() {
        let cam = &cameras[im.camera];
        let rows = offs[i] as usize..offs[i + 1] as usize;
        let (w, h) = (cam.width as f32, cam.height as f32);
        if let Some(k) = rows.clone().find(|&k| !(xy[k][0] >= 0.0 && xy[k][0] <= w && xy[k][1] >= 0.0 && xy[k][1] <= h)) {
            return Err(invalid(format!("keypoint {k} of image {i} ({}): position {:?} outside its {}x{} image", im.name, xy[k], cam.width, cam.height)));
        }
        let mut observed: Vec<u32> = points[rows].iter().copied().filter(|&q| q != NO_POINT).collect();
        if let Some(&q) = observed.iter().find(|&&q| q as usize >= p) {
            return Err(invalid(format!("image {i} ({}): a keypoint observes point {q} ≥ {p} points", im.name)));
        }
        observed.sort_unstable();
        let mut listed = img_ids[img_offs[i] as usize..img_offs[i + 1] as usize].to_vec();
        listed.sort_unstable();
        if observed != listed {
            return Err(invalid(format!("image {i} ({}): its keypoints observe {} points, its point list has {} (they must be the same)", im.name, observed.len(), listed.len())));
        }
    }
    Ok(r)
}

/// Runs every check of [`Map::load`] on the five files in memory (manifest.json, images.json,
/// images/points/global.safetensors) and returns the manifest; for fuzzing and tools that
/// receive a bundle over the wire. Errors name the files by their bundle names.
pub fn check_bundle_bytes(manifest: &[u8], images_json: &[u8], images: &[u8], points: &[u8], global: &[u8], keypoints: Option<&[u8]>, opts: &LoadOptions) -> Result<Manifest> {
    let m = parse_manifest(Path::new(FILE_MANIFEST), manifest)?;
    // Zero-copy casts need the alignment the loader's buffers have.
    let (ib, pb, gb) = (AlignedBytes::copy_from(images), AlignedBytes::copy_from(points), AlignedBytes::copy_from(global));
    let kb = keypoints.map(AlignedBytes::copy_from);
    check_arrays(&m, &BundlePaths::in_dir(Path::new("")), images_json, &ib, &pb, &gb, kb.as_deref(), opts)?;
    Ok(m)
}

impl Map {
    /// Loads and validates a bundle; either the whole map or an error.
    pub fn load(dir: &Path, opts: &LoadOptions) -> Result<Self> {
        let m = read_manifest(dir)?;
        let paths = BundlePaths::in_dir(dir);
        let names_bytes = std::fs::read(&paths.names).map_err(io_err(&paths.names))?;
        let (images_bytes, points_bytes, global_bytes) = (AlignedBytes::read(&paths.images)?, AlignedBytes::read(&paths.points)?, AlignedBytes::read(&paths.global)?);
        let keypoints_bytes = match m.num_keypoints {
            Some(_) if paths.keypoints.exists() => Some(AlignedBytes::read(&paths.keypoints)?),
            _ => None,
        };
        let arrays = check_arrays(&m, &paths, &names_bytes, &images_bytes, &points_bytes, &global_bytes, keypoints_bytes.as_deref(), opts)?;
        let frame = EnuFrame::new(m.origin);
        Ok(Map {
            dir: dir.to_path_buf(),
            manifest: m,
            frame,
            images_bytes,
            points_bytes,
            global_bytes,
            keypoints_bytes,
            arrays,
        })
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }
    pub fn manifest(&self) -> &Manifest {
        &self.manifest
    }
    pub fn id(&self) -> &str {
        &self.manifest.map_id
    }
    /// The map frame: local ENU about `manifest().origin`.
    pub fn enu_frame(&self) -> &EnuFrame {
        &self.frame
    }
    pub fn cameras(&self) -> &[Camera] {
        &self.arrays.cameras
    }
    pub fn images(&self) -> &[MapImage] {
        &self.arrays.images
    }
    pub fn camera_of(&self, image: usize) -> &Camera {
        &self.arrays.cameras[self.arrays.images[image].camera]
    }
    pub fn num_images(&self) -> usize {
        self.arrays.images.len()
    }
    pub fn num_points(&self) -> usize {
        self.manifest.num_points
    }
    pub fn num_observations(&self) -> usize {
        self.manifest.num_observations
    }
    /// Point indices observed by reference image `image` (CSR row).
    pub fn image_points(&self, image: usize) -> &[u32] {
        let offs = cast::<u64>(&self.images_bytes[self.arrays.offsets.clone()]);
        let ids = cast::<u32>(&self.images_bytes[self.arrays.point_ids.clone()]);
        &ids[offs[image] as usize..offs[image + 1] as usize]
    }
    /// All point positions, map frame metres.
    pub fn point_xyz(&self) -> &[[f32; 3]] {
        cast(&self.points_bytes[self.arrays.xyz.clone()])
    }
    pub fn point_position(&self, point: usize) -> Vector3<f64> {
        let p = self.point_xyz()[point];
        Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)
    }
    /// All point descriptors, row-major `num_points × 64`, unit norm (up to f16 rounding).
    pub fn point_descriptors(&self) -> &[f16] {
        cast(&self.points_bytes[self.arrays.desc.clone()])
    }
    pub fn point_descriptor(&self, point: usize) -> &[f16] {
        &self.point_descriptors()[point * DESCRIPTOR_DIM..(point + 1) * DESCRIPTOR_DIM]
    }
    /// Number of reference images that observe each point (track length).
    pub fn point_num_obs(&self) -> &[u32] {
        cast(&self.points_bytes[self.arrays.num_obs.clone()])
    }
    pub fn point_rgb(&self) -> &[[u8; 3]] {
        cast(&self.points_bytes[self.arrays.rgb.clone()])
    }
    /// The VLAD codebook, `k × 64` row-major.
    pub fn vlad_centroids(&self) -> &[f32] {
        cast(&self.global_bytes[self.arrays.centroids.clone()])
    }
    pub fn global_dim(&self) -> usize {
        self.manifest.vlad_clusters * DESCRIPTOR_DIM
    }
    /// The global (VLAD) descriptor of a reference image, unit norm.
    pub fn global_descriptor(&self, image: usize) -> &[f16] {
        let d = self.global_dim();
        &cast::<f16>(&self.global_bytes[self.arrays.global.clone()])[image * d..(image + 1) * d]
    }
    /// Reference images whose camera centre lies within `radius` metres of `xy` (map frame x-y).
    pub fn images_within(&self, xy: [f64; 2], radius: f64) -> Vec<usize> {
        if !(radius.is_finite() && radius >= 0.0 && xy[0].is_finite() && xy[1].is_finite()) {
            return Vec::new();
        }
        let mut v: Vec<usize> = self.arrays.spatial.locate_within_distance(xy, radius * radius).map(|g| g.data as usize).collect();
        v.sort_unstable();
        v
    }
    /// Appends the descriptors of `points` as f32, row-major `points.len() × 64` (a sub-map's
    /// matrix for the 2D-3D correlation). Out-of-range ids are a caller bug and panic.
    pub fn gather_descriptors(&self, points: &[u32], out: &mut Vec<f32>) {
        let all = self.point_descriptors();
        out.reserve(points.len() * DESCRIPTOR_DIM);
        for &p in points {
            out.extend(all[p as usize * DESCRIPTOR_DIM..(p as usize + 1) * DESCRIPTOR_DIM].iter().map(|v| v.to_f32()));
        }
    }
    /// Whether a WGS84 position falls inside the camera-centre box grown by `margin_m` metres.
    pub fn covers(&self, g: &Geodetic, margin_m: f64) -> bool {
        let p = self.frame.to_enu(g);
        let [x0, y0, x1, y1] = self.manifest.coverage_xy;
        p.x >= x0 - margin_m && p.x <= x1 + margin_m && p.y >= y0 - margin_m && p.y <= y1 + margin_m
    }
    /// Bytes of the arrays held in memory.
    pub fn mapped_bytes(&self) -> usize {
        self.images_bytes.len() + self.points_bytes.len() + self.global_bytes.len() + self.keypoints_bytes.as_ref().map_or(0, |k| k.len())
    }
    /// Whether the bundle holds per-reference keypoints (format version 2 built by `map build`).
    pub fn has_keypoints(&self) -> bool {
        self.arrays.keypoints.is_some()
    }
    /// The keypoints of reference `image`; `None` for a bundle without keypoints.
    pub fn image_keypoints(&self, image: usize) -> Option<ImageKeypoints<'_>> {
        let (r, kb) = (self.arrays.keypoints.as_ref()?, self.keypoints_bytes.as_ref()?);
        let offs = cast::<u64>(&kb[r.offsets.clone()]);
        let rows = offs[image] as usize..offs[image + 1] as usize;
        let d = rows.start * DESCRIPTOR_DIM..rows.end * DESCRIPTOR_DIM;
        Some(ImageKeypoints {
            xy: &cast::<[f32; 2]>(&kb[r.xy.clone()])[rows.clone()],
            descriptors: &cast::<f16>(&kb[r.desc.clone()])[d],
            scores: &cast::<f32>(&kb[r.scores.clone()])[rows.clone()],
            points: &cast::<u32>(&kb[r.points.clone()])[rows],
        })
    }
}

/// f16 descriptors must be finite and of unit norm (±5 %, generous for f16 rounding).
fn check_descriptors(bits: &[u16], name: &str) -> Result<()> {
    for (i, row) in bits.chunks_exact(DESCRIPTOR_DIM).enumerate() {
        if row.iter().any(|&h| h & 0x7c00 == 0x7c00) {
            return Err(invalid(format!("{name} {i}: non-finite value")));
        }
        let n2: f32 = row.iter().map(|&h| {
            let v = f16::from_bits(h).to_f32();
            v * v
        }).sum();
        if !(0.9..=1.1).contains(&n2) {
            return Err(invalid(format!("{name} {i}: squared norm {n2}, expected 1")));
        }
    }
    Ok(())
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A small, hand-made but complete map.
    pub(crate) fn tiny_contents() -> MapContents {
        let cam = Camera { model: CameraModel::SimpleRadial, width: 640, height: 480, params: vec![500.0, 320.0, 240.0, 0.01] };
        let mut images = Vec::new();
        for i in 0..3 {
            let r = UnitQuaternion::from_euler_angles(-std::f64::consts::FRAC_PI_2, 0.0, 0.3 * i as f64);
            let centre = Vector3::new(10.0 * i as f64, 5.0, 1.6);
            images.push(MapImage::new(i + 1, format!("{:02}.jpg", i + 1), 0, r, -(r * centre)));
        }
        let mut desc = Vec::new();
        for p in 0..4 {
            let mut d = [0.0f32; 64];
            d[p] = 1.0;
            desc.extend(d.iter().map(|&v| f16::from_f32(v)));
        }
        let k = 2;
        let mut global = vec![f16::from_f32(0.0); 3 * k * 64];
        for i in 0..3 {
            global[i * k * 64 + i] = f16::from_f32(1.0);
        }
        MapContents {
            map_id: "tiny".into(),
            name: "Tiny test map".into(),
            origin: Geodetic::new(55.7, 13.2, 37.0).unwrap(),
            cameras: vec![cam],
            images,
            image_point_offsets: vec![0, 3, 5, 7],
            image_point_ids: vec![0, 1, 2, 1, 3, 0, 3],
            point_xyz: vec![[0.0, 10.0, 1.0], [5.0, 12.0, 2.0], [1.0, 9.0, 3.0], [20.0, 11.0, 0.5]],
            point_descriptors: desc,
            point_num_obs: vec![2, 2, 1, 2],
            point_rgb: vec![[1, 2, 3]; 4],
            vlad_centroids: vec![0.125; k * 64],
            image_global: global,
            feature_model_sha256: "00".repeat(32),
            build: serde_json::json!({"test": true}),
            keypoints: Some(tiny_keypoints()),
        }
    }

    /// Image 0 sees points 0 1 2, image 1 sees 1 3, image 2 sees 0 3; one unobserved keypoint
    /// in images 0 and 2.
    fn tiny_keypoints() -> KeypointArrays {
        let per_image: [&[u32]; 3] = [&[2, 0, NO_POINT, 1], &[1, 3], &[0, NO_POINT, 3]];
        let mut k = KeypointArrays { offsets: vec![0], ..Default::default() };
        for pts in per_image {
            for (j, &q) in pts.iter().enumerate() {
                k.xy.push([10.0 + 100.0 * j as f32, 20.5]);
                let mut d = [f16::from_f32(0.0); 64];
                d[j + 10] = f16::from_f32(1.0);
                k.descriptors.extend(d);
                k.scores.push(0.25);
                k.points.push(q);
            }
            k.offsets.push(k.xy.len() as u64);
        }
        k
    }

    #[test]
    fn map_is_shareable_across_threads() {
        fn assert_send_sync<T: Send + Sync>() {}
        assert_send_sync::<Map>();
    }

    #[test]
    fn round_trip() {
        let c = tiny_contents();
        let d = tempfile::tempdir().unwrap();
        let m = c.write(d.path()).unwrap();
        assert_eq!((m.num_images, m.num_points, m.num_observations), (3, 4, 7));
        let map = Map::load(d.path(), &LoadOptions::default()).unwrap();
        assert_eq!(map.images(), c.images.as_slice());
        assert_eq!(map.cameras(), c.cameras.as_slice());
        assert_eq!(map.point_xyz(), c.point_xyz.as_slice());
        assert_eq!(map.point_descriptors(), c.point_descriptors.as_slice());
        assert_eq!(map.image_points(1), &[1, 3]);
        assert_eq!(map.point_num_obs(), &[2, 2, 1, 2]);
        assert_eq!(map.global_descriptor(2)[2].to_f32(), 1.0);
        assert_eq!(map.vlad_centroids().len(), 128);
        assert_eq!(m.num_keypoints, Some(9));
        let k = map.image_keypoints(2).unwrap();
        assert_eq!((k.len(), k.points, k.xy[1], k.scores[0]), (3, &[0, NO_POINT, 3][..], [110.0, 20.5], 0.25));
        assert_eq!(k.descriptor(1)[11].to_f32(), 1.0);
        assert_eq!(map.images_within([0.0, 5.0], 11.0), vec![0, 1]);
        assert_eq!(map.images_within([100.0, 5.0], 11.0), Vec::<usize>::new());
        assert_eq!(*map.manifest(), read_manifest(d.path()).unwrap());
        let mut g = Vec::new();
        map.gather_descriptors(&[3, 1], &mut g);
        assert_eq!((g.len(), g[3], g[64 + 1]), (128, 1.0, 1.0));
        let near = map.enu_frame().to_geodetic(&Vector3::new(10.0, 5.0, 0.0));
        let far = map.enu_frame().to_geodetic(&Vector3::new(5000.0, 5.0, 0.0));
        assert!(map.covers(&near, 50.0) && !map.covers(&far, 50.0));
    }

    fn written() -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        tiny_contents().write(d.path()).unwrap();
        d
    }

    #[test]
    fn flipped_byte_fails_checksum_but_loads_unverified_when_harmless() {
        let d = written();
        let p = d.path().join(FILE_POINTS);
        let mut b = std::fs::read(&p).unwrap();
        let last = b.len() - 1; // a colour byte: harmless to validation
        b[last] ^= 0x01;
        std::fs::write(&p, &b).unwrap();
        let e = Map::load(d.path(), &LoadOptions::default()).unwrap_err();
        assert!(matches!(e, BundleError::Checksum { .. }), "{e}");
        assert!(e.to_string().contains("points.safetensors"));
        assert!(Map::load(d.path(), &LoadOptions { verify_checksums: false }).is_ok());
    }

    #[test]
    fn newer_version_is_refused() {
        let d = written();
        let p = d.path().join(FILE_MANIFEST);
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        v["format_version"] = (FORMAT_VERSION + 1).into();
        v["something_new"] = "x".into();
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        let e = Map::load(d.path(), &LoadOptions::default()).unwrap_err();
        assert!(matches!(e, BundleError::NewerVersion { found, supported: FORMAT_VERSION, .. } if found == FORMAT_VERSION + 1), "{e}");
    }

    /// A version-1 bundle (no keypoint file, no `num_keypoints`) still loads, without keypoints.
    #[test]
    fn version_1_bundle_loads_without_keypoints() {
        let mut c = tiny_contents();
        c.keypoints = None;
        let d = tempfile::tempdir().unwrap();
        c.write(d.path()).unwrap();
        let p = d.path().join(FILE_MANIFEST);
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        assert!(v.get("num_keypoints").is_none());
        v["format_version"] = 1.into();
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        assert!(!d.path().join(FILE_KEYPOINTS).exists());
        let map = Map::load(d.path(), &LoadOptions::default()).unwrap();
        assert!(!map.has_keypoints() && map.image_keypoints(0).is_none());
        assert_eq!(map.num_points(), 4);
    }

    #[test]
    fn corrupted_keypoints_are_refused() {
        let e = tamper(|c| c.keypoints.as_mut().unwrap().points[1] = 3);
        assert!(e.to_string().contains("image 0 (01.jpg): its keypoints observe"), "{e}");
        let e = tamper(|c| c.keypoints.as_mut().unwrap().points[4] = 7);
        assert!(e.to_string().contains("observes point 7 ≥ 4 points"), "{e}");
        let e = tamper(|c| c.keypoints.as_mut().unwrap().xy[5] = [700.0, 1.0]);
        assert!(e.to_string().contains("outside its 640x480 image"), "{e}");
        let e = tamper(|c| c.keypoints.as_mut().unwrap().scores[0] = f32::NAN);
        assert!(e.to_string().contains("score NaN outside [0, 1]"), "{e}");
        let e = tamper(|c| c.keypoints.as_mut().unwrap().descriptors[70] = f16::from_f32(2.0));
        assert!(e.to_string().contains("keypoint_descriptor 1"), "{e}");
        let e = tamper(|c| c.keypoints.as_mut().unwrap().offsets[2] = 1);
        assert!(e.to_string().contains("keypoint_offsets"), "{e}");
        // Flipped bytes on disk: the checksum; unverified, the shape/value checks still run.
        let d = written();
        let p = d.path().join(FILE_KEYPOINTS);
        let b = std::fs::read(&p).unwrap();
        let mut flipped = b.clone();
        let at = flipped.len() - 20;
        flipped[at] ^= 0x40;
        std::fs::write(&p, &flipped).unwrap();
        let e = Map::load(d.path(), &LoadOptions::default()).unwrap_err();
        assert!(matches!(e, BundleError::Checksum { .. }) && e.to_string().contains("keypoints.safetensors"), "{e}");
        std::fs::write(&p, &b[..b.len() / 2]).unwrap();
        let e = Map::load(d.path(), &LoadOptions { verify_checksums: false }).unwrap_err();
        assert!(e.to_string().contains("keypoints.safetensors"), "{e}");
        std::fs::remove_file(&p).unwrap();
        let e = Map::load(d.path(), &LoadOptions::default()).unwrap_err();
        assert!(e.to_string().contains("keypoints.safetensors") && e.to_string().contains("missing"), "{e}");
    }

    /// Rewrites one tensor file with `f` applied, and updates the checksum so that only the
    /// semantic validation can catch it.
    fn tamper(f: impl FnOnce(&mut MapContents)) -> BundleError {
        let mut c = tiny_contents();
        f(&mut c);
        let d = tempfile::tempdir().unwrap();
        // `write` checks shapes; bypass it only for what it cannot see (values).
        c.write(d.path()).unwrap();
        Map::load(d.path(), &LoadOptions::default()).unwrap_err()
    }

    #[test]
    fn semantic_validation() {
        let e = tamper(|c| c.image_point_ids[2] = 9);
        assert!(e.to_string().contains("point 9 ≥ 4 points"), "{e}");
        let e = tamper(|c| c.point_xyz[1][2] = f32::NAN);
        assert!(e.to_string().contains("point 1: non-finite"), "{e}");
        let e = tamper(|c| c.point_num_obs[2] = 5);
        assert!(e.to_string().contains("point_num_obs"), "{e}");
        let e = tamper(|c| c.point_descriptors[64] = f16::from_f32(3.0));
        assert!(e.to_string().contains("point_descriptor 1"), "{e}");
        let e = tamper(|c| c.images[1].centre.x += 1.0);
        assert!(e.to_string().contains("disagree with the pose"), "{e}");
        let e = tamper(|c| c.image_point_offsets[1] = 6);
        assert!(e.to_string().contains("image_point_offsets"), "{e}");
    }

    #[test]
    fn shape_mismatch_with_manifest_is_refused() {
        let d = written();
        let p = d.path().join(FILE_MANIFEST);
        let mut v: serde_json::Value = serde_json::from_slice(&std::fs::read(&p).unwrap()).unwrap();
        v["num_points"] = 5.into();
        std::fs::write(&p, serde_json::to_vec(&v).unwrap()).unwrap();
        let e = Map::load(d.path(), &LoadOptions::default()).unwrap_err().to_string();
        assert!(e.contains("point_descriptor") || e.contains("point_xyz"), "{e}");
    }

    #[test]
    fn truncated_file_and_missing_file() {
        let d = written();
        let p = d.path().join(FILE_GLOBAL);
        let b = std::fs::read(&p).unwrap();
        std::fs::write(&p, &b[..b.len() / 2]).unwrap();
        let e = Map::load(d.path(), &LoadOptions { verify_checksums: false }).unwrap_err();
        assert!(e.to_string().contains("global.safetensors"), "{e}");
        std::fs::remove_file(&p).unwrap();
        assert!(matches!(Map::load(d.path(), &LoadOptions::default()).unwrap_err(), BundleError::Io { .. }));
    }
}
