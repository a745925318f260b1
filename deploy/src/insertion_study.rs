//! The connector-insertion studies (method.md §14.2) through the real processes: every (method,
//! estimate setting, seed) is a full training run ([`crate::run`]) of `robot-agent run --adapter
//! insertion` against a learner with the thesis's robot hyperparameters.
//!
//! * **R1** — artificial target estimates cycling through `Δx = 0, +1, −1, +2, −2` mm (eq. 6.12)
//!   along the world `x`, the thesis's `Σ̃_g`. Layout `<out>/<method>/seed-<s>/…`.
//! * **R2** — target estimates from a vision host's synthetic camera (`vision` with
//!   [`VISION_CONFIG`]: the port's housing seen 0.63 m away as the thesis's RealSense saw it).
//!   EU-KGRL's agent asks for an estimate over 50 frames before training (`Σ_g` for
//!   `Σ̃_g = blockdiag(Σ_g, 10⁻⁶ I₃)`, and the bias correction aligning their mean to the true
//!   target) and takes a new estimate from a new frame every episode; KGRL then trains on the
//!   estimates EU-KGRL logged, seed by seed (`--estimates-from`). Layout as R1.
//! * **Sweep** — success as a function of the estimate error (the future work the thesis names):
//!   for each error `e` the estimate alternates `+e, −e` per episode. Layout
//!   `<out>/<method>/err-<e>mm/seed-<s>/…`.
//!
//! Each study writes `summary.json` (per method: `seeds`, `episodes`, `final10_success_mean`,
//! `success_by_offset_mm`, `force_cost_first10_mean`, `force_cost_last10_mean`, …) and its figures:
//! `learning_curves.png` (reward, success rate, force cost, action cost: moving average of 10,
//! mean ± 95 % band over seeds, like the thesis's Fig 6.15/6.16) and, for the sweep,
//! `success_vs_error.png`.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::atomic::AtomicBool;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{bail, ensure, Context};
use kgrl_protocol::Method;
use serde::{Deserialize, Serialize};

use crate::plots::{insertion_curves, success_vs_error, StudyRows};
use crate::run::{Binaries, RunJson, RunSpec, SimArmController};
use crate::stats::{first_reaching, mean, mean_ci95, moving_average, tail_mean};
use crate::study::{execute_runs, finish_study};
use kgrl_log::records::{read_episodes, EpisodeRow};
use kgrl_robot_agent::insertion::task::{panda_target, thesis_target};
use kgrl_robot_agent::run_settings::{Adapter, RunSettings};

/// The learner settings of the insertion (`deploy/configs/learner-insertion.toml`), written into
/// every study folder so a study is self-contained.
pub const LEARNER_SETTINGS: &str = include_str!("../configs/learner-insertion.toml");

/// R2's vision host (`deploy/configs/vision-insertion.toml`) and its camera calibration
/// (`cam-insertion.yaml`), written into the study folder.
pub const VISION_CONFIG: &str = include_str!("../configs/vision-insertion.toml");
pub const CAMERA_CALIBRATION: &str = include_str!("../configs/cam-insertion.yaml");
/// R2's vision host on the MuJoCo Panda (`deploy/configs/vision-mujoco.toml`, `cam-mujoco.yaml`):
/// the same camera and housing moved rigidly with the port to the arm's port.
pub const VISION_CONFIG_MUJOCO: &str = include_str!("../configs/vision-mujoco.toml");
pub const CAMERA_CALIBRATION_MUJOCO: &str = include_str!("../configs/cam-mujoco.yaml");
/// The camera and object ids of [`VISION_CONFIG`].
pub const R2_CAMERA: &str = "cam_r2";
pub const R2_OBJECT: &str = "port";

/// Which insertion study.
#[derive(Debug, Clone, PartialEq)]
pub enum InsertionStudyKind {
    /// The thesis's R1: one run per (method, seed) with the offset cycle.
    R1 { offsets_mm: Vec<f64> },
    /// Success against the estimate error: one run per (method, error, seed).
    Sweep { errors_mm: Vec<f64> },
    /// The thesis's R2: vision estimates (EU-KGRL live, KGRL on EU-KGRL's logged ones).
    /// `vision_config`: `None` is [`VISION_CONFIG`] (a replacement must keep the ids
    /// [`R2_CAMERA`] and [`R2_OBJECT`]).
    R2 { estimate_frames: u32, vision_config: Option<PathBuf> },
}

/// The robot an insertion study trains on.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum InsertionRobot {
    /// The insertion simulator inside the agent (`robot-agent run --adapter insertion`: its own
    /// contact model, the thesis's port at [`thesis_target`]).
    Simulated,
    /// The Franka Emika Panda in MuJoCo: every run starts `sim-arm run` beside the agent, whose
    /// adapter is `external-insertion` (6-D pose and F/T over Zenoh), the port at
    /// [`panda_target`]. `time_scale`: the simulation is paced at this many simulated seconds
    /// per wall second and the agent's wall rate and reset speeds with it, so the episodes are
    /// those of a real-time run, only sooner.
    MujocoPanda { time_scale: f64 },
}

impl InsertionRobot {
    /// The name in flags and in `summary.json` (`insertion-sim`, `mujoco-panda`).
    pub fn name(&self) -> &'static str {
        match self {
            Self::Simulated => "insertion-sim",
            Self::MujocoPanda { .. } => "mujoco-panda",
        }
    }

    /// The true port, robot base / world frame.
    pub fn port(&self) -> nalgebra::Isometry3<f64> {
        match self {
            Self::Simulated => thesis_target(),
            Self::MujocoPanda { .. } => panda_target(),
        }
    }

    /// The port's rotation, port → world, row-major.
    pub fn port_rotation(&self) -> [[f64; 3]; 3] {
        let m = self.port().rotation.to_rotation_matrix().into_inner();
        std::array::from_fn(|i| std::array::from_fn(|j| m[(i, j)]))
    }

    /// The run's controller process, if the robot has one.
    fn controller(&self) -> Option<SimArmController> {
        match *self {
            Self::Simulated => None,
            Self::MujocoPanda { time_scale } => {
                Some(SimArmController { robot_id: "panda".into(), time_scale })
            }
        }
    }

    /// The agents' adapter.
    fn adapter(&self) -> Adapter {
        match self {
            Self::Simulated => Adapter::Insertion,
            Self::MujocoPanda { .. } => Adapter::ExternalInsertion,
        }
    }

    /// The robot a study folder's `summary.json` names (`robot`; a summary without it, or no
    /// summary, is the simulator's).
    pub fn of_study(out: &Path) -> Self {
        #[derive(Deserialize)]
        struct Recorded {
            #[serde(default)]
            robot: Option<String>,
            #[serde(default)]
            time_scale: Option<f64>,
        }
        let r: Option<Recorded> =
            std::fs::read(out.join("summary.json")).ok().and_then(|b| serde_json::from_slice(&b).ok());
        match r {
            Some(Recorded { robot: Some(name), time_scale }) if name == "mujoco-panda" => {
                Self::MujocoPanda { time_scale: time_scale.unwrap_or(1.0) }
            }
            _ => Self::Simulated,
        }
    }
}

/// An insertion study.
#[derive(Debug, Clone)]
pub struct InsertionStudySpec {
    pub kind: InsertionStudyKind,
    pub robot: InsertionRobot,
    pub methods: Vec<Method>,
    pub seeds: Vec<u64>,
    pub episodes: u64,
    pub jobs: usize,
    pub out: PathBuf,
    /// `None`: [`LEARNER_SETTINGS`].
    pub learner_settings: Option<PathBuf>,
    pub learner_threads: usize,
    pub command: String,
    pub mcap_log: bool,
    /// Record every run for the Rerun viewer (`<run>/recording.rrd`, the port drawn from
    /// [`INSERTION_SCENE_FILE`]).
    pub rerun_recording: bool,
    /// Every run's `trajectories.csv` and `states.csv` keep its first and last this many
    /// episodes.
    pub trajectory_episodes: u64,
    /// Every run's agent settings before the run's own (the estimates): the primitive's
    /// hyperparameters and the task's settings. `adapter` is `insertion` whatever this says;
    /// the keys of [`crate::run::LAUNCHER_KEYS`] are refused ([`crate::run::check_base_agent_settings`]).
    pub agent: RunSettings,
}

/// Where a study keeps `robot-agent-tools insertion geometry`'s JSON (`viz --insertion-scene`).
pub const INSERTION_SCENE_FILE: &str = "insertion-scene.json";

/// `robot-agent-tools insertion geometry`'s JSON text (checked to parse; `tools`: that binary).
pub fn insertion_scene_from_agent(tools: &Path) -> anyhow::Result<Vec<u8>> {
    scene_json_of(tools, &["insertion", "geometry"])
}

/// The JSON `<exe> <args…>` prints (`robot-agent-tools insertion geometry`, `sim-arm geometry`),
/// checked to parse; errors name the command.
fn scene_json_of(exe: &Path, args: &[&str]) -> anyhow::Result<Vec<u8>> {
    let cmd = format!("{} {}", exe.display(), args.join(" "));
    let out =
        std::process::Command::new(exe).args(args).output().with_context(|| format!("running {cmd}"))?;
    anyhow::ensure!(out.status.success(), "{cmd} failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice::<serde_json::Value>(&out.stdout)
        .with_context(|| format!("parsing the JSON printed by `{cmd}`"))?;
    Ok(out.stdout)
}

/// The port the recorder draws: the simulator's (`robot-agent-tools insertion geometry`) or the
/// MuJoCo arm's (`sim-arm geometry`).
fn rerun_scene_json(robot: InsertionRobot, bins: &Binaries) -> anyhow::Result<Vec<u8>> {
    match (robot, &bins.sim_arm) {
        (InsertionRobot::Simulated, _) => insertion_scene_from_agent(&bins.agent_tools),
        (InsertionRobot::MujocoPanda { .. }, Some(arm)) => scene_json_of(arm, &["geometry"]),
        (InsertionRobot::MujocoPanda { .. }, None) => {
            bail!("--robot mujoco-panda needs the `sim-arm` binary")
        }
    }
}

/// The label of an error setting (`err-1.5mm`).
pub fn error_label(e: f64) -> String {
    format!("err-{e}mm")
}

/// The agent settings an insertion study gives each run itself (the target estimates, the
/// robot's controller). The adapter is the robot's ([`InsertionRobot`]), whatever the settings
/// say.
pub const STUDY_KEYS: [&str; 9] = [
    "offsets_mm",
    "target_object",
    "target_camera",
    "estimate_frames",
    "align_estimates",
    "estimates_from",
    "robot_id",
    "time_scale",
    "port_pose",
];

/// Every run of the study: (folder, the estimates' offsets along x in mm, one per episode).
fn settings(kind: &InsertionStudyKind) -> Vec<(Option<String>, Vec<f64>)> {
    // `+ 0.0` turns −0 into 0.
    let offsets = |o: &[f64]| o.iter().map(|v| v + 0.0).collect();
    match kind {
        InsertionStudyKind::R1 { offsets_mm } => vec![(None, offsets(offsets_mm))],
        InsertionStudyKind::Sweep { errors_mm } => {
            errors_mm.iter().map(|&e| (Some(error_label(e)), offsets(&[e, -e]))).collect()
        }
        InsertionStudyKind::R2 { .. } => vec![],
    }
}

/// R2's runs in two rounds: the methods on live vision estimates first, then KGRL on the
/// estimates the first of them logged (same seed).
fn r2_runs(
    spec: &InsertionStudySpec,
    estimate_frames: u32,
    vision_config: &Path,
    base: impl Fn(Method, u64, Option<&str>) -> RunSpec,
) -> anyhow::Result<(Vec<RunSpec>, Vec<RunSpec>)> {
    let live: Vec<Method> = spec.methods.iter().copied().filter(|m| *m != Method::Kgrl).collect();
    let mut first = Vec::new();
    for &m in &live {
        for &seed in &spec.seeds {
            let mut r = base(m, seed, None);
            r.agent.target_object = Some(R2_OBJECT.into());
            r.agent.target_camera = Some(R2_CAMERA.into());
            r.agent.estimate_frames = Some(estimate_frames);
            r.agent.align_estimates = true;
            r.vision_config = Some(vision_config.to_path_buf());
            first.push(r);
        }
    }
    let mut second = Vec::new();
    if spec.methods.contains(&Method::Kgrl) {
        let Some(&source) = live.first() else {
            bail!("R2 trains KGRL on the estimates an EU-KGRL run logged: add eu-kgrl to --methods");
        };
        for &seed in &spec.seeds {
            let mut r = base(Method::Kgrl, seed, None);
            let logged = run_folder(&spec.out, source, None, seed).join("episodes.csv");
            r.agent.estimates_from = Some(std::path::absolute(&logged)?);
            second.push(r);
        }
    }
    Ok((first, second))
}

fn run_folder(out: &Path, method: Method, label: Option<&str>, seed: u64) -> PathBuf {
    let m = out.join(method.to_string());
    match label {
        Some(l) => m.join(l),
        None => m,
    }
    .join(format!("seed-{seed}"))
}

/// Runs the study, then summarises it (also after failed runs: what ran is summarised).
pub fn run_insertion_study(
    spec: &InsertionStudySpec,
    bins: &Binaries,
    stop: Arc<AtomicBool>,
) -> anyhow::Result<InsertionSummary> {
    if let InsertionStudyKind::Sweep { errors_mm } | InsertionStudyKind::R1 { offsets_mm: errors_mm } =
        &spec.kind
    {
        anyhow::ensure!(!errors_mm.is_empty(), "the study needs at least one offset / error");
        anyhow::ensure!(
            errors_mm.iter().all(|e| e.is_finite() && e.abs() <= 20.0),
            "offsets must be finite and within the ±20 mm constraint tube, got {errors_mm:?}"
        );
    }
    if let InsertionRobot::MujocoPanda { time_scale } = spec.robot {
        anyhow::ensure!(
            time_scale.is_finite() && time_scale > 0.0 && time_scale <= 100.0,
            "--time-scale must be a number in (0, 100], got {time_scale}"
        );
        anyhow::ensure!(
            bins.sim_arm.is_some(),
            "--robot mujoco-panda needs the `sim-arm` binary next to `kgrl` (cargo build --release --workspace --bins)"
        );
    }
    let given = spec.agent.to_table()?;
    if let Some(k) = STUDY_KEYS.iter().find(|k| given.contains_key(**k)) {
        bail!("the agents' settings: `{k}` is set by the study for each run (the study's own flags give the estimates and the robot)");
    }
    let agent = RunSettings { adapter: spec.robot.adapter(), ..spec.agent.clone() };
    crate::run::check_base_agent_settings(&agent, "the agents' settings")?;
    std::fs::create_dir_all(&spec.out).with_context(|| format!("creating {}", spec.out.display()))?;
    let write = |name: &str, text: &str| -> anyhow::Result<PathBuf> {
        let p = std::path::absolute(spec.out.join(name))?;
        std::fs::write(&p, text).with_context(|| format!("writing {}", p.display()))?;
        Ok(p)
    };
    let settings_file = match &spec.learner_settings {
        Some(p) => std::path::absolute(p).unwrap_or_else(|_| p.clone()),
        None => write("learner-insertion.toml", LEARNER_SETTINGS)?,
    };
    let rerun_scene = match spec.rerun_recording {
        true => {
            let p = std::path::absolute(spec.out.join(INSERTION_SCENE_FILE))?;
            std::fs::write(&p, rerun_scene_json(spec.robot, bins)?)
                .with_context(|| format!("writing {}", p.display()))?;
            Some(p)
        }
        false => None,
    };
    let started = Instant::now();
    let base = |method: Method, seed: u64, label: Option<&str>| {
        let tag = label.map(|l| format!("/{}", l.replace('.', "p"))).unwrap_or_default();
        RunSpec {
            method,
            seed,
            episodes: spec.episodes,
            agents: 1,
            out_dir: run_folder(&spec.out, method, label, seed),
            prefix: format!("kgrl/insertion/{method}{tag}/s{seed}"),
            learner_settings: Some(settings_file.clone()),
            learner_threads: spec.learner_threads,
            trajectory_episodes: spec.trajectory_episodes,
            learner_start_timeout: Duration::from_secs(120),
            rerun_scene: rerun_scene.clone(),
            mcap_log: spec.mcap_log,
            agent: agent.clone(),
            vision_config: None,
            controller: spec.robot.controller(),
        }
    };
    let mut rounds = Vec::new();
    match &spec.kind {
        InsertionStudyKind::R2 { estimate_frames, vision_config } => {
            anyhow::ensure!(
                (2..=10_000).contains(estimate_frames),
                "R2: the estimate over {estimate_frames} frames must use 2 to 10000 frames"
            );
            let config = match vision_config {
                Some(p) => std::path::absolute(p)?,
                None => match spec.robot {
                    InsertionRobot::Simulated => {
                        write("cam-insertion.yaml", CAMERA_CALIBRATION)?;
                        write("vision-insertion.toml", VISION_CONFIG)?
                    }
                    InsertionRobot::MujocoPanda { .. } => {
                        write("cam-mujoco.yaml", CAMERA_CALIBRATION_MUJOCO)?;
                        write("vision-mujoco.toml", VISION_CONFIG_MUJOCO)?
                    }
                },
            };
            let (first, second) = r2_runs(spec, *estimate_frames, &config, base)?;
            rounds.push(first);
            rounds.push(second);
        }
        kind => {
            let mut runs = Vec::new();
            for &method in &spec.methods {
                for (label, offsets) in settings(kind) {
                    for &seed in &spec.seeds {
                        let mut r = base(method, seed, label.as_deref());
                        r.agent.offsets_mm = Some(offsets.clone());
                        runs.push(r);
                    }
                }
            }
            rounds.push(runs);
        }
    }
    let mut failures = Vec::new();
    for runs in rounds {
        failures.extend(execute_runs(runs, bins, &stop, spec.jobs));
    }
    let mut summary = summarize_insertion(&spec.out, &spec.kind, &spec.robot, &spec.methods, &spec.seeds)?;
    summary.wall_clock_s = started.elapsed().as_secs_f64();
    summary.command = spec.command.clone();
    summary.jobs = spec.jobs;
    finish_study(&spec.out, &summary, &failures, &stop)?;
    Ok(summary)
}

/// Per method (and, in a sweep, per error): what the thesis reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InsertionMethodSummary {
    pub seeds: usize,
    pub seed_list: Vec<u64>,
    pub episodes: usize,
    /// Success over the last 10 episodes, mean over seeds (and per seed).
    pub final10_success_mean: f64,
    pub final10_success_per_seed: Vec<f64>,
    /// Success rate per estimate offset (mm, estimate − truth along the world x), over every
    /// episode of every seed…
    pub success_by_offset_mm: BTreeMap<String, f64>,
    /// … and over the last 10 episodes.
    pub success_by_offset_mm_last10: BTreeMap<String, f64>,
    pub force_cost_first10_mean: f64,
    pub force_cost_last10_mean: f64,
    pub return_first10_mean: f64,
    pub return_last10_mean: f64,
    /// Per seed: the first episode (0-based, at least 9: a full window) at which the moving
    /// average of 10 of the success reaches 0.9, or null.
    pub first_episode_success_ge_0_9: Vec<Option<u64>>,
    /// Per seed: the mean and the largest distance of the episodes' target estimates from the
    /// true target (mm, 3-D; the thesis's MPE and MaxPE of Table 6.17).
    #[serde(default)]
    pub estimate_mpe_mm_per_seed: Vec<f64>,
    #[serde(default)]
    pub estimate_maxpe_mm_per_seed: Vec<f64>,
    /// Per seed: the same errors in the true port's frame ([`estimate_error_in_port_mm`]): the
    /// largest across the insertion axis (port `x`–`y`, what the chamfer has to catch), mm …
    #[serde(default)]
    pub estimate_lateral_max_mm_per_seed: Vec<f64>,
    /// … and the extremes along it, `[most inward, most outward]` (port `z`, mm; outward, i.e.
    /// positive, is the side where the null trajectory stops short of the seat).
    #[serde(default)]
    pub estimate_axial_range_mm_per_seed: Vec<[f64; 2]>,
    /// Episodes ended by a collision (terminal reward −50), over seeds.
    pub collisions: u64,
    /// Per seed, where the run had a controller process (`--robot mujoco-panda`): the real-time
    /// factor its clock reached (simulated s per wall s, against the study's `time_scale`) and
    /// the fraction of its ticks that ran late by more than a period (`<run>/sim-arm.json`).
    #[serde(default, skip_serializing_if = "all_none")]
    pub controller_real_time_factor_per_seed: Vec<Option<f64>>,
    #[serde(default, skip_serializing_if = "all_none")]
    pub controller_late_tick_fraction_per_seed: Vec<Option<f64>>,
    pub learner_updates_per_seed: Vec<Option<u64>>,
    /// Sum of the runs' wall-clock times, s.
    pub wall_clock_s: f64,
}

/// `summary.json` of an insertion study.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct InsertionSummary {
    pub study: String,
    /// The robot ([`InsertionRobot::name`]); absent in studies before the MuJoCo arm: the
    /// simulator.
    #[serde(default)]
    pub robot: Option<String>,
    /// `mujoco-panda`: simulated seconds per wall second of its runs.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub time_scale: Option<f64>,
    /// R1: per method. Sweep: per method the runs of all errors together.
    pub methods: BTreeMap<String, InsertionMethodSummary>,
    /// Sweep only: per method, per error label.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub by_error: BTreeMap<String, BTreeMap<String, InsertionMethodSummary>>,
    pub wall_clock_s: f64,
    pub jobs: usize,
    pub command: String,
    pub machine: String,
    /// Every run's provenance as its `run.json` records it ([`crate::provenance`]).
    #[serde(default)]
    pub runs: Vec<crate::provenance::RunBuild>,
    /// The runs come from more than one build.
    #[serde(default)]
    pub mixed_builds: bool,
}

fn all_none(v: &[Option<f64>]) -> bool {
    v.iter().all(Option::is_none)
}

fn offset_key(mm: f64) -> String {
    // The offsets are whole tenths of a millimetre; print them without float noise.
    let r = (mm * 10.0).round() / 10.0;
    if r == 0.0 {
        "0".into()
    } else {
        format!("{r}")
    }
}

/// The estimate's error (estimate − truth, mm) in the frame of the true port, `[x, y, z]`, `z`
/// the insertion axis pointing out of the port. `port_to_world`: the port's rotation (row-major,
/// [`InsertionRobot::port_rotation`]; every insertion study's estimates keep it), so world → port
/// is its transpose. The thesis's port (method.md §14.2: rows `(0,1,0), (0,0,1), (1,0,0)`): port
/// `x` = world `z`, `y` = world `x` (R1's offsets), `z` = world `y`. NaN where the row has no
/// estimate.
pub fn estimate_error_in_port_mm(r: &EpisodeRow, port_to_world: &[[f64; 3]; 3]) -> [f64; 3] {
    let world = [r.estimate_x - r.goal_x, r.estimate_y - r.goal_y, r.estimate_z - r.goal_z];
    std::array::from_fn(|j| (0..3).map(|i| port_to_world[i][j] * world[i]).sum::<f64>() * 1e3)
}

/// The summary of the runs found in `folders` (one per seed); `by_offset`: success per estimate
/// offset (R1, sweep; R2's estimates are not on a grid).
fn summarize_runs(
    folders: &[(u64, PathBuf)],
    per_offset: bool,
    port_to_world: &[[f64; 3]; 3],
) -> anyhow::Result<Option<(InsertionMethodSummary, Vec<Vec<EpisodeRow>>)>> {
    let mut ms = InsertionMethodSummary {
        seeds: 0,
        seed_list: vec![],
        episodes: 0,
        final10_success_mean: f64::NAN,
        final10_success_per_seed: vec![],
        success_by_offset_mm: BTreeMap::new(),
        success_by_offset_mm_last10: BTreeMap::new(),
        force_cost_first10_mean: f64::NAN,
        force_cost_last10_mean: f64::NAN,
        return_first10_mean: f64::NAN,
        return_last10_mean: f64::NAN,
        first_episode_success_ge_0_9: vec![],
        estimate_mpe_mm_per_seed: vec![],
        estimate_maxpe_mm_per_seed: vec![],
        estimate_lateral_max_mm_per_seed: vec![],
        estimate_axial_range_mm_per_seed: vec![],
        collisions: 0,
        controller_real_time_factor_per_seed: vec![],
        controller_late_tick_fraction_per_seed: vec![],
        learner_updates_per_seed: vec![],
        wall_clock_s: 0.0,
    };
    let (mut f10, mut l10, mut r10, mut rl10) = (vec![], vec![], vec![], vec![]);
    let mut by_offset: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let mut by_offset_last: BTreeMap<String, (u64, u64)> = BTreeMap::new();
    let mut runs = Vec::new();
    for (seed, dir) in folders {
        let csv = dir.join("episodes.csv");
        if !csv.is_file() {
            tracing::warn!("no {}; skipped", csv.display());
            continue;
        }
        let rows: Vec<EpisodeRow> = read_episodes(&csv)?.into_iter().filter(|r| r.agent_id == "a0").collect();
        if rows.is_empty() {
            continue;
        }
        let success: Vec<f64> = rows.iter().map(|r| r.success as u8 as f64).collect();
        let force: Vec<f64> = rows.iter().map(|r| r.force_cost).collect();
        let ret: Vec<f64> = rows.iter().map(|r| r.episode_return).collect();
        ms.seeds += 1;
        ms.seed_list.push(*seed);
        ms.episodes = ms.episodes.max(rows.len());
        ms.final10_success_per_seed.push(tail_mean(&success, 10));
        let ma = moving_average(&success, 10);
        ms.first_episode_success_ge_0_9
            .push(first_reaching(ma.get(9..).unwrap_or(&[]), 0.9).map(|i| rows[i + 9].episode));
        ms.collisions += rows.iter().filter(|r| r.terminal_reward < -1.0).count() as u64;
        let n10 = rows.len().min(10);
        f10.push(mean(&force[..n10]));
        l10.push(tail_mean(&force, 10));
        r10.push(mean(&ret[..n10]));
        rl10.push(tail_mean(&ret, 10));
        let last_from = rows.len().saturating_sub(10);
        let errors: Vec<f64> = rows.iter().map(|r| r.estimate_error_mm()).filter(|e| e.is_finite()).collect();
        ms.estimate_mpe_mm_per_seed.push(mean(&errors));
        ms.estimate_maxpe_mm_per_seed.push(errors.iter().copied().fold(f64::NAN, f64::max));
        let in_port: Vec<[f64; 3]> = rows
            .iter()
            .map(|r| estimate_error_in_port_mm(r, port_to_world))
            .filter(|e| e.iter().all(|v| v.is_finite()))
            .collect();
        ms.estimate_lateral_max_mm_per_seed
            .push(in_port.iter().map(|e| e[0].hypot(e[1])).fold(f64::NAN, f64::max));
        ms.estimate_axial_range_mm_per_seed.push([
            in_port.iter().map(|e| e[2]).fold(f64::NAN, f64::min),
            in_port.iter().map(|e| e[2]).fold(f64::NAN, f64::max),
        ]);
        for (i, r) in rows.iter().enumerate().filter(|_| per_offset) {
            let k = offset_key(r.estimate_error_x_mm());
            let e = by_offset.entry(k.clone()).or_default();
            e.0 += r.success as u64;
            e.1 += 1;
            if i >= last_from {
                let e = by_offset_last.entry(k).or_default();
                e.0 += r.success as u64;
                e.1 += 1;
            }
        }
        let clock: Option<serde_json::Value> = std::fs::read(dir.join(SimArmController::STATS_FILE))
            .ok()
            .and_then(|b| serde_json::from_slice(&b).ok());
        let figure = |key: &str| clock.as_ref().and_then(|c| c[key].as_f64());
        ms.controller_real_time_factor_per_seed.push(figure("real_time_factor"));
        ms.controller_late_tick_fraction_per_seed.push(figure("late_tick_fraction"));
        let (wall_clock_s, updates) = RunJson::figures(dir);
        ms.wall_clock_s += wall_clock_s;
        ms.learner_updates_per_seed.push(updates);
        runs.push(rows);
    }
    if ms.seeds == 0 {
        return Ok(None);
    }
    ms.final10_success_mean = mean(&ms.final10_success_per_seed);
    ms.force_cost_first10_mean = mean(&f10);
    ms.force_cost_last10_mean = mean(&l10);
    ms.return_first10_mean = mean(&r10);
    ms.return_last10_mean = mean(&rl10);
    ms.success_by_offset_mm = by_offset.into_iter().map(|(k, (s, n))| (k, s as f64 / n as f64)).collect();
    ms.success_by_offset_mm_last10 =
        by_offset_last.into_iter().map(|(k, (s, n))| (k, s as f64 / n as f64)).collect();
    Ok(Some((ms, runs)))
}

/// Reads every run of the study under `out`, writes the figures, returns the summary. Missing
/// runs are skipped with a warning; a study without any run is an error.
pub fn summarize_insertion(
    out: &Path,
    kind: &InsertionStudyKind,
    robot: &InsertionRobot,
    methods: &[Method],
    seeds: &[u64],
) -> anyhow::Result<InsertionSummary> {
    let mut summary = InsertionSummary {
        study: match kind {
            InsertionStudyKind::R1 { .. } => "insertion-r1".into(),
            InsertionStudyKind::Sweep { .. } => "insertion-sweep".into(),
            InsertionStudyKind::R2 { .. } => "insertion-r2".into(),
        },
        robot: Some(robot.name().into()),
        time_scale: match robot {
            InsertionRobot::MujocoPanda { time_scale } => Some(*time_scale),
            InsertionRobot::Simulated => None,
        },
        methods: BTreeMap::new(),
        by_error: BTreeMap::new(),
        wall_clock_s: 0.0,
        jobs: 0,
        command: String::new(),
        machine: kgrl_session::machine(),
        runs: vec![],
        mixed_builds: false,
    };
    (summary.runs, summary.mixed_builds) = crate::provenance::study_builds(out);
    let port = robot.port_rotation();
    let mut rows_by_method: StudyRows = Vec::new();
    let mut sweep_series = Vec::new();
    for &m in methods {
        match kind {
            InsertionStudyKind::R1 { .. } | InsertionStudyKind::R2 { .. } => {
                let folders: Vec<(u64, PathBuf)> =
                    seeds.iter().map(|&s| (s, run_folder(out, m, None, s))).collect();
                let by_offset = matches!(kind, InsertionStudyKind::R1 { .. });
                if let Some((ms, runs)) = summarize_runs(&folders, by_offset, &port)? {
                    summary.methods.insert(m.to_string(), ms);
                    rows_by_method.push((m.to_string(), runs));
                }
            }
            InsertionStudyKind::Sweep { errors_mm } => {
                let mut all = Vec::new();
                let mut per_error = BTreeMap::new();
                let mut points = Vec::new();
                for &e in errors_mm {
                    let label = error_label(e);
                    let folders: Vec<(u64, PathBuf)> =
                        seeds.iter().map(|&s| (s, run_folder(out, m, Some(&label), s))).collect();
                    if let Some((ms, _)) = summarize_runs(&folders, true, &port)? {
                        let (mean, half) = mean_ci95(&ms.final10_success_per_seed);
                        points.push((e, mean, half));
                        per_error.insert(label, ms);
                    }
                    all.extend(folders);
                }
                if let Some((ms, _)) = summarize_runs(&all, true, &port)? {
                    summary.methods.insert(m.to_string(), ms);
                }
                if !per_error.is_empty() {
                    summary.by_error.insert(m.to_string(), per_error);
                    sweep_series.push((m.to_string(), points));
                }
            }
        }
    }
    if summary.methods.is_empty() {
        bail!("no runs with an episodes.csv under {}", out.display());
    }
    if !rows_by_method.is_empty() {
        insertion_curves(&rows_by_method, &out.join("learning_curves.png"))?;
    }
    if !sweep_series.is_empty() {
        success_vs_error(
            &sweep_series,
            "insertion: success over the last 10 episodes vs estimate error (mean ± 95 % CI over seeds)",
            &out.join("success_vs_error.png"),
        )?;
    }
    Ok(summary)
}

/// The insertion study a folder holds, from its `summary.json` (`study`: `insertion-r1`,
/// `insertion-r2` or `insertion-sweep`); a sweep's errors come from its `err-<e>mm` run folders.
/// `None`: not an insertion study (no summary, or another kind of study).
pub fn study_in(out: &Path) -> anyhow::Result<Option<InsertionStudyKind>> {
    let Ok(bytes) = std::fs::read(out.join("summary.json")) else { return Ok(None) };
    let v: serde_json::Value = serde_json::from_slice(&bytes)
        .with_context(|| format!("{}/summary.json is not JSON", out.display()))?;
    Ok(match v.get("study").and_then(|s| s.as_str()) {
        Some("insertion-r1") => Some(InsertionStudyKind::R1 { offsets_mm: vec![] }),
        Some("insertion-r2") => Some(InsertionStudyKind::R2 { estimate_frames: 0, vision_config: None }),
        Some("insertion-sweep") => {
            let mut errors_mm: Vec<f64> = Vec::new();
            for method in std::fs::read_dir(out).with_context(|| format!("reading {}", out.display()))? {
                let method = method?.path();
                let Ok(runs) = std::fs::read_dir(&method) else { continue };
                for run in runs.flatten() {
                    let name = run.file_name().to_string_lossy().into_owned();
                    let e = name.strip_prefix("err-").and_then(|r| r.strip_suffix("mm"));
                    if let Some(e) = e.and_then(|e| e.parse::<f64>().ok()) {
                        if !errors_mm.contains(&e) {
                            errors_mm.push(e);
                        }
                    }
                }
            }
            errors_mm.sort_by(f64::total_cmp);
            ensure!(
                !errors_mm.is_empty(),
                "{}: an insertion sweep without err-<e>mm run folders",
                out.display()
            );
            Some(InsertionStudyKind::Sweep { errors_mm })
        }
        Some(other) if other.starts_with("insertion") => {
            bail!("{}/summary.json: unknown insertion study `{other}`", out.display())
        }
        _ => None,
    })
}

/// `kgrl plot` of an insertion study folder: its summary and figures re-derived from the runs'
/// CSV files, keeping what only the real run knew (wall clock, jobs, command, machine).
pub fn replot_insertion(
    out: &Path,
    kind: &InsertionStudyKind,
    methods: &[Method],
    seeds: &[u64],
) -> anyhow::Result<InsertionSummary> {
    let old = crate::study::RecordedStudy::read(out);
    let robot = InsertionRobot::of_study(out);
    let mut s = summarize_insertion(out, kind, &robot, methods, seeds)?;
    if let Some(old) = old {
        old.keep_in(&mut s.wall_clock_s, &mut s.jobs, &mut s.command, &mut s.machine);
    }
    std::fs::write(out.join("summary.json"), serde_json::to_vec_pretty(&s)?)?;
    Ok(s)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_log::records::{EpisodeCsv, EpisodeRow};

    #[test]
    fn a_sweep_folder_is_replotted_with_the_errors_its_runs_have() {
        let dir = tempfile::tempdir().unwrap();
        for (e, seed) in [(0.0, 0u64), (1.5, 0), (0.0, 1), (1.5, 1)] {
            let run = run_folder(dir.path(), Method::EuKgrl, Some(&error_label(e)), seed);
            std::fs::create_dir_all(&run).unwrap();
            let mut csv = EpisodeCsv::create(&run.join("episodes.csv")).unwrap();
            for ep in 0..12u64 {
                let off = if ep % 2 == 0 { e } else { -e };
                csv.append(&row(ep, off, e < 1.0 || ep >= 6, -2.0)).unwrap();
            }
        }
        // A NaN figure is written as null: the recorded fields must survive it.
        let recorded = r#"{"study":"insertion-sweep","methods":{"kgrl":{"final10_success_mean":null}},"wall_clock_s":1234.5,"jobs":2,"command":"kgrl experiment insertion --study sweep","machine":"m"}"#;
        std::fs::write(dir.path().join("summary.json"), recorded).unwrap();
        let kind = study_in(dir.path()).unwrap().unwrap();
        assert_eq!(kind, InsertionStudyKind::Sweep { errors_mm: vec![0.0, 1.5] });
        let s = match replot_insertion(dir.path(), &kind, &[Method::Kgrl, Method::EuKgrl], &[0, 1, 2]) {
            Ok(s) => s,
            Err(e) if format!("{e:#}").contains("font") => return,
            Err(e) => panic!("{e:#}"),
        };
        let by_error = &s.by_error["eu-kgrl"];
        assert_eq!(by_error["err-0mm"].final10_success_mean, 1.0);
        // Episodes 2..12 are the last 10: 6..12 succeed, 2..6 do not.
        assert!((by_error["err-1.5mm"].final10_success_mean - 0.6).abs() < 1e-12);
        assert!(!s.methods.contains_key("kgrl"), "no KGRL runs in the folder");
        let written: InsertionSummary =
            serde_json::from_slice(&std::fs::read(dir.path().join("summary.json")).unwrap()).unwrap();
        assert_eq!((written.wall_clock_s, written.jobs), (1234.5, 2));
        assert_eq!(written.command, "kgrl experiment insertion --study sweep");
        assert_eq!(written.machine, "m");
        assert!(dir.path().join("success_vs_error.png").is_file());
    }

    #[test]
    fn folders_that_are_not_insertion_studies_are_told_apart() {
        let dir = tempfile::tempdir().unwrap();
        assert_eq!(study_in(dir.path()).unwrap(), None);
        std::fs::write(dir.path().join("summary.json"), r#"{"methods":{}}"#).unwrap();
        assert_eq!(study_in(dir.path()).unwrap(), None, "a 2-D study's summary");
        std::fs::write(dir.path().join("summary.json"), r#"{"study":"insertion-r1"}"#).unwrap();
        assert!(matches!(study_in(dir.path()).unwrap(), Some(InsertionStudyKind::R1 { .. })));
        std::fs::write(dir.path().join("summary.json"), r#"{"study":"insertion-r9"}"#).unwrap();
        assert!(study_in(dir.path())
            .unwrap_err()
            .to_string()
            .contains("unknown insertion study `insertion-r9`"));
        std::fs::write(dir.path().join("summary.json"), r#"{"study":"insertion-sweep"}"#).unwrap();
        assert!(study_in(dir.path()).unwrap_err().to_string().contains("without err-<e>mm run folders"));
        std::fs::write(dir.path().join("summary.json"), "not json").unwrap();
        assert!(study_in(dir.path()).unwrap_err().to_string().contains("is not JSON"));
    }

    fn row(e: u64, offset_mm: f64, success: bool, force: f64) -> EpisodeRow {
        EpisodeRow {
            episode: e,
            agent_id: "a0".into(),
            episode_return: if success { 50.0 } else { -80.0 },
            success,
            action_cost: -1.0,
            obstacle_cost: 0.0,
            terminal_reward: if success { 60.0 } else { 0.0 },
            length: 380,
            truncated: !success,
            goal_x: 0.4428,
            goal_y: 0.8496,
            policy_version: e,
            restricted_zone_entries: 0,
            force_cost: force,
            estimate_x: 0.4428 + offset_mm * 1e-3,
            estimate_y: 0.8496,
            estimate_z: 0.38,
            goal_z: 0.38,
        }
    }

    #[test]
    fn r1_summary_counts_success_per_offset_and_force_costs() {
        let dir = tempfile::tempdir().unwrap();
        let cycle = [0.0, 1.0, -1.0, 2.0, -2.0];
        for seed in 0..2u64 {
            let run = run_folder(dir.path(), Method::Kgrl, None, seed);
            std::fs::create_dir_all(&run).unwrap();
            let mut csv = EpisodeCsv::create(&run.join("episodes.csv")).unwrap();
            for e in 0..20u64 {
                let off = cycle[(e % 5) as usize];
                // The KGRL pattern: ±2 mm fail.
                csv.append(&row(e, off, off.abs() < 1.5, if e < 10 { -10.0 } else { -4.0 })).unwrap();
            }
        }
        let kind = InsertionStudyKind::R1 { offsets_mm: cycle.to_vec() };
        let s = match summarize_insertion(
            dir.path(),
            &kind,
            &InsertionRobot::Simulated,
            &[Method::Kgrl],
            &[0, 1],
        ) {
            Ok(s) => s,
            // Plots need a font; the numbers are what this test is about.
            Err(e) if format!("{e:#}").contains("font") => return,
            Err(e) => panic!("{e:#}"),
        };
        let k = &s.methods["kgrl"];
        assert_eq!((k.seeds, k.episodes), (2, 20));
        assert_eq!(k.success_by_offset_mm["0"], 1.0);
        assert_eq!(k.success_by_offset_mm["1"], 1.0);
        assert_eq!(k.success_by_offset_mm["-1"], 1.0);
        assert_eq!(k.success_by_offset_mm["2"], 0.0);
        assert_eq!(k.success_by_offset_mm["-2"], 0.0);
        assert!((k.final10_success_mean - 0.6).abs() < 1e-12);
        assert_eq!((k.force_cost_first10_mean, k.force_cost_last10_mean), (-10.0, -4.0));
        assert_eq!(k.first_episode_success_ge_0_9, vec![None, None]);
        assert!(dir.path().join("learning_curves.png").is_file());
    }

    #[test]
    fn estimate_errors_are_split_across_and_along_the_insertion_axis() {
        let mut r = row(0, 0.0, true, 0.0);
        // 1 mm along the world x (R1's offset) is across the port (its y), 2 mm along the world y
        // is along the insertion axis, outward, 3 mm along the world z is the port's x.
        (r.estimate_x, r.estimate_y, r.estimate_z) = (r.goal_x + 1e-3, r.goal_y + 2e-3, r.goal_z - 3e-3);
        let port = InsertionRobot::Simulated.port_rotation();
        let e = estimate_error_in_port_mm(&r, &port);
        for (got, want) in e.iter().zip([-3.0, 1.0, 2.0]) {
            assert!((got - want).abs() < 1e-9, "{e:?}");
        }
        assert!((e.iter().map(|v| v * v).sum::<f64>().sqrt() - r.estimate_error_mm()).abs() < 1e-9);
        r.estimate_x = f64::NAN;
        assert!(estimate_error_in_port_mm(&r, &port)[1].is_nan());

        // Per seed: the largest lateral error and the axial extremes.
        let dir = tempfile::tempdir().unwrap();
        let run = run_folder(dir.path(), Method::EuKgrl, None, 0);
        std::fs::create_dir_all(&run).unwrap();
        let mut csv = EpisodeCsv::create(&run.join("episodes.csv")).unwrap();
        for (e, (dx, dy, dz)) in [(0.6, 0.0, 0.8), (0.0, -1.5, 0.0), (0.0, 1.2, -0.3)].into_iter().enumerate()
        {
            let mut r = row(e as u64, dx, true, -1.0);
            (r.estimate_y, r.estimate_z) = (r.goal_y + dy * 1e-3, r.goal_z + dz * 1e-3);
            csv.append(&r).unwrap();
        }
        let (ms, _) = summarize_runs(&[(0, run)], false, &port).unwrap().unwrap();
        assert!((ms.estimate_lateral_max_mm_per_seed[0] - 1.0).abs() < 1e-9, "{ms:?}");
        let [inward, outward] = ms.estimate_axial_range_mm_per_seed[0];
        assert!((inward + 1.5).abs() < 1e-9 && (outward - 1.2).abs() < 1e-9, "{ms:?}");
    }

    #[test]
    fn sweep_runs_alternate_plus_and_minus_the_error() {
        let s = settings(&InsertionStudyKind::Sweep { errors_mm: vec![0.0, 1.5] });
        assert_eq!(s[0], (Some("err-0mm".into()), vec![0.0, 0.0]));
        assert!(s[0].1[1].is_sign_positive(), "−0 is written as 0");
        assert_eq!(s[1], (Some("err-1.5mm".into()), vec![1.5, -1.5]));
        assert_eq!(offset_key(2.0000000000000018), "2");
        assert_eq!(offset_key(-0.0000000001), "0");
    }
}
