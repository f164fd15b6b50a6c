//! The evaluation harness: recall arithmetic, thresholds, the JSON contract, bad lines, and
//! every ablation flag on the real demo map (one shared Localizer).

use std::collections::BTreeMap;
use std::path::Path;
use std::sync::OnceLock;

use sensloc::eval::ablate::{Ablation, RetrievalMode};
use sensloc::eval::degrade::{darken, Degradation};
use sensloc::eval::metrics::{recall, EvalReport, QueryOutcome};
use sensloc::stats::percentile;
use sensloc::eval::retrieval::recall_precision;
use sensloc::eval::{evaluate, EvalOptions, EvalRun};
use sensloc::localizer::{Localizer, LocalizerConfig};
use sensloc::pose::PoseMode;

const MAP: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/lund");
const QUERIES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/lund/queries/queries.jsonl");

fn localizer() -> &'static Localizer {
    static L: OnceLock<Localizer> = OnceLock::new();
    L.get_or_init(|| Localizer::from_maps_dir(MAP.as_ref(), LocalizerConfig::default()).expect("demo map loads"))
}

fn eval_with(ablation: Ablation) -> EvalRun {
    evaluate(localizer(), QUERIES.as_ref(), &EvalOptions { ablation, ..Default::default() }).unwrap()
}

/// The default run, shared by the tests that only read it.
fn default_run() -> &'static EvalRun {
    static R: OnceLock<EvalRun> = OnceLock::new();
    R.get_or_init(|| eval_with(Ablation::default()))
}

fn outcome(cond: &str, status: &str, t: Option<f64>, r: Option<f64>, has_gt: bool) -> QueryOutcome {
    QueryOutcome {
        id: format!("{cond}/{t:?}/{r:?}"),
        condition: cond.into(),
        status: status.into(),
        reason: (status != "LOCALIZED").then(|| "TOO_FEW_MATCHES".into()),
        t_err_m: t,
        r_err_deg: r,
        num_inliers: 40,
        timing_ms: BTreeMap::from([("total".to_string(), 100.0)]),
        has_gt,
        matcher: Some("direct".into()),
        candidate_t_err_m: t,
        candidate_r_err_deg: r,
        candidate_h_err_m: t,
        accuracy: None,
        num_matches: 100,
        num_submap_points: 600,
        num_pruned_points: 0,
    }
}

#[test]
fn demo_day_recall_at_half_metre_five_degrees() {
    let r = &default_run().report;
    assert!(r.errors.is_empty(), "{:?}", r.errors);
    let day = &r.conditions["day"];
    assert_eq!(day.n, 5);
    // Today: all 5 within 0.45 m / 0.5°. The bar is that minus a margin of one query.
    let r05 = day.recall["0.5m_5deg"].unwrap();
    assert!(r05 >= 80.0, "day recall at (0.5 m, 5°) = {r05} %");
    for stage in ["decode", "inference", "retrieval", "matching", "pose", "total"] {
        assert!(day.timing_ms.contains_key(stage), "missing stage {stage}");
    }
}

#[test]
fn recall_arithmetic_on_a_hand_made_set() {
    let qs = [
        outcome("day", "LOCALIZED", Some(0.1), Some(1.0), true),     // all three
        outcome("day", "LOCALIZED", Some(0.3), Some(1.0), true),     // 0.5 m and 1 m
        outcome("day", "LOCALIZED", Some(0.1), Some(6.0), true),     // 1 m only (rotation)
        outcome("day", "LOCALIZED", Some(2.0), Some(0.1), true),     // none
        outcome("day", "NOT_LOCALIZED", None, None, true),           // a miss
        outcome("day", "LOCALIZED", None, None, false),              // no gt: timed, not scored
    ];
    let refs: Vec<&QueryOutcome> = qs.iter().collect();
    let rec = recall(&refs);
    assert_eq!(rec["0.25m_2deg"], Some(20.0));
    assert_eq!(rec["0.5m_5deg"], Some(40.0));
    assert_eq!(rec["1m_10deg"], Some(60.0));
    let rep = EvalReport::from_outcomes(qs.to_vec(), vec![]);
    let day = &rep.conditions["day"];
    assert_eq!((day.n, day.localized), (6, 5));
    // Medians over the four localized queries with ground truth.
    assert_eq!(day.median_t_err_m, Some(0.2));
    assert_eq!(day.median_r_err_deg, Some(1.0));
    assert_eq!(day.timing_ms["total"].p50, 100.0);
    assert_eq!(percentile(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 8.0, 9.0, 10.0, 11.0], 0.9), 10.0);
    // A condition with no ground truth at all has no recall, not 0 %.
    let only_timed = [outcome("x", "LOCALIZED", None, None, false)];
    assert_eq!(recall(&only_timed.iter().collect::<Vec<_>>())["1m_10deg"], None);
}

#[test]
fn threshold_edges_are_inclusive() {
    let exact = outcome("day", "LOCALIZED", Some(0.25), Some(2.0), true);
    assert!(exact.within(0.25, 2.0));
    let over_t = outcome("day", "LOCALIZED", Some(0.25 + 1e-9), Some(2.0), true);
    assert!(!over_t.within(0.25, 2.0) && over_t.within(0.5, 5.0));
    let over_r = outcome("day", "LOCALIZED", Some(0.25), Some(2.0 + 1e-9), true);
    assert!(!over_r.within(0.25, 2.0));
    // Errors on a query that was not localized never count.
    let refused = outcome("day", "NOT_LOCALIZED", Some(0.0), Some(0.0), true);
    assert!(!refused.within(1.0, 10.0));
}

#[test]
fn json_schema_round_trips_with_the_stable_keys() {
    let rep = &default_run().report;
    let text = serde_json::to_string(rep).unwrap();
    let back: EvalReport = serde_json::from_str(&text).unwrap();
    // serde_json parses decimals to within an ulp, not always bit-exactly: compare values.
    assert_json_close(&serde_json::to_value(&back).unwrap(), &serde_json::to_value(rep).unwrap(), "$");
    assert_eq!(back.queries.len(), rep.queries.len());
    let v: serde_json::Value = serde_json::from_str(&text).unwrap();
    let c = &v["conditions"]["day"];
    for k in ["n", "localized", "recall", "median_t_err_m", "median_r_err_deg", "timing_ms"] {
        assert!(c.get(k).is_some(), "condition key {k}");
    }
    for k in ["0.25m_2deg", "0.5m_5deg", "1m_10deg"] {
        assert!(c["recall"][k].is_number(), "recall key {k}");
    }
    assert!(c["timing_ms"]["total"]["p50"].is_number() && c["timing_ms"]["total"]["p90"].is_number());
    let q = &v["queries"][0];
    for k in ["id", "condition", "status", "reason", "t_err_m", "r_err_deg", "num_inliers", "timing_ms"] {
        assert!(q.get(k).is_some(), "query key {k}");
    }
    // A file without the optional keys (e.g. from another tool) still reads.
    let minimal = r#"{"conditions": {}, "queries": [{"id": "a", "condition": "day", "status": "NOT_LOCALIZED",
        "reason": "POSE_NOT_FOUND", "t_err_m": null, "r_err_deg": null, "num_inliers": 0, "timing_ms": {}}]}"#;
    let m: EvalReport = serde_json::from_str(minimal).unwrap();
    assert!(m.queries[0].has_gt && m.errors.is_empty());
}

fn assert_json_close(a: &serde_json::Value, b: &serde_json::Value, at: &str) {
    use serde_json::Value::*;
    match (a, b) {
        (Number(x), Number(y)) => {
            let (x, y) = (x.as_f64().unwrap(), y.as_f64().unwrap());
            assert!((x - y).abs() <= 1e-12 * x.abs().max(1.0), "{at}: {x} vs {y}");
        }
        (Object(x), Object(y)) => {
            assert_eq!(x.keys().collect::<Vec<_>>(), y.keys().collect::<Vec<_>>(), "{at}");
            for (k, v) in x {
                assert_json_close(v, &y[k], &format!("{at}.{k}"));
            }
        }
        (Array(x), Array(y)) => {
            assert_eq!(x.len(), y.len(), "{at}");
            for (i, (u, v)) in x.iter().zip(y).enumerate() {
                assert_json_close(u, v, &format!("{at}[{i}]"));
            }
        }
        _ => assert_eq!(a, b, "{at}"),
    }
}

#[test]
fn drop_gravity_means_no_gravity_rejections() {
    let run = eval_with(Ablation { drop: vec!["gravity".into()], ..Default::default() });
    assert!(run.results.iter().all(|r| r.inliers.gravity_rejected == 0));
    // With gravity, P3P + the gravity check does reject hypotheses.
    let run = eval_with(Ablation { ransac: Some(PoseMode::P3pGravity), ..Default::default() });
    assert!(run.results.iter().map(|r| r.inliers.gravity_rejected).sum::<usize>() > 0);
    // Plain P3P ignores gravity.
    let run = eval_with(Ablation { ransac: Some(PoseMode::P3p), ..Default::default() });
    assert!(run.results.iter().all(|r| r.inliers.gravity_rejected == 0));
}

/// The first demo query with its compass reading turned round: no reference looks that way.
fn flipped_heading_queries(dir: &Path) -> std::path::PathBuf {
    let good = std::fs::read_to_string(QUERIES).unwrap().lines().next().unwrap().to_string();
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    let h = v["request"]["heading"]["degrees"].as_f64().unwrap();
    v["request"]["heading"]["degrees"] = ((h + 180.0) % 360.0).into();
    write_queries(dir, &[v.to_string()])
}

fn eval_file(path: &Path, ablation: Ablation) -> EvalRun {
    evaluate(localizer(), path, &EvalOptions { ablation, ..Default::default() }).unwrap()
}

#[test]
fn retrieval_modes_gate_what_they_name() {
    let default = &default_run().results;
    let n_images = 24;
    let mode = |m: &str| Ablation { retrieval: Some(m.parse().unwrap()), ..Default::default() };
    let none = eval_with(mode("none")).results;
    assert!(none.iter().all(|r| r.retrieval.gate == "UNGATED" && r.retrieval.num_gated == n_images));
    // GPS only: the radius decides (it excludes some references of the demo map).
    let gps = eval_with(mode("gps")).results;
    assert!(gps.iter().all(|r| r.retrieval.num_gated == r.retrieval.num_in_radius && r.retrieval.num_in_radius < n_images));
    assert!(default.iter().zip(&gps).all(|(d, g)| d.retrieval.num_gated <= g.retrieval.num_gated));
    let axis = eval_with(mode("axis")).results;
    assert!(axis.iter().all(|r| r.retrieval.num_in_radius == n_images && r.retrieval.gate == "GATED"));

    // A compass pointing the wrong way: the axis gate empties, GPS alone does not care.
    let d = tempfile::tempdir().unwrap();
    let flipped = flipped_heading_queries(d.path());
    let both = &eval_file(&flipped, Ablation::default()).results[0].retrieval;
    assert_ne!(both.gate, "GATED", "{both:?}");
    let gps = &eval_file(&flipped, mode("gps")).results[0].retrieval;
    assert_eq!((gps.gate.as_str(), gps.num_gated), ("GATED", gps.num_in_radius));
    let axis = &eval_file(&flipped, mode("axis")).results[0].retrieval;
    assert!(axis.gate != "GATED" && axis.num_in_radius == n_images, "{axis:?}");

    let gt = eval_with(mode("gt"));
    assert!(gt.results.iter().all(|r| r.retrieval.gate == "GIVEN" && !r.retrieval.reference_ids.is_empty()));
    assert!(gt.report.conditions["day"].recall["0.5m_5deg"].unwrap() >= 80.0);
}

#[test]
fn topk_theta_and_sensor_drops_change_what_they_name() {
    let default = &default_run().results;
    let top3 = eval_with(Ablation { topk: Some(3), ..Default::default() }).results;
    assert!(top3.iter().all(|r| r.retrieval.reference_ids.len() <= 3));
    assert!(default.iter().any(|r| r.retrieval.reference_ids.len() > 3));
    // θ is the direct matcher's (auto would fall through to LighterGlue's matches).
    let direct = Some(sensloc::localizer::Matcher::Direct);
    let loose = eval_with(Ablation { matcher: direct, ..Default::default() }).results;
    let strict = eval_with(Ablation { theta: Some(0.05), matcher: direct, ..Default::default() }).results;
    for (s, d) in strict.iter().zip(&loose) {
        assert!(s.inliers.num_matches < d.inliers.num_matches, "θ = 0.05 keeps fewer matches");
    }
    let no_gps = eval_with(Ablation { drop: vec!["gps".into()], ..Default::default() }).results;
    assert!(no_gps.iter().all(|r| r.retrieval.num_in_radius == 24));
    assert!(default.iter().all(|r| r.retrieval.num_in_radius < 24));
    // Without the (wrong) compass the gate is the radius alone again.
    let d = tempfile::tempdir().unwrap();
    let flipped = flipped_heading_queries(d.path());
    let no_heading = &eval_file(&flipped, Ablation { drop: vec!["heading".into()], ..Default::default() }).results[0].retrieval;
    assert_eq!((no_heading.gate.as_str(), no_heading.num_gated), ("GATED", no_heading.num_in_radius));
}

fn write_queries(dir: &Path, lines: &[String]) -> std::path::PathBuf {
    std::fs::copy(Path::new(MAP).join("queries/03.jpg"), dir.join("03.jpg")).unwrap();
    let p = dir.join("queries.jsonl");
    std::fs::write(&p, lines.join("\n")).unwrap();
    p
}

#[test]
fn bad_lines_are_reported_skipped_and_fatal_with_strict() {
    let good = std::fs::read_to_string(QUERIES).unwrap().lines().next().unwrap().to_string();
    let mut v: serde_json::Value = serde_json::from_str(&good).unwrap();
    let missing = {
        let mut m = v.clone();
        m["image"] = "nope.jpg".into();
        m.to_string()
    };
    v["gt"]["cam_from_world"]["rotation_wxyz"] = serde_json::json!([1.0, 1.0, 0.0, 0.0]);
    let non_unit = v.to_string();
    let d = tempfile::tempdir().unwrap();
    let path = write_queries(d.path(), &[good.clone(), "{not json".into(), missing, non_unit]);
    let run = evaluate(localizer(), &path, &EvalOptions::default()).unwrap();
    assert_eq!(run.report.queries.len(), 1, "the good line still runs");
    let lines: Vec<usize> = run.report.errors.iter().map(|e| e.line).collect();
    assert_eq!(lines, vec![2, 3, 4]);
    assert!(run.report.errors[1].problem.contains("does not exist"), "{:?}", run.report.errors);
    assert!(run.report.errors[2].problem.contains("unit quaternion"), "{:?}", run.report.errors);
    let err = evaluate(localizer(), &path, &EvalOptions { strict: true, ..Default::default() }).err().unwrap().to_string();
    assert!(err.contains("line 2"), "{err}");

    // An unknown sensor to drop is reported per query with its line, or fatal with --strict; an
    // unknown retrieval mode is refused when the flag is parsed, before anything runs.
    let e = "oracle".parse::<RetrievalMode>().unwrap_err();
    assert!(e.contains("allowed: none, axis, gps, axis+gps, gt"), "{e}");
    let path = write_queries(d.path(), &[good]);
    for ablation in [Ablation { drop: vec!["compass".into()], ..Default::default() }] {
        let run = evaluate(localizer(), &path, &EvalOptions { ablation: ablation.clone(), ..Default::default() }).unwrap();
        assert!(run.report.queries.is_empty());
        assert_eq!(run.report.errors.len(), 1);
        assert_eq!(run.report.errors[0].line, 1);
        assert!(run.report.errors[0].problem.contains("allowed"), "{:?}", run.report.errors);
        assert!(evaluate(localizer(), &path, &EvalOptions { ablation, strict: true, ..Default::default() }).is_err());
    }
}

#[test]
fn retrieval_precision_and_recall_arithmetic() {
    let lists = vec![vec![false, true, false, false, false], vec![true; 20], vec![]];
    let (r, p) = recall_precision(&lists);
    assert_eq!(r[0], (1, 100.0 / 3.0));
    assert_eq!(r[1], (5, 200.0 / 3.0));
    // P@5: (1/5 + 5/5 + 0) / 3.
    assert!((p[0].1 - 100.0 * (0.2 + 1.0) / 3.0).abs() < 1e-9);
    // P@20: a list shorter than k counts the missing ranks as negatives.
    assert!((p[2].1 - 100.0 * (1.0 / 20.0 + 1.0) / 3.0).abs() < 1e-9);
}

#[test]
fn dark_degradation_is_dark_tinted_and_seeded() {
    let img = image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([(x * 4) as u8, (y * 5) as u8, 200]));
    let a = darken(&img, 7, "q");
    assert_eq!(a, darken(&img, 7, "q"), "same seed, same image");
    assert_ne!(a, darken(&img, 8, "q"));
    let mean = |im: &image::RgbImage, c: usize| im.pixels().map(|p| p[c] as f64).sum::<f64>() / (64.0 * 48.0);
    assert!(mean(&a, 2) < 0.5 * mean(&img, 2), "darker");
    let grey = darken(&image::RgbImage::from_pixel(64, 48, image::Rgb([128, 128, 128])), 7, "q");
    assert!(mean(&grey, 0) > mean(&grey, 1) + 2.0 && mean(&grey, 1) > mean(&grey, 2) + 2.0, "sodium cast: red > green > blue");
    assert_eq!(Degradation::Dark.label("day"), "day-dark");
    assert!("dusk".parse::<Degradation>().is_err());
    for d in [Degradation::None, Degradation::Dark, Degradation::Night, Degradation::NightExposed] {
        assert_eq!(d.name().parse::<Degradation>(), Ok(d), "{} round-trips", d.name());
    }
    assert_eq!(Degradation::NightExposed.label("day"), "day-night-exposed");
    // The night models encode JPEG, and the export names them so.
    let jpeg = sensloc::eval::degrade::degrade_bytes(&std::fs::read("data/lund/images/01.jpg").unwrap(), Degradation::NightExposed, 7, "q").unwrap();
    assert_eq!((&jpeg[..2], Degradation::NightExposed.extension()), (&[0xFF, 0xD8][..], "jpg"));
}

#[test]
fn plot_draws_one_curve_per_condition() {
    let mut qs = vec![outcome("day", "LOCALIZED", Some(0.1), Some(1.0), true), outcome("day-dark", "LOCALIZED", Some(0.6), Some(3.0), true)];
    qs.push(outcome("day-dark", "NOT_LOCALIZED", None, None, true));
    let img = sensloc::eval::plot::render(&EvalReport::from_outcomes(qs, vec![]));
    let count = |c: [u8; 3]| img.pixels().filter(|p| p.0 == c).count();
    let [c0, c1] = [sensloc::eval::plot::PALETTE[0], sensloc::eval::plot::PALETTE[1]];
    assert!(count(c0) > 500 && count(c1) > 500, "{} {}", count(c0), count(c1));
}

#[test]
fn the_eval_command_writes_the_report_and_the_plot() {
    let d = tempfile::tempdir().unwrap();
    let (json, png) = (d.path().join("r.json"), d.path().join("r.png"));
    let out = std::process::Command::new(env!("CARGO_BIN_EXE_sensloc"))
        .current_dir(env!("CARGO_MANIFEST_DIR"))
        .args(["eval", "--map", MAP, "--queries", QUERIES, "--json"])
        .arg(&json)
        .arg("--plot")
        .arg(&png)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(stdout.contains("**day**") && stdout.contains("| p90 |"), "{stdout}");
    let r = EvalReport::read(&json).unwrap();
    assert!(r.conditions["day"].recall["0.5m_5deg"].unwrap() >= 80.0);
    assert!(image::open(&png).unwrap().width() > 500);
}

#[test]
fn compare_prints_both_sides_and_ratios() {
    let a = EvalReport::from_outcomes(vec![outcome("day", "LOCALIZED", Some(0.2), Some(1.0), true)], vec![]);
    let b = EvalReport::from_outcomes(
        vec![outcome("day", "LOCALIZED", Some(0.1), Some(1.0), true), outcome("day", "NOT_LOCALIZED", None, None, true)],
        vec![],
    );
    let t = sensloc::eval::report::compare_tables(&a, &b, "sensloc", "colmap");
    assert!(t.contains("| metric | sensloc | colmap | ratio |"), "{t}");
    assert!(t.contains("| recall 0.25 m, 2° (%) | 100.0 | 50.0 | 2.00 |"), "{t}");
    assert!(t.contains("| median t (m) | 0.200 | 0.100 | 2.00 |"), "{t}");
    // A condition only one side has shows dashes, not a division by zero.
    let c = EvalReport::from_outcomes(vec![outcome("night", "LOCALIZED", Some(0.2), Some(1.0), true)], vec![]);
    let t = sensloc::eval::report::compare_tables(&a, &c, "a", "c");
    assert!(t.contains("**night**") && t.contains("| n | - | 1 | - |"), "{t}");
}
