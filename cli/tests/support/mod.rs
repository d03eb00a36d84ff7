//! What the CLI's process tests share: a `sylva` child process with its output collected.

#![allow(clippy::unwrap_used, dead_code)]

use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, ExitStatus, Stdio};
use std::sync::{mpsc, Arc, Mutex};
use std::time::{Duration, Instant};

/// A `sylva` process of the test, its stdout and its log (stderr) collected as it runs; killed
/// when dropped.
pub struct Sylva {
    /// The process.
    pub child: Child,
    stdout: Arc<Mutex<String>>,
    log: Arc<Mutex<String>>,
}

/// Keeps every line of `stream` in `kept`, sending the lines that contain `needle` down `found`.
fn collect(
    stream: impl std::io::Read + Send + 'static,
    kept: Arc<Mutex<String>>,
    watch_for: Option<(&'static str, mpsc::Sender<String>)>,
) {
    std::thread::spawn(move || {
        for line in BufReader::new(stream).lines() {
            let Ok(line) = line else { break };
            if let Some((needle, found)) = &watch_for {
                if line.contains(needle) {
                    let _ = found.send(line.clone());
                }
            }
            let mut kept = kept.lock().unwrap();
            kept.push_str(&line);
            kept.push('\n');
        }
    });
}

impl Sylva {
    /// Starts `sylva args…` with `token` as `SYLVA_TOKEN` (none: unset). A stderr line that
    /// contains `watch_for`'s text is also sent down its channel.
    pub fn spawn(
        args: &[&str],
        token: Option<&str>,
        watch_for: Option<(&'static str, mpsc::Sender<String>)>,
    ) -> Sylva {
        Self::start(
            Command::new(env!("CARGO_BIN_EXE_sylva")),
            args,
            token,
            watch_for,
        )
    }

    /// [`Sylva::spawn`] inside the network namespace `netns` (`ip netns exec NETNS sylva args…`,
    /// which runs `sylva` in place of `ip`: the child is the `sylva` process itself).
    pub fn spawn_in(
        netns: &str,
        args: &[&str],
        token: Option<&str>,
        watch_for: Option<(&'static str, mpsc::Sender<String>)>,
    ) -> Sylva {
        let mut cmd = Command::new("ip");
        cmd.args(["netns", "exec", netns, env!("CARGO_BIN_EXE_sylva")]);
        Self::start(cmd, args, token, watch_for)
    }

    fn start(
        mut cmd: Command,
        args: &[&str],
        token: Option<&str>,
        watch_for: Option<(&'static str, mpsc::Sender<String>)>,
    ) -> Sylva {
        cmd.args(args)
            .env("RUST_LOG", "info")
            .env_remove("SYLVA_TOKEN")
            .env_remove("SYLVA_COORDINATOR_TOKENS")
            .stdout(Stdio::piped())
            .stderr(Stdio::piped());
        if let Some(token) = token {
            cmd.env("SYLVA_TOKEN", token);
        }
        let mut child = cmd.spawn().expect("the sylva binary starts");
        let (stdout, log) = Default::default();
        collect(child.stdout.take().unwrap(), Arc::clone(&stdout), None);
        collect(child.stderr.take().unwrap(), Arc::clone(&log), watch_for);
        Sylva { child, stdout, log }
    }

    /// The log so far.
    pub fn log(&self) -> String {
        self.log.lock().unwrap().clone()
    }

    /// Waits for the process to end within `limit`: its exit status, stdout and stderr.
    /// Waits up to `limit` for the process to end; its status, stdout and log.
    pub fn finish(mut self, limit: Duration) -> (ExitStatus, String, String) {
        let deadline = Instant::now() + limit;
        let status = loop {
            if let Some(status) = self.child.try_wait().unwrap() {
                break status;
            }
            assert!(
                Instant::now() < deadline,
                "sylva did not finish within {limit:?}; its log:\n{}",
                self.log()
            );
            std::thread::sleep(Duration::from_millis(50));
        };
        // The readers end at the pipes' end, shortly after the process.
        std::thread::sleep(Duration::from_millis(200));
        let stdout = self.stdout.lock().unwrap().clone();
        (status, stdout, self.log())
    }
}

impl Drop for Sylva {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Starts a coordinator with `start` (given the watch for its listening line) and waits up to a
/// minute for it to log "coordinator listening on ADDR"; returns it and that line.
pub fn until_listening(
    start: impl FnOnce(Option<(&'static str, mpsc::Sender<String>)>) -> Sylva,
) -> (Sylva, String) {
    let (found, listening) = mpsc::channel();
    let coordinator = start(Some(("coordinator listening on", found)));
    let line = listening
        .recv_timeout(Duration::from_secs(60))
        .unwrap_or_else(|_| panic!("the coordinator did not start:\n{}", coordinator.log()));
    (coordinator, line)
}

/// A path as a UTF-8 argument.
pub fn s(path: &Path) -> &str {
    path.to_str().expect("UTF-8 path")
}

/// Runs `sylva` with `args` to the end (log level `warn`) and returns what it printed.
pub fn run(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_sylva"))
        .args(args)
        .env("RUST_LOG", "warn")
        .output()
        .expect("running sylva")
}

/// Printed bytes as text.
pub fn text(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}
