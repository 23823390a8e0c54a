//! `poe-calib builtin`: list the built-in models or write one to a file.

use anyhow::{Context, Result};
use poe_calib_proto::{builtin as models, formats};
use std::path::PathBuf;

/// Arguments of `builtin`.
#[derive(clap::Args, Debug)]
pub struct Args {
    /// Built-in model to print or write; without it, list them all.
    name: Option<String>,
    /// Write the model here instead of printing it.
    #[arg(long)]
    out: Option<PathBuf>,
    /// List as JSON (with NAME: the model itself is JSON already).
    #[arg(long)]
    json: bool,
}

pub fn run(a: Args) -> Result<()> {
    let Some(name) = a.name else {
        if a.json {
            let list: Vec<_> = models::BUILTINS
                .iter()
                .map(|(n, d)| serde_json::json!({"name": n, "description": d}))
                .collect();
            super::print_json("poe-calib-builtins/1", &serde_json::json!({"models": list}))?;
        } else {
            for (n, d) in models::BUILTINS {
                println!("{n:<18} {d}");
            }
        }
        return Ok(());
    };
    let m = super::load_model(&name).context("poe-calib builtin")?;
    let text = formats::model_to_json(&m);
    match a.out {
        Some(p) => super::write_file(&p, &text),
        None => {
            print!("{text}");
            Ok(())
        }
    }
}
