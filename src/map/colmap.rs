//! COLMAP sparse models: `cameras`, `images` and `points3D` in `.bin` and `.txt`.
//!
//! The layouts are COLMAP's (3.x, `src/colmap/scene/reconstruction_io.cc`). Every count read from a
//! binary file is checked against the bytes left before anything is allocated, so a foreign or
//! damaged file gives an error naming the file and the byte offset instead of an allocation failure.
//! Text files name the line. After reading, the three tables are cross-checked
//! ([`Reconstruction::validate`]).

use std::collections::BTreeMap;
use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use crate::pose::camera::CameraModel;

/// COLMAP's "no 3D point" marker (`kInvalidPoint3DId`, u64::MAX, written as -1 in text files).
const INVALID_POINT3D: u64 = u64::MAX;

#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub id: u32,
    pub model: CameraModel,
    pub width: u64,
    pub height: u64,
    pub params: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Point2D {
    pub xy: [f64; 2],
    pub point3d_id: Option<u64>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Image {
    pub id: u32,
    /// cam_from_world rotation, w x y z.
    pub qvec: [f64; 4],
    /// cam_from_world translation.
    pub tvec: [f64; 3],
    pub camera_id: u32,
    pub name: String,
    pub points2d: Vec<Point2D>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct TrackElement {
    pub image_id: u32,
    pub point2d_idx: u32,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Point3D {
    pub id: u64,
    pub xyz: [f64; 3],
    pub rgb: [u8; 3],
    pub error: f64,
    pub track: Vec<TrackElement>,
}

/// A COLMAP sparse model, keyed by COLMAP ids (ordered, so iteration is deterministic).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Reconstruction {
    pub cameras: BTreeMap<u32, Camera>,
    pub images: BTreeMap<u32, Image>,
    pub points: BTreeMap<u64, Point3D>,
}

#[derive(Debug, thiserror::Error)]
pub enum ColmapError {
    #[error("{file}: cannot read: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{dir}: no COLMAP model (expected cameras, images and points3D as .bin or .txt)")]
    NotFound { dir: PathBuf },
    #[error("{file}: truncated at byte offset {offset}: needed {needed} more bytes for {what}, {left} left")]
    Truncated { file: PathBuf, offset: u64, needed: u64, left: u64, what: &'static str },
    #[error("{file}: at byte offset {offset}: {what} count {count} needs at least {needed} bytes but only {left} are left (not a COLMAP file, or damaged)")]
    CountExceedsFile { file: PathBuf, offset: u64, what: &'static str, count: u64, needed: u128, left: u64 },
    #[error("{file}: {at}: unknown camera model {model}; supported: {supported}")]
    UnknownModel { file: PathBuf, at: String, model: String, supported: String },
    #[error("{file}: {at}: camera model {model} takes {expected} parameters, found {found}")]
    ParamCount { file: PathBuf, at: String, model: &'static str, expected: usize, found: usize },
    #[error("{file}: {at}: {what}")]
    Invalid { file: PathBuf, at: String, what: String },
    #[error("{file}: {trailing} trailing bytes after the last record at offset {offset}")]
    TrailingBytes { file: PathBuf, offset: u64, trailing: u64 },
    #[error("{file}: line {line}: {what}")]
    Parse { file: PathBuf, line: usize, what: String },
    #[error("{file}: duplicate {what} id {id}")]
    Duplicate { file: PathBuf, what: &'static str, id: u64 },
    #[error("inconsistent model: {0}")]
    Inconsistent(String),
}

type Result<T> = std::result::Result<T, ColmapError>;

// ---------------------------------------------------------------------------------------------
// Binary reading

/// A bounds-checked little-endian cursor that knows its file name for error messages.
struct BinReader<'a> {
    file: &'a Path,
    buf: &'a [u8],
    pos: usize,
}

impl<'a> BinReader<'a> {
    fn left(&self) -> u64 {
        (self.buf.len() - self.pos) as u64
    }
    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8]> {
        if self.buf.len() - self.pos < n {
            return Err(ColmapError::Truncated {
                file: self.file.to_path_buf(),
                offset: self.pos as u64,
                needed: n as u64,
                left: self.left(),
                what,
            });
        }
        let s = &self.buf[self.pos..self.pos + n];
        self.pos += n;
        Ok(s)
    }
    fn arr<const N: usize>(&mut self, what: &'static str) -> Result<[u8; N]> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.take(N, what)?);
        Ok(a)
    }
    fn u8(&mut self, what: &'static str) -> Result<u8> {
        Ok(self.arr::<1>(what)?[0])
    }
    fn u32(&mut self, what: &'static str) -> Result<u32> {
        Ok(u32::from_le_bytes(self.arr(what)?))
    }
    fn i32(&mut self, what: &'static str) -> Result<i32> {
        Ok(i32::from_le_bytes(self.arr(what)?))
    }
    fn u64(&mut self, what: &'static str) -> Result<u64> {
        Ok(u64::from_le_bytes(self.arr(what)?))
    }
    fn f64(&mut self, what: &'static str) -> Result<f64> {
        Ok(f64::from_le_bytes(self.arr(what)?))
    }
    /// Reads a count and checks that `count * min_record` bytes are still available.
    fn count(&mut self, what: &'static str, min_record: u64) -> Result<u64> {
        let offset = self.pos as u64;
        let count = self.u64(what)?;
        let needed = count as u128 * min_record as u128;
        if needed > self.left() as u128 {
            return Err(ColmapError::CountExceedsFile {
                file: self.file.to_path_buf(),
                offset,
                what,
                count,
                needed,
                left: self.left(),
            });
        }
        Ok(count)
    }
    fn invalid(&self, offset: usize, what: String) -> ColmapError {
        ColmapError::Invalid { file: self.file.to_path_buf(), at: format!("byte offset {offset}"), what }
    }
    fn finish(&self) -> Result<()> {
        if self.pos != self.buf.len() {
            return Err(ColmapError::TrailingBytes {
                file: self.file.to_path_buf(),
                offset: self.pos as u64,
                trailing: self.left(),
            });
        }
        Ok(())
    }
}

fn read_file(path: &Path) -> Result<Vec<u8>> {
    std::fs::read(path).map_err(|source| ColmapError::Io { file: path.to_path_buf(), source })
}

fn check_finite(vals: &[f64]) -> bool {
    vals.iter().all(|v| v.is_finite())
}

pub fn read_cameras_bin(path: &Path) -> Result<BTreeMap<u32, Camera>> {
    parse_cameras_bin(path, &read_file(path)?)
}

/// [`read_cameras_bin`] on bytes already in memory; `path` only names the source in errors.
pub fn parse_cameras_bin(path: &Path, buf: &[u8]) -> Result<BTreeMap<u32, Camera>> {
    let mut r = BinReader { file: path, buf, pos: 0 };
    // Smallest record: id, model, width, height, no params = 24 bytes.
    let n = r.count("camera", 24)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("camera id")?;
        let model_id = r.i32("camera model id")?;
        let model = CameraModel::from_colmap_id(model_id).ok_or_else(|| ColmapError::UnknownModel {
            file: path.to_path_buf(),
            at: format!("byte offset {}", at + 4),
            model: format!("id {model_id}"),
            supported: CameraModel::ALL.map(|m| format!("{} ({})", m.name(), m.colmap_id())).join(", "),
        })?;
        let width = r.u64("camera width")?;
        let height = r.u64("camera height")?;
        let mut params = Vec::with_capacity(model.num_params());
        for _ in 0..model.num_params() {
            params.push(r.f64("camera parameters")?);
        }
        let cam = Camera { id, model, width, height, params };
        check_camera(&cam).map_err(|what| r.invalid(at, what))?;
        if out.insert(id, cam).is_some() {
            return Err(ColmapError::Duplicate { file: path.to_path_buf(), what: "camera", id: id as u64 });
        }
    }
    r.finish()?;
    Ok(out)
}

fn check_camera(c: &Camera) -> std::result::Result<(), String> {
    if c.width == 0 || c.height == 0 || c.width > 1 << 20 || c.height > 1 << 20 {
        return Err(format!("camera {}: size {}x{} outside 1..=1048576", c.id, c.width, c.height));
    }
    if !check_finite(&c.params) {
        return Err(format!("camera {}: non-finite parameter in {:?}", c.id, c.params));
    }
    Ok(())
}

pub fn read_images_bin(path: &Path) -> Result<BTreeMap<u32, Image>> {
    parse_images_bin(path, &read_file(path)?)
}

/// [`read_images_bin`] on bytes already in memory; `path` only names the source in errors.
pub fn parse_images_bin(path: &Path, buf: &[u8]) -> Result<BTreeMap<u32, Image>> {
    let mut r = BinReader { file: path, buf, pos: 0 };
    // Smallest record: id 4 + pose 56 + camera 4 + empty name 1 + count 8 = 73 bytes.
    let n = r.count("image", 73)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u32("image id")?;
        let mut qvec = [0.0; 4];
        for q in &mut qvec {
            *q = r.f64("image rotation")?;
        }
        let mut tvec = [0.0; 3];
        for t in &mut tvec {
            *t = r.f64("image translation")?;
        }
        let camera_id = r.u32("image camera id")?;
        let name_at = r.pos;
        let rest = &r.buf[r.pos..];
        let len = rest.iter().position(|&b| b == 0).ok_or(ColmapError::Truncated {
            file: path.to_path_buf(),
            offset: name_at as u64,
            needed: 1,
            left: 0,
            what: "the NUL terminating an image name",
        })?;
        let name = std::str::from_utf8(&rest[..len])
            .map_err(|_| r.invalid(name_at, format!("image {id}: name is not UTF-8")))?
            .to_string();
        r.pos += len + 1;
        let np = r.count("image 2D point", 24)?;
        let mut points2d = Vec::with_capacity(np as usize);
        for _ in 0..np {
            let x = r.f64("2D point x")?;
            let y = r.f64("2D point y")?;
            let pid = r.u64("2D point's 3D point id")?;
            points2d.push(Point2D { xy: [x, y], point3d_id: (pid != INVALID_POINT3D).then_some(pid) });
        }
        let img = Image { id, qvec, tvec, camera_id, name, points2d };
        check_image(&img).map_err(|what| r.invalid(at, what))?;
        if out.insert(id, img).is_some() {
            return Err(ColmapError::Duplicate { file: path.to_path_buf(), what: "image", id: id as u64 });
        }
    }
    r.finish()?;
    Ok(out)
}

fn check_image(img: &Image) -> std::result::Result<(), String> {
    if !check_finite(&img.qvec) || !check_finite(&img.tvec) {
        return Err(format!("image {}: non-finite pose", img.id));
    }
    let qn = img.qvec.iter().map(|q| q * q).sum::<f64>().sqrt();
    if (qn - 1.0).abs() > 1e-3 {
        return Err(format!("image {}: rotation quaternion has norm {qn}, expected 1", img.id));
    }
    if img.name.is_empty() {
        return Err(format!("image {}: empty name", img.id));
    }
    if let Some(p) = img.points2d.iter().find(|p| !check_finite(&p.xy)) {
        return Err(format!("image {}: non-finite 2D point {:?}", img.id, p.xy));
    }
    Ok(())
}

pub fn read_points3d_bin(path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    parse_points3d_bin(path, &read_file(path)?)
}

/// [`read_points3d_bin`] on bytes already in memory; `path` only names the source in errors.
pub fn parse_points3d_bin(path: &Path, buf: &[u8]) -> Result<BTreeMap<u64, Point3D>> {
    let mut r = BinReader { file: path, buf, pos: 0 };
    // Smallest record: id 8 + xyz 24 + rgb 3 + error 8 + track length 8 = 51 bytes.
    let n = r.count("3D point", 51)?;
    let mut out = BTreeMap::new();
    for _ in 0..n {
        let at = r.pos;
        let id = r.u64("3D point id")?;
        let mut xyz = [0.0; 3];
        for v in &mut xyz {
            *v = r.f64("3D point position")?;
        }
        let rgb = [r.u8("3D point colour")?, r.u8("3D point colour")?, r.u8("3D point colour")?];
        let error = r.f64("3D point error")?;
        let nt = r.count("track element", 8)?;
        let mut track = Vec::with_capacity(nt as usize);
        for _ in 0..nt {
            track.push(TrackElement { image_id: r.u32("track image id")?, point2d_idx: r.u32("track 2D point index")? });
        }
        let p = Point3D { id, xyz, rgb, error, track };
        check_point(&p).map_err(|what| r.invalid(at, what))?;
        if out.insert(id, p).is_some() {
            return Err(ColmapError::Duplicate { file: path.to_path_buf(), what: "3D point", id });
        }
    }
    r.finish()?;
    Ok(out)
}

fn check_point(p: &Point3D) -> std::result::Result<(), String> {
    if !check_finite(&p.xyz) {
        return Err(format!("3D point {}: non-finite position {:?}", p.id, p.xyz));
    }
    if p.id == INVALID_POINT3D {
        return Err("3D point id 18446744073709551615 is COLMAP's invalid-id marker".into());
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Text reading

/// Non-comment, non-empty lines with their 1-based line numbers. `images.txt` is special: its
/// second line per image may be empty (no 2D points), so it keeps empty lines.
fn text_lines(text: &str, keep_empty: bool) -> Vec<(usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim_end_matches('\r')))
        .filter(|(_, l)| !l.trim_start().starts_with('#') && (keep_empty || !l.trim().is_empty()))
        .collect()
}

fn utf8_text<'a>(path: &Path, bytes: &'a [u8]) -> Result<&'a str> {
    std::str::from_utf8(bytes).map_err(|e| ColmapError::Parse {
        file: path.to_path_buf(),
        line: 0,
        what: format!("not UTF-8 text (byte {})", e.valid_up_to()),
    })
}

fn parse<T: std::str::FromStr>(path: &Path, line: usize, tok: Option<&str>, what: &str) -> Result<T> {
    let tok = tok.ok_or_else(|| ColmapError::Parse { file: path.to_path_buf(), line, what: format!("missing {what}") })?;
    tok.parse().map_err(|_| ColmapError::Parse { file: path.to_path_buf(), line, what: format!("bad {what} {tok:?}") })
}

pub fn read_cameras_txt(path: &Path) -> Result<BTreeMap<u32, Camera>> {
    parse_cameras_txt(path, &read_file(path)?)
}

/// [`read_cameras_txt`] on bytes already in memory; `path` only names the source in errors.
pub fn parse_cameras_txt(path: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Camera>> {
    let text = utf8_text(path, bytes)?;
    let mut out = BTreeMap::new();
    for (line, l) in text_lines(&text, false) {
        let mut t = l.split_whitespace();
        let id: u32 = parse(path, line, t.next(), "camera id")?;
        let name = t.next().unwrap_or("");
        let model = CameraModel::from_name(name).ok_or_else(|| ColmapError::UnknownModel {
            file: path.to_path_buf(),
            at: format!("line {line}"),
            model: format!("{name:?}"),
            supported: CameraModel::supported_names(),
        })?;
        let width: u64 = parse(path, line, t.next(), "camera width")?;
        let height: u64 = parse(path, line, t.next(), "camera height")?;
        let params = t.map(|p| parse::<f64>(path, line, Some(p), "camera parameter")).collect::<Result<Vec<_>>>()?;
        if params.len() != model.num_params() {
            return Err(ColmapError::ParamCount {
                file: path.to_path_buf(),
                at: format!("line {line}"),
                model: model.name(),
                expected: model.num_params(),
                found: params.len(),
            });
        }
        let cam = Camera { id, model, width, height, params };
        check_camera(&cam).map_err(|what| ColmapError::Parse { file: path.to_path_buf(), line, what })?;
        if out.insert(id, cam).is_some() {
            return Err(ColmapError::Duplicate { file: path.to_path_buf(), what: "camera", id: id as u64 });
        }
    }
    Ok(out)
}

pub fn read_images_txt(path: &Path) -> Result<BTreeMap<u32, Image>> {
    parse_images_txt(path, &read_file(path)?)
}

/// [`read_images_txt`] on bytes already in memory; `path` only names the source in errors.
pub fn parse_images_txt(path: &Path, bytes: &[u8]) -> Result<BTreeMap<u32, Image>> {
    let text = utf8_text(path, bytes)?;
    let lines = text_lines(&text, true);
    // Leading empty lines (before the first image) are not records.
    let mut it = lines.into_iter().skip_while(|(_, l)| l.trim().is_empty());
    let mut out = BTreeMap::new();
    while let Some((line, l)) = it.next() {
        if l.trim().is_empty() {
            continue; // trailing blank lines
        }
        let mut t = l.split_whitespace();
        let id: u32 = parse(path, line, t.next(), "image id")?;
        let mut qvec = [0.0; 4];
        for q in &mut qvec {
            *q = parse(path, line, t.next(), "quaternion component")?;
        }
        let mut tvec = [0.0; 3];
        for v in &mut tvec {
            *v = parse(path, line, t.next(), "translation component")?;
        }
        let camera_id: u32 = parse(path, line, t.next(), "camera id")?;
        let name = t.collect::<Vec<_>>().join(" ");
        let (pline, pl) = it.next().ok_or_else(|| ColmapError::Parse {
            file: path.to_path_buf(),
            line,
            what: format!("image {id}: missing the POINTS2D line that follows the image line"),
        })?;
        let toks: Vec<&str> = pl.split_whitespace().collect();
        if !toks.len().is_multiple_of(3) {
            return Err(ColmapError::Parse {
                file: path.to_path_buf(),
                line: pline,
                what: format!("image {id}: {} values, expected triples X Y POINT3D_ID", toks.len()),
            });
        }
        let mut points2d = Vec::with_capacity(toks.len() / 3);
        for c in toks.chunks_exact(3) {
            let x: f64 = parse(path, pline, Some(c[0]), "2D point x")?;
            let y: f64 = parse(path, pline, Some(c[1]), "2D point y")?;
            let pid: i64 = parse(path, pline, Some(c[2]), "3D point id")?;
            if pid < -1 {
                return Err(ColmapError::Parse { file: path.to_path_buf(), line: pline, what: format!("3D point id {pid} (use -1 for none)") });
            }
            points2d.push(Point2D { xy: [x, y], point3d_id: (pid >= 0).then_some(pid as u64) });
        }
        let img = Image { id, qvec, tvec, camera_id, name, points2d };
        check_image(&img).map_err(|what| ColmapError::Parse { file: path.to_path_buf(), line, what })?;
        if out.insert(id, img).is_some() {
            return Err(ColmapError::Duplicate { file: path.to_path_buf(), what: "image", id: id as u64 });
        }
    }
    Ok(out)
}

pub fn read_points3d_txt(path: &Path) -> Result<BTreeMap<u64, Point3D>> {
    parse_points3d_txt(path, &read_file(path)?)
}

/// [`read_points3d_txt`] on bytes already in memory; `path` only names the source in errors.
pub fn parse_points3d_txt(path: &Path, bytes: &[u8]) -> Result<BTreeMap<u64, Point3D>> {
    let text = utf8_text(path, bytes)?;
    let mut out = BTreeMap::new();
    for (line, l) in text_lines(&text, false) {
        let mut t = l.split_whitespace();
        let id: u64 = parse(path, line, t.next(), "3D point id")?;
        let mut xyz = [0.0; 3];
        for v in &mut xyz {
            *v = parse(path, line, t.next(), "3D point coordinate")?;
        }
        let mut rgb = [0u8; 3];
        for c in &mut rgb {
            *c = parse(path, line, t.next(), "colour component (0-255)")?;
        }
        let error: f64 = parse(path, line, t.next(), "reprojection error")?;
        let rest: Vec<&str> = t.collect();
        if !rest.len().is_multiple_of(2) {
            return Err(ColmapError::Parse { file: path.to_path_buf(), line, what: "track must be pairs IMAGE_ID POINT2D_IDX".into() });
        }
        let track = rest
            .chunks_exact(2)
            .map(|c| {
                Ok(TrackElement {
                    image_id: parse(path, line, Some(c[0]), "track image id")?,
                    point2d_idx: parse(path, line, Some(c[1]), "track 2D point index")?,
                })
            })
            .collect::<Result<Vec<_>>>()?;
        let p = Point3D { id, xyz, rgb, error, track };
        check_point(&p).map_err(|what| ColmapError::Parse { file: path.to_path_buf(), line, what })?;
        if out.insert(id, p).is_some() {
            return Err(ColmapError::Duplicate { file: path.to_path_buf(), what: "3D point", id });
        }
    }
    Ok(out)
}

// ---------------------------------------------------------------------------------------------
// Model level

/// Which on-disk flavour a model directory holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Bin,
    Txt,
}

impl Reconstruction {
    /// Reads a model directory, preferring `.bin` when both exist, and cross-checks it.
    pub fn read(dir: &Path) -> Result<Self> {
        let has = |ext: &str| ["cameras", "images", "points3D"].iter().all(|f| dir.join(format!("{f}.{ext}")).is_file());
        let format = if has("bin") {
            Format::Bin
        } else if has("txt") {
            Format::Txt
        } else {
            return Err(ColmapError::NotFound { dir: dir.to_path_buf() });
        };
        Self::read_format(dir, format)
    }

    pub fn read_format(dir: &Path, format: Format) -> Result<Self> {
        let rec = match format {
            Format::Bin => Reconstruction {
                cameras: read_cameras_bin(&dir.join("cameras.bin"))?,
                images: read_images_bin(&dir.join("images.bin"))?,
                points: read_points3d_bin(&dir.join("points3D.bin"))?,
            },
            Format::Txt => Reconstruction {
                cameras: read_cameras_txt(&dir.join("cameras.txt"))?,
                images: read_images_txt(&dir.join("images.txt"))?,
                points: read_points3d_txt(&dir.join("points3D.txt"))?,
            },
        };
        rec.validate()?;
        Ok(rec)
    }

    /// Cross-references: images → cameras, 2D points ↔ 3D points, tracks → images.
    pub fn validate(&self) -> Result<()> {
        for img in self.images.values() {
            let cam = self.cameras.get(&img.camera_id).ok_or_else(|| {
                ColmapError::Inconsistent(format!("image {} ({}) uses camera {}, which is not in cameras", img.id, img.name, img.camera_id))
            })?;
            if cam.params.len() != cam.model.num_params() {
                return Err(ColmapError::Inconsistent(format!("camera {}: wrong parameter count", cam.id)));
            }
            for (j, p) in img.points2d.iter().enumerate() {
                if let Some(pid) = p.point3d_id {
                    let pt = self.points.get(&pid).ok_or_else(|| {
                        ColmapError::Inconsistent(format!(
                            "image {} ({}) 2D point {j} observes 3D point {pid}, which is not in points3D",
                            img.id, img.name
                        ))
                    })?;
                    if !pt.track.iter().any(|t| t.image_id == img.id && t.point2d_idx as usize == j) {
                        return Err(ColmapError::Inconsistent(format!(
                            "image {} 2D point {j} claims 3D point {pid}, whose track does not list it",
                            img.id
                        )));
                    }
                }
            }
        }
        for p in self.points.values() {
            for t in &p.track {
                let img = self.images.get(&t.image_id).ok_or_else(|| {
                    ColmapError::Inconsistent(format!("3D point {} is observed by image {}, which is not in images", p.id, t.image_id))
                })?;
                let p2 = img.points2d.get(t.point2d_idx as usize).ok_or_else(|| {
                    ColmapError::Inconsistent(format!(
                        "3D point {} track refers to 2D point {} of image {}, which has only {}",
                        p.id,
                        t.point2d_idx,
                        t.image_id,
                        img.points2d.len()
                    ))
                })?;
                if p2.point3d_id != Some(p.id) {
                    return Err(ColmapError::Inconsistent(format!(
                        "3D point {} track refers to 2D point {} of image {}, which observes {:?}",
                        p.id, t.point2d_idx, t.image_id, p2.point3d_id
                    )));
                }
            }
        }
        Ok(())
    }

    pub fn num_observations(&self) -> usize {
        self.points.values().map(|p| p.track.len()).sum()
    }

    pub fn write_bin(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let mut b = Vec::new();
        b.extend((self.cameras.len() as u64).to_le_bytes());
        for c in self.cameras.values() {
            b.extend(c.id.to_le_bytes());
            b.extend(c.model.colmap_id().to_le_bytes());
            b.extend(c.width.to_le_bytes());
            b.extend(c.height.to_le_bytes());
            c.params.iter().for_each(|p| b.extend(p.to_le_bytes()));
        }
        std::fs::write(dir.join("cameras.bin"), &b)?;
        b.clear();
        b.extend((self.images.len() as u64).to_le_bytes());
        for i in self.images.values() {
            b.extend(i.id.to_le_bytes());
            i.qvec.iter().chain(&i.tvec).for_each(|v| b.extend(v.to_le_bytes()));
            b.extend(i.camera_id.to_le_bytes());
            b.extend(i.name.as_bytes());
            b.push(0);
            b.extend((i.points2d.len() as u64).to_le_bytes());
            for p in &i.points2d {
                b.extend(p.xy[0].to_le_bytes());
                b.extend(p.xy[1].to_le_bytes());
                b.extend(p.point3d_id.unwrap_or(INVALID_POINT3D).to_le_bytes());
            }
        }
        std::fs::write(dir.join("images.bin"), &b)?;
        b.clear();
        b.extend((self.points.len() as u64).to_le_bytes());
        for p in self.points.values() {
            b.extend(p.id.to_le_bytes());
            p.xyz.iter().for_each(|v| b.extend(v.to_le_bytes()));
            b.extend(p.rgb);
            b.extend(p.error.to_le_bytes());
            b.extend((p.track.len() as u64).to_le_bytes());
            for t in &p.track {
                b.extend(t.image_id.to_le_bytes());
                b.extend(t.point2d_idx.to_le_bytes());
            }
        }
        std::fs::write(dir.join("points3D.bin"), &b)
    }

    /// Writes COLMAP text files. Floats use Rust's shortest round-trip form, so reading them back
    /// gives bit-identical values.
    pub fn write_txt(&self, dir: &Path) -> std::io::Result<()> {
        std::fs::create_dir_all(dir)?;
        let mut s = String::from("# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n");
        for c in self.cameras.values() {
            let _ = write!(s, "{} {} {} {}", c.id, c.model.name(), c.width, c.height);
            c.params.iter().for_each(|p| {
                let _ = write!(s, " {p:?}");
            });
            s.push('\n');
        }
        std::fs::write(dir.join("cameras.txt"), &s)?;
        s = String::from("# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n");
        for i in self.images.values() {
            let _ = write!(s, "{}", i.id);
            i.qvec.iter().chain(&i.tvec).for_each(|v| {
                let _ = write!(s, " {v:?}");
            });
            let _ = writeln!(s, " {} {}", i.camera_id, i.name);
            let pts: Vec<String> = i
                .points2d
                .iter()
                .map(|p| format!("{:?} {:?} {}", p.xy[0], p.xy[1], p.point3d_id.map_or(-1, |v| v as i64)))
                .collect();
            let _ = writeln!(s, "{}", pts.join(" "));
        }
        std::fs::write(dir.join("images.txt"), &s)?;
        s = String::from("# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n");
        for p in self.points.values() {
            let _ = write!(s, "{} {:?} {:?} {:?} {} {} {} {:?}", p.id, p.xyz[0], p.xyz[1], p.xyz[2], p.rgb[0], p.rgb[1], p.rgb[2], p.error);
            p.track.iter().for_each(|t| {
                let _ = write!(s, " {} {}", t.image_id, t.point2d_idx);
            });
            s.push('\n');
        }
        std::fs::write(dir.join("points3D.txt"), &s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn lund_dir() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("data/lund/colmap")
    }

    fn lund() -> Reconstruction {
        Reconstruction::read(&lund_dir()).expect("lund model")
    }

    #[test]
    fn lund_counts() {
        let r = lund();
        assert_eq!(r.cameras.len(), 1);
        assert_eq!(r.images.len(), 29);
        assert_eq!(r.points.len(), 1753);
        assert_eq!(r.num_observations(), 6867);
        let c = &r.cameras[&1];
        assert_eq!((c.model, c.width, c.height), (CameraModel::SimpleRadial, 1024, 768));
        assert!((c.params[0] - 740.13).abs() < 0.01);
        assert_eq!(r.images.values().filter(|i| i.name == "03.jpg").count(), 1);
    }

    #[test]
    fn txt_and_bin_round_trip_identically() {
        let r = lund();
        let dir = tempfile::tempdir().unwrap();
        r.write_txt(dir.path()).unwrap();
        let t = Reconstruction::read_format(dir.path(), Format::Txt).unwrap();
        assert_eq!(t, r);
        let dir2 = tempfile::tempdir().unwrap();
        t.write_bin(dir2.path()).unwrap();
        let b = Reconstruction::read_format(dir2.path(), Format::Bin).unwrap();
        assert_eq!(b, r);
        // Same byte count as COLMAP's own files (COLMAP orders records differently, so not the same bytes).
        for f in ["cameras.bin", "images.bin", "points3D.bin"] {
            let (ours, theirs) = (std::fs::metadata(dir2.path().join(f)).unwrap().len(), std::fs::metadata(lund_dir().join(f)).unwrap().len());
            assert_eq!(ours, theirs, "{f}");
        }
    }

    fn copy_lund() -> tempfile::TempDir {
        let d = tempfile::tempdir().unwrap();
        for f in ["cameras.bin", "images.bin", "points3D.bin"] {
            std::fs::copy(lund_dir().join(f), d.path().join(f)).unwrap();
        }
        d
    }

    #[test]
    fn truncated_bin_is_refused_with_offset() {
        for f in ["cameras.bin", "images.bin", "points3D.bin"] {
            let d = copy_lund();
            let p = d.path().join(f);
            let bytes = std::fs::read(&p).unwrap();
            std::fs::write(&p, &bytes[..bytes.len() - 5]).unwrap();
            let e = Reconstruction::read(d.path()).unwrap_err();
            let msg = e.to_string();
            assert!(matches!(e, ColmapError::Truncated { .. } | ColmapError::CountExceedsFile { .. }), "{msg}");
            assert!(msg.contains(f) && msg.contains("offset"), "{msg}");
        }
    }

    #[test]
    fn huge_count_is_refused_before_allocating() {
        let d = copy_lund();
        let p = d.path().join("points3D.bin");
        let mut bytes = std::fs::read(&p).unwrap();
        bytes[..8].copy_from_slice(&(u64::MAX / 2).to_le_bytes());
        std::fs::write(&p, &bytes).unwrap();
        let e = Reconstruction::read(d.path()).unwrap_err();
        assert!(matches!(e, ColmapError::CountExceedsFile { offset: 0, .. }), "{e}");
    }

    #[test]
    fn unknown_model_id_is_named() {
        let d = copy_lund();
        let p = d.path().join("cameras.bin");
        let mut bytes = std::fs::read(&p).unwrap();
        bytes[12..16].copy_from_slice(&7i32.to_le_bytes()); // after count (8) and id (4)
        std::fs::write(&p, &bytes).unwrap();
        let e = Reconstruction::read(d.path()).unwrap_err().to_string();
        assert!(e.contains("unknown camera model id 7") && e.contains("byte offset 12") && e.contains("SIMPLE_RADIAL"), "{e}");
    }

    #[test]
    fn unknown_model_name_in_txt_names_the_line() {
        let d = tempfile::tempdir().unwrap();
        lund().write_txt(d.path()).unwrap();
        let p = d.path().join("cameras.txt");
        let s = std::fs::read_to_string(&p).unwrap().replace("SIMPLE_RADIAL", "FISHEYE_X");
        std::fs::write(&p, s).unwrap();
        let e = Reconstruction::read(d.path()).unwrap_err().to_string();
        assert!(e.contains("cameras.txt") && e.contains("line 3") && e.contains("FISHEYE_X"), "{e}");
    }

    #[test]
    fn observation_of_missing_image_is_refused() {
        let mut r = lund();
        let id = *r.images.keys().next().unwrap();
        r.images.remove(&id);
        let e = r.validate().unwrap_err().to_string();
        assert!(e.contains("not in images"), "{e}");
        // And through the file path: write the damaged model and read it back.
        let d = tempfile::tempdir().unwrap();
        r.write_bin(d.path()).unwrap();
        assert!(Reconstruction::read(d.path()).is_err());
    }

    #[test]
    fn observation_of_missing_point_is_refused() {
        let mut r = lund();
        let id = *r.points.keys().next().unwrap();
        r.points.remove(&id);
        let e = r.validate().unwrap_err().to_string();
        assert!(e.contains(&format!("observes 3D point {id}, which is not in points3D")), "{e}");
    }

    #[test]
    fn bad_txt_number_names_line() {
        let d = tempfile::tempdir().unwrap();
        lund().write_txt(d.path()).unwrap();
        let p = d.path().join("points3D.txt");
        let mut lines: Vec<String> = std::fs::read_to_string(&p).unwrap().lines().map(String::from).collect();
        lines[4] = lines[4].replacen(' ', " abc ", 1);
        std::fs::write(&p, lines.join("\n")).unwrap();
        let e = Reconstruction::read(d.path()).unwrap_err().to_string();
        assert!(e.contains("points3D.txt: line 5"), "{e}");
    }
}
