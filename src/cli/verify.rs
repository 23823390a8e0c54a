//! `poe-calib verify`: an offline check of a daemon's data directory.

use anyhow::Result;
use std::path::PathBuf;

/// Arguments of `verify`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// The daemon's data directory (`serve --data-dir`). Nothing in it is changed, so a running
    /// daemon may hold it.
    #[arg(long)]
    data_dir: PathBuf,
    /// Print the findings as JSON.
    #[arg(long)]
    json: bool,
}

/// Runs `verify`: exits non-zero when anything acknowledged is damaged (the registry, or a log
/// record with valid records after it); a torn tail alone is reported and is not an error.
pub fn run(a: Args) -> Result<()> {
    let v = poe_calib_server::daemon::verify(&a.data_dir)?;
    if a.json {
        let mut j = serde_json::to_value(&v)?;
        j["damaged"] = serde_json::json!(v.damaged());
        super::print_json("poe-calib-verify/1", &j)?;
    } else {
        println!(
            "{}: registry {}{}",
            a.data_dir.display(),
            v.registry,
            if v.registry_backup_ok {
                " (its backup copy is sound)"
            } else {
                ""
            }
        );
        for l in &v.logs {
            println!(
                "  {:<12} {} bytes, {} records, {} damaged stretch(es){}, torn tail {} bytes",
                l.file,
                l.bytes,
                l.records,
                l.corrupt.len(),
                l.corrupt
                    .iter()
                    .map(|[o, n]| format!(" at {o} ({n} bytes)"))
                    .collect::<String>(),
                l.torn_tail
            );
        }
    }
    if v.damaged() {
        anyhow::bail!(
            "{}: damaged; the daemon quarantines damaged records at its next start and keeps the ones after them",
            a.data_dir.display()
        );
    }
    Ok(())
}
