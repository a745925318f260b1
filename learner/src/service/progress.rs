//! Progress display: an indicatif bar when stderr is a terminal, plain log lines otherwise.
//! [`LogWriter`] lets tracing print above the bar without tearing it.

use std::io::{IsTerminal, Write};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use indicatif::{ProgressBar, ProgressStyle};

use super::trainer::Snapshot;

static BAR: OnceLock<ProgressBar> = OnceLock::new();

/// A tracing writer to stderr that suspends the progress bar while it writes.
pub struct LogWriter;

impl Write for LogWriter {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        match BAR.get() {
            Some(bar) if !bar.is_finished() => bar.suspend(|| std::io::stderr().write_all(buf))?,
            _ => std::io::stderr().write_all(buf)?,
        }
        Ok(buf.len())
    }

    fn flush(&mut self) -> std::io::Result<()> {
        std::io::stderr().flush()
    }
}

/// The numbers shown each tick.
pub struct Line<'a> {
    pub snap: &'a Snapshot,
    pub rejected: u64,
    pub queue_full: u64,
    pub updates_per_s: f64,
}

impl Line<'_> {
    fn text(&self) -> String {
        let s = self.snap;
        format!(
            "updates {} ({:.0}/s, owed {}) | transitions {} from {} agent(s), episodes {} | buffer {}/{} | \
             policy v{} | critic {:.3} actor {:.3} α {:.3} | rejected {} dup {} gap {} full {}",
            s.updates,
            self.updates_per_s,
            s.owed,
            s.env_steps,
            s.agents,
            s.episodes,
            s.buffer_len,
            s.buffer_capacity,
            s.policy_version,
            s.critic_loss,
            s.actor_loss,
            s.ent_coef,
            self.rejected,
            s.duplicates,
            s.after_gap,
            self.queue_full,
        )
    }
}

pub enum Progress {
    Bar(ProgressBar),
    Lines { every: Duration, last: Option<Instant> },
}

impl Progress {
    /// A bar if stderr is a terminal (and `allow_bar`), else log lines every `every`.
    pub fn new(allow_bar: bool, max_updates: Option<u64>, every: Duration) -> Self {
        if allow_bar && std::io::stderr().is_terminal() {
            let bar = match max_updates {
                Some(n) => ProgressBar::new(n).with_style(
                    ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} {msg}")
                        .expect("valid template"),
                ),
                None => ProgressBar::new_spinner().with_style(
                    ProgressStyle::with_template("{spinner} [{elapsed_precise}] {msg}")
                        .expect("valid template"),
                ),
            };
            bar.enable_steady_tick(Duration::from_millis(250));
            let _ = BAR.set(bar.clone());
            Progress::Bar(bar)
        } else {
            Progress::Lines { every, last: None }
        }
    }

    pub fn tick(&mut self, line: &Line<'_>) {
        match self {
            Progress::Bar(bar) => {
                bar.set_position(line.snap.updates);
                bar.set_message(line.text());
            }
            Progress::Lines { every, last } => {
                if last.is_none_or(|t| t.elapsed() >= *every) {
                    *last = Some(Instant::now());
                    tracing::info!("{}", line.text());
                }
            }
        }
    }

    pub fn finish(&self) {
        if let Progress::Bar(bar) = self {
            bar.abandon();
        }
    }
}
