//! Pruning the sub-map by the prior frustum: the points that no camera consistent with the sensor
//! prior (GPS within kσ, heading within kσ, gravity within its tolerance) could see are left out
//! of matching.
//!
//! The test is on azimuth alone, so that it needs neither the altitude nor a depth range. A
//! frustum that contains no vertical ray projects onto the ground as a sector narrower than
//! 180° (two opposite horizontal directions would average to a vertical one), bounded by the
//! azimuths of its corner rays; a camera anywhere in the position disc of radius r sees a point
//! at horizontal distance d > r under bearings within asin(r/d) of the disc centre's.
//!
//! A gravity error of ε moves the camera's level frame by at most ε in pitch and ε/cos(pitch) in
//! roll, so the frustum is first dilated by θ = ε(1 + 1/cos(pitch)). A ray within θ of a pyramid
//! of half-angles (a, b) lies inside the pyramid of half-angles (a + θ/cos(b + θ), b + θ/cos(a +
//! θ)): along a path of length θ the ray's angle in the xz-plane changes at most at the rate
//! 1/cos of its elevation out of that plane, which stays under b + θ.

use nalgebra::{Rotation3, Vector2, Vector3};

use crate::pose::Camera;
use crate::sensor::SensorPrior;

/// Above this pitch bound (the optical axis this close to vertical) the roll, and with it the
/// frustum's azimuths, are too sensitive to a gravity error to prune.
const MAX_PITCH_DEG: f64 = 70.0;

/// Samples per image edge when bounding the undistorted field of view.
const EDGE_SAMPLES: usize = 9;

/// The horizontal sector that every camera consistent with the prior could see.
#[derive(Debug, Clone, PartialEq)]
pub struct PriorFrustum {
    centre_xy: Vector2<f64>,
    radius_m: f64,
    heading_rad: f64,
    /// Half-width of the sector about the heading: the dilated frustum's own plus kσ_heading.
    half_sector_rad: f64,
}

impl PriorFrustum {
    /// The frustum of `camera` under `prior` at `sigmas` standard deviations; None when the prior
    /// cannot bound it: no GPS accuracy, no heading accuracy, no gravity, a near-vertical optical
    /// axis, or a dilated field of view that reaches a vertical ray or half the horizon.
    pub fn new(prior: &SensorPrior, camera: &Camera, sigmas: f64) -> Option<Self> {
        let centre = prior.position_enu?;
        let radius_m = sigmas * prior.horizontal_sigma_m?;
        let heading = prior.heading_deg?.to_radians();
        let heading_slack = (sigmas * prior.heading_sigma_deg?).to_radians();
        let rotation = prior.rotation?;
        let gravity = prior.gravity?;
        let eps = prior.gravity_gate_deg?.to_radians();
        let pitch = (-gravity.z).clamp(-1.0, 1.0).asin().abs() + eps;
        if pitch >= MAX_PITCH_DEG.to_radians() {
            return None;
        }
        let theta = eps * (1.0 + 1.0 / pitch.cos());
        let [left, right, top, bottom] = dilate(half_angles(camera), theta)?;
        let half_sector = sector_half_width(&rotation, heading, [left, right, top, bottom])? + heading_slack;
        if half_sector >= std::f64::consts::PI {
            return None;
        }
        Some(Self { centre_xy: centre.xy(), radius_m, heading_rad: heading, half_sector_rad: half_sector })
    }

    /// Whether some camera consistent with the prior could see the world point `p`.
    pub fn may_see(&self, p: &Vector3<f64>) -> bool {
        let v = p.xy() - self.centre_xy;
        let d = v.norm();
        if d <= self.radius_m {
            return true;
        }
        let slack = (self.radius_m / d).asin();
        let bearing = v.x.atan2(v.y);
        wrapped_difference(bearing, self.heading_rad) <= self.half_sector_rad + slack
    }

    /// The sector's half-width about the heading, in degrees (for reports).
    pub fn half_sector_deg(&self) -> f64 {
        self.half_sector_rad.to_degrees()
    }
}

/// |a − b| on the circle, in [0, π].
fn wrapped_difference(a: f64, b: f64) -> f64 {
    let d = (a - b).rem_euclid(std::f64::consts::TAU);
    d.min(std::f64::consts::TAU - d)
}

/// The undistorted field of view's half-angles [left, right, top, bottom] (radians), bounding the
/// image border sampled along each edge (distortion bends the edges).
fn half_angles(camera: &Camera) -> [f64; 4] {
    let (w, h) = (camera.width as f64, camera.height as f64);
    let mut bound = [0.0f64; 4];
    for i in 0..EDGE_SAMPLES {
        let s = i as f64 / (EDGE_SAMPLES - 1) as f64;
        for px in [Vector2::new(s * w, 0.0), Vector2::new(s * w, h), Vector2::new(0.0, s * h), Vector2::new(w, s * h)] {
            let n = camera.pixel_to_normalized(&px);
            bound[0] = bound[0].max(-n.x);
            bound[1] = bound[1].max(n.x);
            bound[2] = bound[2].max(-n.y);
            bound[3] = bound[3].max(n.y);
        }
    }
    bound.map(f64::atan)
}

/// Half-angles widened so that the pyramid contains every ray within `theta` of the original;
/// None when a side reaches 90°.
fn dilate([left, right, top, bottom]: [f64; 4], theta: f64) -> Option<[f64; 4]> {
    let (a, b) = (left.max(right), top.max(bottom));
    let horizontal = theta / (b + theta).cos();
    let vertical = theta / (a + theta).cos();
    let out = [left + horizontal, right + horizontal, top + vertical, bottom + vertical];
    out.iter().all(|&x| x > 0.0 && x < std::f64::consts::FRAC_PI_2 - 1e-3).then_some(out)
}

/// The largest azimuth difference from `heading` among the pyramid's corner rays under the prior
/// rotation; None when the pyramid contains a vertical ray (its ground sector is then unbounded).
fn sector_half_width(rotation: &Rotation3<f64>, heading: f64, [left, right, top, bottom]: [f64; 4]) -> Option<f64> {
    let (l, r, t, b) = (left.tan(), right.tan(), top.tan(), bottom.tan());
    let inside = |c: Vector3<f64>| c.z > 0.0 && c.x >= -l * c.z && c.x <= r * c.z && c.y >= -t * c.z && c.y <= b * c.z;
    let up_cam = rotation * Vector3::z();
    if inside(up_cam) || inside(-up_cam) {
        return None;
    }
    let world_from_cam = rotation.inverse();
    let mut widest = 0.0f64;
    for corner in [Vector3::new(-l, -t, 1.0), Vector3::new(r, -t, 1.0), Vector3::new(-l, b, 1.0), Vector3::new(r, b, 1.0)] {
        let w = world_from_cam * corner;
        if w.xy().norm() < 1e-9 {
            return None;
        }
        widest = widest.max(wrapped_difference(w.x.atan2(w.y), heading));
    }
    Some(widest)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::camera::CameraModel;
    use crate::map::{LoadOptions, Map};
    use crate::sensor::prior::{gravity_from_pitch_roll, gravity_from_rotation, heading_from_rotation, rotation_from_heading_gravity};
    use nalgebra::Unit;

    fn camera() -> Camera {
        // 1024×768 at f = 740: half-angles 34.7° × 27.4°.
        Camera::new(CameraModel::SimpleRadial, 1024, 768, vec![740.0, 512.0, 384.0, 0.0]).unwrap()
    }

    fn prior_of(position: Vector3<f64>, heading: f64, heading_sigma: f64, down: Unit<Vector3<f64>>, gps_sigma: f64) -> SensorPrior {
        SensorPrior {
            position_enu: Some(position),
            altitude_known: false,
            radius_m: Some(20.0),
            horizontal_sigma_m: Some(gps_sigma),
            vertical_sigma_m: None,
            heading_deg: Some(heading),
            heading_sigma_deg: Some(heading_sigma),
            axis_gate_deg: Some(60.0),
            gravity: Some(down),
            gravity_gate_deg: Some(GRAVITY_GATE_DEG),
            rotation: rotation_from_heading_gravity(heading, &down),
        }
    }

    const GRAVITY_GATE_DEG: f64 = 2.0;

    fn prior(heading: f64, pitch: f64, roll: f64, gps_sigma: f64, heading_sigma: f64) -> SensorPrior {
        prior_of(Vector3::zeros(), heading, heading_sigma, gravity_from_pitch_roll(pitch, roll), gps_sigma)
    }

    fn at(azimuth_deg: f64, distance: f64) -> Vector3<f64> {
        let a = azimuth_deg.to_radians();
        Vector3::new(a.sin() * distance, a.cos() * distance, 1.0)
    }

    #[test]
    fn a_level_camera_sees_its_half_field_of_view_plus_the_slacks() {
        let f = PriorFrustum::new(&prior(90.0, 0.0, 0.0, 1.0, 5.0), &camera(), 3.0).unwrap();
        // 34.7° + the gravity dilation (2°·2/cos(27.4° + 2°) ≈ 4.6°) + 15° of heading.
        assert!((f.half_sector_deg() - 54.3).abs() < 0.3, "{}", f.half_sector_deg());
        assert!(f.may_see(&at(90.0 + 50.0, 100.0)));
        assert!(!f.may_see(&at(90.0 + 60.0, 100.0)));
        assert!(!f.may_see(&at(270.0, 100.0)), "behind the camera");
        // Within the 3 m disc, anything; at 4 m, asin(3/4) = 48.6° more.
        assert!(f.may_see(&at(270.0, 2.9)));
        assert!(f.may_see(&at(90.0 + 100.0, 4.0)));
        assert!(!f.may_see(&at(90.0 + 106.0, 4.0)));
    }

    #[test]
    fn pitch_and_roll_widen_the_sector() {
        let level = PriorFrustum::new(&prior(0.0, 0.0, 0.0, 1.0, 5.0), &camera(), 3.0).unwrap().half_sector_deg();
        let pitched = PriorFrustum::new(&prior(0.0, 40.0, 0.0, 1.0, 5.0), &camera(), 3.0).unwrap().half_sector_deg();
        let rolled = PriorFrustum::new(&prior(0.0, 0.0, 90.0, 1.0, 5.0), &camera(), 3.0).unwrap().half_sector_deg();
        assert!(pitched > level + 5.0, "{pitched} vs {level}");
        // Portrait: the 27.4° side becomes horizontal.
        assert!(rolled < level - 5.0, "{rolled} vs {level}");
    }

    #[test]
    fn refuses_what_it_cannot_bound() {
        let cam = camera();
        assert!(PriorFrustum::new(&prior(0.0, 75.0, 0.0, 1.0, 5.0), &cam, 3.0).is_none(), "near-vertical axis");
        assert!(PriorFrustum::new(&prior(0.0, 0.0, 0.0, 1.0, 60.0), &cam, 3.0).is_none(), "sector reaches 180°");
        let mut p = prior(0.0, 0.0, 0.0, 1.0, 5.0);
        p.heading_sigma_deg = None;
        assert!(PriorFrustum::new(&p, &cam, 3.0).is_none(), "heading accuracy unknown");
        let mut p = prior(0.0, 0.0, 0.0, 1.0, 5.0);
        p.horizontal_sigma_m = None;
        assert!(PriorFrustum::new(&p, &cam, 3.0).is_none(), "GPS accuracy unknown");
        // A 90° camera pitched up 60°: its dilated field holds the zenith.
        let wide = Camera::new(CameraModel::SimplePinhole, 1000, 1000, vec![500.0, 500.0, 500.0]).unwrap();
        assert!(PriorFrustum::new(&prior(0.0, 60.0, 0.0, 1.0, 1.0), &wide, 3.0).is_none());
        assert!(PriorFrustum::new(&prior(0.0, 20.0, 0.0, 1.0, 1.0), &wide, 3.0).is_some());
        // Half-angles past 90° once dilated.
        let fisheye = Camera::new(CameraModel::SimplePinhole, 1000, 1000, vec![150.0, 500.0, 500.0]).unwrap();
        assert!(PriorFrustum::new(&prior(0.0, 0.0, 0.0, 1.0, 1.0), &fisheye, 3.0).is_none());
    }

    /// Every map point that projects into a lund reference from its true pose, under priors off
    /// the truth by just under the bound in each direction (GPS 3σ, heading 3σ, gravity by its
    /// tolerance, in pitch and in roll), and how many points those priors prune.
    fn lund_visible_pruned(scale: f64) -> (usize, usize, usize) {
        let map = Map::load(&std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("maps/lund"), &LoadOptions::default()).unwrap();
        let (gps_sigma, heading_sigma, k) = (2.0, 5.0, 3.0);
        let (mut visible_pruned, mut pruned, mut tested) = (0, 0, 0);
        for (i, image) in map.images().iter().enumerate() {
            let camera = map.camera_of(i);
            let r = Rotation3::from(image.rotation);
            let visible: Vec<bool> = (0..map.num_points())
                .map(|p| {
                    // In front and under 60° off the axis (beyond the 41° corners of lund's
                    // frames), where the radial distortion does not fold far points back in.
                    let x = r * map.point_position(p) + image.translation;
                    x.z > 0.0
                        && x.xy().norm() < 60f64.to_radians().tan() * x.z
                        && camera.project(&x).is_some_and(|px| px.x >= 0.0 && px.y >= 0.0 && px.x <= camera.width as f64 && px.y <= camera.height as f64)
                })
                .collect();
            let (down, heading) = (gravity_from_rotation(&r), heading_from_rotation(&r).unwrap());
            let pitch_axis = Unit::new_normalize(down.cross(&Vector3::x()));
            let roll_axis = Unit::new_normalize(down.cross(&pitch_axis));
            for step in 0..8 {
                let along = (step as f64 * 45.0).to_radians();
                let offset = Vector3::new(along.sin(), along.cos(), 0.0) * k * gps_sigma * scale;
                let dh = if step % 2 == 0 { 1.0 } else { -1.0 } * k * heading_sigma * scale;
                let tilt = if step % 4 < 2 { &pitch_axis } else { &roll_axis };
                let sign = if step < 4 { 1.0 } else { -1.0 };
                let tilted = Rotation3::from_axis_angle(tilt, sign * GRAVITY_GATE_DEG.to_radians() * scale.min(0.99)) * down;
                let p = prior_of(image.centre + offset, (heading + dh).rem_euclid(360.0), heading_sigma, tilted, gps_sigma);
                let f = PriorFrustum::new(&p, camera, k).expect("lund's level references can be bounded");
                for (q, &seen) in visible.iter().enumerate() {
                    let kept = f.may_see(&map.point_position(q));
                    tested += 1;
                    pruned += !kept as usize;
                    visible_pruned += (seen && !kept) as usize;
                }
            }
        }
        (visible_pruned, pruned, tested)
    }

    #[test]
    fn on_lund_no_point_visible_from_the_true_pose_is_pruned_within_the_bound() {
        let (visible_pruned, pruned, tested) = lund_visible_pruned(0.99);
        eprintln!("{pruned} of {tested} point tests pruned");
        assert_eq!(visible_pruned, 0);
        // Not vacuous: with GPS σ 2 m and compass σ 5°, 41 % of the map's point tests prune.
        assert!(pruned * 3 > tested, "{pruned} of {tested} pruned");
        // And beyond the bound (priors 1.5 bounds off) visible points do go.
        let (visible_pruned, _, _) = lund_visible_pruned(1.5);
        eprintln!("{visible_pruned} visible pruned beyond the bound");
        assert!(visible_pruned > 0);
    }
}
