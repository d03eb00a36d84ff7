//! Bearer tokens on the wire, the side both ends share: the metadata key, the client-side
//! interceptor that adds `authorization: Bearer TOKEN` to every call, and where a client finds
//! its token (`--token-file` or `SYLVA_TOKEN`). The coordinator checks tokens and roles in its own
//! `auth` module.

use std::path::Path;

use tonic::metadata::{Ascii, MetadataValue};

/// The metadata key that carries the token.
pub const AUTHORIZATION: &str = "authorization";

/// The environment variable a client reads its token from when no `--token-file` is given.
pub const TOKEN_ENV: &str = "SYLVA_TOKEN";

/// Why a client has no usable token.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// The token file could not be read.
    #[error("token file {path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The token has characters that cannot travel in gRPC metadata, or is empty.
    #[error("{from}: a token must be non-empty printable ASCII without spaces")]
    Invalid {
        /// Where it came from (the file or the environment variable).
        from: String,
    },
}

/// A client interceptor that adds `authorization: Bearer TOKEN` to every request (nothing when
/// the client has no token, as on a loopback farm without authentication). Its `Debug` says
/// only whether there is a token, never the token.
#[derive(Clone, Default)]
pub struct BearerToken(Option<MetadataValue<Ascii>>);

impl std::fmt::Debug for BearerToken {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never the token.
        let shown = if self.is_some() { "<redacted>" } else { "none" };
        f.debug_tuple("BearerToken")
            .field(&format_args!("{shown}"))
            .finish()
    }
}

impl BearerToken {
    /// No token: requests go out as they are.
    pub fn none() -> Self {
        Self(None)
    }

    /// `token` as a bearer token; `from` names where it came from, for the error.
    pub fn new(token: &str, from: &str) -> Result<Self, TokenError> {
        let invalid = || TokenError::Invalid { from: from.into() };
        if token.is_empty() || !token.bytes().all(|b| b.is_ascii_graphic()) {
            return Err(invalid());
        }
        let value = format!("Bearer {token}").parse().map_err(|_| invalid())?;
        Ok(Self(Some(value)))
    }

    /// The token of a client: the first line of `token_file` if given, else `SYLVA_TOKEN` if
    /// set and non-empty, else none.
    pub fn from_file_or_env(token_file: Option<&Path>) -> Result<Self, TokenError> {
        if let Some(path) = token_file {
            let text = std::fs::read_to_string(path).map_err(|source| TokenError::Io {
                path: path.display().to_string(),
                source,
            })?;
            let token = text.lines().next().unwrap_or_default().trim();
            return Self::new(token, &path.display().to_string());
        }
        match std::env::var(TOKEN_ENV) {
            Ok(token) if !token.trim().is_empty() => Self::new(token.trim(), TOKEN_ENV),
            _ => Ok(Self::none()),
        }
    }

    /// Whether it carries a token.
    pub fn is_some(&self) -> bool {
        self.0.is_some()
    }
}

impl tonic::service::Interceptor for BearerToken {
    fn call(&mut self, mut req: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            req.metadata_mut().insert(AUTHORIZATION, value.clone());
        }
        Ok(req)
    }
}

/// What a client connects with: its bearer token and its TLS settings. Its `Debug` shows
/// neither the token nor a private key.
#[derive(Clone, Debug, Default)]
pub struct Credentials {
    /// The token every request carries.
    pub token: BearerToken,
    /// The CA it trusts and the certificate it presents.
    pub tls: crate::tls::ClientTls,
}

impl Credentials {
    /// No token, no TLS: a loopback farm in open mode.
    pub fn none() -> Self {
        Self::default()
    }
}

/// The token a request presents: the value after `Bearer ` in its `authorization` metadata.
pub fn presented_token(metadata: &tonic::metadata::MetadataMap) -> Option<&str> {
    let value = metadata.get(AUTHORIZATION)?.to_str().ok()?;
    value
        .strip_prefix("Bearer ")
        .or_else(|| value.strip_prefix("bearer "))
        .map(str::trim)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    #[test]
    fn bearer_token_is_added_to_requests_and_read_back() {
        let mut token = BearerToken::new("s3cret-token_0123", "test").expect("valid");
        let req = token.call(tonic::Request::new(())).expect("passes");
        assert_eq!(presented_token(req.metadata()), Some("s3cret-token_0123"));
        let req = BearerToken::none()
            .call(tonic::Request::new(()))
            .expect("passes");
        assert_eq!(presented_token(req.metadata()), None);
    }

    #[test]
    fn debug_output_of_a_token_and_of_credentials_never_shows_the_secret() {
        let secret = "s3cret-token_0123";
        let token = BearerToken::new(secret, "test").expect("valid");
        let shown = format!("{token:?} {token:#?}");
        assert!(!shown.contains(secret), "{shown}");
        assert!(shown.contains("redacted"), "{shown}");
        let credentials = Credentials {
            token,
            tls: crate::tls::ClientTls::from_pem(
                Some(b"CA PEM".to_vec()),
                Some((b"CERT PEM".to_vec(), b"KEY PEM".to_vec())),
            ),
        };
        let shown = format!("{credentials:?} {credentials:#?}");
        assert!(!shown.contains(secret), "{shown}");
        assert!(!shown.contains("KEY PEM"), "{shown}");
        assert!(format!("{:?}", BearerToken::none()).contains("none"));
    }

    #[test]
    fn tokens_with_spaces_or_control_characters_are_refused_naming_their_source() {
        for bad in ["", "two words", "tab\there", "é"] {
            let e = BearerToken::new(bad, "tokens.txt").expect_err("invalid");
            assert!(e.to_string().contains("tokens.txt"), "{e}");
        }
    }
}
