//! TLS on the client side: which CA a client trusts (`--ca`), the certificate it presents to a
//! coordinator that asks for one (`--tls-cert`/`--tls-key`, mutual TLS for workers), and the
//! endpoint they make for a URL. `https://` URLs need a CA; `http://` URLs are plain TCP.
//! The coordinator's side is `sylva_coordinator::config::ServerTls`.

use std::path::Path;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity};

/// Why a client's TLS settings are unusable.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file could not be read.
    #[error("{what} {path}: {source}")]
    Io {
        /// Which file it is (CA, certificate, key).
        what: &'static str,
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The settings do not fit together or the URL is malformed.
    #[error("{0}")]
    Invalid(String),
    /// tonic refused the configuration.
    #[error("{context}: {source}")]
    Transport {
        /// What was being set up.
        context: String,
        /// The cause.
        source: tonic::transport::Error,
    },
}

/// Reads a PEM file, naming it in the error.
pub fn read_pem(what: &'static str, path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Io {
        what,
        path: path.display().to_string(),
        source,
    })
}

/// A client's TLS settings: the CA it trusts and, for mutual TLS, its own certificate.
#[derive(Clone, Default)]
pub struct ClientTls {
    ca_pem: Option<Vec<u8>>,
    identity: Option<(Vec<u8>, Vec<u8>)>,
}

impl std::fmt::Debug for ClientTls {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the key.
        f.debug_struct("ClientTls")
            .field("ca", &self.ca_pem.is_some())
            .field("client_certificate", &self.identity.is_some())
            .finish()
    }
}

impl ClientTls {
    /// No TLS settings: `http://` URLs only.
    pub fn none() -> Self {
        Self::default()
    }

    /// Settings from PEM bytes: the CA to trust and optionally a certificate and key to present.
    pub fn from_pem(ca_pem: Option<Vec<u8>>, identity: Option<(Vec<u8>, Vec<u8>)>) -> Self {
        Self { ca_pem, identity }
    }

    /// Settings from PEM files; a certificate needs its key and the other way round.
    pub fn from_files(
        ca: Option<&Path>,
        cert: Option<&Path>,
        key: Option<&Path>,
    ) -> Result<Self, TlsError> {
        let ca_pem = ca.map(|p| read_pem("CA certificate", p)).transpose()?;
        let identity = match (cert, key) {
            (Some(c), Some(k)) => Some((read_pem("certificate", c)?, read_pem("key", k)?)),
            (None, None) => None,
            _ => {
                return Err(TlsError::Invalid(
                    "--tls-cert and --tls-key go together".into(),
                ))
            }
        };
        Ok(Self { ca_pem, identity })
    }

    /// The endpoint for a coordinator `url`: TLS for `https://` (trusting only the CA given),
    /// plain TCP for `http://`.
    pub fn endpoint(&self, url: &str) -> Result<Endpoint, TlsError> {
        let endpoint = Endpoint::from_shared(url.to_string())
            .map_err(|e| TlsError::Invalid(format!("bad coordinator URL {url:?}: {e}")))?;
        if !url.starts_with("https://") {
            if self.ca_pem.is_some() || self.identity.is_some() {
                return Err(TlsError::Invalid(format!(
                    "TLS settings were given but {url} is not an https:// URL"
                )));
            }
            return Ok(endpoint);
        }
        let ca = self.ca_pem.as_ref().ok_or_else(|| {
            TlsError::Invalid(format!(
                "{url} uses TLS: give the CA certificate that signed the coordinator's with --ca"
            ))
        })?;
        let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(ca));
        if let Some((cert, key)) = &self.identity {
            config = config.identity(Identity::from_pem(cert, key));
        }
        endpoint
            .tls_config(config)
            .map_err(|source| TlsError::Transport {
                context: format!("TLS for {url}"),
                source,
            })
    }
}
