//! The tokens of the tests' coordinators with authentication: two submitters (`alice`, `bob`),
//! the workers (`farm`) and an admin (`root`), the table holding them, and the credentials that
//! present one.

use std::sync::Arc;

use sylva_coordinator::auth::TokenTable;
use sylva_coordinator::CoordinatorConfig;
use sylva_proto::auth::{BearerToken, Credentials};

/// Alice's `submit` token.
pub const ALICE: &str = "alice-submit-token-0001";
/// Bob's `submit` token.
pub const BOB: &str = "bob-submit-token-000002";
/// The workers' `worker` token (name `farm`).
pub const WORKER: &str = "farm-worker-token-00003";
/// The `admin` token (name `root`).
pub const ADMIN: &str = "root-admin-token-000004";

/// Credentials presenting token `t`, without TLS.
pub fn token(t: &str) -> Credentials {
    Credentials {
        token: BearerToken::new(t, "test").expect("a valid test token"),
        tls: Default::default(),
    }
}

/// A coordinator configuration holding the four tokens, otherwise the defaults.
pub fn config() -> CoordinatorConfig {
    let list =
        format!("submit:alice:{ALICE} submit:bob:{BOB} worker:farm:{WORKER} admin:root:{ADMIN}");
    CoordinatorConfig {
        tokens: Arc::new(TokenTable::from_list(&list, "test").expect("a valid token list")),
        ..CoordinatorConfig::default()
    }
}
