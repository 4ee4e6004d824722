//! The one logging set-up of bloodscan's command-line programs (server, agent, demo): `tracing`
//! events to stderr, filtered by `RUST_LOG` or else by the program's default, coloured only on a
//! terminal, so stdout stays for what a program prints for people and scripts.

/// Installs the subscriber; `default_filter` (e.g. `"info"`) applies when `RUST_LOG` is unset or
/// unreadable. A second call in one process keeps the first subscriber.
pub fn init(default_filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_from_default_env()
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(default_filter));
    let _ = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_writer(std::io::stderr)
        .with_ansi(std::io::IsTerminal::is_terminal(&std::io::stderr()))
        .try_init();
}
