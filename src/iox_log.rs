//! iceoryx2's log lines through `tracing`: the logger the binary installs before iceoryx2 first
//! logs (iceoryx2 is built with its default console logger, which the Zenoh link carrier needs;
//! see Cargo.toml). Events keep the target of iceoryx2's own tracing logger,
//! `iceoryx2_bb_loggers::tracing`, and its `origin` field, so filters written for it still work.

use iceoryx2_log::{Log, LogLevel};

struct ToTracing;

impl Log for ToTracing {
    fn log(&self, level: LogLevel, origin: std::fmt::Arguments, message: std::fmt::Arguments) {
        const T: &str = "iceoryx2_bb_loggers::tracing";
        // poe-calib configures every node itself (each namespace's prefix and root path), so
        // iceoryx2's default configuration having no file is expected, not worth a warning.
        let level = match level {
            LogLevel::Warn if message.to_string().starts_with("No config file was loaded") => {
                LogLevel::Debug
            }
            l => l,
        };
        match level {
            LogLevel::Trace => tracing::trace!(target: T, origin = %origin, "{}", message),
            LogLevel::Debug => tracing::debug!(target: T, origin = %origin, "{}", message),
            LogLevel::Info => tracing::info!(target: T, origin = %origin, "{}", message),
            LogLevel::Warn => tracing::warn!(target: T, origin = %origin, "{}", message),
            LogLevel::Error | LogLevel::Fatal => {
                tracing::error!(target: T, origin = %origin, "{}", message)
            }
        }
    }
}

static LOGGER: ToTracing = ToTracing;

/// Installs the forwarding logger; call before anything touches iceoryx2.
pub fn install() {
    iceoryx2_log::set_logger(&LOGGER);
}
