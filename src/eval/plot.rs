//! `--plot OUT.png`: cumulative distributions of the translation and rotation errors, one curve
//! per condition, in % of the condition's queries with ground truth (a query that was not
//! localized never enters the curve, so a curve tops out at the localized share). Axes: 0–1 m
//! and 0–5°, with grey lines at the recall thresholds.

use std::collections::BTreeMap;

use image::{Rgb, RgbImage};

use super::metrics::{EvalReport, THRESHOLDS};
use crate::draw::{line, rect, text, text_width};

pub const PALETTE: [[u8; 3]; 6] = [[31, 119, 180], [214, 39, 40], [44, 160, 44], [148, 103, 189], [255, 127, 14], [23, 190, 207]];
const W: i64 = 560;
const H: i64 = 420;
const MARGIN_L: i64 = 60;
const MARGIN_B: i64 = 50;
const MARGIN_T: i64 = 56;
const MARGIN_R: i64 = 20;

/// Per condition: the scored count and the sorted (t, r) errors of the localized queries.
fn curves(r: &EvalReport) -> BTreeMap<String, (usize, Vec<f64>, Vec<f64>)> {
    let mut m: BTreeMap<String, (usize, Vec<f64>, Vec<f64>)> = BTreeMap::new();
    for q in r.queries.iter().filter(|q| q.has_gt) {
        let e = m.entry(q.condition.clone()).or_default();
        e.0 += 1;
        if let (true, Some(t), Some(rr)) = (q.localized(), q.t_err_m, q.r_err_deg) {
            e.1.push(t);
            e.2.push(rr);
        }
    }
    for e in m.values_mut() {
        e.1.sort_by(f64::total_cmp);
        e.2.sort_by(f64::total_cmp);
    }
    m
}

fn panel(img: &mut RgbImage, x0: i64, title: &str, x_max: f64, ticks: &[f64], marks: &[f64], series: &[(Rgb<u8>, usize, &[f64])]) {
    let black = Rgb([0, 0, 0]);
    let grey = Rgb([200, 200, 200]);
    let (pw, ph) = ((W - MARGIN_L - MARGIN_R) as f64, (H - MARGIN_T - MARGIN_B) as f64);
    let (ox, oy) = ((x0 + MARGIN_L) as f64, (H - MARGIN_B) as f64);
    let px = |x: f64, y: f64| (ox + (x / x_max).clamp(0.0, 1.0) * pw, oy - y.clamp(0.0, 1.0) * ph);
    for &m in marks {
        line(img, px(m, 0.0), px(m, 1.0), 1, grey);
    }
    for i in 0..=4 {
        let y = i as f64 / 4.0;
        line(img, px(0.0, y), px(x_max, y), 1, Rgb([235, 235, 235]));
        let label = format!("{}", i * 25);
        text(img, ox as i64 - 8 - text_width(&label, 2), px(0.0, y).1 as i64 - 5, &label, 2, black);
    }
    for &t in ticks {
        let (u, v) = px(t, 0.0);
        line(img, (u, v), (u, v + 5.0), 1, black);
        let label = format!("{t}");
        text(img, u as i64 - text_width(&label, 2) / 2, v as i64 + 10, &label, 2, black);
    }
    line(img, px(0.0, 0.0), px(x_max, 0.0), 2, black);
    line(img, px(0.0, 0.0), px(0.0, 1.0), 2, black);
    text(img, x0 + (W - text_width(title, 3)) / 2, 8, title, 3, black);
    text(img, x0 + 10, MARGIN_T - 22, "% OF QUERIES", 2, black);
    for (c, n, errs) in series {
        let n = (*n).max(1) as f64;
        // Step function: 0 until the first error, then +1/n at each error.
        let mut prev = px(0.0, 0.0);
        for (i, &e) in errs.iter().enumerate() {
            let step = px(e, i as f64 / n);
            line(img, prev, step, 3, *c);
            let up = px(e, (i + 1) as f64 / n);
            line(img, step, up, 3, *c);
            prev = up;
        }
        line(img, prev, px(x_max, (errs.len() as f64) / n), 3, *c);
    }
}

/// Renders both panels side by side with a legend.
pub fn render(r: &EvalReport) -> RgbImage {
    let cs = curves(r);
    let legend_h = 24 * cs.len().max(1) as i64 + 10;
    let mut img = RgbImage::from_pixel((2 * W) as u32, (H + legend_h) as u32, Rgb([255, 255, 255]));
    let colours: Vec<Rgb<u8>> = (0..cs.len()).map(|i| Rgb(PALETTE[i % PALETTE.len()])).collect();
    let t: Vec<(Rgb<u8>, usize, &[f64])> = cs.values().zip(&colours).map(|(e, c)| (*c, e.0, e.1.as_slice())).collect();
    let rr: Vec<(Rgb<u8>, usize, &[f64])> = cs.values().zip(&colours).map(|(e, c)| (*c, e.0, e.2.as_slice())).collect();
    let t_marks: Vec<f64> = THRESHOLDS.iter().map(|x| x.0).collect();
    let r_marks: Vec<f64> = THRESHOLDS.iter().map(|x| x.1).collect();
    panel(&mut img, 0, "TRANSLATION ERROR (m)", 1.0, &[0.0, 0.25, 0.5, 0.75, 1.0], &t_marks, &t);
    panel(&mut img, W, "ROTATION ERROR (DEG)", 5.0, &[0.0, 1.0, 2.0, 3.0, 4.0, 5.0], &r_marks, &rr);
    for (i, ((name, e), c)) in cs.iter().zip(&colours).enumerate() {
        let y = H + 6 + 24 * i as i64;
        rect(&mut img, MARGIN_L, y + 2, 30, 8, *c);
        let label = format!("{name}: {} OF {} LOCALIZED", e.1.len(), e.0);
        text(&mut img, MARGIN_L + 40, y, &label, 3, Rgb([0, 0, 0]));
    }
    img
}

pub fn write(r: &EvalReport, path: &std::path::Path) -> anyhow::Result<()> {
    render(r).save(path).map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))
}
