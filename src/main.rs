//! `poe-calib`: kinematic calibration of robot arms with the product-of-exponentials model.
//! This binary only parses arguments, sets up tracing and dispatches to a verb in `cli/`.

mod alloc_count;
mod cli;
mod iox_log;

#[global_allocator]
static ALLOCATOR: alloc_count::Counting = alloc_count::Counting;

use clap::Parser;
use std::process::ExitCode;

fn main() -> ExitCode {
    alloc_count::tune_malloc();
    iox_log::install();
    let args = cli::Cli::parse();
    // Rust ignores SIGPIPE, so a write to a closed pipe (`poe-calib status | head`) fails and
    // `println!` panics. A verb that prints and ends should end quietly, as Unix tools do; the
    // long-running ones (daemon, link, load) keep the pipe errors their sockets expect.
    #[cfg(unix)]
    if args.ends_quietly_on_a_closed_pipe() {
        // SAFETY: restoring a signal's default disposition before any thread is started.
        unsafe {
            libc::signal(libc::SIGPIPE, libc::SIG_DFL);
        }
    }
    // RUST_LOG filters (POE_CALIB_LOG is an older alias); iceoryx2 logs through tracing too,
    // behind its own gate IOX2_LOG_LEVEL (default warn: its info level dumps configurations).
    let filter = tracing_subscriber::EnvFilter::try_from_env("RUST_LOG")
        .or_else(|_| tracing_subscriber::EnvFilter::try_from_env("POE_CALIB_LOG"))
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("warn"));
    iceoryx2::prelude::set_log_level_from_env_or(iceoryx2::prelude::LogLevel::Warn);
    tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        // Colour only on a terminal: a log file or a pipe gets plain text to grep.
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .init();
    match cli::run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("poe-calib: error: {e:#}");
            ExitCode::from(1)
        }
    }
}
