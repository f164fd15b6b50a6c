//! The `sensloc` command line. Each subcommand group lives in `sensloc::cli`.
use clap::Parser;

#[derive(Parser)]
#[command(name = "sensloc", version, about = "Visual localization with mobile sensor priors (SensLoc)")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Subcommand)]
enum Command {
    /// Benchmarks that print figures.
    #[command(subcommand)]
    Bench(sensloc::cli::bench::BenchCommand),
    /// Build, inspect and plot map bundles.
    #[command(subcommand)]
    Map(sensloc::cli::map::MapCommand),
    /// Serve HTTP and gRPC over every map below --maps.
    Serve(sensloc::cli::serve::ServeArgs),
    /// Localize one image, or the demo queries against their ground truth.
    Localize(sensloc::cli::localize::LocalizeArgs),
    /// Recall and timing tables on a queries.jsonl, with ablations, plots and comparisons.
    Eval(sensloc::cli::eval::EvalArgs),
    /// GET a health URL (default http://127.0.0.1:8080/healthz); exit 0 on 2xx. For container HEALTHCHECKs.
    Healthcheck(sensloc::cli::healthcheck::HealthcheckArgs),
}

fn main() -> anyhow::Result<()> {
    sensloc::cli::retain_freed_memory();
    sensloc::cli::init_tracing();
    // A typo in the SIMD cap must not silently run the native kernels.
    sensloc::matching::simd::cap_from_env().map_err(anyhow::Error::msg)?;
    match Cli::parse().command {
        Command::Bench(c) => sensloc::cli::bench::run(c),
        Command::Map(c) => sensloc::cli::map::run(c),
        Command::Serve(a) => sensloc::cli::serve::run(a),
        Command::Localize(a) => sensloc::cli::localize::run(a),
        Command::Eval(a) => sensloc::cli::eval::run(a),
        Command::Healthcheck(a) => sensloc::cli::healthcheck::run(a),
    }
}
