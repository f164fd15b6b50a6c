use clap::Parser;

#[derive(Parser)]
#[command(name = "sensloc", version, about = "Visual localization with mobile sensor priors")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(clap::Subcommand)]
enum Command {}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {}
}
