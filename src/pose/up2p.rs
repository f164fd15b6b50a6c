//! Upright 2-point absolute pose for a known vertical direction (Kukelova, Bujnak & Pajdla,
//! "Closed-form solutions to minimal absolute pose problems with known vertical direction",
//! ACCV 2010).
//!
//! Both frames are first rotated so that gravity is the +y axis (as PoseLib does); the remaining
//! rotation is then about y: R = [[c, 0, s], [0, 1, 0], [−s, 0, c]]. Each correspondence gives two
//! linear equations xᵢ × (R·Xᵢ + t) = 0 in (t, c, s); four equations leave a one-parameter
//! family, and c² + s² = 1 selects up to two poses.

use nalgebra::{Matrix3, Vector3};

use super::upright::{self, Row};
use super::RtPose;

/// Coefficients of the camera-frame point P = R·X + t, one row per component.
fn point_rows(xw: &Vector3<f64>) -> [Row; 3] {
    [[1.0, 0.0, 0.0, xw.x, xw.z, 0.0], [0.0, 1.0, 0.0, 0.0, 0.0, xw.y], [0.0, 0.0, 1.0, xw.z, -xw.x, 0.0]]
}

/// The two best-conditioned rows of x × P = 0.
fn equations(x: &Vector3<f64>, xw: &Vector3<f64>) -> [Row; 2] {
    upright::equations(x, &point_rows(xw))
}

/// Upright poses (R about y, t) for bearings `x` and world points `xw`, both already expressed
/// in gravity-aligned frames (gravity = +y). Appends to `out` (cleared first).
pub fn up2p_upright(x: [&Vector3<f64>; 2], xw: [&Vector3<f64>; 2], out: &mut Vec<RtPose>) {
    out.clear();
    let e0 = equations(x[0], xw[0]);
    let e1 = equations(x[1], xw[1]);
    let rows = [e0[0], e0[1], e1[0], e1[1]];
    for (c, s, t) in upright::solve(&rows) {
        out.push(RtPose { r: Matrix3::new(c, 0.0, s, 0.0, 1.0, 0.0, -s, 0.0, c), t });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;
    use crate::pose::rotation::exp_so3;
    use rand::{Rng, SeedableRng};

    #[test]
    fn true_pose_is_among_roots() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(11);
        let mut out = Vec::new();
        let trials = 2000;
        let mut found = 0;
        for _ in 0..trials {
            let theta: f64 = rng.random_range(-3.1..3.1);
            let r = exp_so3(&Vector3::new(0.0, theta, 0.0));
            let t = Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-2.0..2.0), rng.random_range(-5.0..5.0));
            let mut b = Vec::new();
            let mut xw = Vec::new();
            for _ in 0..2 {
                let pc =
                    Vector3::new(rng.random_range(-3.0..3.0), rng.random_range(-3.0..3.0), rng.random_range(2.0..20.0));
                xw.push(r.transpose() * (pc - t));
                b.push(pc.normalize());
            }
            up2p_upright([&b[0], &b[1]], [&xw[0], &xw[1]], &mut out);
            assert!(out.len() <= 2);
            for s in &out {
                for i in 0..2 {
                    let p = s.r * xw[i] + s.t;
                    assert!(p.cross(&b[i]).norm() < 1e-6 * p.norm());
                }
            }
            if out.iter().any(|s| (s.r - r).norm() < 1e-6 && (s.t - t).norm() < 1e-6) {
                found += 1;
            }
        }
        assert!(found as f64 >= 0.999 * trials as f64, "found {found}/{trials}");
    }

    /// Independent root count: for a fixed θ the four equations are linear in t, and they are
    /// consistent exactly where det[A_t | A_c·c + A_s·s + b] = 0; scan θ for sign changes.
    #[test]
    fn every_real_root_is_found() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(13);
        let mut out = Vec::new();
        for _ in 0..200 {
            let mut b = Vec::new();
            let mut xw = Vec::new();
            for _ in 0..2 {
                b.push(Vector3::new(rng.random_range(-0.5..0.5), rng.random_range(-0.5..0.5), 1.0).normalize());
                xw.push(Vector3::new(
                    rng.random_range(-9.0..9.0),
                    rng.random_range(-3.0..3.0),
                    rng.random_range(-9.0..9.0),
                ));
            }
            let e0 = equations(&b[0], &xw[0]);
            let e1 = equations(&b[1], &xw[1]);
            let rows = [e0[0], e0[1], e1[0], e1[1]];
            let det = |th: f64| {
                let (s, c) = th.sin_cos();
                Matrix4::from_fn(|i, j| if j < 3 { rows[i][j] } else { rows[i][3] * c + rows[i][4] * s + rows[i][5] })
                    .determinant()
            };
            let steps = 20_000;
            let mut roots = Vec::new();
            let mut prev = det(-std::f64::consts::PI);
            for k in 1..=steps {
                let th = -std::f64::consts::PI + 2.0 * std::f64::consts::PI * k as f64 / steps as f64;
                let cur = det(th);
                if prev.signum() != cur.signum() {
                    roots.push(th);
                }
                prev = cur;
            }
            up2p_upright([&b[0], &b[1]], [&xw[0], &xw[1]], &mut out);
            assert_eq!(out.len(), roots.len(), "roots {roots:?}");
            for th in roots {
                assert!(out.iter().any(|s| {
                    let d = (s.r[(0, 2)].atan2(s.r[(0, 0)]) - th).abs();
                    d.min(2.0 * std::f64::consts::PI - d) < 1e-3
                }));
            }
        }
    }

    #[test]
    fn degenerate_samples_give_no_solution() {
        let mut out = Vec::new();
        let b = Vector3::new(0.1, 0.2, 1.0).normalize();
        let xw = Vector3::new(1.0, 2.0, 3.0);
        up2p_upright([&b, &b], [&xw, &xw], &mut out);
        assert!(out.is_empty());
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        up2p_upright([&nan, &b], [&xw, &(xw * 2.0)], &mut out);
        assert!(out.is_empty());
    }
}
