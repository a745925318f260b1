//! Checkpoints: everything in a [`Learner`] in one self-checking file, written atomically, last K
//! kept, newest intact one restored.
//!
//! File layout (little-endian):
//!
//! ```text
//! "KGRLCKP1" | u64 header_len | header (JSON) | f32 blob | u32 crc32(all preceding bytes)
//! ```
//!
//! The JSON header holds the counters, scheduler, RNG position, Adam step counts, buffer ring
//! position and a table `name → (shape, offset, len)` into the blob. The blob holds the actor,
//! critics, target critics, log α, the three optimisers' moments and the filled part of the
//! replay buffer. The header also carries the caller's own state as JSON
//! ([`CheckpointManager::save_with`]: the learner service's per-agent ack table and counters), so
//! that the learner and what it acknowledged are one atomic unit: no checkpoint exists without
//! the ack positions it goes with. A write goes to `*.tmp`, is fsynced, renamed into place and
//! the directory is fsynced; a torn or corrupted file fails the CRC (or parsing) and the previous
//! one is used. Every length and offset read from a file is checked with overflow-free
//! arithmetic: a crafted file gives a named error, never a panic.

use crate::adam::Adam;
use crate::config::TqcConfig;
use crate::learner::{Counters, EnvSpec, Learner};
use crate::scheduler::UpdateScheduler;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::fs;
use std::io::Write;
use std::path::{Path, PathBuf};
use tch::{no_grad, Device, Tensor};

/// Why a checkpoint could not be written, read or restored.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The bytes are not an intact checkpoint of this format (torn, corrupt or crafted).
    #[error("{0}")]
    Corrupt(String),
    /// An intact checkpoint of another learner (its env spec, network shapes, buffer capacity or
    /// entropy mode differ from this learner's).
    #[error("{0}")]
    Mismatch(String),
    /// A file operation failed (`what`: creating, reading, writing, removing, listing).
    #[error("{what} {path}: {source}")]
    Io { what: &'static str, path: PathBuf, source: std::io::Error },
    /// `keep_last` of a [`CheckpointManager`] is 0.
    #[error("keep_last must be >= 1")]
    KeepLast,
    /// The checkpoint at `path` is not usable ([`verify`]).
    #[error("{}: {source}", path.display())]
    Unusable { path: PathBuf, source: Box<CheckpointError> },
}

/// Returns `Err(CheckpointError::$kind(format!(…)))` unless `$cond` holds.
macro_rules! require {
    ($kind:ident, $cond:expr, $($fmt:tt)+) => {
        let holds: bool = $cond;
        if !holds {
            return Err(CheckpointError::$kind(format!($($fmt)+)));
        }
    };
}

fn io(what: &'static str, path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError {
    let path = path.to_path_buf();
    move |source| CheckpointError::Io { what, path, source }
}

const MAGIC: &[u8; 8] = b"KGRLCKP1";
const FORMAT: u32 = 1;

/// Exact position of a ChaCha8 stream.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RngState {
    pub seed: [u8; 32],
    pub stream: u64,
    pub word_pos_hi: u64,
    pub word_pos_lo: u64,
}

impl RngState {
    pub fn of(rng: &ChaCha8Rng) -> Self {
        let pos = rng.get_word_pos();
        RngState {
            seed: rng.get_seed(),
            stream: rng.get_stream(),
            word_pos_hi: (pos >> 64) as u64,
            word_pos_lo: pos as u64,
        }
    }

    pub fn restore(&self) -> ChaCha8Rng {
        let mut rng = ChaCha8Rng::from_seed(self.seed);
        rng.set_stream(self.stream);
        rng.set_word_pos((u128::from(self.word_pos_hi) << 64) | u128::from(self.word_pos_lo));
        rng
    }
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct TensorEntry {
    name: String,
    shape: Vec<usize>,
    offset: usize,
    len: usize,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
struct Header {
    format: u32,
    cfg: TqcConfig,
    spec: EnvSpec,
    counters: Counters,
    n_updates: u64,
    scheduler: UpdateScheduler,
    rng: RngState,
    adam_step_actor: u64,
    adam_step_critic: u64,
    adam_step_ent: Option<u64>,
    buffer_capacity: usize,
    buffer_pos: usize,
    buffer_len: usize,
    tensors: Vec<TensorEntry>,
    /// The caller's state saved with the learner ([`CheckpointManager::save_with`]); absent in
    /// checkpoints written before it existed.
    #[serde(default)]
    service: Option<serde_json::Value>,
}

/// A checkpoint restored by [`CheckpointManager::restore_latest_with`].
#[derive(Debug, Clone, PartialEq)]
pub struct Restored {
    pub path: PathBuf,
    /// The state saved with it ([`CheckpointManager::save_with`]), if any.
    pub service: Option<serde_json::Value>,
}

fn host_f32(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(&t.detach().to_device(Device::Cpu).contiguous().flatten(0, -1)).expect("f32 tensor")
}

/// Every tensor-valued piece of state, with its checkpoint name.
fn named_state(l: &Learner) -> Vec<(String, Tensor)> {
    let mut out = Vec::new();
    let adam = |prefix: &str, names: &[String], opt: &Adam, out: &mut Vec<(String, Tensor)>| {
        for (n, (m, v)) in names.iter().zip(opt.exp_avg.iter().zip(&opt.exp_avg_sq)) {
            out.push((format!("{prefix}.exp_avg.{n}"), m.shallow_clone()));
            out.push((format!("{prefix}.exp_avg_sq.{n}"), v.shallow_clone()));
        }
    };
    let tqc = &l.tqc;
    let actor: Vec<String> = tqc.actor.named_params().into_iter().map(|(n, _)| n).collect();
    let critic: Vec<String> = tqc.critic.named_params().into_iter().map(|(n, _)| n).collect();
    for (n, t) in tqc.actor.named_params() {
        out.push((format!("actor.{n}"), t.shallow_clone()));
    }
    for (n, t) in tqc.critic.named_params() {
        out.push((format!("critic.{n}"), t.shallow_clone()));
    }
    for (n, t) in tqc.critic_target.named_params() {
        out.push((format!("critic_target.{n}"), t.shallow_clone()));
    }
    adam("adam.actor", &actor, &tqc.actor_optimizer, &mut out);
    adam("adam.critic", &critic, &tqc.critic_optimizer, &mut out);
    if let Some(e) = &tqc.ent {
        out.push(("log_ent_coef".into(), e.log_ent_coef.shallow_clone()));
        adam("adam.ent", &["log_ent_coef".into()], &e.optimizer, &mut out);
    }
    out
}

/// Serialise the learner into checkpoint bytes.
pub fn encode(l: &Learner) -> Vec<u8> {
    encode_with(l, None)
}

/// Serialise the learner and `service` (the caller's state, kept in the header) into checkpoint
/// bytes.
pub fn encode_with(l: &Learner, service: Option<&serde_json::Value>) -> Vec<u8> {
    let b = &l.buffer;
    let (o, a, n) = (b.obs_dim, b.act_dim, b.len);
    let mut blob: Vec<f32> = Vec::new();
    let mut entries = Vec::new();
    let mut put = |name: String, shape: Vec<usize>, data: &[f32]| {
        entries.push(TensorEntry { name, shape, offset: blob.len(), len: data.len() });
        blob.extend_from_slice(data);
    };
    for (name, t) in named_state(l) {
        let shape = t.size().iter().map(|&d| d as usize).collect();
        put(name, shape, &host_f32(&t));
    }
    put("buffer.obs".into(), vec![n, o], &b.obs[..n * o]);
    put("buffer.next_obs".into(), vec![n, o], &b.next_obs[..n * o]);
    put("buffer.actions".into(), vec![n, a], &b.actions[..n * a]);
    put("buffer.rewards".into(), vec![n], &b.rewards[..n]);
    put("buffer.terminated".into(), vec![n], &b.terminated[..n]);
    put("buffer.truncated".into(), vec![n], &b.truncated[..n]);

    let tqc = &l.tqc;
    let header = Header {
        format: FORMAT,
        cfg: l.cfg.clone(),
        spec: l.spec.clone(),
        counters: l.counters,
        n_updates: tqc.n_updates,
        scheduler: l.scheduler.clone(),
        rng: RngState::of(&l.rng),
        adam_step_actor: tqc.actor_optimizer.step,
        adam_step_critic: tqc.critic_optimizer.step,
        adam_step_ent: tqc.ent.as_ref().map(|e| e.optimizer.step),
        buffer_capacity: b.capacity,
        buffer_pos: b.pos,
        buffer_len: b.len,
        tensors: entries,
        service: service.cloned(),
    };
    let header = serde_json::to_vec(&header).expect("header serialises");
    let mut bytes = Vec::with_capacity(8 + 8 + header.len() + 4 * blob.len() + 4);
    bytes.extend_from_slice(MAGIC);
    bytes.extend_from_slice(&(header.len() as u64).to_le_bytes());
    bytes.extend_from_slice(&header);
    for v in &blob {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    let crc = crc32fast::hash(&bytes);
    bytes.extend_from_slice(&crc.to_le_bytes());
    bytes
}

/// Check the envelope and split it into header and blob.
fn parse(bytes: &[u8]) -> Result<(Header, Vec<f32>), CheckpointError> {
    require!(Corrupt, bytes.len() >= 8 + 8 + 4, "file too short ({} bytes)", bytes.len());
    let (body, crc) = bytes.split_at(bytes.len() - 4);
    let stored = u32::from_le_bytes(crc.try_into().unwrap());
    let actual = crc32fast::hash(body);
    require!(Corrupt, stored == actual, "CRC mismatch (stored {stored:08x}, computed {actual:08x})");
    require!(Corrupt, &body[..8] == MAGIC, "bad magic");
    let hlen = u64::from_le_bytes(body[8..16].try_into().unwrap());
    let header_end = usize::try_from(hlen).ok().and_then(|h| h.checked_add(16)).filter(|&e| e <= body.len());
    let Some(header_end) = header_end else {
        return Err(CheckpointError::Corrupt(format!(
            "header length {hlen} is past the end of the file ({} bytes)",
            bytes.len()
        )));
    };
    let header: Header = serde_json::from_slice(&body[16..header_end])
        .map_err(|e| CheckpointError::Corrupt(format!("header JSON: {e}")))?;
    require!(Corrupt, header.format == FORMAT, "unknown format {}", header.format);
    let raw = &body[header_end..];
    require!(Corrupt, raw.len() % 4 == 0, "blob is not a whole number of f32");
    let blob: Vec<f32> = raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
    for e in &header.tensors {
        let end = e.offset.checked_add(e.len);
        require!(Corrupt, end.is_some_and(|end| end <= blob.len()), "tensor {} out of range", e.name);
        let n = e.shape.iter().try_fold(1usize, |n, &d| n.checked_mul(d));
        require!(
            Corrupt,
            n == Some(e.len),
            "tensor {}: shape {:?} does not hold {} values",
            e.name,
            e.shape,
            e.len
        );
    }
    Ok((header, blob))
}

/// Restore `l` from checkpoint bytes. Everything is validated before anything is changed, so an
/// error leaves `l` untouched.
pub fn decode_into(l: &mut Learner, bytes: &[u8]) -> Result<(), CheckpointError> {
    decode_with(l, bytes).map(|_| ())
}

/// [`decode_into`], returning the state saved with the learner ([`encode_with`]).
pub fn decode_with(l: &mut Learner, bytes: &[u8]) -> Result<Option<serde_json::Value>, CheckpointError> {
    let (h, blob) = parse(bytes)?;
    require!(Mismatch, h.spec == l.spec, "checkpoint env spec {:?} != learner {:?}", h.spec, l.spec);
    require!(
        Mismatch,
        h.cfg.net_arch == l.cfg.net_arch
            && h.cfg.n_critics == l.cfg.n_critics
            && h.cfg.n_quantiles == l.cfg.n_quantiles,
        "checkpoint network shapes differ from the learner's config"
    );
    require!(
        Mismatch,
        h.buffer_capacity == l.buffer.capacity,
        "buffer capacity {} != {}",
        h.buffer_capacity,
        l.buffer.capacity
    );
    require!(Mismatch, h.adam_step_ent.is_some() == l.tqc.ent.is_some(), "ent_coef mode differs");
    let table: HashMap<&str, &TensorEntry> = h.tensors.iter().map(|e| (e.name.as_str(), e)).collect();
    let get = |name: &str, shape: &[usize]| -> Result<&[f32], CheckpointError> {
        let e = table.get(name).ok_or_else(|| CheckpointError::Mismatch(format!("missing tensor {name}")))?;
        require!(Mismatch, e.shape == shape, "tensor {name}: shape {:?} != {:?}", e.shape, shape);
        Ok(&blob[e.offset..e.offset + e.len])
    };

    // Validate all tensors first.
    let state = named_state(l);
    let mut values = Vec::with_capacity(state.len());
    for (name, t) in &state {
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        values.push(get(name, &shape)?);
    }
    let (o, a, n) = (l.buffer.obs_dim, l.buffer.act_dim, h.buffer_len);
    require!(Corrupt, n <= h.buffer_capacity && h.buffer_pos < h.buffer_capacity, "buffer ring state");
    require!(Corrupt, n.checked_mul(o.max(a)).is_some(), "buffer length {n} overflows");
    let b_obs = get("buffer.obs", &[n, o])?;
    let b_next = get("buffer.next_obs", &[n, o])?;
    let b_act = get("buffer.actions", &[n, a])?;
    let b_rew = get("buffer.rewards", &[n])?;
    let b_term = get("buffer.terminated", &[n])?;
    let b_trunc = get("buffer.truncated", &[n])?;

    // Then apply.
    no_grad(|| {
        for ((_, t), v) in state.iter().zip(values) {
            let src = Tensor::from_slice(v).view(t.size().as_slice()).to_device(t.device());
            t.shallow_clone().copy_(&src);
        }
    });
    let b = &mut l.buffer;
    b.pos = h.buffer_pos;
    b.len = n;
    b.obs[..n * o].copy_from_slice(b_obs);
    b.next_obs[..n * o].copy_from_slice(b_next);
    b.actions[..n * a].copy_from_slice(b_act);
    b.rewards[..n].copy_from_slice(b_rew);
    b.terminated[..n].copy_from_slice(b_term);
    b.truncated[..n].copy_from_slice(b_trunc);
    let tqc = &mut l.tqc;
    tqc.n_updates = h.n_updates;
    tqc.actor_optimizer.step = h.adam_step_actor;
    tqc.critic_optimizer.step = h.adam_step_critic;
    if let (Some(e), Some(s)) = (tqc.ent.as_mut(), h.adam_step_ent) {
        e.optimizer.step = s;
    }
    l.counters = h.counters;
    l.scheduler = h.scheduler;
    l.rng = h.rng.restore();
    Ok(h.service)
}

/// Write `bytes` to `path` atomically: temp file, fsync, rename, fsync the directory.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = path.parent().unwrap_or(Path::new("."));
    let tmp = path.with_extension("tmp");
    {
        let mut f = fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    fs::rename(&tmp, path)?;
    fs::File::open(dir)?.sync_all()
}

/// A directory of rotating checkpoints `ckpt-<seq>.kgrl`.
pub struct CheckpointManager {
    pub dir: PathBuf,
    pub keep_last: usize,
}

impl CheckpointManager {
    pub fn new(dir: impl Into<PathBuf>, keep_last: usize) -> Result<Self, CheckpointError> {
        let dir = dir.into();
        if keep_last == 0 {
            return Err(CheckpointError::KeepLast);
        }
        fs::create_dir_all(&dir).map_err(io("creating", &dir))?;
        Ok(CheckpointManager { dir, keep_last })
    }

    fn seq_of(path: &Path) -> Option<u64> {
        let name = path.file_name()?.to_str()?;
        name.strip_prefix("ckpt-")?.strip_suffix(".kgrl")?.parse().ok()
    }

    /// Checkpoint files, oldest first.
    pub fn list(&self) -> Result<Vec<PathBuf>, CheckpointError> {
        let mut files: Vec<(u64, PathBuf)> = fs::read_dir(&self.dir)
            .map_err(io("listing", &self.dir))?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter_map(|p| Self::seq_of(&p).map(|s| (s, p)))
            .collect();
        files.sort();
        Ok(files.into_iter().map(|(_, p)| p).collect())
    }

    /// Save a new checkpoint and delete all but the newest `keep_last`.
    pub fn save(&self, l: &Learner) -> Result<PathBuf, CheckpointError> {
        self.save_with(l, None)
    }

    /// [`CheckpointManager::save`] with `service` (the caller's state) inside the same file: both
    /// are written, or neither, and older checkpoints are removed only once it is on disk.
    pub fn save_with(
        &self,
        l: &Learner,
        service: Option<&serde_json::Value>,
    ) -> Result<PathBuf, CheckpointError> {
        let files = self.list()?;
        let seq = files.last().and_then(|p| Self::seq_of(p)).map_or(0, |s| s + 1);
        let path = self.dir.join(format!("ckpt-{seq:010}.kgrl"));
        write_atomic(&path, &encode_with(l, service)).map_err(io("writing", &path))?;
        let files = self.list()?;
        if files.len() > self.keep_last {
            for old in &files[..files.len() - self.keep_last] {
                fs::remove_file(old).map_err(io("removing", old))?;
            }
        }
        tracing::debug!(path = %path.display(), "checkpoint saved");
        Ok(path)
    }

    /// Restore the newest checkpoint that is intact, falling back to older ones (with a warning
    /// for each bad one). Returns the file used, or `None` if there is none usable. On success
    /// the scheduler's outstanding debt is forgiven (no catch-up burst).
    pub fn restore_latest(&self, l: &mut Learner) -> Result<Option<PathBuf>, CheckpointError> {
        Ok(self.restore_latest_with(l)?.map(|r| r.path))
    }

    /// [`CheckpointManager::restore_latest`], with the state saved in the checkpoint.
    pub fn restore_latest_with(&self, l: &mut Learner) -> Result<Option<Restored>, CheckpointError> {
        for path in self.list()?.into_iter().rev() {
            let result =
                fs::read(&path).map_err(io("reading", &path)).and_then(|bytes| decode_with(l, &bytes));
            match result {
                Ok(service) => {
                    l.scheduler.on_resume();
                    tracing::info!(path = %path.display(), "checkpoint restored");
                    return Ok(Some(Restored { path, service }));
                }
                Err(e) => tracing::warn!(
                    path = %path.display(),
                    error = %e,
                    "checkpoint unusable (torn or corrupt), trying the previous one"
                ),
            }
        }
        Ok(None)
    }
}

/// Fail loudly if `path` is not a usable checkpoint (tooling / tests).
pub fn verify(path: &Path) -> Result<(), CheckpointError> {
    let bytes = fs::read(path).map_err(io("reading", path))?;
    parse(&bytes)
        .map(|_| ())
        .map_err(|e| CheckpointError::Unusable { path: path.to_path_buf(), source: Box::new(e) })
}
