//! EXIF fields sensloc uses: orientation, GPS, focal length and sensor geometry.
//!
//! Sensor-plane fields (focal-plane resolution, `PixelXDimension`) refer to the image as STORED;
//! the helpers below convert them to the UPRIGHT image (after the orientation is applied),
//! which is the frame every camera model and coordinate of sensloc uses.
use exif::{In, Tag, Value};
use serde::Serialize;

/// GPS block of the EXIF data (WGS84).
#[derive(Clone, Debug, Default, PartialEq, Serialize)]
pub struct ExifGps {
    pub latitude_deg: f64,
    pub longitude_deg: f64,
    /// Metres above the WGS84 ellipsoid / sea level as the device wrote it; negative below.
    pub altitude_m: Option<f64>,
    /// GPSDOP (dilution of precision).
    pub dop: Option<f64>,
    /// GPSHPositioningError in metres (EXIF 2.31).
    pub horizontal_error_m: Option<f64>,
    /// GPSImgDirection: azimuth of the image direction, degrees clockwise from north.
    pub img_direction_deg: Option<f64>,
    /// true when GPSImgDirectionRef is "M" (magnetic north), false for "T" or absent.
    pub img_direction_magnetic: bool,
}

impl ExifGps {
    /// The fix's position, if its coordinates are a valid WGS84 position (altitude 0 when absent).
    pub fn position(&self) -> Option<crate::geodesy::Geodetic> {
        crate::geodesy::Geodetic::new(self.latitude_deg, self.longitude_deg, self.altitude_m.unwrap_or(0.0)).ok()
    }

    /// The fix's stated 1σ horizontal accuracy: GPSHPositioningError, else the DOP read as
    /// metres (OpenSfM's convention; phones write ~5–10).
    pub fn horizontal_accuracy_m(&self) -> Option<f64> {
        self.horizontal_error_m.or(self.dop).filter(|v| v.is_finite() && *v > 0.0)
    }
}

/// Pixels per millimetre on the focal plane, in the STORED image axes.
#[derive(Clone, Copy, Debug, PartialEq, Serialize)]
pub struct FocalPlaneResolution {
    pub x_px_per_mm: f64,
    pub y_px_per_mm: f64,
}

/// Where a focal length estimate came from.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub enum FocalSource {
    /// FocalLength (mm) × FocalPlaneXResolution: the physical sensor geometry.
    SensorGeometry,
    /// FocalLengthIn35mmFilm: f_px = f35 / 36 mm × the long side (the OpenSfM convention).
    Equivalent35mm,
}

#[derive(Clone, Debug, PartialEq, Serialize)]
pub struct ExifInfo {
    /// Orientation applied to get the upright image, 1..=8 (1 when absent or invalid).
    pub orientation: u16,
    /// The raw Orientation tag value, if any (may be garbage; then `orientation` is 1).
    pub orientation_tag: Option<u32>,
    pub make: Option<String>,
    pub model: Option<String>,
    pub datetime_original: Option<String>,
    pub focal_length_mm: Option<f64>,
    pub focal_length_35mm: Option<f64>,
    pub focal_plane: Option<FocalPlaneResolution>,
    /// PixelXDimension / PixelYDimension (stored axes).
    pub exif_width: Option<u32>,
    pub exif_height: Option<u32>,
    pub gps: Option<ExifGps>,
    /// Non-fatal problems found while reading (logged as warnings too).
    pub warnings: Vec<String>,
}

impl Default for ExifInfo {
    fn default() -> Self {
        ExifInfo {
            orientation: 1,
            orientation_tag: None,
            make: None,
            model: None,
            datetime_original: None,
            focal_length_mm: None,
            focal_length_35mm: None,
            focal_plane: None,
            exif_width: None,
            exif_height: None,
            gps: None,
            warnings: Vec::new(),
        }
    }
}

fn f64_at(v: &Value, i: usize) -> Option<f64> {
    let x = match v {
        Value::Rational(r) => r.get(i).map(|r| r.to_f64()),
        Value::SRational(r) => r.get(i).map(|r| r.to_f64()),
        Value::Float(f) => f.get(i).map(|&f| f as f64),
        Value::Double(f) => f.get(i).copied(),
        _ => v.get_uint(i).map(|u| u as f64),
    }?;
    x.is_finite().then_some(x)
}

fn ascii(v: &Value) -> Option<String> {
    match v {
        Value::Ascii(parts) => parts.first().map(|p| String::from_utf8_lossy(p).trim_matches(char::from(0)).trim().to_string()).filter(|s| !s.is_empty()),
        _ => None,
    }
}

impl ExifInfo {
    /// Reads the EXIF block of a JPEG/PNG byte string. Never fails: missing or unreadable EXIF
    /// gives the defaults (orientation 1, nothing else).
    pub fn parse(bytes: &[u8]) -> ExifInfo {
        let mut info = ExifInfo::default();
        let ex = match exif::Reader::new().read_from_container(&mut std::io::Cursor::new(bytes)) {
            Ok(e) => e,
            Err(exif::Error::NotFound(_)) => return info,
            Err(e) => {
                info.warn(format!("EXIF block unreadable, ignored: {e}"));
                return info;
            }
        };
        let get = |t: Tag| ex.get_field(t, In::PRIMARY).map(|f| &f.value);
        if let Some(v) = get(Tag::Orientation) {
            let raw = v.get_uint(0);
            info.orientation_tag = raw;
            match raw {
                Some(o @ 1..=8) => info.orientation = o as u16,
                other => info.warn(format!("EXIF orientation {other:?} is not in 1..=8; ignored (image used as stored)")),
            }
        }
        info.make = get(Tag::Make).and_then(ascii);
        info.model = get(Tag::Model).and_then(ascii);
        info.datetime_original = get(Tag::DateTimeOriginal).and_then(ascii);
        info.focal_length_mm = get(Tag::FocalLength).and_then(|v| f64_at(v, 0)).filter(|&f| f > 0.0);
        info.focal_length_35mm = get(Tag::FocalLengthIn35mmFilm).and_then(|v| f64_at(v, 0)).filter(|&f| f > 0.0);
        info.exif_width = get(Tag::PixelXDimension).and_then(|v| v.get_uint(0)).filter(|&w| w > 0);
        info.exif_height = get(Tag::PixelYDimension).and_then(|v| v.get_uint(0)).filter(|&h| h > 0);
        // FocalPlaneResolutionUnit: 2 = inch (default), 3 = cm, 4 = mm, 5 = um.
        let unit_mm = match get(Tag::FocalPlaneResolutionUnit).and_then(|v| v.get_uint(0)).unwrap_or(2) {
            3 => Some(10.0),
            4 => Some(1.0),
            5 => Some(1e-3),
            2 => Some(25.4),
            _ => None,
        };
        let fx = get(Tag::FocalPlaneXResolution).and_then(|v| f64_at(v, 0));
        let fy = get(Tag::FocalPlaneYResolution).and_then(|v| f64_at(v, 0));
        if let (Some(x), Some(u)) = (fx, unit_mm) {
            let y = fy.unwrap_or(x);
            if x > 0.0 && y > 0.0 {
                info.focal_plane = Some(FocalPlaneResolution { x_px_per_mm: x / u, y_px_per_mm: y / u });
            }
        }
        info.gps = Self::parse_gps(&get);
        info
    }

    fn parse_gps<'a>(get: &dyn Fn(Tag) -> Option<&'a Value>) -> Option<ExifGps> {
        let dms = |v: &Value| -> Option<f64> {
            let d = f64_at(v, 0)?;
            Some(d + f64_at(v, 1).unwrap_or(0.0) / 60.0 + f64_at(v, 2).unwrap_or(0.0) / 3600.0)
        };
        let reference = |t: Tag| get(t).and_then(ascii).and_then(|s| s.chars().next());
        let mut lat = get(Tag::GPSLatitude).and_then(dms)?;
        let mut lon = get(Tag::GPSLongitude).and_then(dms)?;
        if reference(Tag::GPSLatitudeRef) == Some('S') {
            lat = -lat;
        }
        if reference(Tag::GPSLongitudeRef) == Some('W') {
            lon = -lon;
        }
        if !(-90.0..=90.0).contains(&lat) || !(-180.0..=180.0).contains(&lon) {
            tracing::warn!(lat, lon, "EXIF GPS position out of range; ignored");
            return None;
        }
        let below = get(Tag::GPSAltitudeRef).and_then(|v| v.get_uint(0)) == Some(1);
        let altitude_m = get(Tag::GPSAltitude).and_then(|v| f64_at(v, 0)).map(|a| if below { -a } else { a });
        let img_direction_deg = get(Tag::GPSImgDirection).and_then(|v| f64_at(v, 0)).filter(|d| (0.0..=360.0).contains(d));
        Some(ExifGps {
            latitude_deg: lat,
            longitude_deg: lon,
            altitude_m,
            dop: get(Tag::GPSDOP).and_then(|v| f64_at(v, 0)).filter(|&d| d > 0.0),
            horizontal_error_m: get(Tag::GPSHPositioningError).and_then(|v| f64_at(v, 0)).filter(|&d| d >= 0.0),
            img_direction_deg,
            img_direction_magnetic: reference(Tag::GPSImgDirectionRef) == Some('M'),
        })
    }

    fn warn(&mut self, msg: String) {
        tracing::warn!("{msg}");
        self.warnings.push(msg);
    }

    /// Orientations 5..=8 transpose the image: stored width becomes upright height.
    pub fn swaps_axes(&self) -> bool {
        self.orientation >= 5
    }

    /// Physical sensor size in mm (upright axes), from PixelX/YDimension and the focal-plane
    /// resolution, when both are present.
    pub fn sensor_size_mm(&self) -> Option<[f64; 2]> {
        let fp = self.focal_plane?;
        let (w, h) = (self.exif_width? as f64 / fp.x_px_per_mm, self.exif_height? as f64 / fp.y_px_per_mm);
        Some(if self.swaps_axes() { [h, w] } else { [w, h] })
    }

    /// Focal length in pixels for the UPRIGHT image of `width` x `height` pixels, preferring the
    /// physical sensor geometry over the 35 mm equivalent.
    pub fn focal_px(&self, width: u32, height: u32) -> Option<(f64, FocalSource)> {
        if width == 0 || height == 0 {
            return None;
        }
        // Stored-frame width of this image (the focal-plane resolution's x axis).
        let stored_w = if self.swaps_axes() { height } else { width } as f64;
        if let (Some(f), Some(fp)) = (self.focal_length_mm, self.focal_plane) {
            let resample = self.exif_width.map_or(1.0, |ew| stored_w / ew as f64);
            let fpx = f * fp.x_px_per_mm * resample;
            if fpx.is_finite() && fpx > 0.0 {
                return Some((fpx, FocalSource::SensorGeometry));
            }
        }
        let f35 = self.focal_length_35mm?;
        Some((f35 / 36.0 * width.max(height) as f64, FocalSource::Equivalent35mm))
    }
}
