//! What every reach binary does first: parse its arguments with the
//! project's exit-code contract (2 for bad usage, 0 for `--help`), and log
//! to stderr in a journald-friendly form (no colours, no timestamps: the
//! journal adds its own; level from `REACH_LOG`, default `info`).

use std::process::ExitCode;

/// Parses `T` from the command line, or returns the exit code to leave with.
pub fn parse_args<T: clap::Parser>() -> Result<T, ExitCode> {
    T::try_parse().map_err(|e| {
        let _ = e.print();
        if e.use_stderr() {
            ExitCode::from(2)
        } else {
            ExitCode::SUCCESS
        }
    })
}

/// Installs the stderr logger.
pub fn init_logging() {
    init_logging_with("info");
}

/// Installs the stderr logger with `default_filter` where `REACH_LOG` is
/// not set (e.g. `info,rustdds=warn` for a process whose libraries are
/// chatty at `info`).
pub fn init_logging_with(default_filter: &str) {
    tracing_subscriber::fmt()
        .with_writer(std::io::stderr)
        .with_ansi(false)
        .without_time()
        .with_target(false)
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_env("REACH_LOG")
                .unwrap_or_else(|_| default_filter.into()),
        )
        .init();
}
