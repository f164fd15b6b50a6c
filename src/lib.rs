//! sensloc: visual localization with mobile sensor priors (SensLoc, CVPR 2023).
//!
//! The modules follow the pipeline, one stage each:
//! request → `sensor` prior → `retrieval` → `matching` → `pose` → (`fusion` over a sequence) → response.

pub mod cli;
pub mod client;
pub mod draw;
pub mod eval;
pub mod features;
pub mod fusion;
pub mod geodesy;
pub mod localizer;
pub mod map;
pub mod matching;
pub mod pose;
pub mod retrieval;
pub mod sensor;
pub mod stats;
pub mod server;
