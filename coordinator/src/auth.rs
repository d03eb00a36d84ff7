//! Who may call what: bearer tokens with roles, checked by a tonic interceptor ([`Gate`]) in front
//! of each service.
//!
//! - **Roles.** `submit`: submit jobs, watch, fetch and cancel its own jobs, list (its own jobs),
//!   upload blobs. `worker`: only `WorkerService` and blob reads. `admin`: everything, including
//!   other users' jobs.
//! - **Tokens** come from a TOML file (`[[tokens]]` tables with `name`, `role`, `token`) or the
//!   environment (`SYLVA_COORDINATOR_TOKENS`, entries `role:name:token` separated by commas or
//!   white space). Only their SHA-256 is kept; a presented token is hashed and compared with every
//!   entry in constant time; tokens are never logged.
//! - **Open mode.** With no tokens configured every caller is an anonymous admin: the loopback
//!   farm of `sylva render` and the tests. `sylva coordinator` refuses open mode on a non-loopback
//!   address unless told `--insecure`.

use std::path::Path;
use std::sync::Arc;

use sha2::{Digest, Sha256};
use sylva_proto::auth::presented_token;
use tonic::{Request, Status};

/// The environment variable holding the coordinator's tokens (`role:name:token`, …).
pub const TOKENS_ENV: &str = "SYLVA_COORDINATOR_TOKENS";

/// The shortest token accepted, characters: shorter ones are guessable.
pub const MIN_TOKEN_CHARS: usize = 16;

/// What a token lets its holder do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Role {
    /// Submit jobs and manage its own.
    Submit,
    /// Run tasks: `WorkerService` and blob reads.
    Worker,
    /// Everything.
    Admin,
}

impl Role {
    /// The role's name in token files.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Submit => "submit",
            Role::Worker => "worker",
            Role::Admin => "admin",
        }
    }

    fn parse(s: &str) -> Option<Self> {
        match s {
            "submit" => Some(Role::Submit),
            "worker" => Some(Role::Worker),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }
}

/// The authenticated caller of a request, put into its extensions by [`Gate`].
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Caller {
    /// The token's name (empty in open mode).
    pub name: String,
    /// Its role.
    pub role: Role,
}

impl Caller {
    /// The caller of an open-mode coordinator: anonymous, allowed everything.
    pub fn anonymous() -> Self {
        Self {
            name: String::new(),
            role: Role::Admin,
        }
    }

    /// Whether it may act on a job owned by `owner`.
    pub fn may_access(&self, owner: &str) -> bool {
        self.role == Role::Admin || self.name == owner
    }

    /// The caller of `req`, as [`Gate`] recorded it; anonymous where no gate ran (unit tests of
    /// the services without sockets).
    pub fn of<T>(req: &Request<T>) -> Caller {
        req.extensions()
            .get::<Caller>()
            .cloned()
            .unwrap_or_else(Caller::anonymous)
    }

    /// PERMISSION_DENIED unless its role is admin or one of `allowed`; `what` names the call.
    pub fn require(&self, allowed: &[Role], what: &str) -> Result<(), Status> {
        if self.role == Role::Admin || allowed.contains(&self.role) {
            Ok(())
        } else {
            Err(Status::permission_denied(format!(
                "the {} token {:?} may not {what}",
                self.role.as_str(),
                self.name
            )))
        }
    }
}

/// Why a token table could not be loaded.
#[derive(Debug, thiserror::Error)]
pub enum TokenTableError {
    /// The file could not be read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
    /// The file or variable does not parse, or an entry is invalid.
    #[error("{from}: {message}")]
    Invalid {
        /// The file or variable.
        from: String,
        /// What is wrong (with the line and field, for files).
        message: String,
    },
}

struct Entry {
    name: String,
    role: Role,
    sha256: [u8; 32],
}

/// The tokens a coordinator accepts; empty means open mode.
#[derive(Default)]
pub struct TokenTable {
    entries: Vec<Entry>,
}

impl std::fmt::Debug for TokenTable {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Names and roles only: never the hashes, let alone the tokens.
        f.debug_list()
            .entries(self.entries.iter().map(|e| (&e.name, e.role)))
            .finish()
    }
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenFile {
    tokens: Vec<TokenFileEntry>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct TokenFileEntry {
    name: String,
    role: String,
    token: String,
}

impl TokenTable {
    /// Open mode: no tokens, every caller is an anonymous admin.
    pub fn open() -> Self {
        Self::default()
    }

    /// Whether no tokens are configured.
    pub fn is_open(&self) -> bool {
        self.entries.is_empty()
    }

    /// Number of tokens.
    pub fn len(&self) -> usize {
        self.entries.len()
    }

    /// Whether it holds no tokens (the same as [`Self::is_open`]).
    pub fn is_empty(&self) -> bool {
        self.entries.is_empty()
    }

    /// A table from `(role, name, token)` triples; `from` names their source in errors.
    pub fn from_entries<'a>(
        entries: impl IntoIterator<Item = (&'a str, &'a str, &'a str)>,
        from: &str,
    ) -> Result<Self, TokenTableError> {
        let invalid = |message: String| TokenTableError::Invalid {
            from: from.into(),
            message,
        };
        let mut table = Self::default();
        for (role_text, name, token) in entries {
            let role = Role::parse(role_text).ok_or_else(|| {
                invalid(format!(
                    "token {name:?}: unknown role {role_text:?}; use submit, worker or admin"
                ))
            })?;
            if name.is_empty() {
                return Err(invalid("a token needs a name".into()));
            }
            if token.chars().count() < MIN_TOKEN_CHARS
                || !token.bytes().all(|b| b.is_ascii_graphic())
            {
                return Err(invalid(format!(
                    "token {name:?} must be at least {MIN_TOKEN_CHARS} printable ASCII characters \
                     without spaces"
                )));
            }
            if table.entries.iter().any(|e| e.name == name) {
                return Err(invalid(format!("two tokens are named {name:?}")));
            }
            let sha256: [u8; 32] = Sha256::digest(token.as_bytes()).into();
            if table.entries.iter().any(|e| e.sha256 == sha256) {
                return Err(invalid(format!("token {name:?} repeats another token")));
            }
            table.entries.push(Entry {
                name: name.into(),
                role,
                sha256,
            });
        }
        Ok(table)
    }

    /// Parses a TOML token file: `[[tokens]]` tables with `name`, `role` and `token`.
    pub fn from_toml(text: &str, from: &str) -> Result<Self, TokenTableError> {
        let file: TokenFile = toml::from_str(text).map_err(|e| TokenTableError::Invalid {
            from: from.into(),
            message: e.to_string(),
        })?;
        Self::from_entries(
            file.tokens
                .iter()
                .map(|t| (t.role.as_str(), t.name.as_str(), t.token.as_str())),
            from,
        )
    }

    /// Reads a TOML token file.
    pub fn from_file(path: &Path) -> Result<Self, TokenTableError> {
        let text = std::fs::read_to_string(path).map_err(|source| TokenTableError::Io {
            path: path.display().to_string(),
            source,
        })?;
        Self::from_toml(&text, &path.display().to_string())
    }

    /// Parses `role:name:token` entries separated by commas or white space (the form of
    /// [`TOKENS_ENV`]).
    pub fn from_list(text: &str, from: &str) -> Result<Self, TokenTableError> {
        let mut triples = Vec::new();
        for item in text
            .split(|c: char| c == ',' || c.is_whitespace())
            .filter(|s| !s.is_empty())
        {
            let mut parts = item.splitn(3, ':');
            match (parts.next(), parts.next(), parts.next()) {
                (Some(role), Some(name), Some(token)) => triples.push((role, name, token)),
                _ => {
                    return Err(TokenTableError::Invalid {
                        from: from.into(),
                        message: format!("entry {} is not role:name:token", triples.len() + 1),
                    })
                }
            }
        }
        Self::from_entries(triples, from)
    }

    /// The caller a request's metadata authenticates: anonymous in open mode; UNAUTHENTICATED
    /// without a token or with one this table does not hold.
    pub fn authenticate(&self, metadata: &tonic::metadata::MetadataMap) -> Result<Caller, Status> {
        if self.is_open() {
            return Ok(Caller::anonymous());
        }
        let token = presented_token(metadata).ok_or_else(|| {
            Status::unauthenticated(
                "this coordinator needs a token: send `authorization: Bearer TOKEN` \
                 (sylva: --token-file or SYLVA_TOKEN)",
            )
        })?;
        self.authenticate_token(token)
    }

    /// The caller `token` authenticates (the dashboard's login): anonymous in open mode;
    /// UNAUTHENTICATED for a token this table does not hold.
    pub fn authenticate_token(&self, token: &str) -> Result<Caller, Status> {
        if self.is_open() {
            return Ok(Caller::anonymous());
        }
        let presented: [u8; 32] = Sha256::digest(token.as_bytes()).into();
        // Compare with every entry, in constant time per entry, without stopping at a match.
        let mut found: Option<&Entry> = None;
        for e in &self.entries {
            if constant_time_eq(&e.sha256, &presented) {
                found = Some(e);
            }
        }
        found
            .map(|e| Caller {
                name: e.name.clone(),
                role: e.role,
            })
            .ok_or_else(|| Status::unauthenticated("the token is not valid for this coordinator"))
    }
}

/// Equality of two secrets (or their digests) whose time does not depend on where they differ;
/// slices of different lengths are unequal.
pub(crate) fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let diff = a.iter().zip(b).fold(0u8, |acc, (x, y)| acc | (x ^ y));
    a.len() == b.len() && std::hint::black_box(diff) == 0
}

/// The interceptor in front of one service: authenticates the caller, checks that its role may
/// use the service at all, and records it in the request's extensions for the finer checks
/// (job ownership, blob writes) in the handlers.
#[derive(Clone)]
pub struct Gate {
    tokens: Arc<TokenTable>,
    allowed: &'static [Role],
    service: &'static str,
}

impl Gate {
    /// A gate for `service` letting in the roles `allowed`.
    pub fn new(tokens: Arc<TokenTable>, service: &'static str, allowed: &'static [Role]) -> Self {
        Self {
            tokens,
            allowed,
            service,
        }
    }
}

impl tonic::service::Interceptor for Gate {
    fn call(&mut self, mut req: Request<()>) -> Result<Request<()>, Status> {
        let caller = self.tokens.authenticate(req.metadata())?;
        caller.require(self.allowed, &format!("call {}", self.service))?;
        req.extensions_mut().insert(caller);
        Ok(req)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    fn request(token: Option<&str>) -> Request<()> {
        let mut req = Request::new(());
        if let Some(t) = token {
            req.metadata_mut().insert(
                "authorization",
                format!("Bearer {t}").parse().expect("ASCII"),
            );
        }
        req
    }

    fn table() -> Arc<TokenTable> {
        Arc::new(
            TokenTable::from_list(
                "submit:alice:alice-token-0123456789, worker:farm:worker-token-0123456789 \
                 admin:root:admin-token-0123456789",
                "test",
            )
            .expect("valid"),
        )
    }

    #[test]
    fn gate_admits_listed_roles_refuses_others_and_records_the_caller() {
        let mut render = Gate::new(table(), "RenderService", &[Role::Submit, Role::Admin]);
        let req = render
            .call(request(Some("alice-token-0123456789")))
            .expect("submit may use RenderService");
        assert_eq!(
            Caller::of(&req),
            Caller {
                name: "alice".into(),
                role: Role::Submit
            }
        );
        let e = render
            .call(request(Some("worker-token-0123456789")))
            .expect_err("a worker token may not");
        assert_eq!(e.code(), tonic::Code::PermissionDenied);
        assert!(e.message().contains("RenderService"), "{}", e.message());
        let e = render.call(request(None)).expect_err("no token");
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        let e = render
            .call(request(Some("alice-token-0123456780")))
            .expect_err("a wrong token");
        assert_eq!(e.code(), tonic::Code::Unauthenticated);
        // A token is never echoed back.
        assert!(!e.message().contains("alice-token"), "{}", e.message());
    }

    #[test]
    fn open_mode_makes_every_caller_an_anonymous_admin() {
        let mut gate = Gate::new(
            Arc::new(TokenTable::open()),
            "WorkerService",
            &[Role::Worker],
        );
        let req = gate.call(request(None)).expect("open");
        assert_eq!(Caller::of(&req), Caller::anonymous());
        assert!(Caller::anonymous().may_access("anyone"));
    }

    #[test]
    fn token_tables_refuse_short_repeated_or_unknown_role_entries_with_clear_errors() {
        let cases = [
            ("submit:a:short", "at least 16"),
            ("owner:a:0123456789abcdef0", "unknown role"),
            (
                "submit:a:0123456789abcdef0,admin:a:0123456789abcdef1",
                "two tokens are named",
            ),
            (
                "submit:a:0123456789abcdef0,admin:b:0123456789abcdef0",
                "repeats",
            ),
            ("submit-a-0123456789abcdef0", "not role:name:token"),
        ];
        for (text, wanted) in cases {
            let e = TokenTable::from_list(text, "SYLVA_COORDINATOR_TOKENS").expect_err(text);
            let message = e.to_string();
            assert!(message.contains(wanted), "{text}: {message}");
            assert!(message.starts_with("SYLVA_COORDINATOR_TOKENS"), "{message}");
            assert!(
                !message.contains("0123456789abcdef"),
                "a token leaks: {message}"
            );
        }
        let e = TokenTable::from_toml(
            "[[tokens]]\nname = \"a\"\nrole = \"submit\"\ntoken = \"0123456789abcdef0\"\ncolour = 1\n",
            "farm-tokens.toml",
        )
        .expect_err("unknown field");
        assert!(e.to_string().contains("colour"), "{e}");
        assert!(e.to_string().contains("line 5"), "{e}");
        let t = TokenTable::from_toml(
            "[[tokens]]\nname = \"a\"\nrole = \"admin\"\ntoken = \"0123456789abcdef0\"\n",
            "farm-tokens.toml",
        )
        .expect("valid");
        assert_eq!(t.len(), 1);
        assert_eq!(format!("{t:?}"), "[(\"a\", Admin)]");
    }
}
