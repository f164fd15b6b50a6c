//! `sensloc bench ...`: commands that print figures.

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Direct 2D-3D matcher: dual-softmax + MNN timing and confidence statistics.
    Matching(crate::matching::bench::MatchingBenchArgs),
    /// Server overhead per route beyond the localizer, and multipart/JSON/gRPC agreement.
    Server(crate::server::bench::ServerBenchArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Matching(a) => crate::matching::bench::run(a),
        BenchCommand::Server(a) => crate::server::bench::run(a),
    }
}
