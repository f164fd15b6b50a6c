//! The demo queries on every SIMD path this CPU can run (the cap lowers what an AVX-512 machine
//! uses to what an AVX2-only or a baseline CPU has), so that the portable paths users run are
//! tested end to end, not only kernel by kernel. One test: the cap is process-wide.

use sensloc::eval::ablate::Ablation;
use sensloc::eval::demo::run_queries;
use sensloc::eval::read_queries;
use sensloc::localizer::{Localizer, LocalizerConfig, Status};
use sensloc::matching::simd::{self, Cap};

const MAP: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/lund");
const QUERIES: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/maps/lund/queries/queries.jsonl");

#[test]
fn demo_queries_localize_on_every_simd_path() {
    let loc = Localizer::from_maps_dir(MAP.as_ref(), LocalizerConfig::default()).expect("demo map loads");
    let (queries, bad) = read_queries(QUERIES.as_ref()).unwrap();
    assert!(bad.is_empty(), "{bad:?}");
    let mut native: Vec<(usize, usize)> = Vec::new();
    for cap in [Cap::Native, Cap::Avx2Vnni, Cap::Avx2, Cap::Baseline] {
        simd::set_cap(cap);
        let isa = simd::isa();
        let rows = run_queries(&loc, &queries, &Ablation::default()).unwrap();
        for (k, r) in rows.iter().enumerate() {
            let (t, rot) = r.errors.unwrap_or((f64::INFINITY, f64::INFINITY));
            eprintln!("cap {} ({}): {} t={t:.3} m r={rot:.2}° {} / {}", cap.name(), isa.describe(), r.id, r.inliers, r.matches);
            assert!(r.status == Status::Localized && t <= 0.5 && rot <= 2.0, "cap {} ({}): {} → {:?} t={t:.3} m r={rot:.2}°", cap.name(), isa.describe(), r.id, r.status);
            // The products differ in rounding only, and the decisions are taken on exact values:
            // the same matches give the same inliers, to a few near-ties.
            if cap == Cap::Native {
                native.push((r.inliers, r.matches));
            } else {
                let (ni, nm) = native[k];
                let close = |a: usize, b: usize| a.abs_diff(b) <= 3.max(b / 50);
                assert!(close(r.inliers, ni) && close(r.matches, nm), "cap {}: {} gave {} / {} against native {ni} / {nm}", cap.name(), r.id, r.inliers, r.matches);
            }
        }
    }
    simd::set_cap(Cap::Native);
}
