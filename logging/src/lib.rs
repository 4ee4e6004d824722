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

/// An error and its causes on one line, each said once: a cause whose text the line already
/// holds (an error that prints its source in its own message) is not repeated.
pub fn error_line<'a>(
    chain: impl IntoIterator<Item = &'a (dyn std::error::Error + 'static)>,
) -> String {
    let mut line = String::new();
    for cause in chain {
        let text = cause.to_string();
        if line.contains(&text) {
            continue;
        }
        if !line.is_empty() {
            line.push_str(": ");
        }
        line.push_str(&text);
    }
    line
}

#[cfg(test)]
mod tests {
    use super::error_line;

    #[derive(Debug)]
    struct Leaf;
    impl std::fmt::Display for Leaf {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            f.write_str("no peak above background")
        }
    }
    impl std::error::Error for Leaf {}

    /// Says its source in its own message, as `#[error("scan: {0}")]` with `#[from]` does.
    #[derive(Debug)]
    struct Wrapper(Leaf);
    impl std::fmt::Display for Wrapper {
        fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
            write!(f, "scan: {}", self.0)
        }
    }
    impl std::error::Error for Wrapper {
        fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
            Some(&self.0)
        }
    }

    #[test]
    fn each_cause_is_said_once() {
        let e = Wrapper(Leaf);
        let chain: Vec<&(dyn std::error::Error + 'static)> = vec![&e, &e.0];
        assert_eq!(error_line(chain), "scan: no peak above background");
        let leaf = Leaf;
        let context = std::io::Error::other("reading the config");
        let chain: Vec<&(dyn std::error::Error + 'static)> = vec![&context, &leaf];
        assert_eq!(
            error_line(chain),
            "reading the config: no peak above background"
        );
    }
}
