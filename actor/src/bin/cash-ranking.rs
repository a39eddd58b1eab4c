//! `cash-ranking RUN_DIR`: CASH's rollout estimates and the cache's rankings against the true
//! returns, setting by setting (see `cash_actor::ranking`).

use clap::Parser;

fn main() -> std::process::ExitCode {
    let args = cash_actor::ranking::RankingArgs::parse();
    let report = cash_actor::ranking::measure(&args).and_then(|report| {
        if let Some(path) = &args.csv {
            std::fs::write(path, report.csv())
                .map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        if let (Some(path), Some(text)) = (&args.follow_csv, report.follow_csv()) {
            std::fs::write(path, text).map_err(|e| anyhow::anyhow!("{}: {e}", path.display()))?;
        }
        Ok(report)
    });
    match report {
        Ok(report) => {
            print!("{}", report.markdown());
            std::process::ExitCode::SUCCESS
        }
        Err(e) => {
            eprintln!("cash-ranking: {e:#}");
            std::process::ExitCode::FAILURE
        }
    }
}
