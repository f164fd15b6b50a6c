//! Camera models with COLMAP's names, ids and parameter order.

use serde::{Deserialize, Serialize};

/// The COLMAP camera models sensloc supports (ids as in COLMAP's `cameras.bin`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum CameraModel {
    /// f, cx, cy
    SimplePinhole,
    /// fx, fy, cx, cy
    Pinhole,
    /// f, cx, cy, k
    SimpleRadial,
    /// f, cx, cy, k1, k2
    Radial,
    /// fx, fy, cx, cy, k1, k2, p1, p2
    Opencv,
}

impl CameraModel {
    pub const ALL: [CameraModel; 5] = [
        CameraModel::SimplePinhole,
        CameraModel::Pinhole,
        CameraModel::SimpleRadial,
        CameraModel::Radial,
        CameraModel::Opencv,
    ];

    pub fn name(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "SIMPLE_PINHOLE",
            CameraModel::Pinhole => "PINHOLE",
            CameraModel::SimpleRadial => "SIMPLE_RADIAL",
            CameraModel::Radial => "RADIAL",
            CameraModel::Opencv => "OPENCV",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.name() == name)
    }

    /// COLMAP's numeric model id.
    pub fn colmap_id(self) -> i32 {
        match self {
            CameraModel::SimplePinhole => 0,
            CameraModel::Pinhole => 1,
            CameraModel::SimpleRadial => 2,
            CameraModel::Radial => 3,
            CameraModel::Opencv => 4,
        }
    }

    pub fn from_colmap_id(id: i32) -> Option<Self> {
        Self::ALL.into_iter().find(|m| m.colmap_id() == id)
    }

    pub fn num_params(self) -> usize {
        match self {
            CameraModel::SimplePinhole => 3,
            CameraModel::Pinhole => 4,
            CameraModel::SimpleRadial => 4,
            CameraModel::Radial => 5,
            CameraModel::Opencv => 8,
        }
    }

    /// Comma-separated list of the supported names, for error messages.
    pub fn supported_names() -> String {
        Self::ALL.map(|m| m.name()).join(", ")
    }
}

use nalgebra::{Matrix2, Matrix2x3, Vector2, Vector3};

/// Why a camera could not be built.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum CameraError {
    #[error("camera model {model} takes {expected} parameters ({order}), got {got}")]
    ParamCount { model: &'static str, expected: usize, got: usize, order: &'static str },
    #[error("camera parameter {index} ({name}) is {value}; all parameters must be finite")]
    NonFinite { index: usize, name: &'static str, value: f64 },
    #[error("focal length {name} = {value}; it must be positive")]
    NonPositiveFocal { name: &'static str, value: f64 },
    #[error("image size {width}x{height}; width and height must be positive")]
    ZeroSize { width: u32, height: u32 },
}

impl CameraModel {
    /// Parameter names in COLMAP's order.
    pub fn param_names(self) -> &'static [&'static str] {
        match self {
            CameraModel::SimplePinhole => &["f", "cx", "cy"],
            CameraModel::Pinhole => &["fx", "fy", "cx", "cy"],
            CameraModel::SimpleRadial => &["f", "cx", "cy", "k"],
            CameraModel::Radial => &["f", "cx", "cy", "k1", "k2"],
            CameraModel::Opencv => &["fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2"],
        }
    }

    fn param_order(self) -> &'static str {
        match self {
            CameraModel::SimplePinhole => "f, cx, cy",
            CameraModel::Pinhole => "fx, fy, cx, cy",
            CameraModel::SimpleRadial => "f, cx, cy, k",
            CameraModel::Radial => "f, cx, cy, k1, k2",
            CameraModel::Opencv => "fx, fy, cx, cy, k1, k2, p1, p2",
        }
    }
}

/// A calibrated camera: COLMAP model, image size and parameters.
///
/// Pixel convention is COLMAP's: the image's top-left corner is (0, 0) and the centre of the
/// top-left pixel is (0.5, 0.5). Projection: `p_cam` → normalized `(x/z, y/z)` → distortion
/// (model dependent) → `(fx·xd + cx, fy·yd + cy)`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Camera {
    pub model: CameraModel,
    pub width: u32,
    pub height: u32,
    pub params: Vec<f64>,
}

/// Distortion coefficients in OPENCV's general form (the other models are special cases).
#[derive(Debug, Clone, Copy, Default)]
struct Distortion {
    k1: f64,
    k2: f64,
    p1: f64,
    p2: f64,
}

impl Distortion {
    fn is_zero(&self) -> bool {
        self.k1 == 0.0 && self.k2 == 0.0 && self.p1 == 0.0 && self.p2 == 0.0
    }

    /// Distorted normalized coordinates and d(distorted)/d(undistorted).
    fn apply(&self, u: &Vector2<f64>) -> (Vector2<f64>, Matrix2<f64>) {
        let (x, y) = (u.x, u.y);
        let (xx, yy, xy) = (x * x, y * y, x * y);
        let r2 = xx + yy;
        let radial = self.k1 * r2 + self.k2 * r2 * r2;
        let dradial = self.k1 + 2.0 * self.k2 * r2; // d radial / d r2
        let dx = x * radial + 2.0 * self.p1 * xy + self.p2 * (r2 + 2.0 * xx);
        let dy = y * radial + 2.0 * self.p2 * xy + self.p1 * (r2 + 2.0 * yy);
        let j00 = 1.0 + radial + x * dradial * 2.0 * x + 2.0 * self.p1 * y + self.p2 * 6.0 * x;
        let j01 = x * dradial * 2.0 * y + 2.0 * self.p1 * x + self.p2 * 2.0 * y;
        let j10 = y * dradial * 2.0 * x + 2.0 * self.p2 * y + self.p1 * 2.0 * x;
        let j11 = 1.0 + radial + y * dradial * 2.0 * y + 2.0 * self.p2 * x + self.p1 * 6.0 * y;
        (Vector2::new(x + dx, y + dy), Matrix2::new(j00, j01, j10, j11))
    }
}

impl Camera {
    /// Builds a camera, checking the parameter count, finiteness and positive focal lengths.
    pub fn new(model: CameraModel, width: u32, height: u32, params: Vec<f64>) -> Result<Self, CameraError> {
        if params.len() != model.num_params() {
            return Err(CameraError::ParamCount {
                model: model.name(),
                expected: model.num_params(),
                got: params.len(),
                order: model.param_order(),
            });
        }
        if width == 0 || height == 0 {
            return Err(CameraError::ZeroSize { width, height });
        }
        let names = model.param_names();
        for (index, &value) in params.iter().enumerate() {
            if !value.is_finite() {
                return Err(CameraError::NonFinite { index, name: names[index], value });
            }
        }
        let focal_count = match model {
            CameraModel::Pinhole | CameraModel::Opencv => 2,
            _ => 1,
        };
        for i in 0..focal_count {
            if params[i] <= 0.0 {
                return Err(CameraError::NonPositiveFocal { name: names[i], value: params[i] });
            }
        }
        Ok(Self { model, width, height, params })
    }

    /// Focal lengths (fx, fy) in pixels.
    pub fn focal(&self) -> (f64, f64) {
        match self.model {
            CameraModel::Pinhole | CameraModel::Opencv => (self.params[0], self.params[1]),
            _ => (self.params[0], self.params[0]),
        }
    }

    /// Principal point (cx, cy) in pixels (COLMAP convention).
    pub fn principal_point(&self) -> (f64, f64) {
        match self.model {
            CameraModel::Pinhole | CameraModel::Opencv => (self.params[2], self.params[3]),
            _ => (self.params[1], self.params[2]),
        }
    }

    fn distortion(&self) -> Distortion {
        let p = &self.params;
        match self.model {
            CameraModel::SimplePinhole | CameraModel::Pinhole => Distortion::default(),
            CameraModel::SimpleRadial => Distortion { k1: p[3], ..Default::default() },
            CameraModel::Radial => Distortion { k1: p[3], k2: p[4], ..Default::default() },
            CameraModel::Opencv => Distortion { k1: p[4], k2: p[5], p1: p[6], p2: p[7] },
        }
    }

    /// True when the model has non-zero distortion coefficients.
    pub fn has_distortion(&self) -> bool {
        !self.distortion().is_zero()
    }

    /// Projects a camera-frame point to pixels; `None` when it is not in front of the camera.
    pub fn project(&self, p_cam: &Vector3<f64>) -> Option<Vector2<f64>> {
        self.project_with_jacobian(p_cam).map(|(px, _)| px)
    }

    /// Pixel and d(pixel)/d(p_cam); `None` when the point is not in front of the camera.
    pub fn project_with_jacobian(&self, p_cam: &Vector3<f64>) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
        if !(p_cam.z > f64::EPSILON * p_cam.xy().norm().max(1.0)) || !p_cam.iter().all(|v| v.is_finite()) {
            return None;
        }
        let iz = 1.0 / p_cam.z;
        let u = Vector2::new(p_cam.x * iz, p_cam.y * iz);
        let du_dp = Matrix2x3::new(iz, 0.0, -u.x * iz, 0.0, iz, -u.y * iz);
        let (d, dd_du) = self.distortion().apply(&u);
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        let px = Vector2::new(fx * d.x + cx, fy * d.y + cy);
        let k = Matrix2::new(fx, 0.0, 0.0, fy);
        Some((px, k * dd_du * du_dp))
    }

    /// Pixel → undistorted normalized image coordinates (x/z, y/z).
    ///
    /// Distortion is inverted by Newton's method on the analytic Jacobian (as COLMAP does
    /// numerically); the best iterate is returned if it has not converged after 100 steps.
    pub fn pixel_to_normalized(&self, px: &Vector2<f64>) -> Vector2<f64> {
        let (fx, fy) = self.focal();
        let (cx, cy) = self.principal_point();
        let d = Vector2::new((px.x - cx) / fx, (px.y - cy) / fy);
        let dist = self.distortion();
        if dist.is_zero() {
            return d;
        }
        let mut u = d;
        for _ in 0..100 {
            let (du, j) = dist.apply(&u);
            let r = du - d;
            if r.norm_squared() < 1e-28 {
                break;
            }
            let Some(ji) = j.try_inverse() else { break };
            let step = ji * r;
            if !step.iter().all(|v| v.is_finite()) {
                break;
            }
            u -= step;
        }
        if u.iter().all(|v| v.is_finite()) {
            u
        } else {
            d
        }
    }

    /// Pixel → normalized ray `(x, y, 1)` in the camera frame (undistorted).
    pub fn unproject(&self, px: &Vector2<f64>) -> Vector3<f64> {
        let u = self.pixel_to_normalized(px);
        Vector3::new(u.x, u.y, 1.0)
    }

    /// Pixel → unit bearing vector in the camera frame.
    pub fn bearing(&self, px: &Vector2<f64>) -> Vector3<f64> {
        self.unproject(px).normalize()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cameras() -> Vec<Camera> {
        vec![
            Camera::new(CameraModel::SimplePinhole, 640, 480, vec![500.0, 320.0, 240.0]).unwrap(),
            Camera::new(CameraModel::Pinhole, 640, 480, vec![500.0, 520.0, 320.0, 240.0]).unwrap(),
            Camera::new(CameraModel::SimpleRadial, 640, 480, vec![500.0, 320.0, 240.0, -0.1]).unwrap(),
            Camera::new(CameraModel::Radial, 640, 480, vec![500.0, 320.0, 240.0, -0.1, 0.02]).unwrap(),
            Camera::new(CameraModel::Opencv, 640, 480, vec![500.0, 510.0, 320.0, 240.0, -0.1, 0.02, 1e-3, -2e-3])
                .unwrap(),
        ]
    }

    #[test]
    fn project_unproject_round_trip() {
        for cam in cameras() {
            for &(x, y) in &[(0.5, 0.5), (10.0, 400.0), (320.0, 240.0), (639.5, 479.5), (600.0, 20.0)] {
                let px = Vector2::new(x, y);
                let ray = cam.unproject(&px);
                let back = cam.project(&(ray * 3.0)).unwrap();
                assert!((back - px).norm() < 1e-8, "{:?}: {px} -> {back}", cam.model);
            }
        }
    }

    #[test]
    fn jacobian_matches_finite_differences() {
        for cam in cameras() {
            let p = Vector3::new(0.3, -0.2, 2.0);
            let (_, j) = cam.project_with_jacobian(&p).unwrap();
            for k in 0..3 {
                let mut dp = Vector3::zeros();
                dp[k] = 1e-6;
                let num = (cam.project(&(p + dp)).unwrap() - cam.project(&(p - dp)).unwrap()) / 2e-6;
                assert!((num - j.column(k)).norm() < 1e-4 * num.norm().max(1.0), "{:?} col {k}", cam.model);
            }
        }
    }

    #[test]
    fn behind_camera_is_none() {
        let cam = &cameras()[0];
        assert!(cam.project(&Vector3::new(0.0, 0.0, -1.0)).is_none());
        assert!(cam.project(&Vector3::new(1.0, 0.0, 0.0)).is_none());
        assert!(cam.project(&Vector3::new(f64::NAN, 0.0, 1.0)).is_none());
    }

    #[test]
    fn bad_parameters_are_typed_errors() {
        assert!(matches!(
            Camera::new(CameraModel::Pinhole, 640, 480, vec![1.0, 2.0, 3.0]),
            Err(CameraError::ParamCount { expected: 4, got: 3, .. })
        ));
        assert!(matches!(
            Camera::new(CameraModel::SimplePinhole, 640, 480, vec![f64::NAN, 2.0, 3.0]),
            Err(CameraError::NonFinite { index: 0, .. })
        ));
        assert!(matches!(
            Camera::new(CameraModel::Pinhole, 640, 480, vec![500.0, -1.0, 3.0, 4.0]),
            Err(CameraError::NonPositiveFocal { name: "fy", .. })
        ));
        assert!(matches!(
            Camera::new(CameraModel::SimplePinhole, 0, 480, vec![500.0, 2.0, 3.0]),
            Err(CameraError::ZeroSize { .. })
        ));
    }
}
