//! Case files for `robot-agent-tools primitive eval CASE.json [-o OUT.json]` (see the module docs of
//! [`super`] for the key reference).

use nalgebra::{DMatrix, DVector};
use serde::{Deserialize, Serialize};
use serde_json::Value;
use std::collections::BTreeMap;
use std::sync::Arc;

use super::constraints::ConstraintSet;
use super::demos::DemoSet;
use super::error::{invalid, PrimitiveError, Result};
use super::eu::{modified_sigma, EuConfig, EuMode, SigmaE};
use super::gmm::{fit_gmm, Gmm, GmmFitConfig};
use super::gmr::gmr;
use super::kernel::Rbf;
use super::kmp::{KmpParams, LcNsKmp, NsVariant, NullSpace, PointConstraint};
use super::qp::{QpSettings, QpSolverKind};
use super::receding::{Method, RecedingConfig, RecedingHorizon};
use super::reference::{linspace01, Reference};

const KEYS: &[&str] = &[
    "mode",
    "reference",
    "gmm",
    "s",
    "demos",
    "gmm_fit",
    "kernel",
    "lambda",
    "beta",
    "ns_variant",
    "constraints",
    "eu",
    "window",
    "zeta",
    "zeta_at",
    "residual",
    "h",
    "solver",
];

/// Result of a case evaluation (serialised as the output JSON).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CaseOutput {
    /// `window` or `rollout`.
    pub mode: String,
    /// The variant evaluated (`Kgrl`, `EuKgrl`, …).
    pub method: String,
    /// Window: `W × O` output at every window point; rollout: the applied output per step.
    pub trajectory: Vec<Vec<f64>>,
    /// Rollout only: the outputs with ζ ≡ 0 for the same steps.
    pub null_trajectory: Option<Vec<Vec<f64>>>,
    /// Window: α (`m`); rollout: α per step.
    pub alpha: Value,
    /// `max (c − gᵀη)` over the constraints (window: every window point; rollout: every window
    /// point of every step and every executed point); `≤ 0` when met; `null` without constraints.
    pub max_violation: Option<f64>,
    /// Time input of every trajectory row (rollout: `s_r`, `r = min(n, N)`).
    pub s: Vec<f64>,
    /// Window mode: `[start, end]`, 1-based inclusive.
    pub window: Option<[usize; 2]>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct RefSpec {
    s: Option<Vec<f64>>,
    mu: Vec<Vec<f64>>,
    sigma: Vec<Vec<Vec<f64>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GmmSpec {
    weights: Vec<f64>,
    means: Vec<Vec<f64>>,
    covariances: Vec<Vec<Vec<f64>>>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct GmmFitSpec {
    n_components: Option<usize>,
    reg_covar: Option<f64>,
    max_iter: Option<usize>,
    tol: Option<f64>,
    seed: Option<u64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct KernelSpec {
    #[serde(rename = "type")]
    kind: Option<String>,
    length_scale: Option<f64>,
    amplitude: Option<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct GcSpec {
    #[serde(rename = "G")]
    g: Vec<Vec<f64>>,
    c: Vec<f64>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ConstraintSpec {
    #[serde(rename = "G")]
    g: Option<Vec<Vec<f64>>>,
    c: Option<Vec<f64>>,
    steps: Option<Vec<usize>>,
    per_step: Option<Vec<Option<GcSpec>>>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EuSpec {
    t_s: usize,
    #[serde(rename = "C_mod")]
    c_mod: f64,
    #[serde(rename = "Sigma_E")]
    sigma_e: Value,
    null_trajectory_correction: Option<bool>,
    mode: Option<String>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct WindowSpec {
    start: usize,
    length: usize,
}

fn get<T: for<'de> Deserialize<'de>>(obj: &BTreeMap<String, Value>, key: &str) -> Result<Option<T>> {
    match obj.get(key) {
        None | Some(Value::Null) => Ok(None),
        Some(v) => serde_json::from_value(v.clone()).map(Some).map_err(|e| invalid(key, e.to_string())),
    }
}

fn matrix(rows: &[Vec<f64>], key: &str, cols: Option<usize>) -> Result<DMatrix<f64>> {
    let c = cols.unwrap_or_else(|| rows.first().map_or(0, |r| r.len()));
    for (i, r) in rows.iter().enumerate() {
        if r.len() != c {
            return Err(invalid(key, format!("row {} has {} entries, expected {c}", i + 1, r.len())));
        }
    }
    Ok(DMatrix::from_fn(rows.len(), c, |i, j| rows[i][j]))
}

fn square(m: &[Vec<f64>], key: &str, o: usize) -> Result<DMatrix<f64>> {
    if m.len() != o {
        return Err(invalid(key, format!("expected an {o}×{o} matrix, got {} rows", m.len())));
    }
    matrix(m, key, Some(o))
}

/// Parses and evaluates a case given as JSON text.
pub fn evaluate_case_str(text: &str) -> Result<CaseOutput> {
    let v: Value = serde_json::from_str(text).map_err(|e| invalid("case", format!("not valid JSON: {e}")))?;
    evaluate_case(&v)
}

/// Reads and evaluates a case file.
pub fn evaluate_case_file(path: &std::path::Path) -> Result<CaseOutput> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| PrimitiveError::Io { file: path.to_path_buf(), source: e })?;
    evaluate_case_str(&text)
}

/// Resolves the reference of a case (`reference`, `gmm` + `s`, or `demos` + `gmm_fit`).
fn case_reference(obj: &BTreeMap<String, Value>) -> Result<Reference> {
    let s: Option<Vec<f64>> = get(obj, "s")?;
    let n_sources =
        ["reference", "gmm", "demos"].iter().filter(|k| obj.get(**k).is_some_and(|v| !v.is_null())).count();
    if n_sources != 1 {
        return Err(invalid(
            "reference",
            "give exactly one of `reference`, `gmm` (+ `s`) or `demos` (+ `gmm_fit`)",
        ));
    }
    if let Some(r) = get::<RefSpec>(obj, "reference")? {
        let mu = matrix(&r.mu, "reference.mu", None)?;
        let o = mu.ncols();
        let sigma = r
            .sigma
            .iter()
            .enumerate()
            .map(|(i, m)| square(m, &format!("reference.sigma[{i}]"), o))
            .collect::<Result<Vec<_>>>()?;
        return Reference::new(r.s.or(s), mu, sigma);
    }
    if let Some(g) = get::<GmmSpec>(obj, "gmm")? {
        let means: Vec<DVector<f64>> = g.means.iter().map(|m| DVector::from_vec(m.clone())).collect();
        let d = means.first().map_or(0, |m| m.len());
        let covs = g
            .covariances
            .iter()
            .enumerate()
            .map(|(i, m)| square(m, &format!("gmm.covariances[{i}]"), d))
            .collect::<Result<Vec<_>>>()?;
        let gmm = Gmm::new(g.weights, means, covs)?;
        let s = s.ok_or_else(|| invalid("s", "required with `gmm`: the GMR time grid"))?;
        return gmr(&gmm, &s);
    }
    let demos: Vec<Vec<Vec<f64>>> = get(obj, "demos")?.expect("checked");
    let arrays = demos
        .iter()
        .enumerate()
        .map(|(i, d)| matrix(d, &format!("demos[{i}]"), None))
        .collect::<Result<Vec<_>>>()?;
    let set = DemoSet::from_arrays(arrays, "case.demos")?;
    let fs: GmmFitSpec = get(obj, "gmm_fit")?.unwrap_or_default();
    let def = GmmFitConfig::default();
    let cfg = GmmFitConfig {
        n_components: fs.n_components.unwrap_or(def.n_components),
        reg_covar: fs.reg_covar.unwrap_or(def.reg_covar),
        max_iter: fs.max_iter.unwrap_or(def.max_iter),
        tol: fs.tol.unwrap_or(def.tol),
        seed: fs.seed.unwrap_or(def.seed),
    };
    let fit = fit_gmm(&set.data_matrix(), &cfg)?;
    gmr(&fit.gmm, &s.unwrap_or_else(|| set.time_grid()))
}

fn case_constraints(obj: &BTreeMap<String, Value>, n: usize, o: usize) -> Result<ConstraintSet> {
    let Some(c) = get::<ConstraintSpec>(obj, "constraints")? else {
        return Ok(ConstraintSet::none(n, o));
    };
    if let Some(per) = c.per_step {
        if c.g.is_some() || c.c.is_some() || c.steps.is_some() {
            return Err(invalid("constraints", "give either `per_step` or `G`, `c` (and `steps`), not both"));
        }
        if per.len() != n {
            return Err(invalid(
                "constraints.per_step",
                format!("has {} entries, expected N = {n}", per.len()),
            ));
        }
        let list = per
            .into_iter()
            .enumerate()
            .map(|(i, e)| {
                e.map(|gc| -> Result<_> {
                    let g = matrix(&gc.g, &format!("constraints.per_step[{i}].G"), Some(o))?;
                    Ok((g, DVector::from_vec(gc.c)))
                })
                .transpose()
            })
            .collect::<Result<Vec<_>>>()?;
        return ConstraintSet::per_step(o, list);
    }
    let g = c.g.ok_or_else(|| invalid("constraints.G", "missing (F×O array)"))?;
    let cv = c.c.ok_or_else(|| invalid("constraints.c", "missing (length F)"))?;
    let g = matrix(&g, "constraints.G", Some(o))?;
    ConstraintSet::uniform(n, &g, &DVector::from_vec(cv), c.steps.as_deref())
}

fn case_eu(obj: &BTreeMap<String, Value>, n: usize, o: usize) -> Result<Option<(EuConfig, bool)>> {
    let Some(e) = get::<EuSpec>(obj, "eu")? else { return Ok(None) };
    let parsed: std::result::Result<Vec<Vec<f64>>, _> = serde_json::from_value(e.sigma_e.clone());
    let sigma_e = match parsed {
        Ok(m) => SigmaE::Constant(square(&m, "eu.Sigma_E", o)?),
        Err(_) => {
            let list: Vec<Vec<Vec<f64>>> = serde_json::from_value(e.sigma_e).map_err(|err| {
                invalid("eu.Sigma_E", format!("expected an O×O matrix or a list of N O×O matrices: {err}"))
            })?;
            if list.len() != n {
                return Err(invalid(
                    "eu.Sigma_E",
                    format!("per-step list has {} entries, expected N = {n}", list.len()),
                ));
            }
            SigmaE::PerStep(
                list.iter()
                    .enumerate()
                    .map(|(i, m)| square(m, &format!("eu.Sigma_E[{i}]"), o))
                    .collect::<Result<_>>()?,
            )
        }
    };
    let mode = match e.mode.as_deref() {
        None | Some("replace") => EuMode::Replace,
        Some("add") => EuMode::Add,
        Some(m) => return Err(invalid("eu.mode", format!("`{m}`: expected `replace` or `add`"))),
    };
    Ok(Some((
        EuConfig { t_s: e.t_s, c_mod: e.c_mod, sigma_e, mode },
        e.null_trajectory_correction.unwrap_or(false),
    )))
}

fn rows_of(m: &DMatrix<f64>) -> Vec<Vec<f64>> {
    (0..m.nrows()).map(|i| m.row(i).iter().copied().collect()).collect()
}

/// Evaluates a parsed case (see the module docs of [`super`] for the keys).
pub fn evaluate_case(v: &Value) -> Result<CaseOutput> {
    let obj: BTreeMap<String, Value> = match v {
        Value::Object(m) => m.iter().map(|(k, v)| (k.clone(), v.clone())).collect(),
        _ => return Err(invalid("case", "must be a JSON object")),
    };
    for k in obj.keys() {
        if !KEYS.contains(&k.as_str()) {
            return Err(invalid(k, format!("unknown key (known: {})", KEYS.join(", "))));
        }
    }
    let mode: String =
        get(&obj, "mode")?.ok_or_else(|| invalid("mode", "missing (`window` or `rollout`)"))?;
    if mode != "window" && mode != "rollout" {
        return Err(invalid("mode", format!("`{mode}`: expected `window` or `rollout`")));
    }
    let reference = case_reference(&obj)?;
    let (n, o) = (reference.n(), reference.o());
    let kernel = match get::<KernelSpec>(&obj, "kernel")? {
        None => Rbf::default(),
        Some(k) => {
            if let Some(t) = &k.kind {
                if t != "rbf" {
                    return Err(invalid("kernel.type", format!("`{t}`: only `rbf` is supported")));
                }
            }
            let d = Rbf::default();
            Rbf::new(k.length_scale.unwrap_or(d.length_scale), k.amplitude.unwrap_or(d.amplitude))?
        }
    };
    let lambda: f64 = get(&obj, "lambda")?.ok_or_else(|| invalid("lambda", "missing (> 0)"))?;
    let beta: f64 = get(&obj, "beta")?.ok_or_else(|| invalid("beta", "missing (≥ 0)"))?;
    let ns_variant = match get::<String>(&obj, "ns_variant")?.as_deref() {
        None | Some("thesis") => NsVariant::Thesis,
        Some("exact") => NsVariant::Exact,
        Some(s) => return Err(invalid("ns_variant", format!("`{s}`: expected `thesis` or `exact`"))),
    };
    let solver = match get::<String>(&obj, "solver")?.as_deref() {
        None | Some("active_set") => QpSolverKind::ActiveSet,
        Some("clarabel") => QpSolverKind::Clarabel,
        Some(s) => return Err(invalid("solver", format!("`{s}`: expected `active_set` or `clarabel`"))),
    };
    let constraints = case_constraints(&obj, n, o)?;
    let eu = case_eu(&obj, n, o)?;
    let residual: bool = get(&obj, "residual")?.unwrap_or(false);
    if residual && eu.is_some() {
        return Err(invalid("residual", "the residual baseline does not combine with `eu`"));
    }
    let method = match (&eu, residual) {
        (Some((_, true)), _) => Method::EuKgrlCorrected,
        (Some((_, false)), _) => Method::EuKgrl,
        (None, true) if constraints.is_empty() => Method::Residual,
        (None, true) => Method::ResidualConstrained,
        (None, false) => Method::Kgrl,
    };
    // Keys one mode reads and the other would silently ignore are refused by name.
    let (own, foreign): (&str, &[&str]) =
        if mode == "window" { ("window", &["h"]) } else { ("rollout", &["zeta_at"]) };
    if let Some(k) = foreign.iter().find(|k| obj.contains_key(**k)) {
        let why = match *k {
            "h" => "the rollout horizon; window mode's horizon is `window.length`",
            _ => "window mode's null-space inputs; a rollout applies one `zeta` row per step",
        };
        return Err(invalid(*k, format!("not used in {own} mode (it is {why})")));
    }
    let zeta: Option<Vec<Vec<f64>>> = get(&obj, "zeta")?;
    let zeta = zeta.map(|z| matrix(&z, "zeta", Some(o))).transpose()?;
    if mode == "window" {
        let w: WindowSpec = get(&obj, "window")?
            .ok_or_else(|| invalid("window", "missing `{start, length}` in window mode"))?;
        if w.start == 0 || w.start > n {
            return Err(invalid("window.start", format!("{} outside 1..={n}", w.start)));
        }
        let (a, e) = (w.start, (w.start + w.length).min(n));
        let zeta_at: Vec<usize> = get(&obj, "zeta_at")?.unwrap_or_else(|| vec![a]);
        for &z in &zeta_at {
            if z < a || z > e {
                return Err(invalid("zeta_at", format!("index {z} outside the window {a}..={e}")));
            }
        }
        let zeta = zeta.unwrap_or_else(|| DMatrix::zeros(zeta_at.len(), o));
        if zeta.nrows() != zeta_at.len() {
            return Err(invalid(
                "zeta",
                format!("{} rows but `zeta_at` has {} entries", zeta.nrows(), zeta_at.len()),
            ));
        }
        constraints.check_feasible()?;
        let s_w = &reference.s[a - 1..e];
        let mu_w = reference.mu.rows(a - 1, e - a + 1).into_owned();
        let sig_mod = eu.as_ref().map(|(eu, _)| modified_sigma(&reference.sigma, eu)).transpose()?;
        let (sig_lc, sig_ns): (&[DMatrix<f64>], Option<&[DMatrix<f64>]>) = match method {
            Method::EuKgrl => (&sig_mod.as_ref().expect("eu")[a - 1..e], None),
            Method::EuKgrlCorrected => {
                (&reference.sigma[a - 1..e], Some(&sig_mod.as_ref().expect("eu")[a - 1..e]))
            }
            _ => (&reference.sigma[a - 1..e], None),
        };
        let mut pcs = Vec::new();
        if method != Method::Residual {
            for i in a..=e {
                for k in constraints.offset(i)..constraints.offset(i + 1) {
                    pcs.push(PointConstraint {
                        point: i - a,
                        g: constraints.g_row(k).to_vec(),
                        c: constraints.c(k),
                    });
                }
            }
        }
        let ns = if residual {
            NullSpace::Residual(zeta_at.iter().map(|&z| z - a).collect())
        } else {
            NullSpace::Projector(zeta_at.iter().map(|&z| reference.s[z - 1]).collect())
        };
        let variant = if residual { NsVariant::Thesis } else { ns_variant };
        let prob =
            LcNsKmp::new(&kernel, s_w, &mu_w, sig_lc, sig_ns, &pcs, ns, KmpParams { lambda, beta, variant })?;
        let sol = prob.solve(&zeta, solver, &QpSettings::default())?;
        let traj = prob.predict(s_w, &sol);
        let max_violation = prob.max_violation(&traj);
        return Ok(CaseOutput {
            mode,
            method: format!("{method:?}"),
            trajectory: rows_of(&traj),
            null_trajectory: None,
            alpha: Value::from(sol.alpha.iter().copied().collect::<Vec<f64>>()),
            max_violation,
            s: s_w.to_vec(),
            window: Some([a, e]),
        });
    }
    // Rollout: the horizon is `window.length` (the window at step n is n..=min(n + length, N)),
    // or `h`, the same number under its older name; the whole remaining reference without either.
    let from_window = match get::<WindowSpec>(&obj, "window")? {
        Some(w) if w.start != 1 => {
            return Err(invalid(
                "window.start",
                format!("{}: a rollout runs from step 1 (give `window: {{start: 1, length: h}}`)", w.start),
            ))
        }
        Some(w) => Some(w.length),
        None => None,
    };
    let h = match (from_window, get::<usize>(&obj, "h")?) {
        (Some(l), Some(h)) if l != h => {
            return Err(invalid("h", format!("{h} differs from window.length {l}; give the horizon once")))
        }
        (Some(l), _) | (None, Some(l)) => l,
        (None, None) => n.saturating_sub(1),
    };
    let steps = zeta.as_ref().map_or(n, |z| z.nrows());
    let zeta = zeta.unwrap_or_else(|| DMatrix::zeros(n, o));
    let mut cfg = RecedingConfig::new(reference.clone(), Arc::new(kernel), lambda, beta, h);
    cfg.ns_variant = ns_variant;
    cfg.method = method;
    cfg.constraints = constraints;
    cfg.eu = eu.map(|(e, _)| e);
    cfg.solver = solver;
    let mut rh = RecedingHorizon::new(cfg)?;
    let cons_active = method != Method::Residual;
    let mut out = vec![0.0; o];
    let mut traj = Vec::with_capacity(steps);
    let mut alphas = Vec::with_capacity(steps);
    let mut s_out = Vec::with_capacity(steps);
    let mut worst: Option<f64> = None;
    let upd = |w: &mut Option<f64>, v: Option<f64>| {
        if let Some(v) = v {
            *w = Some(w.map_or(v, |x: f64| x.max(v)));
        }
    };
    for step in 1..=steps {
        let z: Vec<f64> = zeta.row(step - 1).iter().copied().collect();
        let info = rh.step(step, &z, &mut out)?;
        upd(&mut worst, info.max_violation);
        if cons_active {
            upd(&mut worst, rh.config().constraints.violation(info.r, &out));
        }
        traj.push(out.clone());
        alphas.push(rh.alpha().to_vec());
        s_out.push(reference.s[info.r - 1]);
    }
    if method == Method::Residual {
        // Report the violation of the constraints the baseline ignores.
        let full = case_constraints(&obj, n, o)?;
        for (k, p) in traj.iter().enumerate() {
            upd(&mut worst, full.violation((k + 1).min(n), p));
        }
    }
    rh.reset();
    let zero = vec![0.0; o];
    let mut null = Vec::with_capacity(steps);
    for step in 1..=steps {
        rh.step(step, &zero, &mut out)?;
        null.push(out.clone());
    }
    Ok(CaseOutput {
        mode,
        method: format!("{method:?}"),
        trajectory: traj,
        null_trajectory: Some(null),
        alpha: serde_json::to_value(alphas).map_err(|e| invalid("alpha", e.to_string()))?,
        max_violation: worst,
        s: s_out,
        window: None,
    })
}

/// Default time grid for a reference of `n` points (`linspace(0, 1, n)`).
pub fn default_grid(n: usize) -> Vec<f64> {
    linspace01(n)
}
