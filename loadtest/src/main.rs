//! `sensloc-loadtest`: see `sensloc_loadtest` and `--help`.

use std::io::Write as _;

use clap::Parser as _;
use sensloc_loadtest::cli::{Args, Mode};
use sensloc_loadtest::client::{self, Workload};
use sensloc_loadtest::report::{markdown, ramp_markdown};
use sensloc_loadtest::Generator;

fn main() -> anyhow::Result<()> {
    let args = Args::parse();
    let workload = Workload::from_queries_file(&args.queries, args.limit_queries)?;
    if let Some(path) = &args.write_body {
        std::fs::write(path, &workload.multipart[0])?;
        println!("multipart/form-data; boundary={}", sensloc::client::MULTIPART_BOUNDARY);
        return Ok(());
    }
    let plan = args.plan()?;
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build()?;
    rt.block_on(async move {
        let (tx, rx) = tokio::sync::watch::channel(false);
        // First Ctrl-C: stop sending, print what was measured. Second: exit at once.
        tokio::spawn(async move {
            if tokio::signal::ctrl_c().await.is_ok() {
                eprintln!("interrupted: stopping and printing the summary (Ctrl-C again to quit now)");
                let _ = tx.send(true);
                if tokio::signal::ctrl_c().await.is_ok() {
                    std::process::exit(130);
                }
            }
        });
        let sender = client::connect(&plan.target, workload, plan.options.max_outstanding).await?;
        let g = Generator::new(sender, plan.target.to_string());
        let (md, json, summary) = if let Some(ramp) = &plan.ramp {
            let r = g
                .ramp(ramp, &plan.options, &rx, |step| {
                    eprintln!("step: {}", step.summary_line());
                })
                .await?;
            let summary = format!(
                "capacity {} ({}) → {}",
                r.capacity_rate.map_or("none".into(), |c| format!("{c:.1} q/s")),
                r.stop_reason,
                r.at_capacity.target
            );
            (ramp_markdown(&r), serde_json::to_string_pretty(&r)?, summary)
        } else {
            let r = match args.mode {
                Mode::Open => g.open(args.rate, plan.duration, &plan.options, &rx).await?,
                Mode::Closed => g.closed(args.concurrency, plan.duration, &plan.options, &rx).await?,
            };
            (markdown(&r), serde_json::to_string_pretty(&r)?, r.summary_line())
        };
        println!("{md}");
        std::io::stdout().flush()?;
        eprintln!("{summary}");
        if let Some(path) = &args.json {
            std::fs::write(path, json + "\n")?;
        }
        anyhow::Ok(())
    })
}
