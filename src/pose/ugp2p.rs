//! Upright generalized 2-point absolute pose: a generalized camera (rays with distinct origins)
//! whose frame shares the world's vertical axis. PoseLib's `ugp2p` (Larsson et al., PoseLib);
//! Sweeney, Flynn & Turk, "Efficient Computation of Absolute Pose for Gravity-Aware Augmented
//! Reality", ISMAR 2015.
//!
//! Both frames have z up, so the unknown rotation is about z: R = [[c, −s, 0], [s, c, 0],
//! [0, 0, 1]]. A ray with origin oᵢ and direction dᵢ through world point Xᵢ gives
//! dᵢ × (R·Xᵢ + t − oᵢ) = 0, two independent linear equations in (t, c, s, 1); four equations
//! leave a one-parameter family, and c² + s² = 1 selects up to two poses. With all origins at
//! zero this is the single-camera upright 2-point problem (`up2p`).

use nalgebra::{Matrix3, Vector3};

use super::upright::{self, Row};
use super::RtPose;

/// Coefficients of P = R·X + t − o (the point relative to the ray origin), one row per component.
fn point_rows(o: &Vector3<f64>, xw: &Vector3<f64>) -> [Row; 3] {
    [[1.0, 0.0, 0.0, xw.x, -xw.y, -o.x], [0.0, 1.0, 0.0, xw.y, xw.x, -o.y], [0.0, 0.0, 1.0, 0.0, 0.0, xw.z - o.z]]
}

/// The two best-conditioned rows of d × P = 0.
fn equations(o: &Vector3<f64>, d: &Vector3<f64>, xw: &Vector3<f64>) -> [Row; 2] {
    upright::equations(d, &point_rows(o, xw))
}

/// Upright poses (R about z, t) with R·Xᵢ + t on the ray oᵢ + λ·dᵢ (rig frame, z up; λ may have
/// either sign, cheirality is the caller's). `dirs` need not be unit. Appends to `out`
/// (cleared first); degenerate or non-finite samples give nothing.
pub fn ugp2p(origins: [&Vector3<f64>; 2], dirs: [&Vector3<f64>; 2], xw: [&Vector3<f64>; 2], out: &mut Vec<RtPose>) {
    out.clear();
    let e0 = equations(origins[0], dirs[0], xw[0]);
    let e1 = equations(origins[1], dirs[1], xw[1]);
    let rows = [e0[0], e0[1], e1[0], e1[1]];
    for (c, s, t) in upright::solve(&rows) {
        out.push(RtPose { r: Matrix3::new(c, -s, 0.0, s, c, 0.0, 0.0, 0.0, 1.0), t });
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Matrix4;
    use crate::pose::rotation::{exp_so3, rotation_between};
    use crate::pose::up2p::up2p_upright;
    use rand::{Rng, SeedableRng};
    use std::f64::consts::PI;

    fn rand_vec<R: Rng>(rng: &mut R, a: f64) -> Vector3<f64> {
        Vector3::new(rng.random_range(-a..a), rng.random_range(-a..a), rng.random_range(-a..a))
    }

    fn yaw(r: &Matrix3<f64>) -> f64 {
        r[(1, 0)].atan2(r[(0, 0)])
    }

    #[test]
    fn true_pose_is_among_roots() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(21);
        let mut out = Vec::new();
        let trials = 2000;
        let mut found = 0;
        for _ in 0..trials {
            let theta: f64 = rng.random_range(-3.1..3.1);
            let r = exp_so3(&Vector3::new(0.0, 0.0, theta));
            let t = Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-2.0..2.0));
            let mut o = Vec::new();
            let mut d = Vec::new();
            let mut xw = Vec::new();
            for _ in 0..2 {
                let oi = rand_vec(&mut rng, 1.0);
                let di = rand_vec(&mut rng, 1.0).normalize();
                let p = oi + rng.random_range(2.0..20.0) * di;
                xw.push(r.transpose() * (p - t));
                o.push(oi);
                d.push(di);
            }
            ugp2p([&o[0], &o[1]], [&d[0], &d[1]], [&xw[0], &xw[1]], &mut out);
            assert!(out.len() <= 2);
            for s in &out {
                for i in 0..2 {
                    let p = s.r * xw[i] + s.t - o[i];
                    assert!(p.cross(&d[i]).norm() < 1e-6 * p.norm().max(1.0));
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
        let mut rng = rand_pcg::Pcg64::seed_from_u64(23);
        let mut out = Vec::new();
        let mut total = 0;
        for _ in 0..200 {
            let o: Vec<_> = (0..2).map(|_| rand_vec(&mut rng, 1.0)).collect();
            let d: Vec<_> = (0..2).map(|_| rand_vec(&mut rng, 1.0).normalize()).collect();
            let xw: Vec<_> = (0..2).map(|_| rand_vec(&mut rng, 9.0)).collect();
            let e0 = equations(&o[0], &d[0], &xw[0]);
            let e1 = equations(&o[1], &d[1], &xw[1]);
            let rows = [e0[0], e0[1], e1[0], e1[1]];
            let det = |th: f64| {
                let (s, c) = th.sin_cos();
                Matrix4::from_fn(|i, j| if j < 3 { rows[i][j] } else { rows[i][3] * c + rows[i][4] * s + rows[i][5] })
                    .determinant()
            };
            let steps = 20_000;
            let mut roots = Vec::new();
            let mut prev = det(-PI);
            for k in 1..=steps {
                let th = -PI + 2.0 * PI * k as f64 / steps as f64;
                let cur = det(th);
                if prev.signum() != cur.signum() {
                    roots.push(th);
                }
                prev = cur;
            }
            ugp2p([&o[0], &o[1]], [&d[0], &d[1]], [&xw[0], &xw[1]], &mut out);
            assert_eq!(out.len(), roots.len(), "roots {roots:?}");
            total += roots.len();
            for th in roots {
                assert!(out.iter().any(|s| {
                    let e = (yaw(&s.r) - th).abs();
                    e.min(2.0 * PI - e) < 1e-3
                }));
            }
        }
        // Both "no real root" and "two roots" occur, so the count is really tested.
        assert!(total > 100 && total < 400, "{total} roots");
    }

    /// With all origins at zero the problem is the single-camera one: compare with `up2p` (which
    /// wants gravity along +y, so both frames are rotated z-down → +y for it).
    #[test]
    fn central_case_matches_up2p() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(29);
        let g = rotation_between(&Vector3::new(0.0, 0.0, -1.0), &Vector3::y());
        let zero = Vector3::zeros();
        let (mut out, mut reference) = (Vec::new(), Vec::new());
        let mut compared = 0;
        for _ in 0..500 {
            let d: Vec<_> = (0..2).map(|_| rand_vec(&mut rng, 1.0).normalize()).collect();
            let xw: Vec<_> = (0..2).map(|_| rand_vec(&mut rng, 9.0)).collect();
            ugp2p([&zero, &zero], [&d[0], &d[1]], [&xw[0], &xw[1]], &mut out);
            let (b0, b1, x0, x1) = (g * d[0], g * d[1], g * xw[0], g * xw[1]);
            up2p_upright([&b0, &b1], [&x0, &x1], &mut reference);
            assert_eq!(out.len(), reference.len());
            for m in &reference {
                let (r, t) = (g.transpose() * m.r * g, g.transpose() * m.t);
                assert!(out.iter().any(|s| (s.r - r).norm() < 1e-8 && (s.t - t).norm() < 1e-8 * (1.0 + t.norm())));
                compared += 1;
            }
        }
        assert!(compared > 300, "{compared}");
    }

    #[test]
    fn degenerate_samples_give_no_solution() {
        let mut out = Vec::new();
        let o = Vector3::new(0.2, -0.1, 0.0);
        let d = Vector3::new(0.1, 0.2, 1.0).normalize();
        let xw = Vector3::new(1.0, 2.0, 3.0);
        // The same ray and point twice.
        ugp2p([&o, &o], [&d, &d], [&xw, &xw], &mut out);
        assert!(out.is_empty());
        // One world point seen along two rays: the rays pin R·X + t but not θ.
        let o2 = Vector3::new(1.0, 0.0, 0.0);
        let p = o + 5.0 * d;
        let d2 = (p - o2).normalize();
        ugp2p([&o, &o2], [&d, &d2], [&xw, &xw], &mut out);
        assert!(out.is_empty());
        let nan = Vector3::new(f64::NAN, 0.0, 1.0);
        ugp2p([&o, &o2], [&nan, &d], [&xw, &(xw * 2.0)], &mut out);
        assert!(out.is_empty());
        ugp2p([&nan, &o2], [&d, &d2], [&xw, &(xw * 2.0)], &mut out);
        assert!(out.is_empty());
        ugp2p([&o, &o2], [&d, &d2], [&xw, &nan], &mut out);
        assert!(out.is_empty());
    }
}
