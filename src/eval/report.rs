//! Markdown tables: per condition, the ablation grid, and a side-by-side comparison.

use std::fmt::Write;

use super::metrics::{ConditionSummary, EvalReport, THRESHOLDS};

fn pct(v: Option<f64>) -> String {
    v.map_or("-".into(), |v| format!("{v:.1}"))
}

fn num(v: Option<f64>, digits: usize) -> String {
    v.map_or("-".into(), |v| format!("{v:.digits$}"))
}

/// The stage order of the localizer, then anything else alphabetically.
const STAGES: [&str; 9] = ["decode", "preprocess", "queue", "inference", "retrieval", "matching", "pose", "guided", "total"];

fn ordered_stages(c: &ConditionSummary) -> Vec<&str> {
    let mut v: Vec<&str> = STAGES.iter().copied().filter(|s| c.timing_ms.contains_key(*s)).collect();
    v.extend(c.timing_ms.keys().map(String::as_str).filter(|k| !STAGES.contains(k)));
    v
}

fn recall_header() -> String {
    THRESHOLDS.iter().map(|(t, r, _)| format!("{t} m, {r}° (%)")).collect::<Vec<_>>().join(" | ")
}

fn recall_cells(c: &ConditionSummary) -> String {
    THRESHOLDS.iter().map(|(_, _, k)| pct(c.recall.get(*k).copied().flatten())).collect::<Vec<_>>().join(" | ")
}

fn localized_cell(c: &ConditionSummary) -> String {
    let p = if c.n == 0 { 0.0 } else { 100.0 * c.localized as f64 / c.n as f64 };
    format!("{} ({p:.1} %)", c.localized)
}

/// n, localized, the recalls and the median errors of one condition, as table cells.
fn summary_cells(c: &ConditionSummary) -> String {
    format!("{} | {} | {} | {} | {}", c.n, localized_cell(c), recall_cells(c), num(c.median_t_err_m, 3), num(c.median_r_err_deg, 2))
}

/// One markdown table per condition (recall, medians, and the p50/p90 of every stage).
pub fn condition_tables(r: &EvalReport) -> String {
    let mut s = String::new();
    for (name, c) in &r.conditions {
        let _ = writeln!(s, "**{name}**\n");
        let _ = writeln!(s, "| n | localized | {} | median t (m) | median R (°) |", recall_header());
        let _ = writeln!(s, "|---|---|---|---|---|---|---|");
        let _ = writeln!(s, "| {} |\n", summary_cells(c));
        let stages = ordered_stages(c);
        let _ = writeln!(s, "| ms | {} |", stages.join(" | "));
        let _ = writeln!(s, "|---|{}", "---|".repeat(stages.len()));
        for (label, f) in [("p50", 0usize), ("p90", 1)] {
            let cells: Vec<String> = stages
                .iter()
                .map(|k| {
                    let p = c.timing_ms[*k];
                    format!("{:.1}", if f == 0 { p.p50 } else { p.p90 })
                })
                .collect();
            let _ = writeln!(s, "| {label} | {} |", cells.join(" | "));
        }
        let _ = writeln!(s);
    }
    if !r.errors.is_empty() {
        let _ = writeln!(s, "{} line(s) skipped as errors:", r.errors.len());
        for e in &r.errors {
            let _ = writeln!(s, "- line {}: {}", e.line, e.problem);
        }
    }
    s
}

/// The ablation grid: one row per (setting, condition).
pub fn grid_table(rows: &[(String, EvalReport, f64)]) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "| setting | condition | n | localized | {} | median t (m) | median R (°) | gravity-rejected / query | p50 total ms |", recall_header());
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|---|");
    for (name, r, grav) in rows {
        for (cond, c) in &r.conditions {
            let total = c.timing_ms.get("total").map_or("-".into(), |p| format!("{:.0}", p.p50));
            let _ = writeln!(s, "| {name} | {cond} | {} | {grav:.0} | {total} |", summary_cells(c));
        }
        if !r.errors.is_empty() {
            let _ = writeln!(s, "| {name} | ({} errors) | | | | | | | | | |", r.errors.len());
        }
    }
    s
}

fn ratio(a: Option<f64>, b: Option<f64>) -> String {
    match (a, b) {
        (Some(a), Some(b)) if b.abs() > 1e-12 => format!("{:.2}", a / b),
        _ => "-".into(),
    }
}

/// Both reports side by side per condition, with this / other ratios.
pub fn compare_tables(this: &EvalReport, other: &EvalReport, this_name: &str, other_name: &str) -> String {
    let mut s = String::new();
    let mut conds: Vec<&String> = this.conditions.keys().chain(other.conditions.keys()).collect();
    conds.sort();
    conds.dedup();
    for cond in conds {
        let (a, b) = (this.conditions.get(cond), other.conditions.get(cond));
        let _ = writeln!(s, "**{cond}**\n");
        let _ = writeln!(s, "| metric | {this_name} | {other_name} | ratio |");
        let _ = writeln!(s, "|---|---|---|---|");
        let mut row = |label: &str, f: &dyn Fn(&ConditionSummary) -> Option<f64>, digits: usize| {
            let (x, y) = (a.and_then(f), b.and_then(f));
            let _ = writeln!(s, "| {label} | {} | {} | {} |", num(x, digits), num(y, digits), ratio(x, y));
        };
        row("n", &|c| Some(c.n as f64), 0);
        row("localized", &|c| Some(c.localized as f64), 0);
        for (t, r, k) in THRESHOLDS {
            row(&format!("recall {t} m, {r}° (%)"), &|c| c.recall.get(k).copied().flatten(), 1);
        }
        row("median t (m)", &|c| c.median_t_err_m, 3);
        row("median R (°)", &|c| c.median_r_err_deg, 2);
        row("p50 total ms", &|c| c.timing_ms.get("total").map(|p| p.p50), 1);
        row("p90 total ms", &|c| c.timing_ms.get("total").map(|p| p.p90), 1);
        let _ = writeln!(s);
    }
    s
}

/// Inlier thresholds of the risk-coverage tables.
pub const RISK_INLIER_THRESHOLDS: [f64; 9] = [0.0, 20.0, 40.0, 60.0, 80.0, 100.0, 150.0, 200.0, 300.0];

/// Per condition: the served decision, then every candidate accepted at an inlier threshold,
/// with the coverage and the share of accepted poses outside (0.5 m, 5°) and (5 m, 10°); and
/// how well `accuracy.horizontal_m` covers the true horizontal error.
pub fn risk_tables(r: &EvalReport) -> String {
    use super::risk::{decided, inliers, risk_coverage, GROSS, WRONG};
    let mut s = String::new();
    for (name, c) in &r.conditions {
        let qs: Vec<&super::QueryOutcome> = r.queries.iter().filter(|q| &q.condition == name).collect();
        let _ = writeln!(s, "**{name}**: risk-coverage over {} queries with ground truth\n", qs.iter().filter(|q| q.has_gt).count());
        let _ = writeln!(s, "| accepted when | accepted | coverage (%) | outside ({} m, {}°) (%) | outside ({} m, {}°) (%) |", WRONG.0, WRONG.1, GROSS.0, GROSS.1);
        let _ = writeln!(s, "|---|---|---|---|---|");
        let rows = risk_coverage(&qs, decided, &[1.0]).into_iter().map(|r| ("LOCALIZED (the decision)".to_string(), r));
        let sweep = risk_coverage(&qs, inliers, &RISK_INLIER_THRESHOLDS).into_iter().map(|r| (format!("≥ {} inliers", r.threshold), r));
        for (label, row) in rows.chain(sweep) {
            let _ = writeln!(s, "| {label} | {} | {:.1} | {:.1} | {:.1} |", row.accepted, row.coverage_pct, row.risk_pct, row.gross_pct);
        }
        let _ = writeln!(
            s,
            "\naccuracy.horizontal_m ≥ true horizontal error: {} % of the localized; median predicted / true: {}\n",
            num(c.accuracy_covers_pct, 1),
            num(c.accuracy_ratio_median, 2)
        );
    }
    s
}
