//! Movement primitives: demonstrations → GMM/GMR → KMP → LC-KMP → NS-KMP → LC-NS-KMP, the
//! KGRL / EU-KGRL policy-in-the-loop evaluation and the residual baseline (method.md §2–§11).
//!
//! Conventions (§1): `f64` throughout; reference index `n = 1..N` is **1-based** in every public
//! API; outputs `η ∈ ℝ^O` (`O = 2` positions in m, or `O = 6` poses `[x y z a_z a_y a_x]` in
//! m / rad); stacked vectors are point-major; time `s` uses the reference grid's scaling
//! (default `linspace(0, 1, N)`).
//!
//! # Equation → implementation map
//!
//! | method.md | what | implemented in |
//! |---|---|---|
//! | §2 | EM with k-means++ init, `reg_covar`, log-domain E-step | [`gmm::fit_gmm`], [`gmm::kmeans`] |
//! | §3 | GMR for a time input (log-domain weights, moment matching) | [`gmr::gmr`] |
//! | §4 | `k(s,s')`, `K = k(S,S) ⊗ I_O`, `k*` | [`kernel::Rbf`], [`kernel::block_gram`] |
//! | (KMP-mean) §5 | `k* (K + λΣ)^{-1} μ` | [`kmp::kmp_mean`]; per step: `b_r` in [`receding::RecedingHorizon`] |
//! | §5 covariance | `(N/λ_c)(k I − k*(K+λ_cΣ)^{-1}k*ᵀ)` | [`kmp::kmp_covariance`] |
//! | (LC-QP) §6 | `P = ḠᵀKAΣḠ`, `q = ḠᵀKAμ − c` | [`kmp::LcNsKmp::new`] (direct), `RecedingHorizon` tables `P_r`, `q₀_r` |
//! | (LC-mean) §6 | `k*Aμ + k*AΣḠα` | [`kmp::LcNsKmp::predict`]; per step `b_r + R_r α` |
//! | (NS) §7 | `(β/γ)(k̂* − k*AK̂)K̲^{-1}ζ̂`, `thesis`/`exact` | [`kmp::LcNsKmp`] with [`kmp::NullSpace::Projector`], [`kmp::NsVariant`]; per step `S_r ζ` |
//! | (LC-NS) §8 | `τ₁ + τ₂ + τ₃` | [`kmp::LcNsKmp::predict`], [`receding::RecedingHorizon::step`] |
//! | (LCNS-QP) §8 | `α*(ζ) = argmin_{α≥0} ½αᵀPα + q(ζ)ᵀα`, `q(ζ) = q₀ + Qζ` | [`kmp::LcNsKmp::solve`], `RecedingHorizon::step` with [`qp::ActiveSetQp`] / [`qp::solve_clarabel`] |
//! | §9 | KGRL, residual baseline (plain / constrained) | [`receding::Method`] (`Kgrl`, `Residual`, `ResidualConstrained`), [`kmp::NullSpace::Residual`] |
//! | §10 table | `b_r, R_r, S_r, P_r, q₀_r, Q_r` per index, `K − KAK = λKAΣ`; parallel normals share a column (`P[i,j] = s_i s_j P̃[u_i,u_j]`) | `RecedingHorizon::new` (private `build_row`, faer by default, [`receding::Precompute`]), view: [`receding::RecedingHorizon::table`]; `P` through [`qp::SharedDirections`] |
//! | eq. 5.2 §11.1 | `Σ'_n = Σ̂_n` (`n ≤ t_s`) else `C_mod Σ_E(n)` (`replace`) / `Σ̂_n + C_mod Σ_E(n)` (`add`) | [`eu::modified_sigma`], [`eu::SigmaE`] (constant, per step, function of `n`) |
//! | §11.2 | EU-KGRL output with `Σ'` everywhere | [`receding::Method::EuKgrl`] |
//! | §11 `Σ_E` | one checked `O × O` SPD matrix per scenario (flag, estimate or default) | [`external_covariance::ExternalCovariance`] |
//! | §11.3 | null-trajectory correction (LC part `Σ̂`, NS part `Σ'`, α from LCNS-QP with `T'`) | [`receding::Method::EuKgrlCorrected`] |
//! | §6 feasibility | infeasible constraint sets | [`constraints::ConstraintSet::check_feasible`], [`PrimitiveError::InfeasibleConstraints`] |
//!
//! # Control-loop API
//!
//! ```no_run
//! use kgrl_robot_agent::primitives::*;
//! # fn demo(reference: Reference) -> Result<()> {
//! let cfg = RecedingConfig::new(reference, std::sync::Arc::new(Rbf::default()), 20.0, 5.0, 10);
//! let mut rh = RecedingHorizon::new(cfg)?;          // precomputes the §10 tables
//! let mut out = vec![0.0; rh.o()];
//! let info = rh.step(1, &vec![0.0; rh.o()], &mut out)?; // allocation-free
//! let null = rh.null_trajectory();                 // N × O, ζ ≡ 0
//! let bound = rh.exploration_bound(1);             // S_r and its singular values
//! # let _ = (info, null, bound); Ok(()) }
//! ```
//!
//! # Case files (`robot-agent-tools primitive eval CASE.json [-o OUT.json]`)
//!
//! A JSON object; unknown keys are errors, so are keys the chosen mode does not use (`h` in window
//! mode, `zeta_at` in rollout mode), and every error names its key.
//!
//! | key | type | meaning |
//! |---|---|---|
//! | `mode` | `"window"` \| `"rollout"` | required |
//! | `reference` | `{s?, mu: N×O, sigma: N×O×O}` | the reference; `s` defaults to `linspace(0,1,N)` (or the top-level `s`) |
//! | `gmm` + `s` | `{weights: C, means: C×(1+O), covariances: C×(1+O)×(1+O)}`, `s: N` | GMR of given GMM parameters on grid `s` (time = dimension 0) |
//! | `demos` + `gmm_fit` | list of `N_m×(1+O)` arrays; `{n_components=5, reg_covar=1e-5, max_iter=100, tol=1e-3, seed=0}` | EM fit then GMR on `s` (default: the first demo's time column) |
//! | `kernel` | `{type: "rbf", length_scale=0.1, amplitude=1}` | optional |
//! | `lambda`, `beta` | numbers | required; `λ > 0`, `β ≥ 0` |
//! | `ns_variant` | `"thesis"` (default) \| `"exact"` | §7 |
//! | `constraints` | `{G: F×O, c: F, steps?: [1-based]}` or `{per_step: [{G, c} \| null, … N entries]}` | rows of `G` are `gᵀ`; `gᵀη ≥ c`; `steps` defaults to all |
//! | `eu` | `{t_s, C_mod, Sigma_E: O×O or N×O×O, null_trajectory_correction=false, mode="replace"\|"add"}` | EU-KGRL (§11) |
//! | `window` | `{start, length}` | window mode (required): points `start..=min(start+length, N)` (1-based; the §10 window with `h = length`); rollout mode (optional): `start` must be 1 and `length` is the horizon `h` of every step's window `n..=min(n+h, N)` |
//! | `zeta_at` | list of 1-based indices in the window | window mode only: null-space inputs `ŝ`; default `[start]` |
//! | `zeta` | rows of length `O` | window mode: one row per `zeta_at` (default zeros); rollout: one row per step (default `N` zero rows); steps `n > N` reuse index `N` |
//! | `residual` | bool | residual baseline (§9): `Residual` without, `ResidualConstrained` with `constraints` |
//! | `h` | integer | rollout mode only: the horizon under its older name, the same as `window.length` (both given must agree); neither: `N − 1`, the whole remaining reference |
//! | `solver` | `"active_set"` (default) \| `"clarabel"` | QP solver |
//!
//! Output: `{mode, method, trajectory, null_trajectory, alpha, max_violation, s, window}` — see
//! [`case::CaseOutput`].

// Numerics style: `!(x > 0.0)` deliberately rejects NaN; index loops mirror the formulas.
#![allow(clippy::neg_cmp_op_on_partial_ord, clippy::needless_range_loop)]

pub mod case;
pub mod constraints;
pub mod demos;
pub mod error;
pub mod eu;
pub mod external_covariance;
pub mod gmm;
pub mod gmr;
pub mod kernel;
pub mod kmp;
pub mod qp;
pub mod receding;
pub mod recipe;
pub mod reference;

pub use constraints::ConstraintSet;
pub use demos::DemoSet;
pub use error::{PrimitiveError, Result};
pub use eu::{EuConfig, EuMode, SigmaE};
pub use external_covariance::{ExternalCovariance, SigmaEError};
pub use gmm::{fit_gmm, Gmm, GmmFitConfig};
pub use gmr::gmr;
pub use kernel::{Kernel, Rbf};
pub use kmp::{KmpParams, LcNsKmp, NsVariant, NullSpace, PointConstraint};
pub use qp::{QpSettings, QpSolverKind};
pub use receding::{
    ExplorationBound, Method, Precompute, RecedingConfig, RecedingHorizon, StepInfo, TableRow,
};
pub use recipe::PrimitiveRecipe;
pub use reference::Reference;
