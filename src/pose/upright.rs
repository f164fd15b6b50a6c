//! What the upright 2-point solvers share (`up2p`, `ugp2p`): with the rotation about the
//! vertical written (c, s), every correspondence gives linear equations in (t1, t2, t3, c, s, 1);
//! two correspondences give four, leaving a one-parameter family, and c² + s² = 1 selects up to
//! two solutions.

use nalgebra::{Matrix4, Vector3, Vector4};

/// Row of the linear system: coefficients of (t1, t2, t3, c, s) and the constant.
pub(crate) type Row = [f64; 6];

fn cross_row(xj: f64, pk: &Row, xk: f64, pj: &Row) -> Row {
    let mut r = [0.0; 6];
    for i in 0..6 {
        r[i] = xj * pk[i] - xk * pj[i];
    }
    r
}

/// The two best-conditioned rows of x × P = 0 (those containing x's largest component), for
/// P given as one row per component.
pub(crate) fn equations(x: &Vector3<f64>, p: &[Row; 3]) -> [Row; 2] {
    let m = x.iamax();
    let (o1, o2) = ((m + 1) % 3, (m + 2) % 3);
    [cross_row(x[m], &p[o1], x[o1], &p[m]), cross_row(x[m], &p[o2], x[o2], &p[m])]
}

/// Solves the 4×4 block for the four unknowns other than `free` as affine functions of `free`.
fn solve_affine(rows: &[Row; 4], free: usize) -> Option<(Vector4<f64>, Vector4<f64>, f64)> {
    let cols: [usize; 4] = if free == 4 { [0, 1, 2, 3] } else { [0, 1, 2, 4] };
    let a = Matrix4::from_fn(|i, j| rows[i][cols[j]]);
    let det = a.determinant();
    let inv = a.try_inverse()?;
    let m0 = Vector4::from_fn(|i, _| rows[i][5]);
    let mf = Vector4::from_fn(|i, _| rows[i][free]);
    Some((-(inv * m0), -(inv * mf), det.abs()))
}

/// The solutions (c, s, t) of four equations, c² + s² = 1 exactly; none for a degenerate or
/// non-finite system.
pub(crate) fn solve(rows: &[Row; 4]) -> Vec<(f64, f64, Vector3<f64>)> {
    let mut out = Vec::with_capacity(2);
    // Pick the better conditioned of the two eliminations (free s, or free c).
    let (sol, free_is_s) = match (solve_affine(rows, 4), solve_affine(rows, 3)) {
        (Some(a), Some(b)) => {
            if a.2 >= b.2 {
                (a, true)
            } else {
                (b, false)
            }
        }
        (Some(a), None) => (a, true),
        (None, Some(b)) => (b, false),
        (None, None) => return out,
    };
    let (u, v, det) = sol;
    let scale: f64 = rows.iter().map(|r| r[..5].iter().map(|c| c * c).sum::<f64>().sqrt()).product();
    if !(det > 1e-12 * scale) {
        return out;
    }
    // other = u[3] + v[3]·free,  other² + free² = 1
    let qa = 1.0 + v[3] * v[3];
    let qb = 2.0 * u[3] * v[3];
    let qc = u[3] * u[3] - 1.0;
    let disc = qb * qb - 4.0 * qa * qc;
    if !(disc >= 0.0) {
        return out;
    }
    let sq = disc.sqrt();
    let roots = [(-qb + sq) / (2.0 * qa), (-qb - sq) / (2.0 * qa)];
    let n = if sq == 0.0 { 1 } else { 2 };
    for &f in &roots[..n] {
        let other = u[3] + v[3] * f;
        let (c, s) = if free_is_s { (other, f) } else { (f, other) };
        let t = Vector3::new(u[0] + v[0] * f, u[1] + v[1] * f, u[2] + v[2] * f);
        // c² + s² = 1 holds up to rounding; renormalize to stay exactly on SO(2).
        let norm = (c * c + s * s).sqrt();
        let (c, s) = (c / norm, s / norm);
        if t.iter().all(|v| v.is_finite()) && c.is_finite() && s.is_finite() {
            out.push((c, s, t));
        }
    }
    out
}
