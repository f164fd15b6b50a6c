#![no_main]
//! See `sensloc_fuzz::harness::proto_request` (fuzz/src/harness.rs) for what this target checks.
libfuzzer_sys::fuzz_target!(|data: &[u8]| sensloc_fuzz::harness::proto_request(data));
