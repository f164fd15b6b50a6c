//! `sensloc-loadtest`: a load generator for `sensloc serve` that measures latency from each
//! request's *scheduled* send time (wrk2's rule), so that a slow server cannot hide its queueing
//! delay by slowing the generator down (coordinated omission).
//!
//! - [`schedule`]: the open-loop timetable and the ramp's rate steps;
//! - [`client`]: one request over HTTP multipart or gRPC `Localize`, classified by status;
//! - [`run`]: the open loop, the closed loop and the ramp;
//! - [`stats`]: HdrHistogram recording; [`report`]: the Markdown and JSON output;
//! - [`cli`]: flags, hard caps and the loopback check.

pub mod cli;
pub mod client;
pub mod report;
pub mod run;
pub mod schedule;
pub mod stats;

pub use client::{Outcome, Sender, StatusClass, Target, Workload};
pub use report::{RampReport, Report};
pub use run::{Generator, RunOptions};
