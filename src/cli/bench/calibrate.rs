//! `sensloc bench calibrate`: τ, θ and the refinement against ground truth. For every query with
//! a `gt` pose, each match's 3-D point is projected with the true pose; a match is correct when
//! its refined pixel lies within `--correct-px` of that projection.

use nalgebra::Vector2;

use crate::eval::read_queries;
use crate::localizer::{Localizer, LocalizerConfig, Observed, QueryOptions};
use crate::matching::{MatcherConfig, Refinement};

#[derive(clap::Args)]
pub struct CalibrateArgs {
    #[command(flatten)]
    pub input: crate::cli::MapQueries,
    #[arg(long, value_delimiter = ',', default_value = "0.1,0.05,0.03,0.02")]
    pub tau: Vec<f32>,
    #[arg(long, value_delimiter = ',', default_value = "0.0005,0.001,0.002,0.005,0.01,0.02,0.05")]
    pub theta: Vec<f32>,
    /// Distance to the true projection under which a match counts as correct (px).
    #[arg(long, default_value_t = 8.0)]
    pub correct_px: f64,
}

pub fn run(a: CalibrateArgs) -> anyhow::Result<()> {
    let queries_path = a.input.queries_path();
    let (queries, _) = read_queries(&queries_path)?;
    let methods = [Refinement::CellCentre, Refinement::Heatmap, Refinement::Descriptor];
    // (tau, theta) → (matches, correct); (method) → refinement errors at the default τ, θ.
    let mut grid = vec![vec![(0usize, 0usize); a.theta.len()]; a.tau.len()];
    let mut refine_err: Vec<Vec<f64>> = vec![Vec::new(); methods.len()];
    let mut peak: Vec<Vec<f32>> = vec![Vec::new(); a.tau.len()];
    let base = LocalizerConfig::default();
    let loc = Localizer::from_maps_dir(&a.input.map, base.clone())?;
    for q in queries.iter().filter(|q| q.gt.is_some()) {
        let gt = q.gt.expect("filtered");
        let bytes = std::fs::read(&q.image_path)?;
        let Observed::Ready(obs) = loc.observe(&bytes, crate::sensor::validate(&q.record.request)?, &QueryOptions::default())? else { continue };
        let submap = loc.retrieve(&obs, &QueryOptions::default()).points;
        let truth = |x: &nalgebra::Vector3<f64>| obs.camera.project(&(gt.rotation * x + gt.translation));
        let close = |p: &Vector2<f64>, x: &nalgebra::Vector3<f64>| truth(x).is_some_and(|t| (t - p).norm() <= a.correct_px);
        for (ti, &tau) in a.tau.iter().enumerate() {
            let mut mc = base.matcher;
            mc.dual_softmax.temperature = tau;
            // θ = 0 keeps every mutual pair; count each θ from the confidences.
            let c = loc.correspond(&obs, &submap, &mc, 0.0)?;
            for (&c, (p, x)) in c.confidence.iter().zip(c.points2d.iter().zip(&c.points3d)) {
                peak[ti].push(c);
                for (hi, &th) in a.theta.iter().enumerate() {
                    if c >= th {
                        grid[ti][hi].0 += 1;
                        grid[ti][hi].1 += close(p, x) as usize;
                    }
                }
            }
        }
        let theta = base.matcher.threshold;
        for (mi, &refinement) in methods.iter().enumerate() {
            let c = loc.correspond(&obs, &submap, &MatcherConfig { refinement, ..base.matcher }, theta)?;
            for (p, x) in c.points2d.iter().zip(&c.points3d) {
                if let Some(t) = truth(x) {
                    if (t - p).norm() < 24.0 {
                        refine_err[mi].push((t - p).norm());
                    }
                }
            }
        }
    }
    println!("Mutual nearest neighbours kept by θ, and the share within {} px of the true projection:\n", a.correct_px);
    print!("| τ | max P | median P |");
    for th in &a.theta {
        print!(" θ={th} |");
    }
    println!();
    println!("|{}", "---|".repeat(3 + a.theta.len()));
    for (ti, tau) in a.tau.iter().enumerate() {
        let mut p = peak[ti].clone();
        p.sort_by(f32::total_cmp);
        let (mx, md) = (p.last().copied().unwrap_or(0.0), p.get(p.len() / 2).copied().unwrap_or(0.0));
        print!("| {tau} | {mx:.4} | {md:.5} |");
        for &(n, c) in &grid[ti] {
            if n == 0 {
                print!(" 0 |");
            } else {
                print!(" {n} ({:.0} %) |", 100.0 * c as f64 / n as f64);
            }
        }
        println!();
    }
    println!("\nRefinement error at τ = {}, θ = {} (matches within 24 px of the truth):\n", base.matcher.dual_softmax.temperature, base.matcher.threshold);
    println!("| refinement | n | median px | ≤ 2 px | ≤ 4 px |");
    println!("|---|---|---|---|---|");
    for (mi, m) in methods.iter().enumerate() {
        let mut e = refine_err[mi].clone();
        e.sort_by(f64::total_cmp);
        let share = |t: f64| 100.0 * e.iter().filter(|&&v| v <= t).count() as f64 / e.len().max(1) as f64;
        println!("| {m:?} | {} | {:.2} | {:.0} % | {:.0} % |", e.len(), e.get(e.len() / 2).copied().unwrap_or(f64::NAN), share(2.0), share(4.0));
    }
    Ok(())
}
