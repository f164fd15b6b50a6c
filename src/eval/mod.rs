//! Evaluation on `queries.jsonl` files: parsing, the harness, recall and the paper's tables,
//! retrieval R@k/P@k, ablations and the ground-truth retrieval oracle, CDF plots and a low-light
//! degradation.

pub mod ablate;
pub mod degrade;
pub mod demo;
pub mod metrics;
pub mod night;
pub mod plot;
pub mod queries;
pub mod report;
pub mod retrieval;
pub mod risk;
pub mod run;
pub mod sequence;
pub mod vio;

pub use metrics::{ConditionSummary, EvalReport, LineError, QueryOutcome, THRESHOLDS};
pub use queries::{drop_sensors, pose_error, read_queries, Query, QueryRecord};
pub use run::{evaluate, EvalOptions, EvalRun};
