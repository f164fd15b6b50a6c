//! Rotation and quaternion helpers. Quaternions are written w, x, y, z everywhere.

use nalgebra::{Matrix3, Quaternion, Rotation3, UnitQuaternion, Vector3};

/// World "down" in the map frame (ENU, z up).
pub const WORLD_DOWN: Vector3<f64> = Vector3::new(0.0, 0.0, -1.0);

/// Unit quaternion from `[w, x, y, z]` (normalized; `None` for a zero or non-finite input).
pub fn quat_from_wxyz(q: [f64; 4]) -> Option<UnitQuaternion<f64>> {
    let raw = Quaternion::new(q[0], q[1], q[2], q[3]);
    let n = raw.norm();
    if !n.is_finite() || n < 1e-12 {
        return None;
    }
    Some(UnitQuaternion::from_quaternion(raw))
}

/// `[w, x, y, z]` of a unit quaternion, with w ≥ 0 so that the output is unique.
pub fn quat_to_wxyz(q: &UnitQuaternion<f64>) -> [f64; 4] {
    let c = q.quaternion().coords; // nalgebra stores x, y, z, w
    let s = if c[3] < 0.0 { -1.0 } else { 1.0 };
    [s * c[3], s * c[0], s * c[1], s * c[2]]
}

/// Skew-symmetric matrix `[v]×` such that `[v]× a = v × a`.
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v.z, v.y, v.z, 0.0, -v.x, -v.y, v.x, 0.0)
}

/// Rotation exp([w]×) of a rotation vector (axis · angle in radians).
pub fn exp_so3(w: &Vector3<f64>) -> Matrix3<f64> {
    Rotation3::new(*w).into_inner()
}

/// The smallest rotation taking unit vector `a` onto unit vector `b`.
pub fn rotation_between(a: &Vector3<f64>, b: &Vector3<f64>) -> Matrix3<f64> {
    let v = a.cross(b);
    let c = a.dot(b);
    if c < -1.0 + 1e-12 {
        // Opposite vectors: half-turn about any axis perpendicular to a.
        let mut axis = a.cross(&Vector3::x());
        if axis.norm() < 1e-6 {
            axis = a.cross(&Vector3::y());
        }
        let axis = axis.normalize();
        return 2.0 * axis * axis.transpose() - Matrix3::identity();
    }
    let k = skew(&v);
    Matrix3::identity() + k + k * k / (1.0 + c)
}

/// Angle between two (not necessarily unit) vectors, in degrees; robust near 0 and 180.
pub fn angle_between_deg(a: &Vector3<f64>, b: &Vector3<f64>) -> f64 {
    a.cross(b).norm().atan2(a.dot(b)).to_degrees()
}

/// Geodesic angle between two rotation matrices, in degrees.
pub fn rotation_angle_deg(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let c = ((a.transpose() * b).trace() - 1.0) / 2.0;
    c.clamp(-1.0, 1.0).acos().to_degrees()
}

/// Projects a near-rotation matrix onto SO(3) (via the quaternion of its closest rotation).
pub fn orthonormalize(m: &Matrix3<f64>) -> UnitQuaternion<f64> {
    UnitQuaternion::from_matrix_eps(m, 1e-12, 50, UnitQuaternion::identity())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wxyz_round_trip() {
        let q = UnitQuaternion::from_euler_angles(0.1, -0.4, 2.0);
        let w = quat_to_wxyz(&q);
        assert!(w[0] >= 0.0);
        let back = quat_from_wxyz(w).unwrap();
        assert!(back.angle_to(&q) < 1e-12);
        assert!(quat_from_wxyz([0.0; 4]).is_none());
        assert!(quat_from_wxyz([f64::NAN, 0.0, 0.0, 1.0]).is_none());
        // identity is w = 1
        assert_eq!(quat_to_wxyz(&UnitQuaternion::identity()), [1.0, 0.0, 0.0, 0.0]);
    }

    #[test]
    fn rotation_between_maps_a_to_b() {
        let cases = [
            (Vector3::new(0.0, 0.0, -1.0), Vector3::new(0.0, 1.0, 0.0)),
            (Vector3::new(1.0, 0.0, 0.0), Vector3::new(-1.0, 0.0, 0.0)),
            (Vector3::new(0.3, 0.4, 0.5).normalize(), Vector3::new(0.3, 0.4, 0.5).normalize()),
        ];
        for (a, b) in cases {
            let r = rotation_between(&a, &b);
            assert!((r * a - b).norm() < 1e-12);
            assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12);
            assert!((r.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn angles() {
        assert!((angle_between_deg(&Vector3::x(), &Vector3::y()) - 90.0).abs() < 1e-12);
        let r = exp_so3(&Vector3::new(0.0, 0.0, 3f64.to_radians()));
        assert!((rotation_angle_deg(&r, &Matrix3::identity()) - 3.0).abs() < 1e-9);
    }
}
