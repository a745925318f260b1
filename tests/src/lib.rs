//! Helpers shared by the workspace-level end-to-end tests in `tests/tests/`: the built binaries,
//! child processes that cannot outlive a failing test, and polling with a deadline.

pub mod netns;

use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus};
use std::time::{Duration, Instant};

/// A workspace binary next to the running test (`target/<profile>/deps/<test>` →
/// `target/<profile>/<name>`). Panics with the build command if it is missing.
pub fn bin(name: &str) -> PathBuf {
    let exe = std::env::current_exe().expect("the test's own path");
    let p = exe.parent().and_then(Path::parent).expect("target/<profile>/deps").join(name);
    assert!(p.is_file(), "{} not built; run `cargo test --workspace`", p.display());
    p
}

/// A learner settings file with small networks, so that a few episodes train in seconds on CPU
/// (the schedule is the thesis's): `dir/learner.toml`.
pub fn small_learner_settings(dir: &Path) -> PathBuf {
    let p = dir.join("learner.toml");
    std::fs::write(&p, "[tqc]\npreset = \"thesis-sim\"\nnet_arch = [32, 32]\nbatch_size = 32\n")
        .expect("writing learner.toml");
    p
}

/// The insertion's learner settings with small networks (19-D observation, 6-D action, the
/// thesis's robot schedule), `extra` TOML lines appended under `[tqc]`: `dir/learner-insertion.toml`.
pub fn small_insertion_learner_settings(dir: &Path, extra: &str) -> PathBuf {
    let p = dir.join("learner-insertion.toml");
    std::fs::write(
        &p,
        format!(
            "[env]\nobs_dim = 19\nact_dim = 6\n[tqc]\npreset = \"thesis-robot\"\nnet_arch = [32, 32]\nbatch_size = 32\ngradient_steps = 1\n{extra}"
        ),
    )
    .expect("writing learner-insertion.toml");
    p
}

/// The rows of a CSV file with a header (an `episodes.csv`) as numbers; NaN where a field is not
/// one (an agent id).
pub fn csv_numbers(path: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    text.lines()
        .skip(1)
        .map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap_or(f64::NAN)).collect())
        .collect()
}

/// The repository root (`.venv`, `scripts/`).
pub fn repo_root() -> PathBuf {
    // At run time first: cargo sets it for the test process, and a target dir shared between
    // checkouts (CI's persistent CARGO_TARGET_DIR) may hold a binary compiled in another one.
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .parent()
        .expect("tests/ is in the repository")
        .to_path_buf()
}

/// A child process that is stopped when dropped: SIGTERM first (so that it can clean up, e.g.
/// `viz --serve` stops its viewer), SIGKILL after 5 s. A failing assertion leaves nothing behind.
pub struct Proc(pub Child);

impl Proc {
    pub fn spawn(cmd: &mut Command) -> Self {
        Proc(cmd.spawn().expect("starting a test process"))
    }

    /// Sends SIGTERM.
    pub fn terminate(&self) {
        let _ = Command::new("kill").args(["-TERM", &self.0.id().to_string()]).status();
    }

    /// Waits for the exit, at most `limit`.
    pub fn wait_exit(&mut self, limit: Duration) -> ExitStatus {
        let deadline = Instant::now() + limit;
        loop {
            if let Some(st) = self.0.try_wait().expect("polling a test process") {
                return st;
            }
            assert!(Instant::now() < deadline, "process {} did not exit in {limit:?}", self.0.id());
            std::thread::sleep(Duration::from_millis(20));
        }
    }

    pub fn is_running(&mut self) -> bool {
        matches!(self.0.try_wait(), Ok(None))
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        if self.is_running() {
            self.terminate();
            let deadline = Instant::now() + Duration::from_secs(5);
            while Instant::now() < deadline && self.is_running() {
                std::thread::sleep(Duration::from_millis(50));
            }
        }
        let _ = self.0.kill();
        let _ = self.0.wait();
    }
}

/// Polls `f` every 20 ms until it holds; panics naming `what` after `limit`.
pub fn wait_until(what: &str, limit: Duration, mut f: impl FnMut() -> bool) {
    let deadline = Instant::now() + limit;
    while !f() {
        assert!(Instant::now() < deadline, "timed out waiting for {what}");
        std::thread::sleep(Duration::from_millis(20));
    }
}

/// Waits until something accepts TCP connections on `127.0.0.1:port`.
pub fn wait_for_port(port: u16, limit: Duration) {
    wait_until(&format!("port {port} to accept connections"), limit, || {
        std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
    });
}

/// The text of `rerun rrd print RRD` (the venv's viewer CLI, the SDK's version): one summary line
/// per chunk, `Chunk(…) with N rows (…) - /entity/path - data columns: […]`. Panics naming the
/// file when the CLI fails.
pub fn rrd_print(rrd: &Path) -> String {
    let out = Command::new(repo_root().join(".venv/bin/rerun"))
        .args(["rrd", "print"])
        .arg(rrd)
        .output()
        .unwrap_or_else(|e| panic!("running rerun rrd print {}: {e}", rrd.display()));
    assert!(
        out.status.success(),
        "rerun rrd print {}: {}",
        rrd.display(),
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// Rows per entity path over all chunks of [`rrd_print`]'s text.
pub fn rrd_rows_per_entity(text: &str) -> std::collections::BTreeMap<String, u64> {
    let mut rows = std::collections::BTreeMap::new();
    for line in text.lines().filter(|l| l.starts_with("Chunk(")) {
        let n: u64 = line
            .split(" with ")
            .nth(1)
            .and_then(|r| r.split(' ').next())
            .and_then(|n| n.parse().ok())
            .unwrap_or_else(|| panic!("no row count in `{line}`"));
        let path =
            line.split(" - ").nth(1).unwrap_or_else(|| panic!("no entity in `{line}`")).trim().to_string();
        *rows.entry(path).or_default() += n;
    }
    rows
}
