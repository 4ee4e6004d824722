//! `bloodscan-server`: serve the API, or administer users and microscopes in the data directory.

use std::io::BufRead;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::sync::Arc;

use anyhow::{Context, bail};
use bloodscan_server::accounts::AccountStore;
use bloodscan_server::clock::SystemClock;
use bloodscan_server::jobs::JobStore;
use bloodscan_server::jobs::{Queue, QueueConfig};
use bloodscan_server::storage::objects::S3Config;
use bloodscan_server::storage::postgres::{self, PgConfig, PostgresAccountStore, PostgresJobStore};
use bloodscan_server::storage::sqlite::{Db, SqliteAccountStore, SqliteJobStore};
use bloodscan_server::{BlobsConfig, DatabaseConfig, ServerConfig, admin};
use clap::{Parser, Subcommand};
use serde::Deserialize;

/// The bloodscan server: job queue, agent API and image storage.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// Directory holding the SQLite database (bloodscan.sqlite3) and the images (blobs/).
    #[arg(long, global = true, env = "BLOODSCAN_DATA_DIR")]
    data_dir: Option<PathBuf>,
    /// Keep the queue, users and microscopes in PostgreSQL (`postgres://user:pass@host/db`),
    /// which several servers may share, instead of SQLite in the data directory.
    #[arg(
        long,
        global = true,
        env = "BLOODSCAN_DATABASE_URL",
        hide_env_values = true
    )]
    database_url: Option<String>,
    /// The PostgreSQL schema to keep bloodscan's tables in (created if missing), when not the
    /// database's default; lets one database hold several deployments.
    #[arg(long, global = true, env = "BLOODSCAN_DATABASE_SCHEMA")]
    database_schema: Option<String>,
    /// PostgreSQL connections this server opens at most [default: 16]. PostgreSQL serves
    /// most with a few active connections per core: keep replicas × pool near 2–4 × its cores.
    #[arg(long, global = true, env = "BLOODSCAN_DATABASE_POOL", value_parser = clap::value_parser!(u32).range(1..))]
    database_pool: Option<u32>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the API until SIGINT or SIGTERM.
    Serve(Box<ServeArgs>),
    /// Manage clinics.
    #[command(subcommand)]
    Clinic(ClinicCommand),
    /// Manage people and their roles.
    #[command(subcommand)]
    User(UserCommand),
    /// Manage microscopes.
    #[command(subcommand)]
    Microscope(MicroscopeCommand),
}

#[derive(Debug, clap::Args)]
struct ServeArgs {
    /// A TOML file with any of: data_dir, listen, lease_s, max_attempts, max_run_min, blob_limit_mb,
    /// secure_cookies, trusted_proxies, max_connections, max_connections_per_address,
    /// body_min_rate, body_timeout_s, sweep_retention_days, derived_jobs, derived_memory_mb,
    /// metrics_token, metrics_clinics, blobs, s3_endpoint, s3_region, database_url, database_schema,
    /// database_pool.
    /// Flags and environment variables override it.
    #[arg(long, env = "BLOODSCAN_CONFIG")]
    config: Option<PathBuf>,
    /// Address to listen on [default: 127.0.0.1:8080].
    #[arg(long, env = "BLOODSCAN_LISTEN", value_parser = parse_listen)]
    listen: Option<SocketAddr>,
    /// A lease lasts this long without a heartbeat, s [default: 60].
    #[arg(long, env = "BLOODSCAN_LEASE_S")]
    lease_s: Option<u32>,
    /// Failed attempts before a job fails (restarts do not count) [default: 5].
    #[arg(long, env = "BLOODSCAN_MAX_ATTEMPTS")]
    max_attempts: Option<u32>,
    /// Hard cap on a job's running time, minutes [default: 240].
    #[arg(long, env = "BLOODSCAN_MAX_RUN_MIN")]
    max_run_min: Option<u32>,
    /// Largest image accepted, MiB [default: 32].
    #[arg(long, env = "BLOODSCAN_BLOB_LIMIT_MB")]
    blob_limit_mb: Option<u32>,
    /// Mark the web session cookies Secure: set it when a TLS proxy serves the pages.
    #[arg(long, env = "BLOODSCAN_SECURE_COOKIES")]
    secure_cookies: bool,
    /// A reverse proxy's address whose X-Forwarded-For names the client (repeatable; set it
    /// to the TLS proxy's, or every client counts as the proxy for the login limit).
    #[arg(
        long = "trusted-proxy",
        env = "BLOODSCAN_TRUSTED_PROXIES",
        value_delimiter = ','
    )]
    trusted_proxies: Vec<std::net::IpAddr>,
    /// Open connections at most (also kept under the descriptor limit) [default: 4096].
    #[arg(long, env = "BLOODSCAN_MAX_CONNECTIONS")]
    max_connections: Option<usize>,
    /// Open connections one client address may hold (trusted proxies are exempt) [default: 256].
    #[arg(long, env = "BLOODSCAN_MAX_CONNECTIONS_PER_ADDRESS")]
    max_connections_per_address: Option<usize>,
    /// Slowest average rate a request body may arrive at after its first 10 s, bytes/s
    /// [default: 1024].
    #[arg(long, env = "BLOODSCAN_BODY_MIN_RATE")]
    body_min_rate: Option<u32>,
    /// Longest any request body may take, s [default: 600].
    #[arg(long, env = "BLOODSCAN_BODY_TIMEOUT_S")]
    body_timeout_s: Option<u32>,
    /// Days an orphan image stays in the store's trash before it is deleted [default: 14].
    #[arg(long, env = "BLOODSCAN_SWEEP_RETENTION_DAYS")]
    sweep_retention_days: Option<u32>,
    /// Slides, thumbnails and recordings made at once [default: 2].
    #[arg(long, env = "BLOODSCAN_DERIVED_JOBS")]
    derived_jobs: Option<usize>,
    /// Memory those may use together, MiB [default: 768].
    #[arg(long, env = "BLOODSCAN_DERIVED_MEMORY_MB")]
    derived_memory_mb: Option<u64>,
    /// `/metrics` answers only `Authorization: Bearer TOKEN` (Prometheus's `authorization`
    /// setting); open when unset.
    #[arg(long, env = "BLOODSCAN_METRICS_TOKEN", hide_env_values = true)]
    metrics_token: Option<String>,
    /// Clinics `/metrics` labels by name, the first made; later ones count as `other`
    /// [default: 20].
    #[arg(long, env = "BLOODSCAN_METRICS_CLINICS", value_parser = clap::value_parser!(u32).range(0..=1000))]
    metrics_clinics: Option<u32>,
    /// Keep images in an S3-compatible bucket, `s3://BUCKET/PREFIX`, instead of the data
    /// directory; credentials come from AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY.
    #[arg(long, env = "BLOODSCAN_BLOBS")]
    blobs: Option<String>,
    /// The S3 service's URL when it is not AWS (MinIO, Ceph, Garage…).
    #[arg(long, env = "BLOODSCAN_S3_ENDPOINT")]
    s3_endpoint: Option<String>,
    /// The bucket's region [default: AWS_REGION, else us-east-1].
    #[arg(long, env = "BLOODSCAN_S3_REGION")]
    s3_region: Option<String>,
}

/// An address to listen on, with the fix named for a host name (`localhost:8080`): a socket is
/// bound to an address, and `localhost` may be IPv4 or IPv6.
fn parse_listen(s: &str) -> Result<SocketAddr, String> {
    s.parse().map_err(|_| match s.rsplit_once(':') {
        Some((host, port)) if host.eq_ignore_ascii_case("localhost") => {
            format!("`{s}` names a host; listen on an address: 127.0.0.1:{port} (or [::1]:{port})")
        }
        Some((_, port)) if port.parse::<u16>().is_ok() => format!(
            "`{s}`: listen on an IP address and port, e.g. 127.0.0.1:{port} or 0.0.0.0:{port}"
        ),
        _ => format!("`{s}`: an IP address and port, e.g. 127.0.0.1:8080"),
    })
}

/// The config file's `listen`, read as [`parse_listen`] reads the flag.
fn listen_from_file<'de, D: serde::Deserializer<'de>>(
    d: D,
) -> Result<Option<SocketAddr>, D::Error> {
    let text = Option::<String>::deserialize(d)?;
    text.map(|t| parse_listen(&t).map_err(serde::de::Error::custom))
        .transpose()
}

/// The config file: the same settings as the flags.
#[derive(Debug, Default, Deserialize)]
#[serde(deny_unknown_fields)]
struct ConfigFile {
    data_dir: Option<PathBuf>,
    #[serde(default, deserialize_with = "listen_from_file")]
    listen: Option<SocketAddr>,
    lease_s: Option<u32>,
    max_attempts: Option<u32>,
    max_run_min: Option<u32>,
    blob_limit_mb: Option<u32>,
    secure_cookies: Option<bool>,
    trusted_proxies: Option<Vec<std::net::IpAddr>>,
    max_connections: Option<usize>,
    max_connections_per_address: Option<usize>,
    body_min_rate: Option<u32>,
    body_timeout_s: Option<u32>,
    sweep_retention_days: Option<u32>,
    derived_jobs: Option<usize>,
    derived_memory_mb: Option<u64>,
    metrics_token: Option<String>,
    metrics_clinics: Option<u32>,
    blobs: Option<String>,
    s3_endpoint: Option<String>,
    s3_region: Option<String>,
    database_url: Option<String>,
    database_schema: Option<String>,
    database_pool: Option<u32>,
}

#[derive(Debug, Subcommand)]
enum ClinicCommand {
    /// Add a clinic: its microscopes, scans and people are its own.
    Add {
        /// Its name: 1–64 of A-Z a-z 0-9 . _ -
        name: String,
    },
    /// List clinics with their microscopes, people and scans.
    List,
    /// Rename a clinic; its scans, microscopes and people stay with it.
    Rename {
        /// Its current name.
        name: String,
        /// Its new name.
        new_name: String,
    },
}

#[derive(Debug, Subcommand)]
enum UserCommand {
    /// Add a user; the password is read from the first line of standard input.
    Add {
        /// Login name.
        name: String,
        /// In a clinic: coordinator (submits, cancels, rescans) or reviewer (reads, marks);
        /// everywhere: admin (everything) or programme (every clinic's figures, no samples).
        #[arg(long)]
        role: String,
        /// The clinic of a coordinator or reviewer (may be left out while there is one).
        #[arg(long)]
        clinic: Option<String>,
    },
    /// Grant a role: in a clinic (`--clinic C --role coordinator|reviewer`, replacing the one
    /// held there) or everywhere (`--role admin|programme`).
    Grant {
        /// Login name.
        name: String,
        /// coordinator, reviewer, admin or programme.
        #[arg(long)]
        role: String,
        /// The clinic of a coordinator or reviewer role (may be left out while there is one).
        #[arg(long)]
        clinic: Option<String>,
    },
    /// Revoke a role: the one held in a clinic (`--clinic C`) or the global one (`--role
    /// admin|programme`); a user left with no role is logged out everywhere.
    Revoke {
        /// Login name.
        name: String,
        /// The clinic whose role to revoke.
        #[arg(long, conflicts_with = "role")]
        clinic: Option<String>,
        /// The global role to revoke: admin or programme.
        #[arg(long)]
        role: Option<String>,
    },
    /// End every session of a user now (a leaked token, a person leaving).
    Logout {
        /// Login name.
        name: String,
    },
    /// Lift the lock that failed logins in a row put on a user's account.
    Unlock {
        /// Login name.
        name: String,
    },
}

#[derive(Debug, Subcommand)]
enum MicroscopeCommand {
    /// Register a microscope in a clinic and print its one-time enrolment code.
    Add {
        /// Its name: 1–64 of A-Z a-z 0-9 . _ -
        name: String,
        /// Its clinic (may be left out while there is one).
        #[arg(long)]
        clinic: Option<String>,
    },
    /// List microscopes with clinic, status, objective and last contact.
    List,
    /// Move a microscope to another clinic; a scan it is running finishes under its own.
    Move {
        /// Its name.
        name: String,
        /// The clinic it now serves.
        #[arg(long)]
        clinic: String,
    },
    /// Revoke a microscope's token; any job it holds goes back in the queue.
    Revoke {
        /// Its name.
        name: String,
    },
}

fn main() -> ExitCode {
    bloodscan_logging::init("info");
    let cli = Cli::parse();
    let runtime = match tokio::runtime::Runtime::new() {
        Ok(r) => r,
        Err(e) => {
            eprintln!("bloodscan-server: starting the runtime: {e}");
            return ExitCode::FAILURE;
        }
    };
    match runtime.block_on(run(cli)) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!(
                "bloodscan-server: {}",
                bloodscan_logging::error_line(e.chain())
            );
            ExitCode::FAILURE
        }
    }
}

fn data_dir(cli: Option<PathBuf>, file: Option<PathBuf>) -> PathBuf {
    cli.or(file).unwrap_or_else(|| PathBuf::from("./data"))
}

/// The stores the admin subcommands work on: PostgreSQL when a URL is given, else the data
/// directory's SQLite.
async fn open_stores(
    dir: &Path,
    database: Option<PgConfig>,
) -> anyhow::Result<(Arc<dyn AccountStore>, Arc<dyn JobStore>)> {
    if let Some(database) = database {
        let pool = postgres::open(&database).await?;
        return Ok((
            Arc::new(PostgresAccountStore::new(pool.clone())),
            Arc::new(PostgresJobStore::new(pool)),
        ));
    }
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    let db = Db::open(dir)
        .await
        .with_context(|| format!("opening the database in {}", dir.display()))?;
    Ok((
        Arc::new(SqliteAccountStore::new(db.clone())),
        Arc::new(SqliteJobStore::new(db)),
    ))
}

async fn run(cli: Cli) -> anyhow::Result<()> {
    let clock = SystemClock;
    let database = pg_config(cli.database_url, cli.database_schema, cli.database_pool);
    let stores = || open_stores_for(&cli.data_dir, database.clone());
    match cli.command {
        Command::Serve(args) => serve(cli.data_dir, database, cli.database_pool, *args).await,
        Command::Clinic(command) => {
            clinic_command(command, stores().await?.0.as_ref(), &clock).await
        }
        Command::User(UserCommand::Add { name, role, clinic }) => {
            let parsed = admin::parse_role(&role).map_err(|e| anyhow::anyhow!("--{e}"))?;
            let roles = match parsed {
                Ok(clinic_role) => admin::NewRoles {
                    clinic: clinic.as_deref(),
                    role: Some(clinic_role),
                    global: None,
                },
                Err(global) if clinic.is_none() => admin::NewRoles {
                    global: Some(global),
                    ..Default::default()
                },
                Err(global) => bail!(
                    "--role {}: a role in every clinic takes no --clinic",
                    global.as_str()
                ),
            };
            let mut password = String::new();
            std::io::stdin()
                .lock()
                .read_line(&mut password)
                .context("reading the password from standard input")?;
            let password = password.trim_end_matches(['\r', '\n']);
            if password.is_empty() {
                bail!(
                    "no password on standard input: pipe one in, e.g. `echo 'a long password' | bloodscan-server user add {name} --role {role}`"
                );
            }
            let (accounts, _) = stores().await?;
            admin::add_user(accounts.as_ref(), &clock, &name, roles, password).await?;
            let roles = admin::user_roles(accounts.as_ref(), &name).await?;
            println!("added {name}: {}", roles_line(&roles));
            Ok(())
        }
        Command::User(UserCommand::Grant { name, role, clinic }) => {
            let (accounts, _) = stores().await?;
            let roles = match admin::parse_role(&role).map_err(|e| anyhow::anyhow!("--{e}"))? {
                Ok(clinic_role) => {
                    let (_, clinic) = admin::clinic(accounts.as_ref(), clinic.as_deref()).await?;
                    admin::set_clinic_role(accounts.as_ref(), &name, &clinic, Some(clinic_role))
                        .await?
                }
                Err(global) if clinic.is_none() => {
                    admin::set_global_role(accounts.as_ref(), &name, Some(global)).await?
                }
                Err(global) => bail!(
                    "--role {}: a role in every clinic takes no --clinic",
                    global.as_str()
                ),
            };
            println!("{name}: {}", roles_line(&roles));
            Ok(())
        }
        Command::User(UserCommand::Revoke { name, clinic, role }) => {
            let (accounts, _) = stores().await?;
            let roles = match (clinic, role) {
                (Some(clinic), _) => {
                    admin::set_clinic_role(accounts.as_ref(), &name, &clinic, None).await?
                }
                (None, Some(role)) => {
                    match admin::parse_role(&role).map_err(|e| anyhow::anyhow!("--{e}"))? {
                        Err(_) => admin::set_global_role(accounts.as_ref(), &name, None).await?,
                        Ok(_) => bail!(
                            "--role {role}: a clinic role is revoked with --clinic C (the role held there)"
                        ),
                    }
                }
                (None, None) => bail!(
                    "name the role to revoke: --clinic C (the role held there) or --role admin|programme; `user logout {name}` ends their sessions"
                ),
            };
            println!("{name}: {}", roles_line(&roles));
            if roles.sessions_ended > 0 {
                println!("no role left: ended {} session(s)", roles.sessions_ended);
            }
            Ok(())
        }
        Command::User(UserCommand::Logout { name }) => {
            let (accounts, _) = stores().await?;
            let revoked = bloodscan_server::auth::revoke_sessions(accounts.as_ref(), &name).await?;
            println!("ended {revoked} session(s) of {name}");
            Ok(())
        }
        Command::User(UserCommand::Unlock { name }) => {
            let (accounts, _) = stores().await?;
            if !accounts.unlock_user(&name).await? {
                bail!("no user named {name}");
            }
            println!("unlocked {name}");
            Ok(())
        }
        Command::Microscope(MicroscopeCommand::Add { name, clinic }) => {
            let (accounts, _) = stores().await?;
            let enrolment =
                admin::add_microscope(accounts.as_ref(), &clock, &name, clinic.as_deref()).await?;
            println!("{}", enrolment.enrolment_code);
            eprintln!("enrolment code for {name}: it works once; put it in the agent's config");
            Ok(())
        }
        Command::Microscope(MicroscopeCommand::List) => {
            let (accounts, _) = stores().await?;
            let now_ms = bloodscan_server::clock::WallClock::now_ms(&clock);
            println!("name\tclinic\tstatus\tobjective\tagent_version\tlast_seen");
            for m in admin::microscopes(accounts.as_ref()).await? {
                println!(
                    "{}\t{}\t{}\t{}\t{}\t{}",
                    m.name,
                    m.clinic,
                    m.status,
                    m.capabilities.map(|c| c.objective).unwrap_or_default(),
                    m.agent_version.unwrap_or_default(),
                    m.last_seen_ms
                        .map(|t| last_seen(now_ms, t))
                        .unwrap_or_else(|| "never".into())
                );
            }
            Ok(())
        }
        Command::Microscope(MicroscopeCommand::Move { name, clinic }) => {
            let (accounts, store) = stores().await?;
            let (clinic_id, _) = admin::clinic(accounts.as_ref(), Some(&clinic)).await?;
            let queue = Queue::new(store, Arc::new(clock), QueueConfig::default());
            let moved = queue.move_microscope(&name, clinic_id).await?;
            println!("moved {name} from {} to {}", moved.from, moved.to);
            if let Some(job) = moved.running_job {
                println!("its running scan {job} finishes under {}", moved.from);
            }
            Ok(())
        }
        Command::Microscope(MicroscopeCommand::Revoke { name }) => {
            let (_, store) = stores().await?;
            // The same rule as the API's revocation; a running server's claimers notice on
            // their next poll.
            let queue = Queue::new(store, Arc::new(clock), QueueConfig::default());
            queue.revoke(&name).await?;
            println!("revoked {name}");
            Ok(())
        }
    }
}

/// The clinic subcommands.
async fn clinic_command(
    command: ClinicCommand,
    accounts: &dyn AccountStore,
    clock: &SystemClock,
) -> anyhow::Result<()> {
    match command {
        ClinicCommand::Add { name } => {
            admin::add_clinic(accounts, clock, &name).await?;
            println!("added clinic {name}");
        }
        ClinicCommand::List => {
            println!("name\tmicroscopes\tpeople\tscans");
            for c in admin::clinics(accounts).await? {
                println!("{}\t{}\t{}\t{}", c.name, c.microscopes, c.people, c.jobs);
            }
        }
        ClinicCommand::Rename { name, new_name } => {
            admin::rename_clinic(accounts, &name, &new_name).await?;
            println!("renamed clinic {name} to {new_name}");
        }
    }
    Ok(())
}

/// A user's roles in one line: `admin; coordinator in kisumu, reviewer in lodwar`.
fn roles_line(roles: &bloodscan_protocol::clinics::UserRoles) -> String {
    let clinics: Vec<String> = roles
        .clinics
        .iter()
        .map(|m| format!("{} in {}", m.role.as_str(), m.clinic))
        .collect();
    match (roles.global_role, clinics.is_empty()) {
        (None, true) => "no role".to_owned(),
        (None, false) => clinics.join(", "),
        (Some(g), true) => g.as_str().to_owned(),
        (Some(g), false) => format!("{}; {}", g.as_str(), clinics.join(", ")),
    }
}

/// When a microscope was last heard from, for people: UTC time and how long ago.
fn last_seen(now_ms: i64, then_ms: i64) -> String {
    let at = u64::try_from(then_ms)
        .ok()
        .map(|ms| std::time::UNIX_EPOCH + std::time::Duration::from_millis(ms))
        .map(httpdate::fmt_http_date)
        .unwrap_or_default();
    format!("{at} ({})", bloodscan_server::clock::ago(now_ms, then_ms))
}

/// [`open_stores`] for the command line's data directory and URL.
async fn open_stores_for(
    data_dir_flag: &Option<PathBuf>,
    database: Option<PgConfig>,
) -> anyhow::Result<(Arc<dyn AccountStore>, Arc<dyn JobStore>)> {
    open_stores(&data_dir(data_dir_flag.clone(), None), database).await
}

/// The PostgreSQL database a URL (and a schema) names, if any.
fn pg_config(url: Option<String>, schema: Option<String>, pool: Option<u32>) -> Option<PgConfig> {
    url.map(|url| {
        let defaults = PgConfig::new(&url);
        PgConfig {
            schema,
            max_connections: pool.unwrap_or(defaults.max_connections),
            ..defaults
        }
    })
}

async fn serve(
    cli_data_dir: Option<PathBuf>,
    database: Option<PgConfig>,
    pool: Option<u32>,
    args: ServeArgs,
) -> anyhow::Result<()> {
    let file: ConfigFile = match &args.config {
        Some(path) => {
            let text = std::fs::read_to_string(path)
                .with_context(|| format!("reading {}", path.display()))?;
            toml::from_str(&text).with_context(|| format!("parsing {}", path.display()))?
        }
        None => ConfigFile::default(),
    };
    let mut config = ServerConfig::new(data_dir(cli_data_dir, file.data_dir));
    if let Some(listen) = args.listen.or(file.listen) {
        config.listen = listen;
    }
    if let Some(s) = args.lease_s.or(file.lease_s) {
        if s < 5 {
            bail!("lease_s {s}: use at least 5 s");
        }
        config.queue.lease_ms = i64::from(s) * 1000;
    }
    if let Some(n) = args.max_attempts.or(file.max_attempts) {
        if n == 0 {
            bail!("max_attempts must be at least 1");
        }
        config.queue.max_attempts = n;
    }
    if let Some(min) = args.max_run_min.or(file.max_run_min) {
        config.queue.max_run_ms = i64::from(min) * 60_000;
    }
    if let Some(mb) = args.blob_limit_mb.or(file.blob_limit_mb) {
        config.blob_limit_bytes = u64::from(mb) * 1024 * 1024;
    }
    config.secure_cookies = args.secure_cookies || file.secure_cookies.unwrap_or(false);
    if let Some(n) = args.max_connections.or(file.max_connections) {
        if n == 0 {
            bail!("max_connections must be at least 1");
        }
        config.connections.max_connections = n;
    }
    if let Some(n) = args
        .max_connections_per_address
        .or(file.max_connections_per_address)
    {
        if n == 0 {
            bail!("max_connections_per_address must be at least 1");
        }
        config.connections.max_per_address = n;
    }
    if let Some(rate) = args.body_min_rate.or(file.body_min_rate) {
        if rate == 0 {
            bail!("body_min_rate must be at least 1 byte/s");
        }
        config.connections.body.min_bytes_per_s = f64::from(rate);
    }
    if let Some(s) = args.body_timeout_s.or(file.body_timeout_s) {
        if s < 10 {
            bail!("body_timeout_s {s}: use at least 10 s");
        }
        config.connections.body.deadline = std::time::Duration::from_secs(u64::from(s));
    }
    if let Some(days) = args.sweep_retention_days.or(file.sweep_retention_days) {
        config.sweep.retention = std::time::Duration::from_secs(u64::from(days) * 86_400);
    }
    if let Some(n) = args.derived_jobs.or(file.derived_jobs) {
        if n == 0 {
            bail!("derived_jobs must be at least 1");
        }
        config.derived.jobs = n;
    }
    if let Some(mb) = args.derived_memory_mb.or(file.derived_memory_mb) {
        if mb < 64 {
            bail!("derived_memory_mb {mb}: use at least 64 MiB");
        }
        config.derived.memory_bytes = mb * 1024 * 1024;
    }
    config.metrics_token = args.metrics_token.or(file.metrics_token);
    if let Some(n) = args.metrics_clinics.or(file.metrics_clinics) {
        if n > 1000 {
            bail!("metrics_clinics {n}: use at most 1000 (each clinic adds a few dozen series)");
        }
        config.metrics_clinics = n as usize;
    }
    if config
        .metrics_token
        .as_deref()
        .is_some_and(|t| t.len() < 16)
    {
        bail!("metrics_token must be at least 16 characters");
    }
    config.trusted_proxies = if args.trusted_proxies.is_empty() {
        file.trusted_proxies.unwrap_or_default()
    } else {
        args.trusted_proxies
    };
    if let Some(url) = args.blobs.or(file.blobs) {
        let mut s3 = S3Config::from_url(&url).map_err(|e| anyhow::anyhow!("blobs: {e}"))?;
        s3.endpoint = args.s3_endpoint.or(file.s3_endpoint);
        s3.region = args.s3_region.or(file.s3_region);
        config.blobs = BlobsConfig::S3(s3);
    }
    let from_file = || pg_config(file.database_url.clone(), None, None);
    if let Some(mut database) = database.or_else(from_file) {
        database.schema = database.schema.or(file.database_schema);
        if let Some(pool) = pool.or(file.database_pool) {
            if pool == 0 {
                bail!("database_pool: 0 connections; give at least 1");
            }
            database.max_connections = pool;
        }
        config.database = DatabaseConfig::Postgres(database);
    }
    let server = bloodscan_server::start_with_clock(config, Arc::new(SystemClock)).await?;
    println!("listening on http://{}", server.addr);
    shutdown_signal().await;
    tracing::info!("shutting down");
    server.stop().await.context("serving")?;
    Ok(())
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        () = ctrl_c => {}
        () = term => {}
    }
}
