//! The `sylva` command-line tool: renders scenes, runs the coordinator and workers, submits jobs,
//! solves lattice-Boltzmann lighting, writes demo scenes and runs benchmarks. Each subcommand lives
//! in its own module under `cmd/`.

mod cmd;
mod progress;

use clap::{Parser, Subcommand};

/// sylva: a render farm for forest ecosystems.
#[derive(Parser)]
#[command(name = "sylva", version, about, long_about = None)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Render a scene (default: the built-in beech forest) to PNG and/or EXR.
    Render(cmd::render::RenderArgs),
    /// Benchmarks that print figures for BENCHMARKS.md.
    #[command(subcommand)]
    Bench(cmd::bench::BenchCommand),
    /// Run a coordinator: the gRPC services that workers and clients talk to.
    // Boxed: its settings make it by far the largest variant.
    Coordinator(Box<cmd::coordinator::CoordinatorArgs>),
    /// Run a worker (one loop per adapter) for a coordinator.
    Worker(cmd::worker::WorkerArgs),
    /// Submit a scene to a coordinator, follow it and write the outputs.
    Submit(cmd::submit::SubmitArgs),
    /// Show a coordinator's jobs, workers and throughput.
    Status(cmd::status::StatusArgs),
    /// Write the outputs of a finished job to files.
    Fetch(cmd::fetch::FetchArgs),
    /// Write, inspect or export scenes.
    #[command(subcommand)]
    Scene(cmd::scene::SceneCommand),
    /// Solve lattice-Boltzmann lighting on a density volume or a species; picture the field.
    Lb(cmd::lb::LbArgs),
}

/// An error and its causes on one line, each cause once: many errors already name their cause
/// in their own message, and `{:#}` would repeat it.
fn report(e: &anyhow::Error) -> String {
    let mut out = e.to_string();
    for cause in e.chain().skip(1) {
        let text = cause.to_string();
        if !out.contains(&text) {
            out.push_str(": ");
            out.push_str(&text);
        }
    }
    out
}

/// Whether log lines get ANSI colours: only when stderr (where they go) is a terminal and
/// `NO_COLOR` is unset or empty.
fn log_colours() -> bool {
    use std::io::IsTerminal;
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

fn main() -> std::process::ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()),
        )
        .with_writer(std::io::stderr)
        // Colour only on a terminal: a log redirected to a file or a pipe stays plain text.
        .with_ansi(log_colours())
        .init();
    let cli = Cli::parse();
    let result = match cli.command {
        Command::Render(a) => cmd::render::run(a),
        Command::Bench(c) => cmd::bench::run(c),
        Command::Scene(c) => cmd::scene::run(c),
        Command::Lb(a) => cmd::lb::run(a),
        Command::Coordinator(a) => cmd::coordinator::run(*a),
        Command::Worker(a) => cmd::worker::run(a),
        Command::Submit(a) => cmd::submit::run(a),
        Command::Status(a) => cmd::status::run(a),
        Command::Fetch(a) => cmd::fetch::run(a),
    };
    match result {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", report(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::report;

    #[test]
    fn error_report_names_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "no such file");
        // A message that already names its cause, with context on top.
        let e = anyhow::Error::new(std::io::Error::other(format!("farm.toml: {io}")))
            .context("reading the config");
        assert_eq!(report(&e), "reading the config: farm.toml: no such file");
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(report(&plain), "outer: inner");
    }
}
