//! The sensor gate of SensLoc's retrieval: keep reference images within τ_t (x-y) of the GPS
//! prior whose principal axis is within τ_o of the prior's, widening once before giving up.

use nalgebra::{Vector2, Vector3};
use serde::Serialize;

/// What the sensors say about where the query camera is and where it looks.
#[derive(Debug, Clone, Copy, Default)]
pub struct GatePrior {
    /// Prior camera centre in the map frame (x-y used; GPS altitude is unreliable).
    pub position_xy: Option<Vector2<f64>>,
    /// Gate radius in metres: max(τ_t, 3σ_h).
    pub radius_m: f64,
    /// Prior optical axis in the map frame, and whether it is a full 3-D axis (heading and
    /// gravity known) or only an azimuth (heading alone: compare horizontal projections).
    pub axis: Option<(Vector3<f64>, AxisKind)>,
    /// Axis gate in degrees: max(τ_o, 3σ_heading).
    pub axis_gate_deg: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AxisKind {
    Full,
    Azimuth,
}

/// How the gate ended up being applied; reported in every response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum GateOutcome {
    /// No prior at all: every reference image is a candidate.
    Ungated,
    /// The gate with its nominal size kept at least one image.
    Gated,
    /// The nominal gate was empty; twice its size kept at least one image.
    Widened,
    /// Even the widened gate was empty: fell back to every reference image.
    FellBack,
}

/// One reference image as the gate sees it.
#[derive(Debug, Clone, Copy)]
pub struct GateView {
    pub center: Vector3<f64>,
    pub axis: Vector3<f64>,
}

/// Angle in degrees between two directions, comparing only the horizontal parts for
/// [`AxisKind::Azimuth`]. Directions with no horizontal part never pass an azimuth gate.
pub fn axis_angle_deg(a: &Vector3<f64>, b: &Vector3<f64>, kind: AxisKind) -> f64 {
    let (a, b) = match kind {
        AxisKind::Full => (*a, *b),
        AxisKind::Azimuth => (Vector3::new(a.x, a.y, 0.0), Vector3::new(b.x, b.y, 0.0)),
    };
    let (na, nb) = (a.norm(), b.norm());
    if na < 1e-9 || nb < 1e-9 {
        return 180.0;
    }
    (a.dot(&b) / (na * nb)).clamp(-1.0, 1.0).acos().to_degrees()
}

/// Applies the gate with a size multiplier. `within_radius(center_xy, r)` is the spatial index's
/// radius query; it returns candidate indices into `views`.
fn gate_once(
    prior: &GatePrior,
    views: &[GateView],
    within_radius: &dyn Fn(Vector2<f64>, f64) -> Vec<usize>,
    widen: f64,
) -> Vec<usize> {
    let mut ids: Vec<usize> = match prior.position_xy {
        Some(p) => within_radius(p, prior.radius_m * widen),
        None => (0..views.len()).collect(),
    };
    if let Some((axis, kind)) = prior.axis {
        let limit = (prior.axis_gate_deg * widen).min(180.0);
        ids.retain(|&i| axis_angle_deg(&views[i].axis, &axis, kind) <= limit);
    }
    ids.sort_unstable();
    ids
}

/// The gate, with the brief's fallbacks: nominal → 2× → everything.
pub fn sensor_gate(
    prior: &GatePrior,
    views: &[GateView],
    within_radius: &dyn Fn(Vector2<f64>, f64) -> Vec<usize>,
) -> (Vec<usize>, GateOutcome) {
    if prior.position_xy.is_none() && prior.axis.is_none() {
        return ((0..views.len()).collect(), GateOutcome::Ungated);
    }
    let ids = gate_once(prior, views, within_radius, 1.0);
    if !ids.is_empty() {
        return (ids, GateOutcome::Gated);
    }
    let ids = gate_once(prior, views, within_radius, 2.0);
    if !ids.is_empty() {
        return (ids, GateOutcome::Widened);
    }
    ((0..views.len()).collect(), GateOutcome::FellBack)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn brute_radius(views: &[GateView]) -> impl Fn(Vector2<f64>, f64) -> Vec<usize> + '_ {
        move |p, r| (0..views.len()).filter(|&i| (views[i].center.xy() - p).norm() <= r).collect()
    }

    fn view(x: f64, y: f64, az_deg: f64) -> GateView {
        // Azimuth clockwise from north (+y) towards east (+x).
        let a = az_deg.to_radians();
        GateView { center: Vector3::new(x, y, 1.5), axis: Vector3::new(a.sin(), a.cos(), 0.0) }
    }

    fn prior(x: f64, y: f64, az: Option<f64>) -> GatePrior {
        GatePrior {
            position_xy: Some(Vector2::new(x, y)),
            radius_m: 20.0,
            axis: az.map(|a| (view(0.0, 0.0, a).axis, AxisKind::Azimuth)),
            axis_gate_deg: 60.0,
        }
    }

    #[test]
    fn radius_and_axis_gate_on_a_hand_made_layout() {
        // Two looking north at 5 m and 15 m, one looking south at 10 m, one north at 30 m.
        let views = [view(5.0, 0.0, 0.0), view(0.0, 15.0, 10.0), view(10.0, 0.0, 180.0), view(30.0, 0.0, 0.0)];
        let f = brute_radius(&views);
        let (ids, out) = sensor_gate(&prior(0.0, 0.0, Some(0.0)), &views, &f);
        assert_eq!((ids, out), (vec![0, 1], GateOutcome::Gated));
        // Looking south keeps only the south-facing one.
        let (ids, _) = sensor_gate(&prior(0.0, 0.0, Some(170.0)), &views, &f);
        assert_eq!(ids, vec![2]);
        // Without heading the axis gate is off.
        let (ids, _) = sensor_gate(&prior(0.0, 0.0, None), &views, &f);
        assert_eq!(ids, vec![0, 1, 2]);
    }

    #[test]
    fn widens_once_then_falls_back() {
        let views = [view(30.0, 0.0, 0.0), view(100.0, 0.0, 0.0)];
        let f = brute_radius(&views);
        let (ids, out) = sensor_gate(&prior(0.0, 0.0, None), &views, &f);
        assert_eq!((ids, out), (vec![0], GateOutcome::Widened));
        let (ids, out) = sensor_gate(&prior(-500.0, 0.0, None), &views, &f);
        assert_eq!((ids, out), (vec![0, 1], GateOutcome::FellBack));
        let none = GatePrior { position_xy: None, radius_m: 20.0, axis: None, axis_gate_deg: 60.0 };
        assert_eq!(sensor_gate(&none, &views, &f).1, GateOutcome::Ungated);
    }

    #[test]
    fn axis_angles() {
        let n = Vector3::new(0.0, 1.0, 0.0);
        let tilted_ne = Vector3::new(1.0, 1.0, -1.0);
        assert!((axis_angle_deg(&n, &tilted_ne, AxisKind::Azimuth) - 45.0).abs() < 1e-9);
        assert!(axis_angle_deg(&n, &tilted_ne, AxisKind::Full) > 45.0);
        assert_eq!(axis_angle_deg(&n, &Vector3::new(0.0, 0.0, -1.0), AxisKind::Azimuth), 180.0);
    }
}
