//! `sensloc bench ...`: commands that print figures.

#[derive(clap::Subcommand)]
pub enum BenchCommand {
    /// Map load time and resident memory per point (`sensloc map synth` makes a large map).
    MapLoad(crate::cli::map::MapLoadArgs),
}

pub fn run(cmd: BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::MapLoad(a) => crate::cli::map::run_load_bench(a),
    }
}
