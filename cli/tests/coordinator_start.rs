//! `sylva coordinator` refusing to start, run as the real binary: on an address other hosts can
//! reach with neither tokens nor TLS, and with a flag out of range. Each must exit non-zero at
//! once with an error that says why, before it listens, and never panic.

#![allow(clippy::unwrap_used)]

use std::time::Duration;

mod support;

use support::Sylva;

/// Runs `sylva coordinator args…` (no token in its environment), which must fail: its stderr.
fn refused(args: &[&str]) -> String {
    let mut all = vec!["coordinator"];
    all.extend_from_slice(args);
    let (status, _, log) = Sylva::spawn(&all, None, None).finish(Duration::from_secs(30));
    assert!(!status.success(), "it started: {status}\n{log}");
    assert!(!log.contains("panicked"), "{log}");
    assert!(!log.contains("coordinator listening on"), "{log}");
    log
}

#[test]
fn an_open_coordinator_on_a_non_loopback_address_exits_naming_the_address_and_insecure() {
    let log = refused(&["--listen", "0.0.0.0:0", "--ephemeral"]);
    assert!(log.contains("refusing to listen on 0.0.0.0:0"), "{log}");
    assert!(log.contains("neither tokens nor TLS"), "{log}");
    assert!(log.contains("--insecure"), "{log}");
}

#[test]
fn an_absurd_lease_timeout_exits_with_an_error_naming_the_flag_not_a_panic() {
    let log = refused(&[
        "--lease-timeout-s",
        "1e30",
        "--ephemeral",
        "--listen",
        "127.0.0.1:0",
    ]);
    assert!(log.contains("error: --lease-timeout-s"), "{log}");
    assert!(log.contains("must be a number of seconds"), "{log}");
}
