//! The experiment runner: every (method, seed) of a study as a full training run through the real
//! processes ([`crate::run`]), `--jobs` of them at a time, then the study's `summary.json` and
//! figures ([`crate::plots`]), all re-derivable from the files on disk (`kgrl plot DIR`).
//!
//! Layout of a study folder:
//!
//! ```text
//! <out>/scene.json                      the 2-D scene (robot-agent-tools sim2d geometry)
//! <out>/<method>/seed-<s>/episodes.csv  one row per episode (see record::EPISODE_COLUMNS)
//! <out>/<method>/seed-<s>/run.json      spec, wall clock, learner updates, t_s
//! <out>/<method>/seed-<s>/trajectories.csv, null_trajectory.csv, *.log, checkpoints/
//! <out>/<method>/seed-<s>/run.mcap      every message of the run (`kgrl run`; `--no-mcap`)
//! <out>/summary.json                    per method: the figures the thesis reports
//! <out>/learning_curves.png             Fig 6.3/6.5 panels
//! <out>/exploration-<method>.png        Fig 6.1/6.2/6.4 (first seed: first and last episodes)
//! ```

use std::collections::VecDeque;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use anyhow::{bail, Context};
use indicatif::{MultiProgress, ProgressBar, ProgressDrawTarget, ProgressStyle};
use kgrl_protocol::Method;
use serde::{Deserialize, Serialize};

use crate::plots::{exploration, learning_curves, ExplorationPanel, StudyRows};
use crate::provenance::{study_builds, Build, RunBuild};
use crate::run::{run_training, Binaries, RunJson, RunSpec};
use crate::stats::{first_reaching, mean, moving_average, tail_mean};
use kgrl_log::records::{read_episodes, read_points, EpisodeRow, Scene, Trajectories};
use kgrl_robot_agent::run_settings::{Adapter, RunSettings};

/// A study: methods × seeds, each a run of `episodes` episodes.
#[derive(Debug, Clone)]
pub struct StudySpec {
    pub methods: Vec<Method>,
    pub seeds: Vec<u64>,
    pub episodes: u64,
    pub agents: u32,
    pub jobs: usize,
    pub out: PathBuf,
    pub learner_settings: Option<PathBuf>,
    pub learner_threads: usize,
    /// The command line, recorded in the summary.
    pub command: String,
    /// Record every run for the Rerun viewer (`<run>/recording.rrd`).
    pub rerun_recording: bool,
    /// Log every run's messages to `<run>/run.mcap`.
    pub mcap_log: bool,
    /// Every run's agents' settings ([`RunSpec::agent`]: the adapter, the demonstrations, …).
    pub agent: RunSettings,
    /// Keep the runs already complete in `out` (a `run.json` of the same spec, not interrupted,
    /// with every episode) and run only the others; an incomplete run folder is moved aside to
    /// `seed-<s>.partial-<unix time>` first. The study's wall clock adds up over the invocations.
    pub resume: bool,
    /// With `resume`: keep complete runs of another build too (or of no recorded build); the
    /// summary then says `mixed_builds`. Without it such a run is an error that names both builds.
    pub allow_mixed_builds: bool,
}

/// The run folder of (method, seed).
pub fn run_dir(out: &Path, method: Method, seed: u64) -> PathBuf {
    out.join(method.to_string()).join(format!("seed-{seed}"))
}

/// Runs every (method, seed), then summarises. Runs that fail are reported and the others go on;
/// the error lists them.
pub fn run_study(spec: &StudySpec, bins: &Binaries, stop: Arc<AtomicBool>) -> anyhow::Result<Summary> {
    crate::run::check_base_agent_settings(&spec.agent, "the agents' settings")?;
    std::fs::create_dir_all(&spec.out).with_context(|| format!("creating {}", spec.out.display()))?;
    let sim2d = spec.agent.adapter == Adapter::Sim2d;
    if sim2d {
        let scene = scene_from_agent(&bins.agent_tools)?;
        std::fs::write(spec.out.join("scene.json"), serde_json::to_vec_pretty(&scene)?)?;
    }
    let started = Instant::now();
    // Seed by seed, every method of a seed before the next seed: a study stopped early (see
    // `resume`) compares the methods on the same seeds.
    let mut runs: Vec<RunSpec> = spec
        .seeds
        .iter()
        .flat_map(|&s| spec.methods.iter().map(move |&m| (m, s)))
        .map(|(method, seed)| RunSpec {
            method,
            seed,
            episodes: spec.episodes,
            agents: spec.agents,
            out_dir: run_dir(&spec.out, method, seed),
            prefix: format!("kgrl/{method}/s{seed}"),
            learner_settings: spec.learner_settings.clone(),
            learner_threads: spec.learner_threads,
            trajectory_episodes: 5,
            learner_start_timeout: Duration::from_secs(120),
            rerun_scene: (spec.rerun_recording && sim2d).then(|| spec.out.join("scene.json")),
            mcap_log: spec.mcap_log,
            agent: spec.agent.clone(),
            vision_config: None,
            controller: None,
        })
        .collect();
    let mut earlier_wall_clock_s = 0.0;
    let mut invocations = 1;
    if spec.resume {
        let build = Build::of(bins)?;
        runs = keep_incomplete_runs(runs, &build, spec.allow_mixed_builds)?;
        if let Some(previous) = RecordedStudy::read(&spec.out) {
            earlier_wall_clock_s = previous.wall_clock_s.unwrap_or(0.0);
            invocations += previous.invocations.unwrap_or(1);
        }
    }
    let failures = execute_runs(runs, bins, &stop, spec.jobs);
    let mut summary = summarize(&spec.out, &spec.methods, &spec.seeds)?;
    summary.wall_clock_s = earlier_wall_clock_s + started.elapsed().as_secs_f64();
    summary.invocations = invocations;
    summary.command = spec.command.clone();
    summary.jobs = spec.jobs;
    finish_study(&spec.out, &summary, &failures, &stop)?;
    Ok(summary)
}

/// `--resume`: the runs of `runs` that still have to run. A run folder whose `run.json` records
/// the same run, complete, is kept; one without a complete `run.json` is moved aside
/// (nothing is deleted); one that records a different run (other episodes, agents, adapter,
/// settings) is an error that names it, so two studies never mix in one folder. A complete run
/// of another build than `build` (other binaries, or none recorded) is an error naming both,
/// unless `allow_mixed_builds`.
pub fn keep_incomplete_runs(
    runs: Vec<RunSpec>,
    build: &Build,
    allow_mixed_builds: bool,
) -> anyhow::Result<Vec<RunSpec>> {
    let mut todo = Vec::new();
    for run in runs {
        let dir = &run.out_dir;
        if !dir.exists() {
            todo.push(run);
            continue;
        }
        match RunJson::read(dir) {
            Some(done) if !done.interrupted => {
                let (a, b) = (&done.spec, &run);
                let same = a.method == b.method
                    && a.seed == b.seed
                    && a.episodes == b.episodes
                    && a.agents == b.agents
                    && a.learner_settings == b.learner_settings
                    && a.agent == b.agent;
                if !same {
                    bail!(
                        "--resume: {} holds a different run ({} episodes × {} agent(s), learner settings \
                         {:?}, agent settings {}); this study asks for {} × {} ({:?}, {}): use another --out",
                        dir.display(),
                        a.episodes,
                        a.agents,
                        a.learner_settings,
                        a.agent.to_table().map(|t| t.to_string()).unwrap_or_default().trim(),
                        b.episodes,
                        b.agents,
                        b.learner_settings,
                        b.agent.to_table().map(|t| t.to_string()).unwrap_or_default().trim(),
                    );
                }
                let want = (b.episodes * b.agents as u64) as usize;
                let other_build = match &done.provenance {
                    Some(p) if p.build.same_binaries(build) => None,
                    Some(p) => Some(p.build.describe()),
                    None => Some("no recorded build (written before provenance was recorded)".to_owned()),
                };
                if let (Some(theirs), true, false) =
                    (&other_build, done.episodes_recorded >= want, allow_mixed_builds)
                {
                    bail!(
                        "--resume: {} was run by another build ({theirs}); this one is {}: rebuild that one, \
                         use another --out, or give --allow-mixed-builds (the summary then says mixed_builds)",
                        dir.display(),
                        build.describe()
                    );
                }
                if done.episodes_recorded >= want {
                    tracing::info!(dir = %dir.display(), "--resume: run already complete; kept");
                    continue;
                }
                set_aside(dir)?;
            }
            _ => set_aside(dir)?,
        }
        todo.push(run);
    }
    Ok(todo)
}

/// Moves an incomplete run folder to `<dir>.partial-<unix seconds>`.
fn set_aside(dir: &Path) -> anyhow::Result<()> {
    let secs = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_secs());
    let name = format!("{}.partial-{secs}", dir.file_name().and_then(|n| n.to_str()).unwrap_or("run"));
    let aside = dir.with_file_name(name);
    std::fs::rename(dir, &aside)
        .with_context(|| format!("--resume: moving incomplete {} aside", dir.display()))?;
    tracing::warn!(from = %dir.display(), to = %aside.display(), "--resume: incomplete run moved aside; it runs again");
    Ok(())
}

/// Writes a study's `summary.json` into `out`, then turns failed runs or an early stop into the
/// study's error (what ran stays on disk and in the summary).
pub fn finish_study(
    out: &Path,
    summary: &impl Serialize,
    failures: &[String],
    stop: &AtomicBool,
) -> anyhow::Result<()> {
    std::fs::write(out.join("summary.json"), serde_json::to_vec_pretty(summary)?)?;
    if !failures.is_empty() {
        bail!("{} run(s) failed:\n  {}", failures.len(), failures.join("\n  "));
    }
    if stop.load(std::sync::atomic::Ordering::Relaxed) {
        bail!("stopped before the study finished; what ran is in {}", out.display());
    }
    Ok(())
}

/// Runs every spec in `runs` through the real processes, `jobs` at a time, with a progress bar
/// each; returns one line per failed run (the others go on). Stops taking new runs once `stop` is
/// set.
pub fn execute_runs(runs: Vec<RunSpec>, bins: &Binaries, stop: &Arc<AtomicBool>, jobs: usize) -> Vec<String> {
    let multi = MultiProgress::new();
    if !std::io::IsTerminal::is_terminal(&std::io::stderr()) {
        multi.set_draw_target(ProgressDrawTarget::hidden());
    }
    let style =
        ProgressStyle::with_template("{prefix:>28} [{bar:30}] {pos:>4}/{len} ep {elapsed_precise} {msg}")
            .expect("valid template")
            .progress_chars("=> ");
    let queue = Arc::new(Mutex::new(VecDeque::from(runs)));
    let failures = Arc::new(Mutex::new(Vec::<String>::new()));
    std::thread::scope(|scope| {
        for _ in 0..jobs.max(1) {
            let (queue, failures, stop, multi, style) =
                (queue.clone(), failures.clone(), stop.clone(), multi.clone(), style.clone());
            scope.spawn(move || loop {
                let Some(run) = queue.lock().unwrap().pop_front() else { break };
                if stop.load(std::sync::atomic::Ordering::Relaxed) {
                    break;
                }
                let label = run.out_dir.display().to_string();
                let bar = multi.add(ProgressBar::new(run.episodes).with_style(style.clone()));
                bar.set_prefix(format!("{} seed {}", run.method, run.seed));
                tracing::info!(method = %run.method, seed = run.seed, dir = %label, "run started");
                match run_training(&run, bins, &bar, &stop) {
                    Ok(r) => {
                        let rate =
                            r.rows.iter().filter(|x| x.success).count() as f64 / r.rows.len().max(1) as f64;
                        bar.finish_with_message(format!(
                            "done in {:.0} s, success {rate:.2}",
                            r.wall_clock_s
                        ));
                        tracing::info!(
                            method = %run.method,
                            seed = run.seed,
                            dir = %label,
                            episodes = r.rows.len(),
                            success_rate = rate,
                            wall_clock_s = r.wall_clock_s,
                            "run finished"
                        );
                    }
                    Err(e) => {
                        bar.abandon_with_message("failed");
                        tracing::error!("{e:#}");
                        failures.lock().unwrap().push(format!("{label}: {e:#}"));
                    }
                }
            });
        }
    });
    let failures = std::mem::take(&mut *failures.lock().unwrap());
    failures
}

/// `robot-agent-tools sim2d geometry` (`tools`: that binary).
pub fn scene_from_agent(tools: &Path) -> anyhow::Result<Scene> {
    let agent = tools;
    let out = std::process::Command::new(agent)
        .args(["sim2d", "geometry"])
        .output()
        .with_context(|| format!("running {} sim2d geometry", agent.display()))?;
    if !out.status.success() {
        bail!("{} sim2d geometry failed: {}", agent.display(), String::from_utf8_lossy(&out.stderr));
    }
    serde_json::from_slice(&out.stdout)
        .context("parsing the scene printed by `robot-agent-tools sim2d geometry`")
}

/// Per method: what the thesis reports, over the seeds found on disk.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct MethodSummary {
    pub seeds: usize,
    pub seed_list: Vec<u64>,
    pub episodes: usize,
    /// Success over the last 50 episodes, mean over seeds.
    pub final50_success_mean: f64,
    pub final50_success_per_seed: Vec<f64>,
    /// Per seed: the first episode (0-based, as in episodes.csv; at least 9, a full window) at
    /// which the moving average of 10 of the success reaches 0.9, or null.
    pub first_episode_success_ge_0_9: Vec<Option<u64>>,
    /// Executed steps inside the restricted zone, summed over seeds and episodes.
    pub restricted_zone_entries: u64,
    /// Sum of the runs' wall-clock times, s.
    pub wall_clock_s: f64,
    pub final50_return_mean: f64,
    pub final50_obstacle_cost_mean: f64,
    pub final50_action_cost_mean: f64,
    pub first10_obstacle_cost_mean: f64,
    pub first10_success_mean: f64,
    /// Learner gradient steps per run (last metrics seen).
    pub learner_updates_per_seed: Vec<Option<u64>>,
}

/// `summary.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Summary {
    pub methods: std::collections::BTreeMap<String, MethodSummary>,
    /// The whole study's wall clock, s (0 when re-derived by `kgrl plot`).
    pub wall_clock_s: f64,
    pub jobs: usize,
    /// How many `kgrl experiment` invocations ran this study (more than 1 with `--resume`).
    #[serde(default = "one")]
    pub invocations: u32,
    pub command: String,
    pub machine: String,
    /// Every run's provenance as its `run.json` records it ([`crate::provenance`]).
    #[serde(default)]
    pub runs: Vec<RunBuild>,
    /// The runs come from more than one build (`--resume --allow-mixed-builds`).
    #[serde(default)]
    pub mixed_builds: bool,
}

fn one() -> u32 {
    1
}

/// What only the real runs of a study knew, as its `summary.json` recorded it: kept when the
/// summary is re-derived (`kgrl plot`) or the study resumed (`--resume`). `None` where the file
/// does not have the field.
///
/// Read as plain JSON, field by field: a figure that was NaN is `null` in the file and would not
/// parse back into the typed summary, and that must not lose these.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct RecordedStudy {
    pub wall_clock_s: Option<f64>,
    pub jobs: Option<usize>,
    pub invocations: Option<u32>,
    pub command: Option<String>,
    pub machine: Option<String>,
}

impl RecordedStudy {
    /// From `summary.json` in study folder `out`; `None` without a readable JSON file there.
    pub fn read(out: &Path) -> Option<Self> {
        let bytes = std::fs::read(out.join("summary.json")).ok()?;
        let v: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
        let text = |k: &str| v.get(k).and_then(|x| x.as_str()).map(str::to_owned);
        Some(Self {
            wall_clock_s: v.get("wall_clock_s").and_then(|x| x.as_f64()),
            jobs: v.get("jobs").and_then(|x| x.as_u64()).map(|n| n as usize),
            invocations: v.get("invocations").and_then(|x| x.as_u64()).map(|n| n as u32),
            command: text("command"),
            machine: text("machine"),
        })
    }

    /// Puts the recorded fields into `(wall_clock_s, jobs, command, machine)`, leaving those the
    /// file did not have.
    pub fn keep_in(
        self,
        wall_clock_s: &mut f64,
        jobs: &mut usize,
        command: &mut String,
        machine: &mut String,
    ) {
        if let Some(v) = self.wall_clock_s {
            *wall_clock_s = v;
        }
        if let Some(v) = self.jobs {
            *jobs = v;
        }
        if let Some(v) = self.command {
            *command = v;
        }
        if let Some(v) = self.machine {
            *machine = v;
        }
    }
}

/// Reads every run of `methods × seeds` under `out`, writes the figures, returns the summary
/// (also the on-disk `summary.json` when called by `kgrl plot`). Missing runs, and runs whose
/// `run.json` says they were interrupted, are skipped with a warning; a study without any run is
/// an error.
pub fn summarize(out: &Path, methods: &[Method], seeds: &[u64]) -> anyhow::Result<Summary> {
    let mut rows_by_method: StudyRows = Vec::new();
    let mut summary = Summary {
        methods: Default::default(),
        wall_clock_s: 0.0,
        jobs: 0,
        invocations: 1,
        command: String::new(),
        machine: kgrl_session::machine(),
        runs: vec![],
        mixed_builds: false,
    };
    (summary.runs, summary.mixed_builds) = study_builds(out);
    for &m in methods {
        let mut runs = Vec::new();
        let mut ms = MethodSummary {
            seeds: 0,
            seed_list: vec![],
            episodes: 0,
            final50_success_mean: f64::NAN,
            final50_success_per_seed: vec![],
            first_episode_success_ge_0_9: vec![],
            restricted_zone_entries: 0,
            wall_clock_s: 0.0,
            final50_return_mean: f64::NAN,
            final50_obstacle_cost_mean: f64::NAN,
            final50_action_cost_mean: f64::NAN,
            first10_obstacle_cost_mean: f64::NAN,
            first10_success_mean: f64::NAN,
            learner_updates_per_seed: vec![],
        };
        let (mut ret, mut obs, mut act, mut obs10, mut suc10) = (vec![], vec![], vec![], vec![], vec![]);
        for &s in seeds {
            let dir = run_dir(out, m, s);
            let csv = dir.join("episodes.csv");
            if !csv.is_file() {
                tracing::warn!("no {}; skipped", csv.display());
                continue;
            }
            if RunJson::read(&dir).is_some_and(|j| j.interrupted) {
                tracing::warn!(dir = %dir.display(), "interrupted run (stopped before its last episode); skipped");
                continue;
            }
            let rows: Vec<EpisodeRow> =
                read_episodes(&csv)?.into_iter().filter(|r| r.agent_id == "a0").collect();
            let success: Vec<f64> = rows.iter().map(|r| r.success as u8 as f64).collect();
            let f = |g: fn(&EpisodeRow) -> f64| rows.iter().map(g).collect::<Vec<f64>>();
            ms.seeds += 1;
            ms.seed_list.push(s);
            ms.episodes = ms.episodes.max(rows.len());
            ms.final50_success_per_seed.push(tail_mean(&success, 50));
            // The moving average of 10 counts from the 10th episode on (a full window).
            let ma = moving_average(&success, 10);
            ms.first_episode_success_ge_0_9
                .push(first_reaching(ma.get(9..).unwrap_or(&[]), 0.9).map(|i| rows[i + 9].episode));
            ms.restricted_zone_entries += rows.iter().map(|r| r.restricted_zone_entries as u64).sum::<u64>();
            ret.push(tail_mean(&f(|r| r.episode_return), 50));
            obs.push(tail_mean(&f(|r| r.obstacle_cost), 50));
            act.push(tail_mean(&f(|r| r.action_cost), 50));
            obs10.push(mean(&f(|r| r.obstacle_cost)[..rows.len().min(10)]));
            suc10.push(mean(&success[..rows.len().min(10)]));
            let (wall_clock_s, updates) = RunJson::figures(&dir);
            ms.wall_clock_s += wall_clock_s;
            ms.learner_updates_per_seed.push(updates);
            runs.push(rows);
        }
        if ms.seeds == 0 {
            continue;
        }
        ms.final50_success_mean = mean(&ms.final50_success_per_seed);
        ms.final50_return_mean = mean(&ret);
        ms.final50_obstacle_cost_mean = mean(&obs);
        ms.final50_action_cost_mean = mean(&act);
        ms.first10_obstacle_cost_mean = mean(&obs10);
        ms.first10_success_mean = mean(&suc10);
        summary.methods.insert(m.to_string(), ms);
        rows_by_method.push((m.to_string(), runs));
    }
    if rows_by_method.is_empty() {
        bail!("no runs with an episodes.csv under {}", out.display());
    }
    learning_curves(&rows_by_method, &out.join("learning_curves.png"))?;
    let scene: Scene = serde_json::from_slice(
        &std::fs::read(out.join("scene.json"))
            .with_context(|| format!("reading {}/scene.json", out.display()))?,
    )
    .context("parsing scene.json")?;
    for (name, runs) in &rows_by_method {
        let m: Method = name.parse().map_err(|e| anyhow::anyhow!("{e}"))?;
        let Some(&seed) = summary.methods[name].seed_list.first() else { continue };
        let dir = run_dir(out, m, seed);
        let traj = Trajectories::read(&dir.join("trajectories.csv")).unwrap_or_default();
        let null = read_points(&dir.join("null_trajectory.csv")).unwrap_or_default();
        let t_s = RunJson::read(&dir).and_then(|j| j.t_s).map_or(scene.t_s, |t| t as usize);
        let rows = &runs[0];
        let n = rows.len() as u64;
        let first: Vec<u64> = (0..n.min(5)).collect();
        let last: Vec<u64> = (n.saturating_sub(5)..n).collect();
        let panels = [
            ExplorationPanel {
                title: format!("episodes {}–{} (start)", 0, n.min(5).saturating_sub(1)),
                episodes: first,
                trajectories: &traj,
                rows,
            },
            ExplorationPanel {
                title: format!("episodes {}–{} (end)", n.saturating_sub(5), n.saturating_sub(1)),
                episodes: last,
                trajectories: &traj,
                rows,
            },
        ];
        exploration(
            &scene,
            &null,
            t_s,
            &panels,
            &format!("{name}, seed {seed}: exploration before and after training"),
            &out.join(format!("exploration-{name}.png")),
        )?;
    }
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn what_a_run_recorded_survives_a_null_figure_and_missing_fields() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(RecordedStudy::read(dir.path()), None, "no summary.json");
        // A NaN mean is written as null: the typed summary no longer parses, the record does.
        let nan = serde_json::to_string(&serde_json::json!({ "final50_success_mean": f64::NAN })).unwrap();
        assert!(nan.contains("null"), "{nan}");
        std::fs::write(
            dir.path().join("summary.json"),
            format!(r#"{{"methods":{{"kgrl":{nan}}},"wall_clock_s":812.5,"jobs":2,"invocations":3,"command":"kgrl experiment sim","machine":"m"}}"#),
        )
        .unwrap();
        assert!(serde_json::from_slice::<Summary>(&std::fs::read(dir.path().join("summary.json")).unwrap())
            .is_err());
        let r = RecordedStudy::read(dir.path()).unwrap();
        assert_eq!(r.wall_clock_s, Some(812.5));
        assert_eq!((r.jobs, r.invocations), (Some(2), Some(3)));
        let (mut wall, mut jobs, mut command, mut machine) = (0.0, 1, "new".to_string(), "here".to_string());
        r.keep_in(&mut wall, &mut jobs, &mut command, &mut machine);
        assert_eq!((wall, jobs, command.as_str(), machine.as_str()), (812.5, 2, "kgrl experiment sim", "m"));

        // Fields the file lacks leave what the caller has.
        std::fs::write(dir.path().join("summary.json"), r#"{"wall_clock_s":5.0}"#).unwrap();
        let (mut wall, mut jobs, mut command, mut machine) = (0.0, 1, "new".to_string(), "here".to_string());
        RecordedStudy::read(dir.path()).unwrap().keep_in(&mut wall, &mut jobs, &mut command, &mut machine);
        assert_eq!((wall, jobs, command.as_str(), machine.as_str()), (5.0, 1, "new", "here"));
        std::fs::write(dir.path().join("summary.json"), "not json").unwrap();
        assert_eq!(RecordedStudy::read(dir.path()), None);
    }

    fn spec(out: &Path, method: Method, seed: u64, episodes: u64) -> RunSpec {
        RunSpec {
            method,
            seed,
            episodes,
            agents: 1,
            out_dir: run_dir(out, method, seed),
            prefix: format!("kgrl/{method}/s{seed}"),
            learner_settings: None,
            learner_threads: 1,
            trajectory_episodes: 5,
            learner_start_timeout: Duration::from_secs(120),
            rerun_scene: None,
            mcap_log: false,
            agent: RunSettings::default(),
            vision_config: None,
            controller: None,
        }
    }

    /// A build whose executables' digests are `tag`.
    fn build(tag: &str) -> Build {
        let binaries = ["learner", "robot-agent"].iter().map(|n| (n.to_string(), tag.to_string())).collect();
        Build { commit: Some(format!("commit-{tag}")), dirty: Some(false), binaries }
    }

    fn provenance(tag: &str) -> crate::provenance::Provenance {
        crate::provenance::Provenance::new(build(tag), &[], 1)
    }

    fn write_run_json(run: &RunSpec, episodes_recorded: usize, interrupted: bool) {
        write_run_json_of(run, episodes_recorded, interrupted, Some(provenance("b1")));
    }

    fn write_run_json_of(
        run: &RunSpec,
        episodes_recorded: usize,
        interrupted: bool,
        provenance: Option<crate::provenance::Provenance>,
    ) {
        std::fs::create_dir_all(&run.out_dir).unwrap();
        let j = RunJson {
            spec: run.clone(),
            episodes_recorded,
            wall_clock_s: 12.0,
            interrupted,
            learner_updates: Some(100),
            t_s: Some(60),
            episodes_recovered: 0,
            provenance,
        };
        std::fs::write(run.out_dir.join("run.json"), serde_json::to_vec(&j).unwrap()).unwrap();
        std::fs::write(run.out_dir.join("episodes.csv"), "recorded").unwrap();
    }

    #[test]
    fn resume_keeps_complete_runs_and_sets_incomplete_ones_aside() {
        let out = tempfile::tempdir().unwrap();
        let (m, e) = (Method::EuKgrl, 4);
        let runs: Vec<RunSpec> = (0..5).map(|s| spec(out.path(), m, s, e)).collect();
        write_run_json(&runs[0], 4, false); // complete: kept
        write_run_json(&runs[1], 4, true); // stopped on a signal: runs again
        write_run_json(&runs[2], 2, false); // fewer episodes than asked: runs again
        std::fs::create_dir_all(&runs[3].out_dir).unwrap(); // no run.json: runs again
                                                            // runs[4] has no folder at all: runs.
        let todo = keep_incomplete_runs(runs, &build("b1"), false).unwrap();
        assert_eq!(todo.iter().map(|r| r.seed).collect::<Vec<_>>(), [1, 2, 3, 4]);
        let method_dir = out.path().join(m.to_string());
        assert!(method_dir.join("seed-0/run.json").is_file(), "the complete run stays where it was");
        for s in 1..4 {
            assert!(!method_dir.join(format!("seed-{s}")).exists(), "seed {s} was not moved aside");
        }
        let mut aside: Vec<String> = std::fs::read_dir(&method_dir)
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .filter(|n| n.contains(".partial-"))
            .collect();
        aside.sort();
        assert_eq!(aside.len(), 3, "{aside:?}");
        assert!(aside[0].starts_with("seed-1.partial-") && aside[2].starts_with("seed-3.partial-"));
        // What was recorded survives in the folder set aside.
        let kept = method_dir.join(&aside[0]).join("episodes.csv");
        assert_eq!(std::fs::read_to_string(kept).unwrap(), "recorded");
    }

    #[test]
    fn the_summary_leaves_interrupted_runs_out() {
        let out = tempfile::tempdir().unwrap();
        let committed =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/sim-study-reduced/scene.json");
        std::fs::copy(committed, out.path().join("scene.json")).unwrap();
        for (seed, interrupted) in [(0, false), (1, true)] {
            let run = spec(out.path(), Method::Kgrl, seed, 3);
            write_run_json(&run, 3, interrupted);
            let mut csv = kgrl_log::records::EpisodeCsv::create(&run.out_dir.join("episodes.csv")).unwrap();
            for e in 0..3 {
                csv.append(&kgrl_log::records::EpisodeRow {
                    episode: e,
                    agent_id: "a0".into(),
                    episode_return: 10.0,
                    success: true,
                    action_cost: -0.1,
                    obstacle_cost: 0.0,
                    terminal_reward: 200.0,
                    length: 300,
                    truncated: false,
                    goal_x: 0.4,
                    goal_y: 0.8,
                    policy_version: e,
                    restricted_zone_entries: 0,
                    force_cost: 0.0,
                    estimate_x: 0.4,
                    estimate_y: 0.8,
                    estimate_z: 0.0,
                    goal_z: 0.0,
                })
                .unwrap();
            }
        }
        match summarize(out.path(), &[Method::Kgrl], &[0, 1]) {
            Ok(s) => assert_eq!(s.methods["kgrl"].seed_list, vec![0], "the interrupted seed 1 is left out"),
            // Plots need a font; which runs are summarised is what this test is about.
            Err(e) if format!("{e:#}").contains("font") => {}
            Err(e) => panic!("{e:#}"),
        }
    }

    /// `--resume` keeps complete runs of this build; one of another build, or of no recorded
    /// build, is refused naming both, unless mixed builds are allowed, and the summary's run
    /// list then says the study is mixed.
    #[test]
    fn resume_refuses_runs_of_another_build_unless_allowed() {
        let out = tempfile::tempdir().unwrap();
        let runs: Vec<RunSpec> = (0..3).map(|s| spec(out.path(), Method::Kgrl, s, 4)).collect();
        write_run_json_of(&runs[0], 4, false, Some(provenance("b1")));
        write_run_json_of(&runs[1], 4, false, Some(provenance("b2")));
        write_run_json_of(&runs[2], 4, false, None);
        let err = keep_incomplete_runs(runs[..2].to_vec(), &build("b1"), false).unwrap_err().to_string();
        assert!(err.contains("seed-1") && err.contains("commit-b2") && err.contains("commit-b1"), "{err}");
        assert!(err.contains("--allow-mixed-builds"), "{err}");
        let err = keep_incomplete_runs(vec![runs[2].clone()], &build("b1"), false).unwrap_err().to_string();
        assert!(err.contains("no recorded build"), "{err}");
        assert!(keep_incomplete_runs(vec![runs[0].clone()], &build("b1"), false).unwrap().is_empty());
        assert!(
            keep_incomplete_runs(runs.clone(), &build("b1"), true).unwrap().is_empty(),
            "allowed: all kept"
        );
        let (listed, mixed) = study_builds(out.path());
        let names: Vec<&str> = listed.iter().map(|r| r.run.as_str()).collect();
        assert_eq!(names, ["kgrl/seed-0", "kgrl/seed-1", "kgrl/seed-2"]);
        assert!(mixed, "b1 and b2");
        assert!(listed[2].provenance.is_none());
        assert_eq!(listed[0].provenance.as_ref().unwrap().build.binaries["learner"], "b1");
        std::fs::remove_dir_all(&runs[1].out_dir).unwrap();
        assert!(!study_builds(out.path()).1, "one build and one unrecorded: not mixed");
    }

    /// The committed results were written before the typed agent settings (argv text in
    /// `agent_args`); `--resume` reads them as the settings they gave.
    #[test]
    fn run_json_written_before_the_typed_settings_reads_as_their_settings() {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/insertion-r2/kgrl/seed-0");
        let run = RunJson::read(&dir).expect("the committed run.json reads");
        let agent = &run.spec.agent;
        assert_eq!(agent.adapter, Adapter::Insertion);
        assert_eq!(
            (agent.primitive.lambda, agent.primitive.beta, agent.primitive.reg_covar),
            (Some(1e4), Some(150.0), Some(1e-8))
        );
        assert_eq!(agent.rules.observation, Some(kgrl_robot_agent::insertion::ObservationScaling::Coarse));
        assert!(agent.estimates_from.as_ref().is_some_and(|p| p.ends_with("eu-kgrl/seed-0/episodes.csv")));
        let sim =
            RunJson::read(&Path::new(env!("CARGO_MANIFEST_DIR")).join("../results/sim-study/kgrl/seed-0"))
                .expect("the committed 2-D run.json reads");
        assert_eq!(sim.spec.agent.adapter, Adapter::Sim2d);
        assert_eq!(sim.spec.agent.lockstep_timeout_s, 86400.0);
    }

    #[test]
    fn resume_refuses_a_run_of_other_agent_settings() {
        let out = tempfile::tempdir().unwrap();
        let old = spec(out.path(), Method::Kgrl, 0, 30);
        write_run_json(&old, 30, false);
        let mut new = spec(out.path(), Method::Kgrl, 0, 30);
        new.agent.policy_limits.zeta_max = 0.5;
        let err = keep_incomplete_runs(vec![new], &build("b1"), false).unwrap_err().to_string();
        assert!(err.contains("zeta_max = 0.5"), "{err}");
        let same = spec(out.path(), Method::Kgrl, 0, 30);
        assert!(
            keep_incomplete_runs(vec![same], &build("b1"), false).unwrap().is_empty(),
            "the same settings: kept"
        );
    }

    #[test]
    fn resume_refuses_a_folder_that_holds_another_study() {
        let out = tempfile::tempdir().unwrap();
        let old = spec(out.path(), Method::Kgrl, 0, 30);
        write_run_json(&old, 30, false);
        let err = keep_incomplete_runs(vec![spec(out.path(), Method::Kgrl, 0, 250)], &build("b1"), false)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("holds a different run") && err.contains("30 episodes") && err.contains("250"),
            "{err}"
        );
        assert!(old.out_dir.join("run.json").is_file(), "nothing was moved");
    }
}
