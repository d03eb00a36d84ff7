//! The options with which `sylva submit`, `sylva status` and `sylva worker` authenticate to a
//! coordinator: a bearer token, the CA that signed the coordinator's certificate (for `https://`
//! URLs) and, for mutual TLS, the client's own certificate and key.

use std::path::PathBuf;

use clap::Args;
use sylva_proto::auth::{BearerToken, Credentials};
use sylva_proto::tls::ClientTls;

/// How a client proves who it is and checks whom it talks to.
#[derive(Args, Clone, Debug, Default)]
pub struct CredentialArgs {
    /// File whose first line is the bearer token to present; default: the `SYLVA_TOKEN`
    /// environment variable; neither: no token (a coordinator in open mode).
    #[arg(long)]
    pub token_file: Option<PathBuf>,
    /// PEM CA certificate that signed the coordinator's certificate (needed for `https://` URLs).
    #[arg(long)]
    pub ca: Option<PathBuf>,
    /// PEM certificate to present to a coordinator that requires client certificates (mutual
    /// TLS); goes with `--tls-key`.
    #[arg(long)]
    pub tls_cert: Option<PathBuf>,
    /// PEM private key of `--tls-cert`.
    #[arg(long)]
    pub tls_key: Option<PathBuf>,
}

impl CredentialArgs {
    /// Reads the token and the PEM files.
    pub fn load(&self) -> anyhow::Result<Credentials> {
        Ok(Credentials {
            token: BearerToken::from_file_or_env(self.token_file.as_deref())?,
            tls: ClientTls::from_files(
                self.ca.as_deref(),
                self.tls_cert.as_deref(),
                self.tls_key.as_deref(),
            )?,
        })
    }
}
