//! Evaluation on `queries.jsonl` files: parsing, pose errors, recall.

pub mod queries;

pub use queries::{drop_sensors, pose_error, read_queries, Query, QueryRecord};
