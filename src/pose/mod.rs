//! Camera models, minimal solvers, robust estimation and refinement.

pub mod camera;
