//! What the launcher records from the Zenoh traffic of a run, and its files.
//!
//! * `episodes.csv` — one row per `EpisodeSummary`, written and flushed as each arrives (a run
//!   stopped with Ctrl-C keeps every episode it finished);
//! * `trajectories.csv` — the executed and commanded points (`AgentState`) of the episodes chosen
//!   for the exploration plots (first and last five);
//! * `null_trajectory.csv` — the agent's null trajectory (from its `PrimitiveSummary`).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufRead, BufReader, BufWriter, Write};
use std::path::{Path, PathBuf};

use kgrl_protocol::{AgentState, EpisodeSummary};
use serde::{Deserialize, Serialize};

/// Why a run record could not be written or read; names the file and, for a bad line, the line.
#[derive(Debug, thiserror::Error)]
pub enum RecordsError {
    #[error("{action} {path}: {source}")]
    Io {
        action: &'static str,
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path}: header must be `{expected}`, found `{found}`")]
    Header { path: PathBuf, expected: &'static str, found: String },
    #[error("{path} line {line}: {problem}")]
    Line { path: PathBuf, line: usize, problem: String },
}

fn io<'a>(action: &'static str, path: &'a Path) -> impl FnOnce(std::io::Error) -> RecordsError + 'a {
    move |source| RecordsError::Io { action, path: path.to_path_buf(), source }
}

fn create(path: &Path) -> Result<BufWriter<File>, RecordsError> {
    Ok(BufWriter::new(File::create(path).map_err(io("creating", path))?))
}

fn read_text(path: &Path) -> Result<String, RecordsError> {
    std::fs::read_to_string(path).map_err(io("reading", path))
}

/// One episode, as the CSV holds it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpisodeRow {
    pub episode: u64,
    pub agent_id: String,
    pub episode_return: f64,
    pub success: bool,
    pub action_cost: f64,
    pub obstacle_cost: f64,
    pub terminal_reward: f64,
    pub length: u32,
    pub truncated: bool,
    /// The sampled goal (simulation: the true target), m.
    pub goal_x: f64,
    pub goal_y: f64,
    pub policy_version: u64,
    pub restricted_zone_entries: u32,
    /// Force cost `Σ r_f` (0 in the 2-D simulation).
    pub force_cost: f64,
    /// The target estimate the episode used, m (2-D: `z` is 0).
    pub estimate_x: f64,
    pub estimate_y: f64,
    pub estimate_z: f64,
    /// The true target's `z`, m (2-D: 0).
    pub goal_z: f64,
}

pub const EPISODE_COLUMNS: &str = "episode,agent_id,return,success,action_cost,obstacle_cost,terminal_reward,length,truncated,goal_x,goal_y,policy_version,restricted_zone_entries,force_cost,estimate_x,estimate_y,estimate_z,goal_z";

/// The header of the files written before the force cost and the estimate were recorded (read
/// with those columns as 0 / NaN).
pub const EPISODE_COLUMNS_V1: &str = "episode,agent_id,return,success,action_cost,obstacle_cost,terminal_reward,length,truncated,goal_x,goal_y,policy_version,restricted_zone_entries";

impl EpisodeRow {
    pub fn from_summary(s: &EpisodeSummary) -> Self {
        let goal = s.true_target.as_deref().unwrap_or(&s.target_estimate);
        EpisodeRow {
            episode: s.episode_id,
            agent_id: s.agent_id.clone(),
            episode_return: s.episode_return,
            success: s.success,
            action_cost: s.action_cost,
            obstacle_cost: s.obstacle_cost,
            terminal_reward: s.terminal_reward,
            length: s.length,
            truncated: s.truncated,
            goal_x: goal.first().copied().unwrap_or(f64::NAN),
            goal_y: goal.get(1).copied().unwrap_or(f64::NAN),
            policy_version: s.policy_version,
            restricted_zone_entries: s.restricted_zone_entries,
            force_cost: s.force_cost,
            estimate_x: s.target_estimate.first().copied().unwrap_or(f64::NAN),
            estimate_y: s.target_estimate.get(1).copied().unwrap_or(f64::NAN),
            estimate_z: s.target_estimate.get(2).copied().unwrap_or(0.0),
            goal_z: goal.get(2).copied().unwrap_or(0.0),
        }
    }

    /// The estimate's error along the world `x` (estimate − truth), mm: the R1 offset.
    pub fn estimate_error_x_mm(&self) -> f64 {
        (self.estimate_x - self.goal_x) * 1e3
    }

    /// The distance of the estimate from the truth (3-D; 2-D scenes have `z = 0` in both), mm;
    /// NaN when the row has no estimate.
    pub fn estimate_error_mm(&self) -> f64 {
        let d = [self.estimate_x - self.goal_x, self.estimate_y - self.goal_y, self.estimate_z - self.goal_z];
        d.iter().map(|v| v * v).sum::<f64>().sqrt() * 1e3
    }

    fn to_csv(&self) -> String {
        format!(
            "{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{},{}",
            self.episode,
            self.agent_id,
            self.episode_return,
            self.success as u8,
            self.action_cost,
            self.obstacle_cost,
            self.terminal_reward,
            self.length,
            self.truncated as u8,
            self.goal_x,
            self.goal_y,
            self.policy_version,
            self.restricted_zone_entries,
            self.force_cost,
            self.estimate_x,
            self.estimate_y,
            self.estimate_z,
            self.goal_z
        )
    }

    /// One data line; the error says which column is wrong and how.
    fn from_csv(line: &str) -> Result<Self, String> {
        let f: Vec<&str> = line.split(',').map(str::trim).collect();
        if f.len() != 13 && f.len() != 18 {
            return Err(format!(
                "expected 18 columns ({EPISODE_COLUMNS}) or the 13 of older files, found {}",
                f.len()
            ));
        }
        let num = |i: usize| -> Result<f64, String> {
            f[i].parse::<f64>().map_err(|e| format!("column {} `{}` is not a number: {e}", i + 1, f[i]))
        };
        let flag = |i: usize| -> Result<bool, String> {
            match f[i] {
                "0" => Ok(false),
                "1" => Ok(true),
                other => Err(format!("column {} must be 0 or 1, found `{other}`", i + 1)),
            }
        };
        let int = |i: usize, name: &str| format!("{name} `{}` is not a whole number", f[i]);
        Ok(EpisodeRow {
            episode: f[0].parse().map_err(|_| int(0, "episode"))?,
            agent_id: f[1].to_string(),
            episode_return: num(2)?,
            success: flag(3)?,
            action_cost: num(4)?,
            obstacle_cost: num(5)?,
            terminal_reward: num(6)?,
            length: f[7].parse().map_err(|_| int(7, "length"))?,
            truncated: flag(8)?,
            goal_x: num(9)?,
            goal_y: num(10)?,
            policy_version: f[11].parse().map_err(|_| int(11, "policy_version"))?,
            restricted_zone_entries: f[12].parse().map_err(|_| int(12, "restricted_zone_entries"))?,
            force_cost: if f.len() > 13 { num(13)? } else { 0.0 },
            estimate_x: if f.len() > 13 { num(14)? } else { f64::NAN },
            estimate_y: if f.len() > 13 { num(15)? } else { f64::NAN },
            estimate_z: if f.len() > 13 { num(16)? } else { 0.0 },
            goal_z: if f.len() > 13 { num(17)? } else { 0.0 },
        })
    }
}

/// Appends rows to `episodes.csv`, flushing each one.
pub struct EpisodeCsv {
    out: BufWriter<File>,
    path: PathBuf,
}

impl EpisodeCsv {
    /// Creates `path` with the header [`EPISODE_COLUMNS`].
    pub fn create(path: &Path) -> Result<Self, RecordsError> {
        let mut out = create(path)?;
        writeln!(out, "{EPISODE_COLUMNS}").and_then(|()| out.flush()).map_err(io("writing", path))?;
        Ok(Self { out, path: path.to_path_buf() })
    }

    /// Appends one row and flushes it.
    pub fn append(&mut self, row: &EpisodeRow) -> Result<(), RecordsError> {
        let out = &mut self.out;
        writeln!(out, "{}", row.to_csv()).and_then(|()| out.flush()).map_err(io("writing", &self.path))
    }
}

/// Reads an `episodes.csv` written by [`EpisodeCsv`]; a bad line is an error naming file and line.
pub fn read_episodes(path: &Path) -> Result<Vec<EpisodeRow>, RecordsError> {
    let file = File::open(path).map_err(io("opening", path))?;
    let mut rows = Vec::new();
    for (i, line) in BufReader::new(file).lines().enumerate() {
        let line = line.map_err(io("reading", path))?;
        if i == 0 {
            if line.trim() != EPISODE_COLUMNS && line.trim() != EPISODE_COLUMNS_V1 {
                return Err(RecordsError::Header {
                    path: path.into(),
                    expected: EPISODE_COLUMNS,
                    found: line,
                });
            }
            continue;
        }
        if line.trim().is_empty() {
            continue;
        }
        let row = EpisodeRow::from_csv(&line).map_err(|problem| RecordsError::Line {
            path: path.into(),
            line: i + 1,
            problem,
        })?;
        rows.push(row);
    }
    Ok(rows)
}

/// One recorded step: (1-based step, executed position, commanded position), m.
pub type TrajectoryPoint = (u32, [f64; 2], [f64; 2]);

/// Executed (`pose`) and commanded points per episode, for the episodes it was told to keep.
#[derive(Debug, Default, Clone)]
pub struct Trajectories {
    pub keep: Vec<u64>,
    /// episode → points in arrival order.
    pub points: BTreeMap<u64, Vec<TrajectoryPoint>>,
}

impl Trajectories {
    pub fn new(keep: Vec<u64>) -> Self {
        Self { keep, points: BTreeMap::new() }
    }

    pub fn record(&mut self, s: &AgentState) {
        if !self.keep.contains(&s.episode_id) || s.pose.len() < 2 || s.commanded_pose.len() < 2 {
            return;
        }
        self.points.entry(s.episode_id).or_default().push((
            s.step,
            [s.pose[0], s.pose[1]],
            [s.commanded_pose[0], s.commanded_pose[1]],
        ));
    }

    /// Writes `episode,step,x,y,cmd_x,cmd_y`, episodes and steps in order.
    pub fn write(&self, path: &Path) -> Result<(), RecordsError> {
        let mut out = create(path)?;
        let mut lines = || -> std::io::Result<()> {
            writeln!(out, "episode,step,x,y,cmd_x,cmd_y")?;
            for (e, pts) in &self.points {
                let mut pts = pts.clone();
                pts.sort_by_key(|p| p.0);
                for (step, p, c) in pts {
                    writeln!(out, "{e},{step},{},{},{},{}", p[0], p[1], c[0], c[1])?;
                }
            }
            out.flush()
        };
        lines().map_err(io("writing", path))
    }

    /// Reads what [`Trajectories::write`] wrote.
    pub fn read(path: &Path) -> Result<Self, RecordsError> {
        let text = read_text(path)?;
        let mut t = Trajectories::default();
        for (i, line) in text.lines().enumerate().skip(1) {
            let f = numbers(path, i + 1, line, 6)?;
            let e = f[0] as u64;
            if !t.keep.contains(&e) {
                t.keep.push(e);
            }
            t.points.entry(e).or_default().push((f[1] as u32, [f[2], f[3]], [f[4], f[5]]));
        }
        Ok(t)
    }
}

/// Line `line_no` (1-based) of `path`: `columns` comma-separated numbers; anything else is an
/// error naming the file and the line.
fn numbers(path: &Path, line_no: usize, line: &str, columns: usize) -> Result<Vec<f64>, RecordsError> {
    let bad = |problem: String| RecordsError::Line { path: path.into(), line: line_no, problem };
    let f: Vec<f64> = line
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|e| bad(format!("not comma-separated numbers: {e}")))?;
    if f.len() != columns {
        return Err(bad(format!("expected {columns} columns, found {}", f.len())));
    }
    Ok(f)
}

/// The header of `states.csv`: the insertion's 6-D steps of the kept episodes (pose and
/// commanded pose `[x y z a_z a_y a_x]` in the estimated target frame, m and rad; the wrench at the
/// centre of compliance in that frame, N and N·m; the null-space action ζ ∈ [−1, 1]⁶).
pub const STATE_COLUMNS: &str = "episode,step,x,y,z,a_z,a_y,a_x,cmd_x,cmd_y,cmd_z,cmd_a_z,cmd_a_y,cmd_a_x,\
fx,fy,fz,tx,ty,tz,zeta_x,zeta_y,zeta_z,zeta_a_z,zeta_a_y,zeta_a_x";

/// One 6-D step of `states.csv` (frames and units: [`STATE_COLUMNS`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StateRow {
    pub pose: [f64; 6],
    pub commanded: [f64; 6],
    /// Zeros where the adapter measured none.
    pub wrench: [f64; 6],
    pub zeta: [f64; 6],
}

impl StateRow {
    fn blocks(&self) -> [&[f64; 6]; 4] {
        [&self.pose, &self.commanded, &self.wrench, &self.zeta]
    }
}

/// Every 6-D step (pose, commanded pose, wrench, ζ) of the episodes it was told to keep: what
/// an insertion run did along the axis, in the angles and with its actions, which
/// `trajectories.csv` (the first two coordinates) does not show. States of other shapes are
/// left out; a missing wrench is written as zeros.
#[derive(Debug, Default, Clone)]
pub struct StateTrajectories {
    pub keep: Vec<u64>,
    /// episode → (step, row) in arrival order.
    pub steps: BTreeMap<u64, Vec<(u32, StateRow)>>,
}

impl StateTrajectories {
    pub fn new(keep: Vec<u64>) -> Self {
        Self { keep, steps: BTreeMap::new() }
    }

    pub fn record(&mut self, s: &AgentState) {
        if !self.keep.contains(&s.episode_id)
            || s.pose.len() != 6
            || s.commanded_pose.len() != 6
            || s.zeta.len() != 6
        {
            return;
        }
        let six = |v: &[f64]| -> [f64; 6] { std::array::from_fn(|i| v[i]) };
        let row = StateRow {
            pose: six(&s.pose),
            commanded: six(&s.commanded_pose),
            wrench: s.wrench.unwrap_or([0.0; 6]),
            zeta: six(&s.zeta),
        };
        self.steps.entry(s.episode_id).or_default().push((s.step, row));
    }

    pub fn is_empty(&self) -> bool {
        self.steps.is_empty()
    }

    /// Writes [`STATE_COLUMNS`] and one line per step, episodes and steps in order.
    pub fn write(&self, path: &Path) -> Result<(), RecordsError> {
        let mut out = create(path)?;
        let mut lines = || -> std::io::Result<()> {
            writeln!(out, "{STATE_COLUMNS}")?;
            for (e, steps) in &self.steps {
                let mut steps = steps.clone();
                steps.sort_by_key(|p| p.0);
                for (step, row) in steps {
                    write!(out, "{e},{step}")?;
                    for v in row.blocks().into_iter().flatten() {
                        write!(out, ",{v}")?;
                    }
                    writeln!(out)?;
                }
            }
            out.flush()
        };
        lines().map_err(io("writing", path))
    }

    /// Reads a file [`StateTrajectories::write`] wrote; a bad line is an error naming it.
    pub fn read(path: &Path) -> Result<Self, RecordsError> {
        let text = read_text(path)?;
        let mut lines = text.lines();
        let header = lines.next().unwrap_or_default();
        if header.trim() != STATE_COLUMNS {
            return Err(RecordsError::Header {
                path: path.into(),
                expected: STATE_COLUMNS,
                found: header.into(),
            });
        }
        let mut t = StateTrajectories::default();
        for (i, line) in lines.enumerate() {
            let f = numbers(path, i + 2, line, 26)?;
            let e = f[0] as u64;
            if !t.keep.contains(&e) {
                t.keep.push(e);
            }
            let block = |k: usize| -> [f64; 6] { std::array::from_fn(|j| f[2 + 6 * k + j]) };
            let row = StateRow { pose: block(0), commanded: block(1), wrench: block(2), zeta: block(3) };
            t.steps.entry(e).or_default().push((f[1] as u32, row));
        }
        Ok(t)
    }
}

/// Writes `rows × 2` points as `step,x,y` (1-based steps).
pub fn write_points(path: &Path, points: &[[f64; 2]]) -> Result<(), RecordsError> {
    let mut out = create(path)?;
    let mut lines = || -> std::io::Result<()> {
        writeln!(out, "step,x,y")?;
        for (i, p) in points.iter().enumerate() {
            writeln!(out, "{},{},{}", i + 1, p[0], p[1])?;
        }
        out.flush()
    };
    lines().map_err(io("writing", path))
}

/// Reads what [`write_points`] wrote.
pub fn read_points(path: &Path) -> Result<Vec<[f64; 2]>, RecordsError> {
    let text = read_text(path)?;
    text.lines()
        .enumerate()
        .skip(1)
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            let f = numbers(path, i + 1, l, 3).map_err(|_| RecordsError::Line {
                path: path.into(),
                line: i + 1,
                problem: "expected step,x,y".into(),
            })?;
            Ok([f[1], f[2]])
        })
        .collect()
}

/// The 2-D scene, as `robot-agent-tools sim2d geometry` prints it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Scene {
    pub walls: Vec<SceneWall>,
    pub obstacle: [f64; 2],
    pub obstacle_cost_radius: f64,
    pub zone: SceneZone,
    pub mu_g: [f64; 2],
    /// Row-major 2×2.
    pub sigma_g: [f64; 4],
    pub success_radius: f64,
    pub t_s: usize,
    pub horizon: usize,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneWall {
    pub a: [f64; 2],
    pub b: [f64; 2],
}

/// `gᵀp ≥ c` on steps `first..=last`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneZone {
    pub g: [f64; 2],
    pub c: f64,
    pub first: usize,
    pub last: usize,
}

#[cfg(test)]
mod tests {
    use super::*;

    fn row(e: u64) -> EpisodeRow {
        EpisodeRow {
            episode: e,
            agent_id: "a0".into(),
            episode_return: -1.5,
            success: e.is_multiple_of(2),
            action_cost: -0.25,
            obstacle_cost: 0.0,
            terminal_reward: 200.0,
            length: 301,
            truncated: false,
            goal_x: 0.47,
            goal_y: 0.09,
            policy_version: e,
            restricted_zone_entries: 0,
            force_cost: -0.5 * e as f64,
            estimate_x: 0.471,
            estimate_y: 0.088,
            estimate_z: 0.0,
            goal_z: 0.0,
        }
    }

    #[test]
    fn files_of_the_13_column_format_still_read() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.csv");
        std::fs::write(&path, format!("{EPISODE_COLUMNS_V1}\n0,a0,-1.5,1,-0.25,0,200,301,0,0.47,0.09,0,0\n"))
            .unwrap();
        let rows = read_episodes(&path).unwrap();
        assert_eq!(rows.len(), 1);
        assert!(rows[0].success && rows[0].force_cost == 0.0 && rows[0].estimate_x.is_nan());
    }

    #[test]
    fn episodes_csv_round_trips_and_names_bad_lines() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("episodes.csv");
        let mut csv = EpisodeCsv::create(&path).unwrap();
        for e in 0..3 {
            csv.append(&row(e)).unwrap();
        }
        drop(csv);
        assert_eq!(read_episodes(&path).unwrap(), (0..3).map(row).collect::<Vec<_>>());
        let mut text = std::fs::read_to_string(&path).unwrap();
        text.push_str("3,a0,x,1,0,0,0,1,0,0,0,0,0,0,0,0,0,0\n");
        std::fs::write(&path, text).unwrap();
        let err = format!("{:#}", read_episodes(&path).unwrap_err());
        assert!(err.contains("line 5") && err.contains("`x` is not a number"), "{err}");
    }

    #[test]
    fn trajectories_keep_only_chosen_episodes() {
        let mut t = Trajectories::new(vec![1]);
        let state = |e: u64, step: u32| AgentState {
            agent_id: "a0".into(),
            episode_id: e,
            step,
            pose: vec![0.1, 0.2],
            commanded_pose: vec![0.1, 0.25],
            wrench: None,
            zeta: vec![0.0, 0.0],
            phase: kgrl_protocol::Phase::Running,
        };
        t.record(&state(0, 1));
        t.record(&state(1, 2));
        t.record(&state(1, 1));
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.csv");
        t.write(&path).unwrap();
        let back = Trajectories::read(&path).unwrap();
        assert_eq!(back.points.len(), 1);
        assert_eq!(back.points[&1].iter().map(|p| p.0).collect::<Vec<_>>(), vec![1, 2]);
    }

    #[test]
    fn six_d_states_round_trip_in_step_order_and_other_shapes_are_left_out() {
        let mut t = StateTrajectories::new(vec![3]);
        let state = |e: u64, step: u32, dims: usize, wrench: Option<[f64; 6]>| AgentState {
            agent_id: "a0".into(),
            episode_id: e,
            step,
            pose: (0..dims).map(|i| 0.001 * i as f64 + step as f64).collect(),
            commanded_pose: (0..dims).map(|i| -0.5 * i as f64).collect(),
            wrench,
            zeta: (0..dims).map(|i| 0.1 * i as f64 - 0.25).collect(),
            phase: kgrl_protocol::Phase::Running,
        };
        t.record(&state(3, 2, 6, Some([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])));
        t.record(&state(3, 1, 6, None));
        t.record(&state(4, 1, 6, None)); // not kept
        t.record(&state(3, 3, 2, None)); // 2-D: not a 6-D state
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("states.csv");
        t.write(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert_eq!(text.lines().next().unwrap(), STATE_COLUMNS);
        assert_eq!(STATE_COLUMNS.split(',').count(), 26);
        let back = StateTrajectories::read(&path).unwrap();
        assert_eq!(back.keep, vec![3]);
        let steps = &back.steps[&3];
        assert_eq!(steps.iter().map(|p| p.0).collect::<Vec<_>>(), vec![1, 2]);
        assert_eq!(steps[0].1.wrench, [0.0; 6], "a missing wrench is zeros");
        assert_eq!(steps[1].1.wrench, [1.0, 2.0, 3.0, 0.1, 0.2, 0.3]);
        assert_eq!(steps[1].1.pose[5], 0.001 * 5.0 + 2.0);
        assert_eq!(steps[1].1.zeta, std::array::from_fn::<f64, 6, _>(|i| 0.1 * i as f64 - 0.25));
        assert_eq!(steps[1].1.commanded[1], -0.5);
        std::fs::write(&path, format!("{STATE_COLUMNS}\n3,1,0.5\n")).unwrap();
        let err = format!("{:#}", StateTrajectories::read(&path).unwrap_err());
        assert!(err.contains("line 2") && err.contains("26 columns"), "{err}");
    }

    /// Each way a record can be bad is its own error, and its text names the file, the line and
    /// the column (the whole chain in `Display`, no `{:#}` needed).
    #[test]
    fn bad_records_name_file_line_and_column() {
        let dir = tempfile::tempdir().unwrap();
        let missing = dir.path().join("none.csv");
        let e = read_episodes(&missing).unwrap_err();
        assert!(
            matches!(&e, RecordsError::Io { action: "opening", .. }) && e.to_string().contains("none.csv"),
            "{e}"
        );
        let path = dir.path().join("episodes.csv");
        std::fs::write(&path, "episode,return\n").unwrap();
        let e = read_episodes(&path).unwrap_err();
        assert!(matches!(&e, RecordsError::Header { expected: EPISODE_COLUMNS, .. }), "{e}");
        let bad = row(1).to_csv().replacen("-1.5", "x", 1);
        std::fs::write(&path, format!("{EPISODE_COLUMNS}\n{bad}\n")).unwrap();
        let e = read_episodes(&path).unwrap_err().to_string();
        assert!(e.contains("episodes.csv line 2: column 3 `x` is not a number"), "{e}");
        let points = dir.path().join("null.csv");
        std::fs::write(&points, "step,x,y\n1,0.5\n").unwrap();
        let e = read_points(&points).unwrap_err().to_string();
        assert!(e.ends_with("null.csv line 2: expected step,x,y"), "{e}");
    }
}
