//! `sylva coordinator`: runs the coordinator's gRPC services on an address until Ctrl-C or
//! SIGTERM.
//!
//! Settings come from flags, `--config FILE` (every setting; see `deploy/farm.example.toml`)
//! and defaults, in that order ([`super::farm_config`]). Callers authenticate with bearer tokens
//! from `--tokens FILE` or `SYLVA_COORDINATOR_TOKENS` (see `sylva_coordinator::auth`); `--tls-*`
//! serve TLS. With neither the coordinator is open to anyone who can reach it, so it refuses to
//! listen on anything but loopback unless given `--insecure`.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::sync::Arc;
#[cfg(test)]
use std::time::Duration;

use anyhow::Context;
use clap::Args;
use sylva_coordinator::auth::{TokenTable, TOKENS_ENV};
use sylva_coordinator::ops::Ops;
use sylva_coordinator::{Coordinator, CoordinatorConfig, ServerTls};

use super::farm_config::{resolve, FarmFile, Tunables};

/// Arguments of `sylva coordinator`. Every setting may also come from `--config FILE` (see
/// `deploy/farm.example.toml`); a flag wins over the file, the file over the default.
#[derive(Args, Default)]
pub struct CoordinatorArgs {
    /// TOML file with every coordinator setting (`deploy/farm.example.toml` lists them all).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Address to listen on. Default 0.0.0.0:7400.
    #[arg(long)]
    pub listen: Option<String>,
    /// TOML file of the tokens callers present: `[[tokens]]` tables with `name`, `role`
    /// (`submit`, `worker` or `admin`) and `token` (at least 16 characters). Default: the
    /// `SYLVA_COORDINATOR_TOKENS` environment variable (`role:name:token`, comma-separated);
    /// neither: open mode (no authentication).
    #[arg(long)]
    pub tokens: Option<PathBuf>,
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
    /// Folder of the coordinator's files, all kept across restarts: the blob store (`blobs/`),
    /// the jobs' scratch frames and outputs (`frames/`) and the state database
    /// (`state.sqlite3`), from which a coordinator started again resumes its jobs. Default:
    /// `sylva/coordinator` under the user's data folder (`$XDG_DATA_HOME`, else
    /// `~/.local/share`).
    #[arg(long, visible_alias = "state-dir", conflicts_with = "ephemeral")]
    pub data_dir: Option<PathBuf>,
    /// Keep everything in a temporary folder removed at exit: no job survives a restart (tests,
    /// throw-away farms).
    #[arg(long)]
    pub ephemeral: bool,
    /// Allow neither tokens nor TLS on a non-loopback address: anyone who can reach the port can
    /// submit, cancel and fetch any job and pose as a worker. Only for trusted networks.
    #[arg(long)]
    pub insecure: bool,
    /// Serve gRPC health and KEDA's external scaler on this address too, in plaintext and
    /// without tokens (for Kubernetes probes and KEDA; keep it cluster-internal), e.g.
    /// `0.0.0.0:7401`. Health says NOT_SERVING until the state is open and the jobs recovered.
    #[arg(long)]
    pub ops_listen: Option<String>,
    /// Serve Prometheus metrics (`GET /metrics`, HTTP) on this address, e.g. `0.0.0.0:9400`.
    #[arg(long)]
    pub metrics_listen: Option<String>,
    /// Serve the web dashboard on this address, e.g. `0.0.0.0:7480`: jobs, workers, the live
    /// view of a job filling in, submitting a scene from a browser (docs/dashboard.md). Same
    /// tokens (log in with a submit or admin token) and the same TLS as the gRPC port.
    #[arg(long)]
    pub http_listen: Option<String>,
    /// Scheduling and size settings (`[scheduler]` and `[limits]` of the config file).
    #[command(flatten)]
    pub tunables: Tunables,
}

/// The token table: from `--tokens` or the file's `tokens`, else from
/// `SYLVA_COORDINATOR_TOKENS`, else open.
fn token_table(path: Option<&Path>) -> anyhow::Result<TokenTable> {
    if let Some(path) = path {
        return Ok(TokenTable::from_file(path)?);
    }
    match std::env::var(TOKENS_ENV) {
        Ok(list) if !list.trim().is_empty() => Ok(TokenTable::from_list(&list, TOKENS_ENV)?),
        _ => Ok(TokenTable::open()),
    }
}

/// The TLS settings from the certificate, key and client CA files, or none.
fn server_tls(
    cert: Option<&Path>,
    key: Option<&Path>,
    client_ca: Option<&Path>,
) -> anyhow::Result<Option<ServerTls>> {
    let read = |what, path: &Path| -> anyhow::Result<Vec<u8>> {
        Ok(sylva_proto::tls::read_pem(what, path)?)
    };
    match (cert, key) {
        (Some(cert), Some(key)) => Ok(Some(ServerTls {
            cert_pem: read("certificate", cert)?,
            key_pem: read("key", key)?,
            client_ca_pem: client_ca
                .map(|ca| read("client CA certificate", ca))
                .transpose()?,
        })),
        (None, None) => {
            anyhow::ensure!(
                client_ca.is_none(),
                "--client-ca needs TLS: give --tls-cert and --tls-key too"
            );
            Ok(None)
        }
        _ => anyhow::bail!("--tls-cert and --tls-key go together"),
    }
}

/// `sylva/coordinator` under the user's data folder: `$XDG_DATA_HOME`, else `~/.local/share`.
fn default_data_dir() -> Option<PathBuf> {
    let nonempty = |v: std::ffi::OsString| (!v.is_empty()).then(|| PathBuf::from(v));
    std::env::var_os("XDG_DATA_HOME")
        .and_then(nonempty)
        .or_else(|| {
            std::env::var_os("HOME")
                .and_then(nonempty)
                .map(|h| h.join(".local/share"))
        })
        .map(|d| d.join("sylva/coordinator"))
}

/// Everything `sylva coordinator` runs with, from the flags, the config file and the defaults.
struct Settings {
    listen: String,
    ops_listen: Option<String>,
    metrics_listen: Option<String>,
    http_listen: Option<String>,
    insecure: bool,
    config: CoordinatorConfig,
}

fn settings(args: &CoordinatorArgs) -> anyhow::Result<Settings> {
    let file = match &args.config {
        Some(path) => FarmFile::load(path)?,
        None => FarmFile::default(),
    };
    let mut config = resolve(&args.tunables, &file)?;
    let either = |flag: &Option<PathBuf>, key: &Option<PathBuf>| flag.clone().or(key.clone());
    let tokens = token_table(either(&args.tokens, &file.tokens).as_deref())?;
    config.tls = server_tls(
        either(&args.tls_cert, &file.tls.cert).as_deref(),
        either(&args.tls_key, &file.tls.key).as_deref(),
        either(&args.client_ca, &file.tls.client_ca).as_deref(),
    )?;
    config.tokens = Arc::new(tokens);
    config.data_dir = if args.ephemeral {
        None
    } else {
        Some(
            either(&args.data_dir, &file.data_dir)
                .or_else(default_data_dir)
                .context(
                    "no data folder: give --data-dir (neither XDG_DATA_HOME nor HOME is set), \
                     or --ephemeral",
                )?,
        )
    };
    Ok(Settings {
        listen: args
            .listen
            .clone()
            .or(file.listen)
            .unwrap_or_else(|| "0.0.0.0:7400".into()),
        ops_listen: args.ops_listen.clone().or(file.ops_listen.clone()),
        metrics_listen: args.metrics_listen.clone().or(file.metrics_listen.clone()),
        http_listen: args.http_listen.clone().or(file.http_listen.clone()),
        insecure: args.insecure || file.insecure.unwrap_or(false),
        config,
    })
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
    let Settings {
        listen,
        ops_listen,
        metrics_listen,
        http_listen,
        insecure,
        config,
    } = settings(&args)?;
    let runtime = tokio::runtime::Runtime::new().context("starting the async runtime")?;
    runtime.block_on(async {
        let addrs: Vec<SocketAddr> = tokio::net::lookup_host(&listen)
            .await
            .with_context(|| format!("cannot resolve the listen address {listen}"))?
            .collect();
        let (tokens, tls) = (Arc::clone(&config.tokens), config.tls.is_some());
        check_exposure(&addrs, &tokens, tls, insecure)?;
        if let Some(http_listen) = &http_listen {
            let http_addrs: Vec<SocketAddr> = tokio::net::lookup_host(http_listen)
                .await
                .with_context(|| format!("cannot resolve the --http-listen address {http_listen}"))?
                .collect();
            check_exposure(&http_addrs, &tokens, tls, insecure)?;
        }
        if let Some(http_listen) = &http_listen {
            let exposed = tokio::net::lookup_host(http_listen)
                .await
                .map(|mut a| a.any(|a| !a.ip().is_loopback()))
                .unwrap_or(false);
            if !tokens.is_open() && !tls && exposed {
                tracing::warn!(
                    "the dashboard without TLS: tokens typed into its login travel in clear \
                     text; give --tls-cert and --tls-key"
                );
            }
        }
        if !tokens.is_open() && !tls && addrs.iter().any(|a| !a.ip().is_loopback()) {
            tracing::warn!(
                "tokens without TLS: they travel in clear text; give --tls-cert and --tls-key"
            );
        }
        match &config.data_dir {
            Some(dir) => tracing::info!(data_dir = %dir.display(), "coordinator files"),
            None => tracing::warn!(
                "--ephemeral: blobs, frames, outputs and job state go to a temporary folder \
                 removed at exit; no job survives a restart"
            ),
        }
        // The ops port first, so that probes see NOT_SERVING while the state is opened and
        // the jobs recovered, rather than a refused connection.
        let ops = Ops::new();
        let (stopped_tx, stopped) = tokio::sync::watch::channel(false);
        let on_stop = |mut stopped: tokio::sync::watch::Receiver<bool>| async move {
            let _ = stopped.wait_for(|s| *s).await;
        };
        let mut side_servers = Vec::new();
        if let Some(ops_listen) = &ops_listen {
            let listener = bind(ops_listen, "--ops-listen").await?;
            tracing::info!(
                "ops port (gRPC health, KEDA scaler; no tokens) on {}",
                listener.local_addr()?
            );
            let (ops, stopped) = (ops.clone(), stopped.clone());
            side_servers.push(tokio::spawn(async move {
                if let Err(e) = ops.serve(listener, on_stop(stopped)).await {
                    tracing::error!("the ops port failed: {e}");
                }
            }));
        }
        let coordinator =
            Coordinator::with_ops(config, ops).context("preparing the data folder")?;
        if let Some(metrics_listen) = &metrics_listen {
            let listener = bind(metrics_listen, "--metrics-listen").await?;
            tracing::info!("metrics on http://{}/metrics", listener.local_addr()?);
            let hub = Arc::clone(coordinator.hub());
            side_servers.push(tokio::spawn(sylva_proto::metrics_http::serve(
                listener,
                move || hub.metrics_text(),
                on_stop(stopped.clone()),
            )));
        }
        let dashboard = match &http_listen {
            Some(http_listen) => {
                let listener = bind(http_listen, "--http-listen").await?;
                let scheme = if tls { "https" } else { "http" };
                tracing::info!("dashboard on {scheme}://{}/", listener.local_addr()?);
                Some(listener)
            }
            None => None,
        };
        let listener = bind(&listen, "--listen").await?;
        let addr = listener.local_addr()?;
        if tokens.is_open() {
            tracing::warn!("no tokens: every caller is allowed everything (open mode)");
        } else {
            tracing::info!("{} tokens: {tokens:?}", tokens.len());
        }
        tracing::info!("coordinator listening on {addr}");
        let served = coordinator
            .serve_with_dashboard(listener, dashboard, shutdown_signal())
            .await;
        let _ = stopped_tx.send(true);
        for server in side_servers {
            let _ = server.await;
        }
        served.context("serving")?;
        Ok(())
    })
}

/// Binds `addr` (given by `flag`), saying which flag a failure came from.
async fn bind(addr: &str, flag: &str) -> anyhow::Result<tokio::net::TcpListener> {
    tokio::net::TcpListener::bind(addr)
        .await
        .with_context(|| format!("cannot listen on {addr} ({flag})"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn with_lease_timeout(s: f64) -> CoordinatorArgs {
        let mut args = CoordinatorArgs::default();
        args.tunables.scheduler.lease_timeout_s = Some(s);
        args
    }

    #[test]
    fn absurd_lease_timeouts_are_errors_naming_the_flag_not_panics() {
        for s in [1e30, f64::INFINITY, f64::NAN, 0.0, -1.0, 86_401.0] {
            let args = with_lease_timeout(s);
            let e = settings(&args).err().expect("out of range");
            assert!(e.to_string().contains("--lease-timeout-s"), "{e}");
        }
        let args = with_lease_timeout(2.5);
        let s = settings(&args).expect("valid");
        assert_eq!(
            s.config.scheduler.lease_timeout,
            Duration::from_millis(2500)
        );
        assert_eq!(s.listen, "0.0.0.0:7400");
    }

    #[test]
    fn tls_flags_that_do_not_go_together_are_errors_naming_them() {
        let e = server_tls(Some(Path::new("cert.pem")), None, None).expect_err("cert without key");
        assert!(e.to_string().contains("--tls-key"), "{e}");
        let e = server_tls(None, None, Some(Path::new("ca.pem"))).expect_err("CA without TLS");
        assert!(e.to_string().contains("--client-ca"), "{e}");
        let e = server_tls(
            Some(Path::new("/nonexistent/cert.pem")),
            Some(Path::new("/nonexistent/key.pem")),
            None,
        )
        .expect_err("missing files");
        assert!(e.to_string().contains("/nonexistent/cert.pem"), "{e}");
        assert!(server_tls(None, None, None).expect("no TLS").is_none());
    }

    #[test]
    fn a_config_file_sets_what_no_flag_overrides_and_its_errors_name_the_file() {
        let dir = tempfile::tempdir().expect("scratch dir");
        let path = dir.path().join("farm.toml");
        std::fs::write(
            &path,
            "listen = \"127.0.0.1:7401\"\n[scheduler]\nlease_timeout_s = 20\n",
        )
        .expect("write");
        let mut args = CoordinatorArgs {
            config: Some(path.clone()),
            ..CoordinatorArgs::default()
        };
        args.tunables.scheduler.max_credits = Some(7);
        let s = settings(&args).expect("valid");
        assert_eq!(s.listen, "127.0.0.1:7401");
        assert_eq!(s.config.scheduler.lease_timeout, Duration::from_secs(20));
        assert_eq!(s.config.scheduler.max_credits, 7);
        std::fs::write(&path, "[tls]\ncert = \"head.pem\"\nkey = \"head.key\"\n").expect("write");
        let e = settings(&args).err().expect("missing PEM files");
        assert!(
            e.to_string()
                .contains(&dir.path().join("head.pem").display().to_string()),
            "relative to the file: {e}"
        );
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
