//! P3P: Lambda Twist (Persson & Nordberg, "Lambda Twist: An Accurate Fast Robust Perspective
//! Three Point (P3P) Solver", ECCV 2018).
//!
//! Solves λᵢ·xᵢ = R·Xᵢ + t (λᵢ > 0) for unit bearings xᵢ and world points Xᵢ. The three
//! distance constraints |λᵢxᵢ − λⱼxⱼ|² = |Xᵢ − Xⱼ|² are two conics in λ; a root γ of the cubic
//! det(D1 + γ·D2) = 0 makes D1 + γD2 degenerate (a line pair), which gives λ linearly up to
//! scale, then a quadratic. Two corrections to the paper are applied (as noted in later
//! implementations): the sign of M₀₀ in the known-zero eigen decomposition and the swap of the
//! cubic's c1/c2 coefficients. The λ are polished by Gauss–Newton on the three constraints.

use nalgebra::{Matrix3, Vector3};

use super::RtPose;

/// Eigen vectors of a symmetric 3×3 matrix with one zero eigenvalue, for the two non-zero
/// eigenvalues (σ1 with |σ1| ≥ |σ2|). `None` if the eigen problem is degenerate.
fn eig3x3_known0(m: &Matrix3<f64>) -> Option<(Vector3<f64>, Vector3<f64>, f64, f64)> {
    // λ² − tr(M)·λ + (sum of principal 2×2 minors) = 0, since det(M) = 0.
    let p1 = -(m[(0, 0)] + m[(1, 1)] + m[(2, 2)]);
    let p0 = -m[(0, 1)] * m[(0, 1)] - m[(0, 2)] * m[(0, 2)] - m[(1, 2)] * m[(1, 2)]
        + m[(0, 0)] * (m[(1, 1)] + m[(2, 2)])
        + m[(1, 1)] * m[(2, 2)];
    let disc = p1 * p1 / 4.0 - p0;
    if !(disc >= 0.0) {
        return None;
    }
    let disc = disc.sqrt();
    let mut s1 = -p1 / 2.0 + disc;
    let mut s2 = -p1 / 2.0 - disc;
    if s1.abs() < s2.abs() {
        std::mem::swap(&mut s1, &mut s2);
    }
    // Eigen vector (a1, a2, 1) from the first two rows of (M − σI)v = 0 by Cramer's rule.
    let vec_for = |s: f64| -> Option<Vector3<f64>> {
        let c = s * s + m[(0, 0)] * m[(1, 1)] - s * (m[(0, 0)] + m[(1, 1)]) - m[(0, 1)] * m[(0, 1)];
        if c.abs() < 1e-300 {
            return None;
        }
        let a1 = (s * m[(0, 2)] + m[(0, 1)] * m[(1, 2)] - m[(0, 2)] * m[(1, 1)]) / c;
        let a2 = (s * m[(1, 2)] + m[(0, 1)] * m[(0, 2)] - m[(0, 0)] * m[(1, 2)]) / c;
        let n = 1.0 / (1.0 + a1 * a1 + a2 * a2).sqrt();
        Some(Vector3::new(a1 * n, a2 * n, n))
    };
    Some((vec_for(s1)?, vec_for(s2)?, s1, s2))
}

/// Gauss–Newton polish of the depths on the three distance constraints.
#[allow(clippy::too_many_arguments)]
fn refine_lambda(l: &mut [f64; 3], a12: f64, a13: f64, a23: f64, b12: f64, b13: f64, b23: f64) {
    for _ in 0..5 {
        let [l1, l2, l3] = *l;
        let r = Vector3::new(
            l1 * l1 - 2.0 * l1 * l2 * b12 + l2 * l2 - a12,
            l1 * l1 - 2.0 * l1 * l3 * b13 + l3 * l3 - a13,
            l2 * l2 - 2.0 * l2 * l3 * b23 + l3 * l3 - a23,
        );
        if r.amax() < 1e-10 * (a12 + a13 + a23) {
            return;
        }
        let j = Matrix3::new(
            2.0 * (l1 - l2 * b12),
            2.0 * (l2 - l1 * b12),
            0.0,
            2.0 * (l1 - l3 * b13),
            0.0,
            2.0 * (l3 - l1 * b13),
            0.0,
            2.0 * (l2 - l3 * b23),
            2.0 * (l3 - l2 * b23),
        );
        let Some(ji) = j.try_inverse() else { return };
        let d = ji * r;
        if !d.iter().all(|v| v.is_finite()) {
            return;
        }
        l[0] -= d.x;
        l[1] -= d.y;
        l[2] -= d.z;
    }
}

/// All real, positive-depth P3P solutions for unit bearings `x` and world points `xw`.
///
/// Solutions are appended to `out` (cleared first); a degenerate sample (collinear or
/// coincident points, parallel bearings) gives none. Never returns NaN.
pub fn p3p_lambda_twist(x: [&Vector3<f64>; 3], xw: [&Vector3<f64>; 3], out: &mut Vec<RtPose>) {
    out.clear();
    let dx12 = xw[0] - xw[1];
    let dx13 = xw[0] - xw[2];
    let dx23 = xw[1] - xw[2];
    let n12 = dx12.cross(&dx13);
    let a12 = dx12.norm_squared();
    let a13 = dx13.norm_squared();
    let a23 = dx23.norm_squared();
    let scale2 = a12.max(a13).max(a23);
    // Collinear / coincident world points: the rotation is not determined.
    if !(n12.norm_squared() > 1e-20 * scale2 * scale2) {
        return;
    }
    let b12 = x[0].dot(x[1]);
    let b13 = x[0].dot(x[2]);
    let b23 = x[1].dot(x[2]);
    if !(b12.abs() < 1.0 - 1e-14 && b13.abs() < 1.0 - 1e-14 && b23.abs() < 1.0 - 1e-14) {
        return; // parallel bearings
    }

    let (a23b12, a12b23, a23b13, a13b23) = (a23 * b12, a12 * b23, a23 * b13, a13 * b23);
    let d1 = Matrix3::new(a23, -a23b12, 0.0, -a23b12, a23 - a12, a12b23, 0.0, a12b23, -a12);
    let d2 = Matrix3::new(a23, 0.0, -a23b13, 0.0, -a13, a13b23, -a23b13, a13b23, a23 - a13);
    let adj = |d: &Matrix3<f64>| {
        Matrix3::from_columns(&[
            d.column(1).cross(&d.column(2)),
            d.column(2).cross(&d.column(0)),
            d.column(0).cross(&d.column(1)),
        ])
    };
    let (dx1, dx2) = (adj(&d1), adj(&d2));
    // det(D1 + γ D2) = c3 γ³ + c2 γ² + c1 γ + c0
    let c3 = d2.column(0).dot(&dx2.column(0));
    let mut c2 = d1.component_mul(&dx2).sum();
    let mut c1 = d2.component_mul(&dx1).sum();
    let mut c0 = d1.column(0).dot(&dx1.column(0));
    if !(c3.abs() > 1e-300) {
        return;
    }
    c2 /= c3;
    c1 /= c3;
    c0 /= c3;

    // One real root of the monic cubic (any real root works; Cardano / trigonometric form).
    let a = c1 - c2 * c2 / 3.0;
    let b = (2.0 * c2 * c2 * c2 - 9.0 * c2 * c1) / 27.0 + c0;
    let c = b * b / 4.0 + a * a * a / 27.0;
    let mut gamma = if c > 0.0 {
        let c = c.sqrt();
        let b = -0.5 * b;
        (b + c).cbrt() + (b - c).cbrt() - c2 / 3.0
    } else {
        let cc = (3.0 * b / (2.0 * a) * (-3.0 / a).sqrt()).clamp(-1.0, 1.0);
        2.0 * (-a / 3.0).sqrt() * (cc.acos() / 3.0).cos() - c2 / 3.0
    };
    let f = gamma * gamma * gamma + c2 * gamma * gamma + c1 * gamma + c0;
    let df = 3.0 * gamma * gamma + 2.0 * c2 * gamma + c1;
    if df.abs() > 1e-300 {
        gamma -= f / df;
    }
    if !gamma.is_finite() {
        return;
    }

    let d0 = d1 + gamma * d2;
    let Some((e1, e2, sig1, sig2)) = eig3x3_known0(&d0) else { return };
    let ratio = -sig2 / sig1;
    if !(ratio >= 0.0) {
        return;
    }
    let mut s = ratio.sqrt();

    let Some(xx_inv) = Matrix3::from_columns(&[dx12, dx13, n12]).try_inverse() else { return };
    const TOL_DOUBLE_ROOT: f64 = 1e-12;

    for _ in 0..2 {
        // The degenerate conic factors into two planes (e1 ∓ s·e2)·λ = 0.
        let u1 = e1.x - s * e2.x;
        let u2 = e1.y - s * e2.y;
        let u3 = e1.z - s * e2.z;
        s = -s;
        // Solve for whichever of λ1, λ2 has the larger coefficient (u1 = u2 = 0 is degenerate).
        let switch12 = u1.abs() < u2.abs();
        let (w0, w1, qa, qb, qc) = if switch12 {
            if u2 == 0.0 {
                continue;
            }
            let (w0, w1) = (-u1 / u2, -u3 / u2);
            (
                w0,
                w1,
                -a13 * w1 * w1 + 2.0 * a13b23 * w1 - a13 + a23,
                2.0 * a13b23 * w0 - 2.0 * a23b13 - 2.0 * a13 * w0 * w1,
                -a13 * w0 * w0 + a23,
            )
        } else {
            if u1 == 0.0 {
                continue;
            }
            let (w0, w1) = (-u2 / u1, -u3 / u1);
            (
                w0,
                w1,
                (a13 - a12) * w1 * w1 + 2.0 * a12 * b13 * w1 - a12,
                -2.0 * a13 * b12 * w1 + 2.0 * a12 * b13 * w0 - 2.0 * w0 * w1 * (a12 - a13),
                (a13 - a12) * w0 * w0 - 2.0 * a13 * b12 * w0 + a13,
            )
        };
        let disc = qb * qb - 4.0 * qa * qc;
        if !(disc >= -TOL_DOUBLE_ROOT) {
            continue;
        }
        let sq = disc.max(0.0).sqrt();
        // Numerically stable first root; the second is c / (a τ).
        let mut tau = if qb > 0.0 { 2.0 * qc / (-qb - sq) } else { 2.0 * qc / (-qb + sq) };
        for k in 0..2 {
            if k == 1 {
                if disc < TOL_DOUBLE_ROOT {
                    break;
                }
                tau = qc / (qa * tau);
            }
            if !(tau > 0.0) || !tau.is_finite() {
                continue;
            }
            let mut l = if switch12 {
                let l1 = (a13 / (tau * (tau - 2.0 * b13) + 1.0)).sqrt();
                let l3 = tau * l1;
                [l1, w0 * l1 + w1 * l3, l3]
            } else {
                let l2 = (a23 / (tau * (tau - 2.0 * b23) + 1.0)).sqrt();
                let l3 = tau * l2;
                [w0 * l2 + w1 * l3, l2, l3]
            };
            if !(l[0] > 0.0 && l[1] > 0.0 && l[2] > 0.0) {
                continue;
            }
            refine_lambda(&mut l, a12, a13, a23, b12, b13, b23);
            let v1 = l[0] * x[0] - l[1] * x[1];
            let v2 = l[0] * x[0] - l[2] * x[2];
            let yy = Matrix3::from_columns(&[v1, v2, v1.cross(&v2)]);
            let r = yy * xx_inv;
            let t = l[0] * x[0] - r * xw[0];
            if r.iter().all(|v| v.is_finite()) && t.iter().all(|v| v.is_finite()) {
                out.push(RtPose { r, t });
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::pose::test_util::{random_pose, random_scene};
    use rand::SeedableRng;

    #[test]
    fn true_pose_is_among_roots() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(7);
        let mut out = Vec::new();
        let mut found = 0;
        let trials = 2000;
        for _ in 0..trials {
            let pose = random_pose(&mut rng);
            let (b, xw) = random_scene(&mut rng, &pose, 3);
            p3p_lambda_twist([&b[0], &b[1], &b[2]], [&xw[0], &xw[1], &xw[2]], &mut out);
            assert!(out.len() <= 4);
            // Every returned root reprojects exactly.
            for s in &out {
                assert!((s.r.transpose() * s.r - Matrix3::identity()).norm() < 1e-6);
                for i in 0..3 {
                    let p = s.r * xw[i] + s.t;
                    assert!(p.z > 0.0);
                    assert!((p.normalize() - b[i]).norm() < 1e-6);
                }
            }
            if out.iter().any(|s| (s.r - pose.r).norm() < 1e-6 && (s.t - pose.t).norm() < 1e-6) {
                found += 1;
            }
        }
        // Near-degenerate random draws may lose precision; require essentially all.
        assert!(found as f64 >= 0.999 * trials as f64, "found {found}/{trials}");
    }

    /// Independent root count: parametrise by λ1; constraints (A) and (B) give λ2 and λ3 on
    /// two branches each, and the roots of (C) along each branch are the solutions.
    fn brute_force_depths(b: &[Vector3<f64>], xw: &[Vector3<f64>]) -> Vec<[f64; 3]> {
        let (a12, a13, a23) =
            ((xw[0] - xw[1]).norm_squared(), (xw[0] - xw[2]).norm_squared(), (xw[1] - xw[2]).norm_squared());
        let (b12, b13, b23) = (b[0].dot(&b[1]), b[0].dot(&b[2]), b[1].dot(&b[2]));
        let l1max = (a12 / (1.0 - b12 * b12)).sqrt().min((a13 / (1.0 - b13 * b13)).sqrt());
        let branch = |l1: f64, bij: f64, aij: f64, sign: f64| {
            l1 * bij + sign * (l1 * l1 * (bij * bij - 1.0) + aij).max(0.0).sqrt()
        };
        let mut roots = Vec::new();
        for s2 in [-1.0, 1.0] {
            for s3 in [-1.0, 1.0] {
                let f = |l1: f64| {
                    let (l2, l3) = (branch(l1, b12, a12, s2), branch(l1, b13, a13, s3));
                    (l2 * l2 + l3 * l3 - 2.0 * b23 * l2 * l3 - a23, l2, l3)
                };
                let steps = 60_000;
                let mut prev = f(1e-9 * l1max);
                for k in 1..=steps {
                    let l1 = l1max * k as f64 / steps as f64;
                    let cur = f(l1);
                    if prev.0.signum() != cur.0.signum() && cur.1 > 0.0 && cur.2 > 0.0 {
                        roots.push([l1, cur.1, cur.2]);
                    }
                    prev = cur;
                }
            }
        }
        roots
    }

    #[test]
    fn every_real_root_is_found() {
        let mut rng = rand_pcg::Pcg64::seed_from_u64(5);
        let mut out = Vec::new();
        let mut checked = 0;
        for _ in 0..60 {
            let pose = random_pose(&mut rng);
            let (b, xw) = random_scene(&mut rng, &pose, 3);
            let roots = brute_force_depths(&b, &xw);
            // Skip draws with nearly coincident roots (a grid cannot separate them).
            let min_gap = roots
                .iter()
                .enumerate()
                .flat_map(|(i, r)| roots[i + 1..].iter().map(move |q| (r[0] - q[0]).abs()))
                .fold(f64::INFINITY, f64::min);
            if min_gap < 1e-3 {
                continue;
            }
            p3p_lambda_twist([&b[0], &b[1], &b[2]], [&xw[0], &xw[1], &xw[2]], &mut out);
            assert_eq!(out.len(), roots.len(), "roots {roots:?}");
            for r in &roots {
                let hit = out.iter().any(|s| ((s.r * xw[0] + s.t).norm() - r[0]).abs() < 1e-3 * r[0].max(1.0));
                assert!(hit, "root λ1 = {} not found", r[0]);
            }
            checked += 1;
        }
        assert!(checked >= 40, "only {checked} draws checked");
    }

    #[test]
    fn degenerate_samples_give_no_solution() {
        let mut out = Vec::new();
        let b = [
            Vector3::new(0.0, 0.0, 1.0),
            Vector3::new(0.1, 0.0, 1.0).normalize(),
            Vector3::new(0.0, 0.1, 1.0).normalize(),
        ];
        // collinear world points
        let xw = [Vector3::new(0.0, 0.0, 5.0), Vector3::new(1.0, 0.0, 5.0), Vector3::new(2.0, 0.0, 5.0)];
        p3p_lambda_twist([&b[0], &b[1], &b[2]], [&xw[0], &xw[1], &xw[2]], &mut out);
        assert!(out.is_empty());
        // coincident world points
        let xw = [Vector3::new(1.0, 2.0, 5.0); 3];
        p3p_lambda_twist([&b[0], &b[1], &b[2]], [&xw[0], &xw[1], &xw[2]], &mut out);
        assert!(out.is_empty());
        // identical bearings
        let xw = [Vector3::new(0.0, 0.0, 5.0), Vector3::new(1.0, 0.0, 5.0), Vector3::new(0.0, 1.0, 5.0)];
        p3p_lambda_twist([&b[0], &b[0], &b[0]], [&xw[0], &xw[1], &xw[2]], &mut out);
        assert!(out.iter().all(|s| s.r.iter().all(|v| v.is_finite())));
    }
}
