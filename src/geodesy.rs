//! WGS84 geodesy: geodetic ↔ ECEF ↔ local East-North-Up.
//!
//! Closed forms (ECEF → geodetic uses Bowring's method with two Newton-style iterations,
//! sub-millimetre everywhere on and near the Earth's surface).

use nalgebra::{Matrix3, Vector3};
use serde::{Deserialize, Serialize};

/// WGS84 semi-major axis (m).
pub const WGS84_A: f64 = 6_378_137.0;
/// WGS84 flattening.
pub const WGS84_F: f64 = 1.0 / 298.257_223_563;
const E2: f64 = WGS84_F * (2.0 - WGS84_F);

/// A WGS84 position in degrees and metres (ellipsoidal height).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Geodetic {
    pub latitude: f64,
    pub longitude: f64,
    pub altitude: f64,
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum GeodesyError {
    #[error("latitude {0} is outside [-90, 90] degrees")]
    Latitude(f64),
    #[error("longitude {0} is outside [-180, 180] degrees")]
    Longitude(f64),
    #[error("altitude {0} is not a finite number of metres in [-11000, 100000]")]
    Altitude(f64),
}

impl Geodetic {
    pub fn new(latitude: f64, longitude: f64, altitude: f64) -> Result<Self, GeodesyError> {
        if !(latitude.is_finite() && (-90.0..=90.0).contains(&latitude)) {
            return Err(GeodesyError::Latitude(latitude));
        }
        if !(longitude.is_finite() && (-180.0..=180.0).contains(&longitude)) {
            return Err(GeodesyError::Longitude(longitude));
        }
        if !(altitude.is_finite() && (-11_000.0..=100_000.0).contains(&altitude)) {
            return Err(GeodesyError::Altitude(altitude));
        }
        Ok(Self { latitude, longitude, altitude })
    }

    pub fn to_ecef(&self) -> Vector3<f64> {
        let (lat, lon) = (self.latitude.to_radians(), self.longitude.to_radians());
        let n = WGS84_A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
        Vector3::new(
            (n + self.altitude) * lat.cos() * lon.cos(),
            (n + self.altitude) * lat.cos() * lon.sin(),
            (n * (1.0 - E2) + self.altitude) * lat.sin(),
        )
    }

    pub fn from_ecef(p: &Vector3<f64>) -> Self {
        let b = WGS84_A * (1.0 - WGS84_F);
        let ep2 = (WGS84_A * WGS84_A - b * b) / (b * b);
        let r = (p.x * p.x + p.y * p.y).sqrt();
        let lon = p.y.atan2(p.x);
        // Bowring's initial guess, then refine the latitude by fixed-point iteration.
        let theta = (p.z * WGS84_A).atan2(r * b);
        let mut lat = (p.z + ep2 * b * theta.sin().powi(3)).atan2(r - E2 * WGS84_A * theta.cos().powi(3));
        for _ in 0..3 {
            let n = WGS84_A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
            let h = if lat.cos().abs() > 1e-9 { r / lat.cos() - n } else { p.z.abs() - b };
            lat = p.z.atan2(r * (1.0 - E2 * n / (n + h)));
        }
        let n = WGS84_A / (1.0 - E2 * lat.sin().powi(2)).sqrt();
        let alt = if lat.cos().abs() > 1e-9 { r / lat.cos() - n } else { p.z.abs() - b };
        Self { latitude: lat.to_degrees(), longitude: lon.to_degrees(), altitude: alt }
    }
}

/// A local East-North-Up frame (x east, y north, z up, metres) about a geodetic origin.
#[derive(Debug, Clone, Copy)]
pub struct EnuFrame {
    pub origin: Geodetic,
    origin_ecef: Vector3<f64>,
    /// Rows are the east, north and up unit vectors in ECEF.
    enu_from_ecef: Matrix3<f64>,
}

impl EnuFrame {
    pub fn new(origin: Geodetic) -> Self {
        let (lat, lon) = (origin.latitude.to_radians(), origin.longitude.to_radians());
        let (sl, cl, so, co) = (lat.sin(), lat.cos(), lon.sin(), lon.cos());
        let enu_from_ecef = Matrix3::new(-so, co, 0.0, -sl * co, -sl * so, cl, cl * co, cl * so, sl);
        Self { origin, origin_ecef: origin.to_ecef(), enu_from_ecef }
    }

    pub fn to_enu(&self, g: &Geodetic) -> Vector3<f64> {
        self.enu_from_ecef * (g.to_ecef() - self.origin_ecef)
    }

    pub fn to_geodetic(&self, enu: &Vector3<f64>) -> Geodetic {
        Geodetic::from_ecef(&(self.enu_from_ecef.transpose() * enu + self.origin_ecef))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ecef_reference_values() {
        // Reference values computed with the closed form in double precision and cross-checked
        // against pyproj (EPSG:4979 → EPSG:4978).
        let g = Geodetic::new(0.0, 0.0, 0.0).unwrap();
        assert!((g.to_ecef() - Vector3::new(WGS84_A, 0.0, 0.0)).norm() < 1e-6);
        let pole = Geodetic::new(90.0, 0.0, 0.0).unwrap().to_ecef();
        assert!((pole - Vector3::new(0.0, 0.0, 6_356_752.314_245)).norm() < 1e-3);
        let lund = Geodetic::new(55.698166666666665, 13.195388888888889, 37.0).unwrap();
        let e = lund.to_ecef();
        assert!((e - Vector3::new(3_507_553.803_862, 822_391.509_137, 5_245_607.353_790)).norm() < 1e-3, "{e}");
    }

    #[test]
    fn round_trip_is_sub_millimetre() {
        for &(lat, lon, alt) in &[(55.6981, 13.1953, 37.0), (-33.9, 151.2, 50.0), (89.9999, -179.0, 1000.0), (0.0, 180.0, -50.0)] {
            let g = Geodetic::new(lat, lon, alt).unwrap();
            let back = Geodetic::from_ecef(&g.to_ecef());
            let d = (back.to_ecef() - g.to_ecef()).norm();
            assert!(d < 1e-3, "{lat},{lon}: {d}");
            assert!((back.altitude - alt).abs() < 1e-3);
        }
    }

    #[test]
    fn enu_axes() {
        let f = EnuFrame::new(Geodetic::new(55.7, 13.2, 37.0).unwrap());
        let north = f.to_enu(&Geodetic::new(55.7 + 1e-4, 13.2, 37.0).unwrap());
        assert!(north.y > 11.0 && north.x.abs() < 1e-6 && north.z.abs() < 0.01, "{north}");
        let east = f.to_enu(&Geodetic::new(55.7, 13.2 + 1e-4, 37.0).unwrap());
        assert!(east.x > 6.0 && east.y.abs() < 1e-3, "{east}");
        let p = Vector3::new(123.4, -56.7, 8.9);
        assert!((f.to_enu(&f.to_geodetic(&p)) - p).norm() < 1e-6);
    }

    #[test]
    fn rejects_out_of_range() {
        assert_eq!(Geodetic::new(91.0, 0.0, 0.0), Err(GeodesyError::Latitude(91.0)));
        assert!(Geodetic::new(0.0, f64::NAN, 0.0).is_err());
    }
}
