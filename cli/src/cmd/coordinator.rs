//! `sylva coordinator`: runs the coordinator's gRPC services on an address until Ctrl-C or
//! SIGTERM.
//!
//! Callers authenticate with bearer tokens from `--tokens FILE` or `SYLVA_COORDINATOR_TOKENS`
//! (see `sylva_coordinator::auth`). Without tokens the coordinator is open to anyone who can
//! reach it, so it refuses to listen on anything but loopback unless given `--insecure`.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sylva_coordinator::auth::{TokenTable, TOKENS_ENV};
use sylva_coordinator::scheduler::SchedulerConfig;
use sylva_coordinator::{AdmissionLimits, Coordinator, CoordinatorConfig, ServerTls};

/// The longest lease timeout accepted, seconds (one day).
const MAX_LEASE_TIMEOUT_S: f64 = 86_400.0;

/// Arguments of `sylva coordinator`.
#[derive(Args)]
pub struct CoordinatorArgs {
    /// Address to listen on.
    #[arg(long, default_value = "0.0.0.0:7400")]
    pub listen: String,
    /// Seconds of silence after which a worker is lost and its tasks requeued (0 < s ≤ 86400).
    #[arg(long, default_value_t = 10.0)]
    pub lease_timeout_s: f64,
    /// Most bytes the in-memory blob store holds.
    #[arg(long, default_value_t = 8 << 30)]
    pub max_blob_store_bytes: u64,
    /// TOML file of the tokens callers present: `[[tokens]]` tables with `name`, `role`
    /// (`submit`, `worker` or `admin`) and `token` (at least 16 characters). Default: the
    /// `SYLVA_COORDINATOR_TOKENS` environment variable (`role:name:token`, comma-separated);
    /// neither: open mode (no authentication).
    #[arg(long)]
    pub tokens: Option<PathBuf>,
    /// The most framebuffer memory one job may take, bytes (65 bytes a pixel); larger frames are
    /// refused with RESOURCE_EXHAUSTED.
    #[arg(long, default_value_t = AdmissionLimits::default().max_job_framebuffer_bytes)]
    pub max_job_framebuffer_bytes: u64,
    /// The most framebuffer memory all running jobs may take together, bytes.
    #[arg(long, default_value_t = AdmissionLimits::default().max_framebuffer_bytes)]
    pub max_framebuffer_bytes: u64,
    /// The most tasks (tiles and lighting solves) one job may have.
    #[arg(long, default_value_t = AdmissionLimits::default().max_tasks_per_job)]
    pub max_tasks_per_job: u64,
    /// The smallest `render.tile_size` accepted, pixels.
    #[arg(long, default_value_t = AdmissionLimits::default().min_tile_size_px)]
    pub min_tile_size_px: u32,
    /// The most running jobs one token may have at a time.
    #[arg(long, default_value_t = AdmissionLimits::default().max_running_jobs_per_owner)]
    pub max_running_jobs_per_token: usize,
    /// PEM certificate chain to serve TLS with (clients then use `https://` and `--ca`); goes
    /// with `--tls-key`.
    #[arg(long)]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long)]
    pub tls_key: Option<PathBuf>,
    /// PEM CA certificate whose client certificates are required (mutual TLS): a client or
    /// worker without a certificate signed by it is refused at the handshake.
    #[arg(long)]
    pub client_ca: Option<PathBuf>,
    /// Allow open mode (no tokens) on a non-loopback address: anyone who can reach the port can
    /// submit, cancel and fetch any job and pose as a worker. Only for trusted networks.
    #[arg(long)]
    pub insecure: bool,
}

/// The token table of `args`: from `--tokens`, else from `SYLVA_COORDINATOR_TOKENS`, else open.
fn token_table(args: &CoordinatorArgs) -> anyhow::Result<TokenTable> {
    if let Some(path) = &args.tokens {
        return Ok(TokenTable::from_file(path)?);
    }
    match std::env::var(TOKENS_ENV) {
        Ok(list) if !list.trim().is_empty() => Ok(TokenTable::from_list(&list, TOKENS_ENV)?),
        _ => Ok(TokenTable::open()),
    }
}

/// The TLS settings of `args`, or none.
fn server_tls(args: &CoordinatorArgs) -> anyhow::Result<Option<ServerTls>> {
    let read = |what, path: &PathBuf| -> anyhow::Result<Vec<u8>> {
        Ok(sylva_proto::tls::read_pem(what, path)?)
    };
    match (&args.tls_cert, &args.tls_key) {
        (Some(cert), Some(key)) => Ok(Some(ServerTls {
            cert_pem: read("certificate", cert)?,
            key_pem: read("key", key)?,
            client_ca_pem: args
                .client_ca
                .as_ref()
                .map(|ca| read("client CA certificate", ca))
                .transpose()?,
        })),
        (None, None) => {
            anyhow::ensure!(
                args.client_ca.is_none(),
                "--client-ca needs TLS: give --tls-cert and --tls-key too"
            );
            Ok(None)
        }
        _ => anyhow::bail!("--tls-cert and --tls-key go together"),
    }
}

/// The lease timeout of `args`, or an error naming the flag.
fn lease_timeout(args: &CoordinatorArgs) -> anyhow::Result<Duration> {
    let s = args.lease_timeout_s;
    anyhow::ensure!(
        s.is_finite() && s > 0.0 && s <= MAX_LEASE_TIMEOUT_S,
        "--lease-timeout-s must be a number of seconds in (0, {MAX_LEASE_TIMEOUT_S}], got {s}"
    );
    Ok(Duration::from_secs_f64(s))
}

/// Refuses a coordinator with neither tokens nor TLS on an address other hosts can reach, unless
/// `insecure`.
fn check_exposure(
    addrs: &[SocketAddr],
    tokens: &TokenTable,
    tls: bool,
    insecure: bool,
) -> anyhow::Result<()> {
    let exposed: Vec<String> = addrs
        .iter()
        .filter(|a| !a.ip().is_loopback())
        .map(ToString::to_string)
        .collect();
    if tokens.is_open() && !tls && !exposed.is_empty() && !insecure {
        anyhow::bail!(
            "refusing to listen on {} with neither tokens nor TLS: anyone who can reach it could \
             submit, cancel and fetch jobs or pose as a worker. Give tokens (--tokens FILE or \
             {TOKENS_ENV}) and TLS (--tls-cert, --tls-key), listen on loopback (--listen \
             127.0.0.1:7400), or pass --insecure on a trusted network",
            exposed.join(", ")
        );
    }
    Ok(())
}

/// Resolves on Ctrl-C or SIGTERM.
pub async fn shutdown_signal() {
    #[cfg(unix)]
    {
        use tokio::signal::unix::{signal, SignalKind};
        match signal(SignalKind::terminate()) {
            Ok(mut term) => {
                tokio::select! {
                    _ = tokio::signal::ctrl_c() => {}
                    _ = term.recv() => {}
                }
            }
            Err(_) => {
                let _ = tokio::signal::ctrl_c().await;
            }
        }
    }
    #[cfg(not(unix))]
    {
        let _ = tokio::signal::ctrl_c().await;
    }
}

/// Runs `sylva coordinator`.
pub fn run(args: CoordinatorArgs) -> anyhow::Result<()> {
    // Every check before anything listens.
    let lease_timeout = lease_timeout(&args)?;
    let tokens = token_table(&args)?;
    let tls = server_tls(&args)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let addrs: Vec<SocketAddr> = tokio::net::lookup_host(&args.listen)
            .await
            .with_context(|| format!("cannot resolve --listen {}", args.listen))?
            .collect();
        check_exposure(&addrs, &tokens, tls.is_some(), args.insecure)?;
        if !tokens.is_open() && tls.is_none() && addrs.iter().any(|a| !a.ip().is_loopback()) {
            tracing::warn!(
                "tokens without TLS: they travel in clear text; give --tls-cert and --tls-key"
            );
        }
        let listener = tokio::net::TcpListener::bind(&args.listen)
            .await
            .with_context(|| format!("cannot listen on {}", args.listen))?;
        let addr = listener.local_addr()?;
        if tokens.is_open() {
            tracing::warn!("no tokens: every caller is allowed everything (open mode)");
        } else {
            tracing::info!("{} tokens: {tokens:?}", tokens.len());
        }
        let config = CoordinatorConfig {
            scheduler: SchedulerConfig {
                lease_timeout,
                ..SchedulerConfig::default()
            },
            max_blob_store_bytes: args.max_blob_store_bytes,
            tokens: Arc::new(tokens),
            tls,
            admission: AdmissionLimits {
                max_job_framebuffer_bytes: args.max_job_framebuffer_bytes,
                max_framebuffer_bytes: args.max_framebuffer_bytes,
                max_tasks_per_job: args.max_tasks_per_job,
                min_tile_size_px: args.min_tile_size_px,
                max_running_jobs_per_owner: args.max_running_jobs_per_token,
            },
            ..CoordinatorConfig::default()
        };
        tracing::info!("coordinator listening on {addr}");
        Coordinator::new(config)
            .serve(listener, shutdown_signal())
            .await
            .context("serving")?;
        Ok(())
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(listen: &str, lease_timeout_s: f64) -> CoordinatorArgs {
        CoordinatorArgs {
            listen: listen.into(),
            lease_timeout_s,
            max_blob_store_bytes: 1 << 20,
            max_job_framebuffer_bytes: 1 << 30,
            max_framebuffer_bytes: 1 << 30,
            max_tasks_per_job: 1 << 20,
            min_tile_size_px: 4,
            max_running_jobs_per_token: 4,
            tokens: None,
            tls_cert: None,
            tls_key: None,
            client_ca: None,
            insecure: false,
        }
    }

    #[test]
    fn absurd_lease_timeouts_are_errors_naming_the_flag_not_panics() {
        for s in [1e30, f64::INFINITY, f64::NAN, 0.0, -1.0, 86_401.0] {
            let e = lease_timeout(&args("127.0.0.1:0", s)).expect_err("out of range");
            assert!(e.to_string().contains("--lease-timeout-s"), "{e}");
        }
        assert_eq!(
            lease_timeout(&args("127.0.0.1:0", 2.5)).expect("valid"),
            Duration::from_millis(2500)
        );
    }

    #[test]
    fn tls_flags_that_do_not_go_together_are_errors_naming_them() {
        let mut a = args("127.0.0.1:0", 10.0);
        a.tls_cert = Some("cert.pem".into());
        let e = server_tls(&a).expect_err("cert without key");
        assert!(e.to_string().contains("--tls-key"), "{e}");
        let mut a = args("127.0.0.1:0", 10.0);
        a.client_ca = Some("ca.pem".into());
        let e = server_tls(&a).expect_err("client CA without TLS");
        assert!(e.to_string().contains("--client-ca"), "{e}");
        let mut a = args("127.0.0.1:0", 10.0);
        a.tls_cert = Some("/nonexistent/cert.pem".into());
        a.tls_key = Some("/nonexistent/key.pem".into());
        let e = server_tls(&a).expect_err("missing files");
        assert!(e.to_string().contains("/nonexistent/cert.pem"), "{e}");
        assert!(server_tls(&args("127.0.0.1:0", 10.0))
            .expect("no TLS")
            .is_none());
    }

    #[test]
    fn open_mode_is_refused_on_non_loopback_addresses_unless_insecure() {
        let open = TokenTable::open();
        let any: SocketAddr = "0.0.0.0:7400".parse().expect("address");
        let lan: SocketAddr = "192.0.2.7:7400".parse().expect("address");
        let local: SocketAddr = "127.0.0.1:7400".parse().expect("address");
        let local6: SocketAddr = "[::1]:7400".parse().expect("address");
        let e = check_exposure(&[any], &open, false, false).expect_err("exposed, open");
        assert!(e.to_string().contains("0.0.0.0:7400"), "{e}");
        assert!(e.to_string().contains("--insecure"), "{e}");
        assert!(check_exposure(&[local, lan], &open, false, false).is_err());
        assert!(check_exposure(&[local, local6], &open, false, false).is_ok());
        assert!(check_exposure(&[any], &open, false, true).is_ok());
        assert!(
            check_exposure(&[any], &open, true, false).is_ok(),
            "TLS alone"
        );
        let tokens = TokenTable::from_list("admin:root:0123456789abcdef0", "test").expect("valid");
        assert!(
            check_exposure(&[any], &tokens, false, false).is_ok(),
            "tokens alone"
        );
    }
}
