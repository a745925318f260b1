//! The learner's actor evaluated in pure Rust (no libtorch): a squashed-Gaussian MLP
//! `obs → hidden… → (mean, log_std)` from protocol [`PolicyWeights`].
//!
//! * evaluation: `a = tanh(mean)`;
//! * training: `a = tanh(mean + exp(clamp(log_std, −20, 2)) · ε)`, `ε ~ 𝒩(0, I)`;
//! * before the first weights: `a ~ U[−1, 1]^A` (as SB3 acts before `learning_starts`).
//!
//! Actions are in `[−1, 1]^A` (what the learner stores). The agent owns its bounds
//! ([`PolicyLimits`]): weights whose action box is not the unit box, whose hidden widths are not
//! the configured ones, or whose version jumps implausibly are refused by name, and
//! [`PolicyMlp::rescale`] clamps the action to `[−zeta_max, zeta_max]^A` (a non-finite one to 0)
//! before the primitive sees it, whatever the weights compute. All buffers are allocated when
//! weights are loaded; [`PolicyMlp::act`] does not allocate.

use kgrl_protocol::{Activation, PolicyWeights, Validate, ValidationError};
use rand::Rng;
use rand_distr::{Distribution, StandardNormal};

/// Why weights were refused. The previous policy stays in use.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum PolicyError {
    #[error("policy weights invalid: {0}")]
    Invalid(#[from] ValidationError),
    #[error("policy weights have obs_dim {found}, this agent observes {expected}")]
    ObsDim { expected: usize, found: usize },
    #[error("policy weights have act_dim {found}, this agent's action has {expected}")]
    ActDim { expected: usize, found: usize },
    #[error("policy weights version {found} is not newer than the version in use ({current})")]
    StaleVersion { current: u64, found: u64 },
    #[error(
        "policy weights version {found} jumps more than {max} past the version in use ({current}): \
         not a plausible learner update"
    )]
    VersionJump { current: u64, found: u64, max: u64 },
    #[error(
        "policy weights carry the action box [{low}, {high}] in dimension {index}; this agent's \
         policy acts in [-1, 1] (the null-space action ζ) and takes no other box"
    )]
    ActionBox { index: usize, low: f32, high: f32 },
    #[error("policy weights have hidden layers {found:?}, this agent is configured for {expected:?}")]
    Hidden { expected: Vec<u32>, found: Vec<u32> },
}

/// What the agent accepts as its policy, whatever a weights message says: the agent owns its
/// bounds. Weights are refused by name when they do not fit ([`PolicyMlp::load`]), and the
/// action is clamped to `[−zeta_max, zeta_max]^A` on the control thread ([`PolicyMlp::rescale`]).
#[derive(Debug, Clone, PartialEq)]
pub struct PolicyLimits {
    /// Largest |ζ_i| commanded, in `(0, 1]` (1: the method's exploration bound `S_r · unit ball`).
    pub zeta_max: f64,
    /// The actor's hidden widths, when configured (`None`: any within the protocol's limits).
    pub hidden: Option<Vec<u32>>,
    /// The largest step in version between the weights in use (0: none yet) and new ones. The
    /// learner numbers its pushes 1, 2, …; a forged far-future version would otherwise lock out
    /// every later real update.
    pub max_version_jump: u64,
}

impl Default for PolicyLimits {
    fn default() -> Self {
        Self { zeta_max: 1.0, hidden: None, max_version_jump: Self::DEFAULT_MAX_VERSION_JUMP }
    }
}

impl PolicyLimits {
    /// 2²⁰ pushes: far more than a run makes between two weights the agent takes (it takes the
    /// newest at every episode boundary), far less than a forged `u64::MAX`.
    pub const DEFAULT_MAX_VERSION_JUMP: u64 = 1 << 20;

    /// Checks `zeta_max ∈ (0, 1]`, that every configured hidden width is positive and that the
    /// version jump is at least 1.
    pub fn new(zeta_max: f64, hidden: Option<Vec<u32>>, max_version_jump: u64) -> Result<Self, LimitsError> {
        if !(zeta_max > 0.0 && zeta_max <= 1.0) {
            return Err(LimitsError::ZetaMax(zeta_max));
        }
        if let Some(h) = hidden.as_ref().filter(|h| h.is_empty() || h.contains(&0)) {
            return Err(LimitsError::Hidden(h.clone()));
        }
        if max_version_jump == 0 {
            return Err(LimitsError::VersionJump);
        }
        Ok(Self { zeta_max, hidden, max_version_jump })
    }
}

/// Why [`PolicyLimits::new`] refused its settings.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum LimitsError {
    #[error("the ζ bound must be in (0, 1], got {0}")]
    ZetaMax(f64),
    #[error("hidden widths must be one or more positive numbers, got {0:?}")]
    Hidden(Vec<u32>),
    #[error("the largest version jump must be at least 1")]
    VersionJump,
}

/// How the action is chosen.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ActMode {
    /// Sample from the squashed Gaussian (training).
    Stochastic,
    /// `tanh(mean)` (evaluation).
    Deterministic,
    /// ζ = 0: the primitive alone (the null trajectory), whatever the weights.
    Zero,
}

#[derive(Debug, Clone)]
struct Layer {
    /// Row-major `[out, in]`.
    w: Vec<f32>,
    b: Vec<f32>,
    fan_in: usize,
}

impl Layer {
    /// `y = W x + b`. Shapes: `x` has `fan_in` entries, `y` one per row of `W`.
    fn forward(&self, x: &[f32], y: &mut [f32]) {
        for (o, yo) in y.iter_mut().enumerate() {
            let row = &self.w[o * self.fan_in..(o + 1) * self.fan_in];
            *yo = self.b[o] + dot(row, x);
        }
    }
}

/// Independent partial sums [`dot`] keeps (four SSE registers' worth).
const DOT_LANES: usize = 16;

/// `Σ aᵢ bᵢ` over the common length, in [`DOT_LANES`] independent partial sums that the compiler
/// keeps in SIMD registers. One running `f32` sum is a chain of dependent adds that cannot be
/// vectorised (float addition is not associative): for the 2×256 actor it made the forward pass
/// most of a control step. The result differs from the sequential sum by rounding only.
fn dot(a: &[f32], b: &[f32]) -> f32 {
    let n = a.len().min(b.len());
    let (a, b) = (&a[..n], &b[..n]);
    let (a_chunks, a_tail) = a.as_chunks::<DOT_LANES>();
    let (b_chunks, b_tail) = b.as_chunks::<DOT_LANES>();
    let mut acc = [0.0f32; DOT_LANES];
    for (x, y) in a_chunks.iter().zip(b_chunks) {
        for l in 0..DOT_LANES {
            acc[l] += x[l] * y[l];
        }
    }
    let tail: f32 = a_tail.iter().zip(b_tail).map(|(x, y)| x * y).sum();
    acc.iter().sum::<f32>() + tail
}

/// A loaded actor (or none yet: random actions).
#[derive(Debug, Clone)]
pub struct PolicyMlp {
    obs_dim: usize,
    act_dim: usize,
    version: u64,
    trunk: Vec<Layer>,
    mean: Option<Layer>,
    log_std: Option<Layer>,
    activation: Activation,
    limits: PolicyLimits,
    /// Ping-pong activations, sized to the widest layer.
    buf_a: Vec<f32>,
    buf_b: Vec<f32>,
    head_mean: Vec<f32>,
    head_log_std: Vec<f32>,
}

impl PolicyMlp {
    /// No weights yet: [`PolicyMlp::act`] returns uniform random actions.
    pub fn untrained(obs_dim: usize, act_dim: usize) -> Self {
        Self::with_limits(obs_dim, act_dim, PolicyLimits::default())
    }

    /// No weights yet, and `limits` on every weights message and action from now on.
    pub fn with_limits(obs_dim: usize, act_dim: usize, limits: PolicyLimits) -> Self {
        Self {
            obs_dim,
            act_dim,
            version: 0,
            trunk: Vec::new(),
            mean: None,
            log_std: None,
            activation: Activation::Relu,
            limits,
            buf_a: vec![0.0; obs_dim],
            buf_b: vec![0.0; obs_dim],
            head_mean: vec![0.0; act_dim],
            head_log_std: vec![0.0; act_dim],
        }
    }

    /// Version of the weights in use (0 = none).
    pub fn version(&self) -> u64 {
        self.version
    }

    pub fn obs_dim(&self) -> usize {
        self.obs_dim
    }

    pub fn act_dim(&self) -> usize {
        self.act_dim
    }

    /// The limits every weights message and action is held to.
    pub fn limits(&self) -> &PolicyLimits {
        &self.limits
    }

    /// Checks `w` (validation incl. checksum, dims, the agent's [`PolicyLimits`]: the unit action
    /// box, the configured hidden widths, a newer and plausible version) and loads it. On error
    /// the current weights stay.
    pub fn load(&mut self, w: &PolicyWeights) -> Result<(), PolicyError> {
        let a = &w.architecture;
        // Cheap checks first: the shapes this agent takes, before validation walks the data.
        if a.obs_dim as usize != self.obs_dim {
            return Err(PolicyError::ObsDim { expected: self.obs_dim, found: a.obs_dim as usize });
        }
        if a.act_dim as usize != self.act_dim {
            return Err(PolicyError::ActDim { expected: self.act_dim, found: a.act_dim as usize });
        }
        if let Some(expected) = &self.limits.hidden {
            if &a.hidden != expected {
                return Err(PolicyError::Hidden { expected: expected.clone(), found: a.hidden.clone() });
            }
        }
        if w.version <= self.version {
            return Err(PolicyError::StaleVersion { current: self.version, found: w.version });
        }
        if w.version - self.version > self.limits.max_version_jump {
            return Err(PolicyError::VersionJump {
                current: self.version,
                found: w.version,
                max: self.limits.max_version_jump,
            });
        }
        w.validate()?;
        let unit = |low: f32, high: f32| low == -1.0 && high == 1.0;
        if let Some(index) = (0..self.act_dim).find(|&i| !unit(a.action_low[i], a.action_high[i])) {
            return Err(PolicyError::ActionBox {
                index,
                low: a.action_low[index],
                high: a.action_high[index],
            });
        }
        // `validate` checked names and shapes against `expected_tensors`, in order.
        let layer = |i: usize| -> Layer {
            let (wt, bt) = (&w.tensors[2 * i], &w.tensors[2 * i + 1]);
            Layer { w: wt.data.clone(), b: bt.data.clone(), fan_in: wt.shape[1] as usize }
        };
        let n_hidden = a.hidden.len();
        self.trunk = (0..n_hidden).map(layer).collect();
        self.mean = Some(layer(n_hidden));
        self.log_std = Some(layer(n_hidden + 1));
        self.activation = a.activation;
        let widest = a.hidden.iter().map(|&h| h as usize).chain([self.obs_dim]).max().unwrap_or(1);
        self.buf_a = vec![0.0; widest];
        self.buf_b = vec![0.0; widest];
        self.version = w.version;
        Ok(())
    }

    /// Forgets the weights (the agent then acts randomly again); the limits stay.
    pub fn clear(&mut self) {
        *self = Self::with_limits(self.obs_dim, self.act_dim, self.limits.clone());
    }

    /// Writes the action in `[−1, 1]^A` for `obs` into `action`. No allocation.
    ///
    /// Shapes: `obs` has `obs_dim` entries, `action` `act_dim`.
    pub fn act<R: Rng>(&mut self, obs: &[f32], mode: ActMode, rng: &mut R, action: &mut [f32]) {
        debug_assert_eq!(obs.len(), self.obs_dim);
        debug_assert_eq!(action.len(), self.act_dim);
        if mode == ActMode::Zero {
            action.fill(0.0);
            return;
        }
        let (Some(mean), Some(log_std)) = (&self.mean, &self.log_std) else {
            for a in action.iter_mut() {
                *a = rng.random_range(-1.0f32..=1.0);
            }
            return;
        };
        self.buf_a[..self.obs_dim].copy_from_slice(obs);
        let mut width = self.obs_dim;
        for layer in &self.trunk {
            let out = layer.b.len();
            layer.forward(&self.buf_a[..width], &mut self.buf_b[..out]);
            for v in &mut self.buf_b[..out] {
                *v = match self.activation {
                    Activation::Relu => v.max(0.0),
                    Activation::Tanh => v.tanh(),
                };
            }
            std::mem::swap(&mut self.buf_a, &mut self.buf_b);
            width = out;
        }
        mean.forward(&self.buf_a[..width], &mut self.head_mean);
        match mode {
            ActMode::Deterministic => {
                for (a, m) in action.iter_mut().zip(&self.head_mean) {
                    *a = m.tanh();
                }
            }
            ActMode::Zero => unreachable!("handled above"),
            ActMode::Stochastic => {
                log_std.forward(&self.buf_a[..width], &mut self.head_log_std);
                for ((a, m), ls) in action.iter_mut().zip(&self.head_mean).zip(&self.head_log_std) {
                    let eps: f32 = StandardNormal.sample(rng);
                    *a = (m + ls.clamp(-20.0, 2.0).exp() * eps).tanh();
                }
            }
        }
    }

    /// The null-space action ζ the primitive is given for the policy's action `a`:
    /// `ζ_i = zeta_max · clamp(a_i, −1, 1)`, and 0 where `a_i` is not finite. Whatever the
    /// weights compute, `‖ζ‖∞ ≤ zeta_max ≤ 1`. Returns how many entries had to be clamped or
    /// zeroed (0 for a policy that behaves). Shapes: `a` and `out` have `act_dim` entries.
    ///
    /// `a` is corrected in place (what the learner stores is the action that acted).
    pub fn rescale(&self, a: &mut [f32], out: &mut [f64]) -> usize {
        let mut corrected = 0;
        for (z, ai) in out.iter_mut().zip(a.iter_mut()) {
            let bounded = if ai.is_finite() { ai.clamp(-1.0, 1.0) } else { 0.0 };
            corrected += (bounded != *ai) as usize;
            *ai = bounded;
            *z = self.limits.zeta_max * bounded as f64;
        }
        corrected
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_protocol::{NamedTensor, PolicyArchitecture};
    use rand::SeedableRng;

    #[test]
    fn dot_matches_a_double_precision_sum_at_every_length() {
        // Lengths below, at and across the lane count, and the actor's 256.
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for n in [0usize, 1, 5, 15, 16, 17, 31, 32, 33, 100, 256, 1000] {
            let a: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let b: Vec<f32> = (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect();
            let exact: f64 = a.iter().zip(&b).map(|(x, y)| *x as f64 * *y as f64).sum();
            let scale: f64 = a.iter().zip(&b).map(|(x, y)| (*x as f64 * *y as f64).abs()).sum();
            let got = dot(&a, &b) as f64;
            assert!((got - exact).abs() <= 1e-6 * scale.max(1.0), "n = {n}: {got} vs {exact}");
        }
        // Exact on integers, and only the common length counts.
        assert_eq!(dot(&[1.0, 2.0, 3.0], &[4.0, 5.0, 6.0, 100.0]), 32.0);
        let ones = vec![1.0f32; 37];
        assert_eq!(dot(&ones, &ones), 37.0);
    }

    /// A 2-3-2 actor with hand-set weights.
    pub(crate) fn weights(version: u64) -> PolicyWeights {
        let arch = PolicyArchitecture::unit_range(2, 2, &[3], Activation::Relu);
        let data = [
            vec![1.0, 0.0, 0.0, 1.0, 1.0, -1.0], // trunk.0.weight [3, 2]
            vec![0.0, 0.0, 0.5],                 // trunk.0.bias
            vec![1.0, 0.0, 0.0, 0.0, 1.0, 1.0],  // mean.weight [2, 3]
            vec![0.1, -0.1],                     // mean.bias
            vec![0.0; 6],                        // log_std.weight
            vec![-1.0, -1.0],                    // log_std.bias
        ];
        let tensors = arch
            .expected_tensors()
            .into_iter()
            .zip(data)
            .map(|((name, shape), data)| NamedTensor { name, shape, data })
            .collect();
        PolicyWeights::new(version, 0, arch, tensors)
    }

    #[test]
    fn deterministic_action_matches_a_hand_computation() {
        let mut p = PolicyMlp::untrained(2, 2);
        p.load(&weights(1)).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut a = [0.0f32; 2];
        p.act(&[0.5, -2.0], ActMode::Deterministic, &mut rng, &mut a);
        // h = relu([0.5, -2.0, 0.5 + 2.0 + 0.5]) = [0.5, 0, 3]; mean = [0.5 + 0.1, 0 + 3 - 0.1]
        assert!((a[0] - 0.6f32.tanh()).abs() < 1e-6 && (a[1] - 2.9f32.tanh()).abs() < 1e-6, "{a:?}");
    }

    #[test]
    fn stochastic_actions_spread_around_the_mean_and_stay_in_bounds() {
        let mut p = PolicyMlp::untrained(2, 2);
        p.load(&weights(1)).unwrap();
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut a = [0.0f32; 2];
        let (mut sum, n) = (0.0f64, 20_000);
        let mut distinct = std::collections::BTreeSet::new();
        for _ in 0..n {
            p.act(&[0.5, -2.0], ActMode::Stochastic, &mut rng, &mut a);
            assert!(a.iter().all(|x| (-1.0..=1.0).contains(x)));
            sum += (a[0] as f64).atanh();
            distinct.insert((a[0] * 1e4) as i32);
        }
        // E[atanh(a)] = mean = 0.6; std = e^-1.
        assert!((sum / n as f64 - 0.6).abs() < 0.01, "{}", sum / n as f64);
        assert!(distinct.len() > 100);
    }

    #[test]
    fn untrained_policy_is_uniform() {
        let mut p = PolicyMlp::untrained(2, 2);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
        let mut a = [0.0f32; 2];
        let mut mean = 0.0;
        for _ in 0..10_000 {
            p.act(&[0.0, 0.0], ActMode::Deterministic, &mut rng, &mut a);
            mean += a[0] as f64 / 10_000.0;
        }
        assert!(mean.abs() < 0.03 && p.version() == 0);
    }

    #[test]
    fn bad_weights_are_refused_and_the_old_ones_stay() {
        let mut p = PolicyMlp::untrained(2, 2);
        p.load(&weights(2)).unwrap();
        assert_eq!(p.load(&weights(2)), Err(PolicyError::StaleVersion { current: 2, found: 2 }));
        let mut bad = weights(3);
        bad.tensors[0].data[0] = f32::NAN;
        bad.checksum = bad.compute_checksum();
        assert!(matches!(p.load(&bad), Err(PolicyError::Invalid(_))));
        let mut other = PolicyMlp::untrained(3, 2);
        assert!(matches!(other.load(&weights(3)), Err(PolicyError::ObsDim { expected: 3, found: 2 })));
        assert_eq!(p.version(), 2);
    }
}
