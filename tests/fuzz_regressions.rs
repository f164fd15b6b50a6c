//! Replays the fuzz targets' saved inputs under plain `cargo test`, through the same harness
//! functions the fuzz targets run (`fuzz/src/harness.rs`): every crash input in
//! `fuzz/regressions/<target>/` and every file of the committed corpora `fuzz/corpus/<target>/`.
//! A harness panics on a library panic, a broken invariant or an internal error for bad input,
//! so a fixed crash that comes back fails here without cargo-fuzz or a nightly toolchain.

#[path = "../fuzz/src/harness.rs"]
#[allow(dead_code)]
mod harness;

use std::path::{Path, PathBuf};

fn inputs(kind: &str, target: &str) -> Vec<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz").join(kind).join(target);
    let Ok(rd) = std::fs::read_dir(&dir) else { return Vec::new() };
    let mut v: Vec<PathBuf> = rd.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
    v.sort();
    v
}

fn replay(target: &str, run: fn(&[u8])) -> usize {
    let mut n = 0;
    for kind in ["regressions", "corpus"] {
        for path in inputs(kind, target) {
            let data = std::fs::read(&path).unwrap();
            let r = std::panic::catch_unwind(|| run(&data));
            assert!(r.is_ok(), "{target}: {} fails again", path.display());
            n += 1;
        }
    }
    n
}

macro_rules! replay_test {
    ($name:ident) => {
        #[test]
        fn $name() {
            let n = replay(stringify!($name), harness::$name);
            assert!(n > 0, "no saved inputs for {}", stringify!($name));
        }
    };
}

replay_test!(image);
replay_test!(metadata_json);
replay_test!(proto_request);
replay_test!(multipart);
replay_test!(colmap);
replay_test!(bundle);

#[test]
fn split_parts_always_gives_n_parts() {
    let s = harness::PART_SEPARATOR;
    let joined = [b"a".as_slice(), s, b"bc", s, b"", s, b"d"].concat();
    assert_eq!(harness::split_parts(&joined, 4), vec![b"a".as_slice(), b"bc", b"", b"d"]);
    assert_eq!(harness::split_parts(b"xyz", 3), vec![b"xyz".as_slice(), b"", b""]);
    assert_eq!(harness::split_parts(&joined, 2)[1].len(), joined.len() - 1 - s.len());
}

/// proto_request, 10-minute run: a finite but huge `gps.horizontal_accuracy_m` (1.7e260 here)
/// passed validation and made the retrieval radius max(τ_t, 3σ) infinite. Now a typed error.
#[test]
fn huge_gps_accuracy_is_refused_by_name() {
    use prost::Message as _;
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("fuzz/regressions/proto_request/huge_horizontal_accuracy_radius_inf");
    let req = sensloc::server::proto::v1::LocalizeRequest::decode(std::fs::read(path).unwrap().as_slice()).unwrap();
    let (_, meta) = sensloc::server::convert::proto_request(req).unwrap();
    let e = sensloc::sensor::validate(&meta).unwrap_err();
    assert_eq!(e.field, "gps.horizontal_accuracy_m", "{e}");
    assert!(e.allowed.contains("<= 1000000"), "{e}");
}
