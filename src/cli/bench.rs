//! `sensloc bench ...`: commands that print figures.

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Direct 2D-3D matcher: dual-softmax + MNN timing and confidence statistics.
    Matching(crate::matching::bench::MatchingBenchArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Matching(a) => crate::matching::bench::run(a),
    }
}
