//! `sensloc bench ...`: commands that print figures.

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Server overhead per route beyond the localizer, and multipart/JSON/gRPC agreement.
    Server(crate::server::bench::ServerBenchArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Server(a) => crate::server::bench::run(a),
    }
}
