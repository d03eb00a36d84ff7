//! Progress reporting for long commands: an indicatif bar when stderr is a terminal, otherwise a
//! plain log line at every tenth of the work.

use std::io::IsTerminal;
use std::sync::atomic::{AtomicU64, Ordering};

use indicatif::{ProgressBar, ProgressStyle};

/// A progress reporter over `total` units.
pub struct Progress {
    bar: Option<ProgressBar>,
    total: u64,
    unit: &'static str,
    last_logged_tenth: AtomicU64,
}

impl Progress {
    /// Starts reporting.
    pub fn new(total: u64, unit: &'static str) -> Self {
        let bar = std::io::stderr().is_terminal().then(|| {
            let bar = ProgressBar::new(total);
            bar.set_style(
                ProgressStyle::with_template(
                    "{bar:40.green/black} {pos}/{len} {msg} [{elapsed_precise}, eta {eta}]",
                )
                .expect("the template is valid")
                .progress_chars("█▉▊▋▌▍▎▏ "),
            );
            bar.set_message(unit);
            bar
        });
        Self {
            bar,
            total,
            unit,
            last_logged_tenth: AtomicU64::new(0),
        }
    }

    /// Sets the number of units done.
    pub fn set(&self, done: u64) {
        match &self.bar {
            Some(bar) => bar.set_position(done),
            None => {
                let tenth = done * 10 / self.total.max(1);
                if self.last_logged_tenth.fetch_max(tenth, Ordering::Relaxed) < tenth {
                    tracing::info!("{done}/{} {} ({}%)", self.total, self.unit, tenth * 10);
                }
            }
        }
    }

    /// Prints a line for people above the bar (or logs it without a terminal).
    pub fn println(&self, line: &str) {
        match &self.bar {
            Some(bar) => bar.println(line),
            None => tracing::info!("{line}"),
        }
    }

    /// Stops reporting.
    pub fn finish(&self) {
        if let Some(bar) = &self.bar {
            bar.finish_and_clear();
        }
    }
}
