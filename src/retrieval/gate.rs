//! The sensor gate of SensLoc's retrieval: keep reference images within τ_t (x-y) of the GPS
//! prior whose principal axis is within τ_o of the prior's, widening once before giving up.
//! The tests themselves (radius, axis angle) live on [`SensorPrior`]; this is the policy.

use nalgebra::Vector3;
use serde::Serialize;

use crate::sensor::SensorPrior;

/// How the gate ended up being applied; reported in every response.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "SCREAMING_SNAKE_CASE")]
pub enum GateOutcome {
    /// No position and no heading: every reference image is a candidate.
    Ungated,
    /// The gate with its nominal size kept at least one image.
    Gated,
    /// The nominal gate was empty; twice its size kept at least one image.
    Widened,
    /// Even the widened gate was empty: fell back to every reference image.
    FellBack,
}

impl GateOutcome {
    pub fn name(self) -> &'static str {
        match self {
            GateOutcome::Ungated => "UNGATED",
            GateOutcome::Gated => "GATED",
            GateOutcome::Widened => "WIDENED",
            GateOutcome::FellBack => "FELL_BACK",
        }
    }
}

/// The result of the gate: the candidates, how many were inside the radius alone, the outcome.
#[derive(Debug, Clone, PartialEq)]
pub struct Gated {
    pub candidates: Vec<usize>,
    pub num_in_radius: usize,
    pub outcome: GateOutcome,
}

/// One pass of the gate with size multiplier `widen`. `within_radius(xy, r)` is the spatial
/// index's radius query over the reference camera centres; `axes[i]` is image i's optical axis.
fn gate_once(
    prior: &SensorPrior,
    axes: &[Vector3<f64>],
    within_radius: &dyn Fn([f64; 2], f64) -> Vec<usize>,
    widen: f64,
) -> (Vec<usize>, usize) {
    let mut ids: Vec<usize> = match (prior.position_enu, prior.radius_m) {
        (Some(p), Some(r)) => within_radius([p.x, p.y], r * widen),
        _ => (0..axes.len()).collect(),
    };
    let in_radius = ids.len();
    ids.retain(|&i| prior.axis_gate_accepts(&axes[i], widen));
    ids.sort_unstable();
    (ids, in_radius)
}

/// The gate, with the fallbacks: nominal → 2× → every reference image.
pub fn sensor_gate(
    prior: &SensorPrior,
    axes: &[Vector3<f64>],
    within_radius: &dyn Fn([f64; 2], f64) -> Vec<usize>,
) -> Gated {
    let everything = || (0..axes.len()).collect::<Vec<_>>();
    if prior.position_enu.is_none() && prior.axis_gate_deg.is_none() {
        return Gated { candidates: everything(), num_in_radius: axes.len(), outcome: GateOutcome::Ungated };
    }
    let (ids, n) = gate_once(prior, axes, within_radius, 1.0);
    if !ids.is_empty() {
        return Gated { candidates: ids, num_in_radius: n, outcome: GateOutcome::Gated };
    }
    let (ids, n) = gate_once(prior, axes, within_radius, 2.0);
    if !ids.is_empty() {
        return Gated { candidates: ids, num_in_radius: n, outcome: GateOutcome::Widened };
    }
    Gated { candidates: everything(), num_in_radius: n, outcome: GateOutcome::FellBack }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Optical axis with azimuth `az_deg` (clockwise from north = +y), horizontal.
    fn axis(az_deg: f64) -> Vector3<f64> {
        let a = az_deg.to_radians();
        Vector3::new(a.sin(), a.cos(), 0.0)
    }

    fn prior(x: f64, y: f64, heading: Option<f64>) -> SensorPrior {
        SensorPrior {
            position_enu: Some(Vector3::new(x, y, 0.0)),
            altitude_known: false,
            radius_m: Some(20.0),
            horizontal_sigma_m: None,
            vertical_sigma_m: None,
            heading_deg: heading,
            heading_sigma_deg: None,
            axis_gate_deg: heading.map(|_| 60.0),
            gravity: None,
            gravity_gate_deg: None,
            rotation: None,
        }
    }

    fn layout(centres: &[[f64; 2]]) -> impl Fn([f64; 2], f64) -> Vec<usize> + '_ {
        move |p, r| (0..centres.len()).filter(|&i| (centres[i][0] - p[0]).hypot(centres[i][1] - p[1]) <= r).collect()
    }

    #[test]
    fn radius_and_axis_gate_on_a_hand_made_layout() {
        // North-facing at 5 m and 15 m, south-facing at 10 m, north-facing at 30 m.
        let centres = [[5.0, 0.0], [0.0, 15.0], [10.0, 0.0], [30.0, 0.0]];
        let axes = [axis(0.0), axis(10.0), axis(180.0), axis(0.0)];
        let f = layout(&centres);
        let g = sensor_gate(&prior(0.0, 0.0, Some(0.0)), &axes, &f);
        assert_eq!((g.candidates, g.num_in_radius, g.outcome), (vec![0, 1], 3, GateOutcome::Gated));
        // Looking south keeps only the south-facing one.
        assert_eq!(sensor_gate(&prior(0.0, 0.0, Some(170.0)), &axes, &f).candidates, vec![2]);
        // Without heading the axis gate is off.
        assert_eq!(sensor_gate(&prior(0.0, 0.0, None), &axes, &f).candidates, vec![0, 1, 2]);
        // 60° is the gate: heading 301° is 59° from image 0 (passes) and 69° from image 1.
        assert_eq!(sensor_gate(&prior(0.0, 0.0, Some(301.0)), &axes, &f).candidates, vec![0]);
        // 61° from image 0 alone: empty at 60°, kept by the widened (120°) gate.
        let one = layout(&centres[..1]);
        assert_eq!(sensor_gate(&prior(0.0, 0.0, Some(299.0)), &axes[..1], &one).outcome, GateOutcome::Widened);
    }

    #[test]
    fn widens_once_then_falls_back() {
        let centres = [[30.0, 0.0], [100.0, 0.0]];
        let axes = [axis(0.0), axis(0.0)];
        let f = layout(&centres);
        let g = sensor_gate(&prior(0.0, 0.0, None), &axes, &f);
        assert_eq!((g.candidates, g.outcome), (vec![0], GateOutcome::Widened));
        let g = sensor_gate(&prior(-500.0, 0.0, None), &axes, &f);
        assert_eq!((g.candidates, g.outcome), (vec![0, 1], GateOutcome::FellBack));
        let mut none = prior(0.0, 0.0, None);
        none.position_enu = None;
        assert_eq!(sensor_gate(&none, &axes, &f).outcome, GateOutcome::Ungated);
    }
}
