//! What every run was made with, recorded in its `run.json` (issue 35): the build (the sha256 of
//! each executable it started), the source tree the launcher was built from (its commit and
//! whether tracked files differed from it when the run started), the launcher's command line, the
//! sha256 of every settings file the run read, and the machine. A study's `summary.json` lists
//! each run's, and says whether they come from more than one build; `kgrl experiment sim
//! --resume` refuses to add runs of another build to a study unless `--allow-mixed-builds`.
//!
//! The binaries' digests identify the build exactly. The commit and the dirty flag are the
//! source tree's (the folder this launcher was compiled from, `git` run there) at the run's
//! start: a tree changed after the build shows as another commit or as dirty, not as the build.

use std::collections::BTreeMap;
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::run::Binaries;

/// The build a run used: the executables' digests and the source tree's state.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Build {
    /// `git rev-parse HEAD` of the source tree (`None`: not a git checkout, or no `git`).
    pub commit: Option<String>,
    /// Whether tracked files differed from `commit` (`git status --porcelain
    /// --untracked-files=no` not empty).
    pub dirty: Option<bool>,
    /// sha256 (hex) of each executable by name: `kgrl` (this launcher), `learner`, `robot-agent`,
    /// `robot-agent-tools`, and `viz`, `vision`, `sim-arm` where they are built.
    pub binaries: BTreeMap<String, String>,
}

/// A run's provenance ([module docs](self)).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Provenance {
    #[serde(flatten)]
    pub build: Build,
    /// The launcher's command line, as it was given.
    pub command: String,
    /// sha256 (hex) of each settings file the run read, by path: the learner's, the vision
    /// host's, and each agent's as the launcher wrote it.
    pub settings: BTreeMap<String, String>,
    /// CPU model and core count ([`kgrl_session::machine`]).
    pub machine: String,
    /// Cores this process may use.
    pub cpus: usize,
    /// libtorch threads of the run's learner.
    pub learner_threads: usize,
}

/// The sha256 of the file at `path`, hex.
pub fn sha256_file(path: &Path) -> std::io::Result<String> {
    let mut file = std::fs::File::open(path)?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = file.read(&mut buf)?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher.finalize().iter().map(|b| format!("{b:02x}")).collect())
}

/// The source tree this launcher was compiled from (the workspace root).
pub fn source_tree() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn git(tree: &Path, args: &[&str]) -> Option<String> {
    let out = std::process::Command::new("git").arg("-C").arg(tree).args(args).output().ok()?;
    out.status.success().then(|| String::from_utf8_lossy(&out.stdout).into_owned())
}

impl Build {
    /// The build of `bins` and the state of the source tree now; an executable that cannot be
    /// read is an error naming it.
    pub fn of(bins: &Binaries) -> anyhow::Result<Self> {
        let tree = source_tree();
        let commit = git(&tree, &["rev-parse", "HEAD"]).map(|s| s.trim().to_owned());
        let dirty = commit
            .as_ref()
            .and_then(|_| git(&tree, &["status", "--porcelain", "--untracked-files=no"]))
            .map(|s| !s.trim().is_empty());
        let mut binaries = BTreeMap::new();
        if let Ok(exe) = std::env::current_exe() {
            binaries.insert(
                "kgrl".to_owned(),
                sha256_file(&exe).map_err(|e| anyhow::anyhow!("hashing {}: {e}", exe.display()))?,
            );
        }
        let named = [("learner", Some(&bins.learner)), ("robot-agent", Some(&bins.agent))];
        let more = [("robot-agent-tools", Some(&bins.agent_tools)), ("viz", bins.viz.as_ref())];
        let hosts = [("vision", bins.vision.as_ref()), ("sim-arm", bins.sim_arm.as_ref())];
        for (name, path) in named.into_iter().chain(more).chain(hosts) {
            if let Some(p) = path {
                let digest = sha256_file(p).map_err(|e| anyhow::anyhow!("hashing {}: {e}", p.display()))?;
                binaries.insert(name.to_owned(), digest);
            }
        }
        Ok(Self { commit, dirty, binaries })
    }

    /// A one-line description for messages (`commit 011ea31 (dirty), robot-agent 3f2a…`).
    pub fn describe(&self) -> String {
        let commit = match (&self.commit, self.dirty) {
            (Some(c), Some(true)) => format!("commit {} (dirty)", &c[..c.len().min(12)]),
            (Some(c), _) => format!("commit {}", &c[..c.len().min(12)]),
            (None, _) => "no commit".into(),
        };
        let bins: Vec<String> =
            self.binaries.iter().map(|(n, d)| format!("{n} {}", &d[..d.len().min(12)])).collect();
        format!("{commit}, {}", bins.join(", "))
    }

    /// The executables both builds have, with the same digests (an executable one of them lacks,
    /// e.g. `vision` not built, does not count).
    pub fn same_binaries(&self, other: &Build) -> bool {
        self.binaries.iter().all(|(n, d)| other.binaries.get(n).is_none_or(|o| o == d))
            && ["learner", "robot-agent"]
                .iter()
                .all(|n| self.binaries.contains_key(*n) == other.binaries.contains_key(*n))
    }
}

impl Provenance {
    /// `build` with the command line, the digests of `settings` (paths that are not readable
    /// files are left out), the machine and `learner_threads`.
    pub fn new(build: Build, settings: &[PathBuf], learner_threads: usize) -> Self {
        let settings = settings
            .iter()
            .filter_map(|p| sha256_file(p).ok().map(|d| (p.display().to_string(), d)))
            .collect();
        Self {
            build,
            command: std::env::args().collect::<Vec<_>>().join(" "),
            settings,
            machine: kgrl_session::machine(),
            cpus: std::thread::available_parallelism().map_or(0, |n| n.get()),
            learner_threads,
        }
    }
}

/// One run of a study as its summary lists it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunBuild {
    /// The run's folder, relative to the study's.
    pub run: String,
    /// `None`: the run's `run.json` records no provenance (written before it existed).
    pub provenance: Option<Provenance>,
}

/// Every run under study folder `out` (each folder with a `run.json`, not a `*.partial-*` one set
/// aside by `--resume`), in path order, and whether they come from more than one build (runs
/// without a recorded build do not count as another build).
pub fn study_builds(out: &Path) -> (Vec<RunBuild>, bool) {
    let mut dirs = Vec::new();
    let mut stack = vec![out.to_path_buf()];
    while let Some(d) = stack.pop() {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        for e in entries.flatten() {
            let p = e.path();
            let name = e.file_name().to_string_lossy().into_owned();
            if p.is_dir() && !name.contains(".partial-") && name != "checkpoints" {
                if p.join("run.json").is_file() {
                    dirs.push(p.clone());
                }
                stack.push(p);
            }
        }
    }
    dirs.sort();
    let runs: Vec<RunBuild> = dirs
        .iter()
        .map(|d| RunBuild {
            run: d.strip_prefix(out).unwrap_or(d).display().to_string(),
            provenance: crate::run::RunJson::read(d).and_then(|j| j.provenance),
        })
        .collect();
    let builds: Vec<&Build> = runs.iter().filter_map(|r| r.provenance.as_ref().map(|p| &p.build)).collect();
    let mixed = builds.iter().any(|b| !b.same_binaries(builds[0]));
    (runs, mixed)
}
