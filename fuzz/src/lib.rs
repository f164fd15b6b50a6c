//! The fuzz harnesses live in `harness.rs` so that `tests/fuzz_regressions.rs` (a plain
//! `cargo test`) replays saved inputs through exactly the same code.
pub mod harness;
