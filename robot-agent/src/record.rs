//! Recording demonstrations (`robot-agent record`).
//!
//! A demonstration is recorded as a raw time series at the adapter's rate (pose, and wrench where
//! the adapter measures one), checked, resampled to a fixed number of steps over normalised time
//! `t ∈ [0, 1]`, and saved at once — so a later failure never loses what was already recorded:
//!
//! * `demo_<k>.csv` (`t, x, y[, …]`, the format `robot-agent run --demos` and the primitives
//!   load) and `demo_<k>.npy` (the same matrix, float64, `steps × (1 + O)`);
//! * `demo_<k>_wrench.csv` where the adapter measures a wrench (`t, fx, fy, fz, tx, ty, tz`);
//! * `meta.json` ([`DemoMeta`]): robot, frames, units, rate, steps, every saved demonstration with
//!   its raw length and duration, and every refused or discarded one with the reason.
//!
//! Refused ([`Refused`]): too few samples or too short, non-finite values, time not increasing,
//! and jumps (a step between two samples faster than [`RecordLimits::max_speed_m_s`]).
//!
//! Frames: poses are in the adapter's world frame; the target frame of a demonstration is its
//! last pose (method.md §1). Files are written to a temporary name and renamed.

use std::path::{Path, PathBuf};

use nalgebra::DMatrix;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::primitives::demos::DemoSet;
use crate::primitives::PrimitiveError;

/// What a raw demonstration must satisfy.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RecordLimits {
    /// Fewest raw samples.
    pub min_samples: usize,
    /// Shortest duration, s.
    pub min_duration_s: f64,
    /// Fastest plausible motion between two samples (m/s, on the position part); faster is a
    /// jump (a glitch, a lost tracking frame, a teleport).
    pub max_speed_m_s: f64,
}

impl Default for RecordLimits {
    fn default() -> Self {
        Self { min_samples: 20, min_duration_s: 0.2, max_speed_m_s: 3.0 }
    }
}

/// Why a demonstration was refused.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refused {
    #[error("too short: {samples} samples over {duration_s:.3} s (needs ≥ {min_samples} samples and ≥ {min_duration_s} s)")]
    TooShort { samples: usize, duration_s: f64, min_samples: usize, min_duration_s: f64 },
    #[error("non-finite {what} at sample {index}")]
    NonFinite { index: usize, what: &'static str },
    #[error("time does not increase at sample {index}: {t} s after {prev} s")]
    NonMonotoneTime { index: usize, t: f64, prev: f64 },
    #[error("jump at sample {index}: {distance_m:.4} m in {dt_s:.4} s ({speed:.1} m/s > {limit:.1} m/s)")]
    Jump { index: usize, distance_m: f64, dt_s: f64, speed: f64, limit: f64 },
    #[error("pose has {found} values at sample {index}, the first sample had {expected}")]
    Dims { index: usize, expected: usize, found: usize },
}

/// A demonstration as recorded: times (s, any origin), poses (`O` values each), wrenches.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct RawDemo {
    pub t: Vec<f64>,
    pub pose: Vec<Vec<f64>>,
    pub wrench: Vec<Option<[f64; 6]>>,
}

impl RawDemo {
    pub fn push(&mut self, t: f64, pose: &[f64], wrench: Option<[f64; 6]>) {
        self.t.push(t);
        self.pose.push(pose.to_vec());
        self.wrench.push(wrench);
    }

    pub fn len(&self) -> usize {
        self.t.len()
    }

    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Duration, s.
    pub fn duration_s(&self) -> f64 {
        match (self.t.first(), self.t.last()) {
            (Some(a), Some(b)) => b - a,
            _ => 0.0,
        }
    }

    /// Checks the demonstration against `limits` (see [`Refused`]). `position_dims` leading pose
    /// entries are positions in metres (the jump test).
    pub fn check(&self, limits: &RecordLimits, position_dims: usize) -> Result<(), Refused> {
        let expected = self.pose.first().map_or(0, Vec::len);
        for (i, p) in self.pose.iter().enumerate() {
            if p.len() != expected {
                return Err(Refused::Dims { index: i, expected, found: p.len() });
            }
            if !self.t[i].is_finite() {
                return Err(Refused::NonFinite { index: i, what: "time" });
            }
            if p.iter().any(|v| !v.is_finite()) {
                return Err(Refused::NonFinite { index: i, what: "pose" });
            }
            if self.wrench[i].is_some_and(|w| w.iter().any(|v| !v.is_finite())) {
                return Err(Refused::NonFinite { index: i, what: "wrench" });
            }
        }
        let duration_s = self.duration_s();
        if self.len() < limits.min_samples || duration_s < limits.min_duration_s {
            return Err(Refused::TooShort {
                samples: self.len(),
                duration_s,
                min_samples: limits.min_samples,
                min_duration_s: limits.min_duration_s,
            });
        }
        let k = position_dims.min(expected);
        for i in 1..self.len() {
            let dt = self.t[i] - self.t[i - 1];
            if dt <= 0.0 {
                return Err(Refused::NonMonotoneTime { index: i, t: self.t[i], prev: self.t[i - 1] });
            }
            let d = (0..k).map(|j| (self.pose[i][j] - self.pose[i - 1][j]).powi(2)).sum::<f64>().sqrt();
            if d / dt > limits.max_speed_m_s && d > 1e-3 {
                return Err(Refused::Jump {
                    index: i,
                    distance_m: d,
                    dt_s: dt,
                    speed: d / dt,
                    limit: limits.max_speed_m_s,
                });
            }
        }
        Ok(())
    }

    /// Linear resampling at `steps` equally spaced times over the demonstration's duration,
    /// returned as `steps × (1 + O)` with normalised time `t = linspace(0, 1, steps)` first, and
    /// the wrench (`steps × 7`, same time column) when every sample has one. Call after
    /// [`RawDemo::check`].
    pub fn resample(&self, steps: usize) -> (DMatrix<f64>, Option<DMatrix<f64>>) {
        let o = self.pose[0].len();
        let (t0, dur) = (self.t[0], self.duration_s());
        let all_wrench = self.wrench.iter().all(Option::is_some);
        let mut pose = DMatrix::zeros(steps, 1 + o);
        let mut wrench = all_wrench.then(|| DMatrix::zeros(steps, 7));
        let mut j = 0;
        for i in 0..steps {
            let s = i as f64 / (steps - 1).max(1) as f64;
            let t = t0 + s * dur;
            while j + 2 < self.len() && self.t[j + 1] < t {
                j += 1;
            }
            let (ta, tb) = (self.t[j], self.t[(j + 1).min(self.len() - 1)]);
            let a = if tb > ta { ((t - ta) / (tb - ta)).clamp(0.0, 1.0) } else { 0.0 };
            let jb = (j + 1).min(self.len() - 1);
            pose[(i, 0)] = s;
            for d in 0..o {
                pose[(i, 1 + d)] = self.pose[j][d] * (1.0 - a) + self.pose[jb][d] * a;
            }
            if let Some(w) = wrench.as_mut() {
                let (wa, wb) = (self.wrench[j].unwrap_or_default(), self.wrench[jb].unwrap_or_default());
                w[(i, 0)] = s;
                for d in 0..6 {
                    w[(i, 1 + d)] = wa[d] * (1.0 - a) + wb[d] * a;
                }
            }
        }
        (pose, wrench)
    }
}

/// One saved demonstration in [`DemoMeta`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoEntry {
    pub file: String,
    pub npy: String,
    pub wrench: Option<String>,
    pub raw_samples: usize,
    pub duration_s: f64,
    /// The demonstration's target frame: its last pose.
    pub target: Vec<f64>,
}

/// A refused or discarded demonstration in [`DemoMeta`].
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DroppedEntry {
    pub reason: String,
    pub raw_samples: usize,
}

/// `meta.json` of a demonstration folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DemoMeta {
    /// The adapter (and robot id) that recorded them.
    pub robot: String,
    pub pose_frame: String,
    pub target_frame: String,
    pub units: String,
    pub columns: Vec<String>,
    pub rate_hz: f64,
    pub steps: usize,
    pub demos: Vec<DemoEntry>,
    pub refused: Vec<DroppedEntry>,
    pub discarded: Vec<DroppedEntry>,
}

impl DemoMeta {
    /// The description of a recording with pose columns `columns` (after `t`).
    pub fn new(robot: &str, columns: &[&str], rate_hz: f64, steps: usize) -> Self {
        Self {
            robot: robot.to_string(),
            pose_frame: "world (the adapter's base frame)".into(),
            target_frame: "the last pose of each demonstration".into(),
            units: "t: normalised time in [0, 1]; positions m; angles rad; wrench N, N·m".into(),
            columns: std::iter::once("t").chain(columns.iter().copied()).map(String::from).collect(),
            rate_hz,
            steps,
            demos: Vec::new(),
            refused: Vec::new(),
            discarded: Vec::new(),
        }
    }
}

/// Errors writing a demonstration folder.
#[derive(Debug, thiserror::Error)]
pub enum RecordError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{0}")]
    Invalid(String),
}

fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), RecordError> {
    let tmp = path.with_extension(format!("{}.tmp", path.extension().and_then(|e| e.to_str()).unwrap_or("")));
    std::fs::write(&tmp, bytes)
        .and_then(|_| std::fs::rename(&tmp, path))
        .map_err(|source| RecordError::Io { path: path.to_path_buf(), source })
}

fn csv(header: &[String], m: &DMatrix<f64>) -> String {
    let mut s = header.join(",");
    s.push('\n');
    for i in 0..m.nrows() {
        let row: Vec<String> = (0..m.ncols()).map(|j| format!("{:?}", m[(i, j)])).collect();
        s.push_str(&row.join(","));
        s.push('\n');
    }
    s
}

/// `.npy` (v1.0, little-endian float64, C order) of a matrix.
pub fn npy_bytes(m: &DMatrix<f64>) -> Vec<u8> {
    let mut header =
        format!("{{'descr': '<f8', 'fortran_order': False, 'shape': ({}, {}), }}", m.nrows(), m.ncols());
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for i in 0..m.nrows() {
        for j in 0..m.ncols() {
            out.extend_from_slice(&m[(i, j)].to_le_bytes());
        }
    }
    out
}

/// A folder of recorded demonstrations (see the module docs). Opening a folder that already
/// holds demonstrations continues after them and never overwrites one.
#[derive(Debug)]
pub struct DemoFolder {
    dir: PathBuf,
    meta: DemoMeta,
    limits: RecordLimits,
    position_dims: usize,
}

impl DemoFolder {
    pub fn open(
        dir: &Path,
        meta: DemoMeta,
        limits: RecordLimits,
        position_dims: usize,
    ) -> Result<Self, RecordError> {
        if meta.steps < 2 {
            return Err(RecordError::Invalid(format!("steps must be ≥ 2, got {}", meta.steps)));
        }
        std::fs::create_dir_all(dir).map_err(|source| RecordError::Io { path: dir.to_path_buf(), source })?;
        let meta_path = dir.join("meta.json");
        let meta = if meta_path.is_file() {
            let text = std::fs::read_to_string(&meta_path)
                .map_err(|source| RecordError::Io { path: meta_path.clone(), source })?;
            let old: DemoMeta = serde_json::from_str(&text)
                .map_err(|e| RecordError::Invalid(format!("{}: {e}", meta_path.display())))?;
            if old.columns != meta.columns || old.steps != meta.steps {
                return Err(RecordError::Invalid(format!(
                    "{} holds demonstrations with columns {:?} and {} steps; this recording has {:?} and {} (use another --out)",
                    dir.display(),
                    old.columns,
                    old.steps,
                    meta.columns,
                    meta.steps
                )));
            }
            old
        } else {
            meta
        };
        Ok(Self { dir: dir.to_path_buf(), meta, limits, position_dims })
    }

    pub fn meta(&self) -> &DemoMeta {
        &self.meta
    }

    pub fn dir(&self) -> &Path {
        &self.dir
    }

    fn write_meta(&self) -> Result<(), RecordError> {
        let text = serde_json::to_string_pretty(&self.meta).expect("meta serialises");
        write_atomic(&self.dir.join("meta.json"), text.as_bytes())
    }

    /// Checks, resamples and saves `raw`; `Ok(Err(reason))` when it is refused (recorded in
    /// `meta.json`, nothing else written).
    pub fn save(&mut self, raw: &RawDemo) -> Result<Result<PathBuf, Refused>, RecordError> {
        if let Err(why) = raw.check(&self.limits, self.position_dims) {
            return self.refuse(raw, why);
        }
        let (pose, wrench) = raw.resample(self.meta.steps);
        let mut k = self.meta.demos.len() + 1;
        while self.dir.join(format!("demo_{k}.csv")).exists() {
            k += 1;
        }
        let file = format!("demo_{k}.csv");
        let npy = format!("demo_{k}.npy");
        write_atomic(&self.dir.join(&npy), &npy_bytes(&pose))?;
        let wrench_file = match &wrench {
            Some(w) => {
                let name = format!("demo_{k}_wrench.csv");
                let header: Vec<String> =
                    ["t", "fx", "fy", "fz", "tx", "ty", "tz"].map(String::from).to_vec();
                write_atomic(&self.dir.join(&name), csv(&header, w).as_bytes())?;
                Some(name)
            }
            None => None,
        };
        write_atomic(&self.dir.join(&file), csv(&self.meta.columns, &pose).as_bytes())?;
        self.meta.demos.push(DemoEntry {
            file: file.clone(),
            npy,
            wrench: wrench_file,
            raw_samples: raw.len(),
            duration_s: raw.duration_s(),
            target: raw.pose.last().cloned().unwrap_or_default(),
        });
        self.write_meta()?;
        Ok(Ok(self.dir.join(file)))
    }

    /// Saves a 6-D demonstration recorded in the world (`[x y z a_z a_y a_x]`, the robot's base
    /// frame) in its target frame, its last pose, as the insertion primitive takes them (and as
    /// the committed insertion demonstrations are written): checked in the world, the poses
    /// expressed in the target frame with their angles unwrapped, the wrenches kept (they are in
    /// the tool's frame), and the target's world pose noted in `meta.json`. A demonstration
    /// whose poses are not 6-D is refused (recorded in `meta.json`).
    pub fn save_in_target_frame(&mut self, raw: &RawDemo) -> Result<Result<PathBuf, Refused>, RecordError> {
        use crate::insertion::pose::{in_target_frame, isometry};
        if let Err(why) = raw.check(&self.limits, self.position_dims) {
            return self.refuse(raw, why);
        }
        let world: Vec<[f64; 6]> = match raw.pose.iter().map(|p| <[f64; 6]>::try_from(&p[..])).collect() {
            Ok(w) => w,
            Err(_) => {
                let found = raw.pose.first().map_or(0, Vec::len);
                return self.refuse(raw, Refused::Dims { index: 0, expected: 6, found });
            }
        };
        let target = *world.last().expect("a checked demonstration has samples");
        let local = in_target_frame(&isometry(&target), &world);
        let converted = RawDemo {
            t: raw.t.clone(),
            pose: local.iter().map(|p| p.to_vec()).collect(),
            wrench: raw.wrench.clone(),
        };
        let saved = self.save(&converted)?;
        if saved.is_ok() {
            if let Some(entry) = self.meta.demos.last_mut() {
                entry.target = target.to_vec();
            }
            self.write_meta()?;
        }
        Ok(saved)
    }

    /// Notes `raw` as refused for `why` in `meta.json`.
    fn refuse(&mut self, raw: &RawDemo, why: Refused) -> Result<Result<PathBuf, Refused>, RecordError> {
        self.meta.refused.push(DroppedEntry { reason: why.to_string(), raw_samples: raw.len() });
        self.write_meta()?;
        Ok(Err(why))
    }

    /// Notes a demonstration the operator threw away.
    pub fn discard(&mut self, raw: &RawDemo, reason: &str) -> Result<(), RecordError> {
        self.meta.discarded.push(DroppedEntry { reason: reason.to_string(), raw_samples: raw.len() });
        self.write_meta()
    }

    /// The saved demonstrations as a [`DemoSet`].
    pub fn demo_set(&self) -> Result<DemoSet, PrimitiveError> {
        load_demo_dir(std::slice::from_ref(&self.dir))
    }
}

/// Loads demonstrations from folders (their `demo_<k>.csv`, in the order of `k`) and files.
pub fn load_demo_dir(paths: &[PathBuf]) -> Result<DemoSet, PrimitiveError> {
    let mut files = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found: Vec<(u64, PathBuf)> = std::fs::read_dir(p)
                .map_err(|source| PrimitiveError::Io { file: p.clone(), source })?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter_map(|f| {
                    let name = f.file_name()?.to_str()?.to_string();
                    let k = name.strip_prefix("demo_")?.strip_suffix(".csv")?.parse::<u64>().ok()?;
                    Some((k, f))
                })
                .collect();
            if found.is_empty() {
                return Err(PrimitiveError::TooFew(format!("{}: no demo_<k>.csv files", p.display())));
            }
            found.sort();
            files.extend(found.into_iter().map(|(_, f)| f));
        } else {
            files.push(p.clone());
        }
    }
    DemoSet::load(&files)
}

/// A scripted stand-in for a human demonstrator in the 2-D simulation: the thesis's path from the
/// start around the obstacle through the passage to the goal, with human-like variability (a
/// smooth per-demo offset that is wide in the middle and shrinks near the target, like Fig 6.14,
/// and a minimum-jerk speed profile with a varying duration).
#[derive(Debug, Clone)]
pub struct ScriptedOperator {
    rng: ChaCha8Rng,
    /// Mean duration of one demonstration, s.
    pub duration_s: f64,
}

impl ScriptedOperator {
    pub fn new(seed: u64, duration_s: f64) -> Self {
        Self { rng: ChaCha8Rng::seed_from_u64(seed), duration_s }
    }

    /// Draws one demonstration's motion: a function of time `τ ∈ [0, duration]` (s) returning the
    /// position (m), and its duration.
    pub fn draw(&mut self) -> ScriptedMotion {
        let mut n = || -> f64 { StandardNormal.sample(&mut self.rng) };
        let (ax, ay, bx, by) = (n(), n(), n(), n());
        let duration = self.duration_s * self.rng.random_range(0.85..1.15);
        ScriptedMotion { ax, ay, bx, by, duration }
    }
}

/// One scripted demonstration (see [`ScriptedOperator::draw`]).
#[derive(Debug, Clone, Copy)]
pub struct ScriptedMotion {
    ax: f64,
    ay: f64,
    bx: f64,
    by: f64,
    /// s
    pub duration: f64,
}

impl ScriptedMotion {
    /// Position (m) at `tau` seconds (held at the end after `duration`).
    pub fn position(&self, tau: f64) -> [f64; 2] {
        use crate::sim2d::demos::{nominal, spread};
        let x = (tau / self.duration).clamp(0.0, 1.0);
        // Minimum-jerk progress along the path.
        let s = x * x * x * (10.0 - 15.0 * x + 6.0 * x * x);
        let p = nominal(s);
        let e = spread(s);
        let wave = (2.0 * std::f64::consts::PI * s).sin();
        [p[0] + e * (0.8 * self.ax + 0.4 * self.bx * wave), p[1] + e * (0.8 * self.ay + 0.4 * self.by * wave)]
    }
}

/// What a user should know about a set of demonstrations before training on them.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct DemoReport {
    pub demos: usize,
    pub steps: usize,
    pub components: usize,
    /// Final EM lower bound (mean log-likelihood per sample).
    pub log_likelihood: f64,
    pub em_converged: bool,
    /// Per checkpoint step: `(step, demo-to-demo spread (m, RMS over the position dims), null
    /// trajectory position, largest exploration offset per unit ζ for KGRL and for EU-KGRL (m))`.
    pub checkpoints: Vec<ReportRow>,
    /// Smallest and largest KGRL exploration bound over the whole trajectory (m).
    pub kgrl_bound_range: [f64; 2],
}

/// One row of [`DemoReport::checkpoints`].
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ReportRow {
    pub step: usize,
    pub spread_m: f64,
    pub null: Vec<f64>,
    pub kgrl_bound_m: f64,
    pub eu_kgrl_bound_m: f64,
}

/// Fits the simulation's primitive to `demos` and reports on it (2-D, the simulation's scene and
/// hyperparameters, [`crate::sim2d::setup`]).
pub fn sim2d_report(demos: &DemoSet) -> Result<DemoReport, PrimitiveError> {
    use crate::primitives::gmm::fit_gmm;
    use crate::primitives::Method;
    use crate::sim2d::setup::{build, reference, Sim2dPrimitiveParams};
    use crate::sim2d::Sim2dGeometry;
    let params = Sim2dPrimitiveParams { demos: Some(demos.clone()), ..Default::default() };
    let fit = fit_gmm(&demos.data_matrix(), &params.recipe.gmm_config())?;
    let geometry = Sim2dGeometry::default();
    let kgrl = build(Method::Kgrl, &params, &geometry, reference(&params)?)?;
    let eu = build(Method::EuKgrl, &params, &geometry, reference(&params)?)?;
    Ok(report(demos, &fit, &kgrl, &eu, demos.o()))
}

/// Fits the insertion's primitive (its default hyperparameters and `Σ̃_g`,
/// [`crate::insertion::setup`]) to 6-D `demos` in their target frames (`[x y z a_z a_y a_x]`)
/// and reports on it: the spread and the bounds are over the position part (m), the null
/// trajectory's rows give the position and the angles.
pub fn insertion_report(demos: &DemoSet) -> Result<DemoReport, PrimitiveError> {
    use crate::insertion::setup::{build, InsertionPrimitiveParams};
    use crate::primitives::gmm::fit_gmm;
    use crate::primitives::Method;
    if demos.o() != 6 {
        return Err(PrimitiveError::Dimension {
            what: "the insertion's demonstrations (x y z a_z a_y a_x after t)",
            expected: 6,
            got: demos.o(),
        });
    }
    let params = InsertionPrimitiveParams { demos: Some(demos.clone()), ..Default::default() };
    let fit = fit_gmm(&demos.data_matrix(), &params.recipe.gmm_config())?;
    let kgrl = build(Method::Kgrl, &params, params.reference()?)?;
    let eu = build(Method::EuKgrl, &params, params.reference()?)?;
    Ok(report(demos, &fit, &kgrl, &eu, 3))
}

/// The report of `fit` and the two primitives on `demos`; the spread over the first
/// `position_dims` outputs (m).
fn report(
    demos: &DemoSet,
    fit: &crate::primitives::gmm::GmmFit,
    kgrl: &crate::primitives::RecedingHorizon,
    eu: &crate::primitives::RecedingHorizon,
    position_dims: usize,
) -> DemoReport {
    let n = demos.demos[0].nrows();
    let o = demos.o();
    let null = kgrl.null_trajectory();
    let spread = |i: usize| -> f64 {
        let m = demos.demos.len() as f64;
        (0..position_dims)
            .map(|d| {
                let mean = demos.demos.iter().map(|x| x[(i, 1 + d)]).sum::<f64>() / m;
                demos.demos.iter().map(|x| (x[(i, 1 + d)] - mean).powi(2)).sum::<f64>() / (m - 1.0).max(1.0)
            })
            .sum::<f64>()
            .sqrt()
    };
    let checkpoints = (0..=10)
        .map(|k| (k * (n - 1)) / 10 + 1)
        .map(|step| ReportRow {
            step,
            spread_m: spread(step - 1),
            null: (0..o).map(|d| null[(step.min(null.nrows()) - 1, d)]).collect(),
            kgrl_bound_m: kgrl.exploration_bound(step).singular_values[0],
            eu_kgrl_bound_m: eu.exploration_bound(step).singular_values[0],
        })
        .collect();
    let bounds: Vec<f64> = (1..=n).map(|s| kgrl.exploration_bound(s).singular_values[0]).collect();
    DemoReport {
        demos: demos.demos.len(),
        steps: n,
        components: fit.gmm.n_components(),
        log_likelihood: *fit.lower_bounds.last().unwrap_or(&f64::NAN),
        em_converged: fit.converged,
        checkpoints,
        kgrl_bound_range: [
            bounds.iter().copied().fold(f64::INFINITY, f64::min),
            bounds.iter().copied().fold(0.0, f64::max),
        ],
    }
}

impl std::fmt::Display for DemoReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        writeln!(
            f,
            "{} demonstrations × {} steps; GMM: {} components, log-likelihood {:.3} per sample{}",
            self.demos,
            self.steps,
            self.components,
            self.log_likelihood,
            if self.em_converged { "" } else { " (EM did not converge)" }
        )?;
        writeln!(
            f,
            "{:>5} {:>11} {:>22} {:>13} {:>15}",
            "step", "spread [m]", "null trajectory [m]", "KGRL bound", "EU-KGRL bound"
        )?;
        for r in &self.checkpoints {
            let null: Vec<String> = r.null.iter().map(|v| format!("{v:.3}")).collect();
            writeln!(
                f,
                "{:>5} {:>11.4} {:>22} {:>13.4} {:>15.4}",
                r.step,
                r.spread_m,
                null.join(", "),
                r.kgrl_bound_m,
                r.eu_kgrl_bound_m
            )?;
        }
        write!(
            f,
            "KGRL may move the output by {:.4}–{:.4} m per unit action along the trajectory; where that is ~0 the \
             demonstrations agree and leave RL no room (EU-KGRL widens it after t_s by the external covariance).",
            self.kgrl_bound_range[0], self.kgrl_bound_range[1]
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn line(n: usize, dt: f64) -> RawDemo {
        let mut d = RawDemo::default();
        for i in 0..n {
            d.push(i as f64 * dt, &[0.01 * i as f64, 0.5], Some([1.0, 0.0, 0.0, 0.0, 0.0, i as f64]));
        }
        d
    }

    #[test]
    fn bad_demonstrations_are_refused_with_the_reason() {
        let lim = RecordLimits::default();
        assert!(line(100, 0.01).check(&lim, 2).is_ok());
        assert!(matches!(line(5, 0.01).check(&lim, 2), Err(Refused::TooShort { samples: 5, .. })));
        let mut d = line(100, 0.01);
        d.pose[40][1] = f64::NAN;
        assert_eq!(d.check(&lim, 2), Err(Refused::NonFinite { index: 40, what: "pose" }));
        let mut d = line(100, 0.01);
        d.t[30] = d.t[29];
        assert!(matches!(d.check(&lim, 2), Err(Refused::NonMonotoneTime { index: 30, .. })));
        let mut d = line(100, 0.01);
        d.pose[60][0] += 0.2; // 20 cm in 10 ms
        let e = d.check(&lim, 2).unwrap_err();
        assert!(matches!(e, Refused::Jump { index: 60, .. }), "{e}");
        assert!(e.to_string().contains("jump at sample 60"));
        let mut d = line(100, 0.01);
        d.pose[10].push(1.0);
        assert!(matches!(d.check(&lim, 2), Err(Refused::Dims { index: 10, expected: 2, found: 3 })));
    }

    #[test]
    fn resampling_is_exact_for_a_linear_motion_and_keeps_the_ends() {
        // Irregular times, linear motion: linear interpolation is exact.
        let mut d = RawDemo::default();
        let times = [0.0, 0.013, 0.02, 0.05, 0.051, 0.09, 0.1, 0.17, 0.2, 0.31, 0.33, 0.4];
        for &t in &times {
            d.push(10.0 + t, &[2.0 * t, -t], Some([t; 6]));
        }
        let (p, w) = d.resample(9);
        assert_eq!((p.nrows(), p.ncols()), (9, 3));
        for i in 0..9 {
            let s = i as f64 / 8.0;
            let t = s * 0.4;
            assert!((p[(i, 0)] - s).abs() < 1e-15);
            assert!((p[(i, 1)] - 2.0 * t).abs() < 1e-12 && (p[(i, 2)] + t).abs() < 1e-12, "row {i}");
            assert!((w.as_ref().unwrap()[(i, 3)] - t).abs() < 1e-12);
        }
    }

    #[test]
    fn a_folder_keeps_every_saved_demo_and_notes_refusals() {
        let dir = tempfile::tempdir().unwrap();
        let meta = DemoMeta::new("sim2d", &["x", "y"], 100.0, 50);
        let mut f = DemoFolder::open(dir.path(), meta.clone(), RecordLimits::default(), 2).unwrap();
        assert!(f.save(&line(100, 0.01)).unwrap().is_ok());
        assert!(f.save(&line(3, 0.01)).unwrap().is_err());
        let mut second = line(120, 0.01);
        second.pose.iter_mut().for_each(|p| p[1] = 0.6);
        assert!(f.save(&second).unwrap().is_ok());
        f.discard(&line(10, 0.01), "operator").unwrap();
        // Reopening continues; a different shape is refused.
        let f2 = DemoFolder::open(dir.path(), meta, RecordLimits::default(), 2).unwrap();
        assert_eq!((f2.meta().demos.len(), f2.meta().refused.len(), f2.meta().discarded.len()), (2, 1, 1));
        let other = DemoMeta::new("sim2d", &["x", "y", "z"], 100.0, 50);
        assert!(DemoFolder::open(dir.path(), other, RecordLimits::default(), 3)
            .unwrap_err()
            .to_string()
            .contains("another --out"));
        let set = f2.demo_set().unwrap();
        assert_eq!(set.demos.len(), 2);
        assert_eq!(set.demos[0].nrows(), 50);
        // The .npy holds the same matrix as the .csv.
        let npy = crate::primitives::demos::load_npy(&dir.path().join("demo_1.npy")).unwrap();
        assert_eq!(npy[0], set.demos[0]);
        assert!(dir.path().join("demo_2_wrench.csv").is_file());
    }
}
