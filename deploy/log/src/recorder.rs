//! MCAP logs of the Zenoh traffic: what a process sees on the wire, on record.
//!
//! [`McapRecorder`] subscribes to key expressions on an open Zenoh session and writes every sample
//! it receives to an [MCAP](https://mcap.dev/spec) file. The Zenoh callbacks only stamp the
//! receive time and hand the sample to a bounded queue (`try_send`: a full queue drops the sample
//! and counts it, it never blocks Zenoh); a dedicated thread decodes and writes.
//!
//! ## Layout of a file
//!
//! | MCAP record | what it holds |
//! |---|---|
//! | Header | profile [`PROFILE`] (`kgrl`), library `kgrl-log/<version>` |
//! | Schema | one per message kind: name `kgrl_protocol/<Kind>` ([`kgrl_protocol::Body::kind`]), encoding [`SCHEMA_ENCODING`] (`kgrl-postcard`), data = the protocol version as decimal text (e.g. `4`) |
//! | Channel | one per (concrete key, kind): topic = the Zenoh key (e.g. `kgrl/agent/a0/ack` carries two channels, `TransitionAck` and `TrainingProgress`), message encoding [`MESSAGE_ENCODING`] (`postcard`), metadata `protocol_version`, `process` (the recording process) and, when known, `prefix` (its key prefix) |
//! | Message | the payload exactly as received (`postcard(Envelope)`, what [`kgrl_protocol::decode`] reads); `log_time` = wall-clock receive time (ns since the UNIX epoch), `publish_time` = the header's `stamp_ns`, `sequence` = the header's `seq` truncated to its low 32 bits (the full `u64` is in the payload) |
//! | Channel (rejected) | a payload that does not decode is still written, raw, to a channel whose topic is its key, schema `kgrl_protocol/Rejected` ([`REJECTED_KIND`]) and channel metadata `error` = the decode error's text: one channel per (key, error text), so rejected messages can be counted by error from the data section alone (also from a `.part`). After [`MAX_REJECT_CHANNELS`] distinct texts, further ones share the text [`OTHER_ERRORS`]. Their `publish_time` is the receive time and `sequence` the count of rejected messages on that key |
//! | Metadata `kgrl.recorder` | written by `finish`: `process`, `protocol_version`, `keys`, `started_ns`, `finished_ns`, and the counts `received`, `written`, `rejected`, `dropped` (queue full) |
//! | Summary, footer | statistics, channel/schema copies, chunk and metadata indexes (`finish`) |
//!
//! Chunks are uncompressed (the payloads are mostly f32/f64 data, which compresses poorly) and
//! written whole: the writer buffers a chunk in memory (`disable_seeking`) and closes it at
//! [`RecorderOptions::chunk_size`] bytes or [`RecorderOptions::flush_every`] after the last
//! flush, whichever comes first.
//!
//! ## `.part` files and crashes
//!
//! The recorder writes to `PATH.part` and renames it to `PATH` once `finish` wrote the summary and
//! footer (also on drop). A process that crashes leaves `PATH.part`: an MCAP without a data-end
//! record, summary or footer. MCAP's data section is a plain sequence of records, and each chunk
//! is self-contained (its own header, lengths and CRC), so a reader that does not need the footer
//! (`mcap::MessageStream` with `Options::IgnoreEndMagic`, or `kgrl log`) reads every chunk that
//! was completely written; what is lost is the chunk being filled (at most `chunk_size` bytes or
//! `flush_every` of traffic; it is only in memory) and the summary (no index, no statistics). MCAP
//! promises no more than that: a record cut by the crash is unreadable, and `mcap::MessageStream`
//! hands out the records of a chunk before it has checked the chunk's CRC, so `kgrl log`
//! (`kgrl-log-tools`) reads with the CRC checked first and uses whole, intact chunks only.
//! `kgrl log summary` of such a file reports what it could read and says that the file is
//! incomplete.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc::{sync_channel, Receiver, RecvTimeoutError, SyncSender, TrySendError};
use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use crate::mcap_writer::{McapWriteError, McapWriter, MessageHeader};
use kgrl_protocol::{decode, now_ns, PROTOCOL_VERSION};
use thiserror::Error;
use zenoh::Wait;

/// Prefix of every schema name: `kgrl_protocol/<Kind>`.
pub const SCHEMA_PREFIX: &str = "kgrl_protocol/";
/// Schema encoding: "the payload is `postcard(kgrl_protocol::Envelope)`; the schema data is the
/// protocol version (decimal text) the recorder's build speaks".
pub const SCHEMA_ENCODING: &str = "kgrl-postcard";
/// Message encoding of every channel.
pub const MESSAGE_ENCODING: &str = "postcard";
/// Kind of the channels that hold payloads which did not decode.
pub const REJECTED_KIND: &str = "Rejected";
/// MCAP header profile.
pub const PROFILE: &str = "kgrl";
/// Name of the metadata record `finish` writes.
pub const RECORDER_METADATA: &str = "kgrl.recorder";
/// Distinct decode-error texts that get a channel of their own (per file).
pub const MAX_REJECT_CHANNELS: usize = 256;
/// Error text of the rejected channels past [`MAX_REJECT_CHANNELS`].
pub const OTHER_ERRORS: &str = "other decode errors (more distinct errors than the recorder keeps apart)";

/// Suffix of the file being written.
pub const PART_SUFFIX: &str = ".part";

/// Why a log could not be written.
#[derive(Debug, Error)]
pub enum McapLogError {
    #[error("{path}: {source}")]
    Io {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("writing MCAP {path}: {source}")]
    Mcap {
        path: PathBuf,
        #[source]
        source: McapWriteError,
    },
    #[error("subscribing to `{key}` for the MCAP log: {message}")]
    Subscribe { key: String, message: String },
    #[error("the MCAP log needs at least one key expression")]
    NoKeys,
    #[error("the MCAP writer thread of {path} panicked")]
    WriterPanicked { path: PathBuf },
    #[error("--mcap: {0}")]
    Prefix(#[from] kgrl_session::SessionError),
}

/// `PATH.part`.
pub fn part_path(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(PART_SUFFIX);
    PathBuf::from(s)
}

/// The library string of every log this crate writes.
pub const LIBRARY: &str = concat!("kgrl-log/", env!("CARGO_PKG_VERSION"));

type FileWriter = McapWriter<BufWriter<File>>;

/// An MCAP file being written to `PATH.part`, renamed to `PATH` by [`PartFile::finish`]
/// (profile [`PROFILE`], uncompressed chunks of about `chunk_size` bytes).
pub struct PartFile {
    writer: Option<FileWriter>,
    path: PathBuf,
    part: PathBuf,
}

impl PartFile {
    pub fn create(path: &Path, chunk_size: u64) -> Result<Self, McapLogError> {
        let part = part_path(path);
        let file = File::create(&part).map_err(|source| McapLogError::Io { path: part.clone(), source })?;
        let writer = McapWriter::new(BufWriter::new(file), PROFILE, LIBRARY, chunk_size)
            .map_err(|source| McapLogError::Mcap { path: part.clone(), source })?;
        Ok(Self { writer: Some(writer), path: path.to_path_buf(), part })
    }

    pub fn mcap_err(&self, source: McapWriteError) -> McapLogError {
        McapLogError::Mcap { path: self.part.clone(), source }
    }

    /// The writer (open until [`PartFile::finish`]).
    pub fn w(&mut self) -> &mut FileWriter {
        self.writer.as_mut().expect("the MCAP writer is open until finish")
    }

    /// Summary + footer, flush, rename `.part` → path.
    pub fn finish(&mut self) -> Result<PathBuf, McapLogError> {
        let Some(w) = self.writer.take() else { return Ok(self.path.clone()) };
        let inner = w.finish().map_err(|e| self.mcap_err(e))?;
        let file = inner
            .into_inner()
            .map_err(|e| McapLogError::Io { path: self.part.clone(), source: e.into_error() })?;
        file.sync_all().map_err(|source| McapLogError::Io { path: self.part.clone(), source })?;
        std::fs::rename(&self.part, &self.path)
            .map_err(|source| McapLogError::Io { path: self.path.clone(), source })?;
        Ok(self.path.clone())
    }
}

/// What became of one sample.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Written {
    /// Decoded; written to the channel of (key, kind).
    Message { kind: &'static str },
    /// Did not decode; written raw to a `Rejected` channel of its key with this error text.
    Rejected { error: String },
}

/// Writes samples to an MCAP file in the layout of the [module docs](self): the file side of
/// [`McapRecorder`], usable on its own (tests, tools).
pub struct McapLogWriter {
    file: PartFile,
    process: String,
    prefix: Option<String>,
    /// (key, kind or `Rejected`, error text or "") → channel id.
    channels: HashMap<(String, &'static str, String), u16>,
    /// kind → schema id.
    schemas: HashMap<&'static str, u16>,
    /// key → rejected messages on it (their `sequence`).
    rejected_per_key: HashMap<String, u32>,
    reject_texts: usize,
    written: u64,
    rejected: u64,
    /// Something was written since the last chunk was closed.
    dirty: bool,
    started_ns: u64,
}

impl McapLogWriter {
    /// Starts `PATH.part` for `process` (channel metadata); `prefix`: the key prefix recorded, if
    /// there is one (channel metadata `prefix`, used by `kgrl log replay --prefix`).
    pub fn create(path: &Path, process: &str, prefix: Option<&str>) -> Result<Self, McapLogError> {
        Self::create_with(path, process, prefix, RecorderOptions::DEFAULT_CHUNK_SIZE)
    }

    fn create_with(
        path: &Path,
        process: &str,
        prefix: Option<&str>,
        chunk_size: u64,
    ) -> Result<Self, McapLogError> {
        let file = PartFile::create(path, chunk_size)?;
        Ok(Self {
            file,
            process: process.to_string(),
            prefix: prefix.map(str::to_string),
            channels: HashMap::new(),
            schemas: HashMap::new(),
            rejected_per_key: HashMap::new(),
            reject_texts: 0,
            written: 0,
            rejected: 0,
            dirty: false,
            started_ns: now_ns(),
        })
    }

    /// The file being written (`PATH.part`).
    pub fn part_path(&self) -> &Path {
        &self.file.part
    }

    /// Messages written so far (rejected ones included).
    pub fn written(&self) -> u64 {
        self.written
    }

    /// Messages written to `Rejected` channels so far.
    pub fn rejected(&self) -> u64 {
        self.rejected
    }

    fn channel(&mut self, key: &str, kind: &'static str, error: &str) -> Result<u16, McapLogError> {
        let id = (key.to_string(), kind, error.to_string());
        if let Some(&c) = self.channels.get(&id) {
            return Ok(c);
        }
        let schema = match self.schemas.get(kind) {
            Some(&s) => s,
            None => {
                let name = format!("{SCHEMA_PREFIX}{kind}");
                let version = PROTOCOL_VERSION.to_string();
                let s = self
                    .file
                    .w()
                    .add_schema(&name, SCHEMA_ENCODING, version.as_bytes())
                    .map_err(|e| self.file.mcap_err(e))?;
                self.schemas.insert(kind, s);
                s
            }
        };
        let mut meta = BTreeMap::new();
        meta.insert("protocol_version".to_string(), PROTOCOL_VERSION.to_string());
        meta.insert("process".to_string(), self.process.clone());
        if let Some(p) = &self.prefix {
            meta.insert("prefix".to_string(), p.clone());
        }
        if kind == REJECTED_KIND {
            meta.insert("error".to_string(), error.to_string());
        }
        let c = self
            .file
            .w()
            .add_channel(schema, key, MESSAGE_ENCODING, &meta)
            .map_err(|e| self.file.mcap_err(e))?;
        self.channels.insert(id, c);
        Ok(c)
    }

    /// Writes one sample received on `key` at `log_time` (ns since the UNIX epoch).
    pub fn write_sample(
        &mut self,
        key: &str,
        payload: &[u8],
        log_time: u64,
    ) -> Result<Written, McapLogError> {
        let (header, outcome) = match decode(payload) {
            Ok(env) => {
                let kind = env.body.kind();
                let c = self.channel(key, kind, "")?;
                let h = MessageHeader {
                    channel_id: c,
                    // The low 32 bits: MCAP's sequence is a u32 (the full seq is in the payload).
                    sequence: env.header.seq as u32,
                    log_time,
                    publish_time: env.header.stamp_ns,
                };
                (h, Written::Message { kind })
            }
            Err(e) => {
                let mut error = e.to_string();
                let known = self.channels.contains_key(&(key.to_string(), REJECTED_KIND, error.clone()));
                if !known {
                    if self.reject_texts >= MAX_REJECT_CHANNELS {
                        error = OTHER_ERRORS.to_string();
                    } else {
                        self.reject_texts += 1;
                    }
                }
                let c = self.channel(key, REJECTED_KIND, &error)?;
                let n = self.rejected_per_key.entry(key.to_string()).or_default();
                *n = n.wrapping_add(1);
                let h = MessageHeader { channel_id: c, sequence: *n, log_time, publish_time: log_time };
                self.rejected += 1;
                (h, Written::Rejected { error })
            }
        };
        self.file.w().write_message(&header, payload).map_err(|e| self.file.mcap_err(e))?;
        self.written += 1;
        self.dirty = true;
        Ok(outcome)
    }

    /// Closes the current chunk and flushes it to disk: everything written so far is readable
    /// from `PATH.part` even if the process dies now. Cheap when nothing was written.
    pub fn flush(&mut self) -> Result<(), McapLogError> {
        if !self.dirty {
            return Ok(());
        }
        self.file.w().flush().map_err(|e| self.file.mcap_err(e))?;
        self.dirty = false;
        Ok(())
    }

    /// Writes the `kgrl.recorder` metadata (with `extra` entries, e.g. receive counts), the
    /// summary and footer, and renames `PATH.part` to `PATH`. Returns `PATH`.
    pub fn finish(mut self, extra: &BTreeMap<String, String>) -> Result<PathBuf, McapLogError> {
        self.finish_inner(extra)
    }

    fn finish_inner(&mut self, extra: &BTreeMap<String, String>) -> Result<PathBuf, McapLogError> {
        if self.file.writer.is_none() {
            return Ok(self.file.path.clone());
        }
        let mut m = BTreeMap::new();
        m.insert("process".to_string(), self.process.clone());
        m.insert("protocol_version".to_string(), PROTOCOL_VERSION.to_string());
        if let Some(p) = &self.prefix {
            m.insert("prefix".to_string(), p.clone());
        }
        m.insert("started_ns".to_string(), self.started_ns.to_string());
        m.insert("finished_ns".to_string(), now_ns().to_string());
        m.insert("written".to_string(), self.written.to_string());
        m.insert("rejected".to_string(), self.rejected.to_string());
        m.extend(extra.iter().map(|(k, v)| (k.clone(), v.clone())));
        self.file.w().write_metadata(RECORDER_METADATA, &m).map_err(|e| self.file.mcap_err(e))?;
        self.file.finish()
    }
}

impl Drop for McapLogWriter {
    fn drop(&mut self) {
        if self.file.writer.is_some() {
            if let Err(e) = self.finish_inner(&BTreeMap::new()) {
                tracing::warn!("finishing the MCAP log: {e}");
            }
        }
    }
}

/// Settings of a [`McapRecorder`].
#[derive(Debug, Clone)]
pub struct RecorderOptions {
    /// Samples queued between the Zenoh callbacks and the writer thread; more are dropped
    /// (counted in [`RecorderStats::dropped`]).
    pub queue_capacity: usize,
    /// Close the chunk (so that a crash loses nothing older) after this long without a flush.
    pub flush_every: Duration,
    /// Target size of a chunk, bytes.
    pub chunk_size: u64,
    /// The key prefix recorded (channel metadata `prefix`).
    pub prefix: Option<String>,
}

impl RecorderOptions {
    pub const DEFAULT_CHUNK_SIZE: u64 = 1024 * 1024;
}

impl Default for RecorderOptions {
    fn default() -> Self {
        Self {
            queue_capacity: 4096,
            flush_every: Duration::from_secs(1),
            chunk_size: Self::DEFAULT_CHUNK_SIZE,
            prefix: None,
        }
    }
}

/// Counts of a recorder.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct RecorderStats {
    /// Samples the subscribers received.
    pub received: u64,
    /// Samples dropped because the queue to the writer was full.
    pub dropped: u64,
    /// Samples written (decoded or rejected).
    pub written: u64,
    /// Samples that did not decode (written raw to `Rejected` channels).
    pub rejected: u64,
}

#[derive(Default)]
struct Counters {
    received: AtomicU64,
    dropped: AtomicU64,
    written: AtomicU64,
    rejected: AtomicU64,
}

impl Counters {
    fn stats(&self) -> RecorderStats {
        RecorderStats {
            received: self.received.load(Ordering::Relaxed),
            dropped: self.dropped.load(Ordering::Relaxed),
            written: self.written.load(Ordering::Relaxed),
            rejected: self.rejected.load(Ordering::Relaxed),
        }
    }
}

enum Job {
    Sample { key: String, payload: Vec<u8>, log_time: u64 },
    Finish,
}

/// Records Zenoh traffic to an MCAP file (see the [module docs](self)). Keep it alive as long as
/// the process should record; [`McapRecorder::finish`] (or drop) writes the summary and footer
/// and renames `PATH.part` to `PATH`.
pub struct McapRecorder {
    subscribers: Vec<zenoh::pubsub::Subscriber<()>>,
    tx: SyncSender<Job>,
    thread: Option<JoinHandle<Result<PathBuf, McapLogError>>>,
    counters: Arc<Counters>,
    path: PathBuf,
}

impl McapRecorder {
    /// Records every sample on `keys` (key expressions, e.g. `kgrl/**`; they should not overlap,
    /// or a sample is written once per matching expression) to `path`, for `process`.
    pub fn start(
        session: &zenoh::Session,
        path: impl Into<PathBuf>,
        process: &str,
        keys: &[String],
    ) -> Result<Self, McapLogError> {
        Self::start_with(session, path, process, keys, RecorderOptions::default())
    }

    /// With `--mcap FILE` among `net`: starts recording `<prefix>/**` on `session` to FILE for
    /// `process`. Keep the recorder alive until exit and call [`McapRecorder::finish`] on a clean
    /// exit (dropping it finishes too). `None` without the flag.
    pub fn for_connect_args(
        net: &kgrl_session::ConnectArgs,
        session: &zenoh::Session,
        process: &str,
    ) -> Result<Option<Self>, McapLogError> {
        let Some(path) = &net.mcap else { return Ok(None) };
        let keys = net.key_space()?;
        let opts = RecorderOptions { prefix: Some(keys.prefix().to_string()), ..Default::default() };
        let all = format!("{}/**", keys.prefix());
        Ok(Some(Self::start_with(session, path, process, &[all], opts)?))
    }

    /// [`McapRecorder::start`] with settings.
    pub fn start_with(
        session: &zenoh::Session,
        path: impl Into<PathBuf>,
        process: &str,
        keys: &[String],
        opts: RecorderOptions,
    ) -> Result<Self, McapLogError> {
        if keys.is_empty() {
            return Err(McapLogError::NoKeys);
        }
        let path = path.into();
        let mut writer = McapLogWriter::create_with(&path, process, opts.prefix.as_deref(), opts.chunk_size)?;
        let counters = Arc::new(Counters::default());
        let (tx, rx) = sync_channel::<Job>(opts.queue_capacity.max(1));
        let keys_text = keys.join(",");
        let thread = {
            let counters = counters.clone();
            let flush_every = opts.flush_every;
            std::thread::Builder::new()
                .name("mcap-writer".into())
                .spawn(move || writer_thread(&mut writer, rx, &counters, flush_every, keys_text))
                .map_err(|source| McapLogError::Io { path: path.clone(), source })?
        };
        let mut rec = McapRecorder { subscribers: Vec::new(), tx, thread: Some(thread), counters, path };
        for key in keys {
            let (tx, counters) = (rec.tx.clone(), rec.counters.clone());
            let sub = session
                .declare_subscriber(key.as_str())
                .callback(move |s| {
                    if s.kind() != zenoh::sample::SampleKind::Put {
                        return;
                    }
                    // Stamped first: the receive time, not the time after copying the payload.
                    let log_time = now_ns();
                    counters.received.fetch_add(1, Ordering::Relaxed);
                    let job = Job::Sample {
                        key: s.key_expr().as_str().to_string(),
                        payload: s.payload().to_bytes().into_owned(),
                        log_time,
                    };
                    if let Err(TrySendError::Full(_)) = tx.try_send(job) {
                        let n = counters.dropped.fetch_add(1, Ordering::Relaxed) + 1;
                        if n.is_power_of_two() {
                            tracing::warn!(total = n, "MCAP log queue full: sample dropped");
                        }
                    }
                })
                .wait()
                .map_err(|e| McapLogError::Subscribe { key: key.clone(), message: e.to_string() })?;
            rec.subscribers.push(sub);
        }
        tracing::info!(path = %rec.path.display(), keys = %keys.join(","), "MCAP log started");
        Ok(rec)
    }

    /// Where the finished log will be (`PATH`; `PATH.part` while recording).
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// The counts so far.
    pub fn stats(&self) -> RecorderStats {
        self.counters.stats()
    }

    /// Stops subscribing, writes what is queued, the summary and footer, and renames the file.
    pub fn finish(mut self) -> Result<RecorderStats, McapLogError> {
        self.finish_inner()
    }

    fn finish_inner(&mut self) -> Result<RecorderStats, McapLogError> {
        let Some(thread) = self.thread.take() else { return Ok(self.stats()) };
        for s in self.subscribers.drain(..) {
            if let Err(e) = s.undeclare().wait() {
                tracing::debug!("undeclaring an MCAP log subscriber: {e}");
            }
        }
        // Blocking send: waits only for the writer to take what is queued before it.
        let _ = self.tx.send(Job::Finish);
        let path = thread.join().map_err(|_| McapLogError::WriterPanicked { path: self.path.clone() })??;
        let stats = self.stats();
        tracing::info!(
            path = %path.display(),
            written = stats.written,
            rejected = stats.rejected,
            dropped = stats.dropped,
            "MCAP log finished"
        );
        Ok(stats)
    }
}

impl Drop for McapRecorder {
    fn drop(&mut self) {
        if let Err(e) = self.finish_inner() {
            tracing::warn!("finishing the MCAP log {}: {e}", self.path.display());
        }
    }
}

fn writer_thread(
    writer: &mut McapLogWriter,
    rx: Receiver<Job>,
    counters: &Counters,
    flush_every: Duration,
    keys: String,
) -> Result<PathBuf, McapLogError> {
    let mut failed: Option<McapLogError> = None;
    let mut last_flush = Instant::now();
    loop {
        let timeout = flush_every.saturating_sub(last_flush.elapsed()).max(Duration::from_millis(1));
        match rx.recv_timeout(timeout) {
            Ok(Job::Sample { key, payload, log_time }) => {
                if failed.is_some() {
                    continue;
                }
                match writer.write_sample(&key, &payload, log_time) {
                    Ok(w) => {
                        counters.written.fetch_add(1, Ordering::Relaxed);
                        if let Written::Rejected { error } = w {
                            let n = counters.rejected.fetch_add(1, Ordering::Relaxed) + 1;
                            if n.is_power_of_two() {
                                tracing::warn!(
                                    key,
                                    total = n,
                                    "MCAP log: undecodable sample written raw: {error}"
                                );
                            }
                        }
                    }
                    Err(e) => {
                        tracing::error!("MCAP log: {e}; no further samples are written");
                        failed = Some(e);
                    }
                }
            }
            Ok(Job::Finish) | Err(RecvTimeoutError::Disconnected) => break,
            Err(RecvTimeoutError::Timeout) => {}
        }
        if failed.is_none() && last_flush.elapsed() >= flush_every {
            if let Err(e) = writer.flush() {
                tracing::error!("MCAP log: {e}; no further samples are written");
                failed = Some(e);
            }
            last_flush = Instant::now();
        }
    }
    if let Some(e) = failed {
        return Err(e);
    }
    let s = counters.stats();
    let mut extra = BTreeMap::new();
    extra.insert("keys".to_string(), keys);
    extra.insert("received".to_string(), s.received.to_string());
    extra.insert("dropped".to_string(), s.dropped.to_string());
    writer.finish_inner(&extra)
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_protocol::*;
    use mcap::MessageStream;

    fn episode(agent: &str, episode_id: u64, seq: u64, stamp_ns: u64) -> Envelope {
        let mut h = Header::new(agent, seq);
        h.stamp_ns = stamp_ns;
        Envelope::new(
            h,
            Body::EpisodeSummary(EpisodeSummary {
                agent_id: agent.into(),
                episode_id,
                method: Method::EuKgrl,
                episode_return: -1.5 + episode_id as f64,
                success: episode_id % 2 == 1,
                success_source: SuccessSource::Automatic,
                action_cost: -0.5,
                obstacle_cost: 0.0,
                force_cost: 0.0,
                terminal_reward: 0.0,
                length: 300,
                truncated: false,
                target_estimate: vec![0.5, 0.1],
                true_target: None,
                policy_version: episode_id,
                restricted_zone_entries: 0,
                null_space_fallback: false,
                rng_word_pos: 0,
            }),
        )
    }

    fn ack(seq: u64, stamp_ns: u64, progress: bool) -> Envelope {
        let mut h = Header::new("learner", seq);
        h.stamp_ns = stamp_ns;
        let body = if progress {
            Body::TrainingProgress(TrainingProgress {
                agent_id: "a0".into(),
                stream: 1,
                trained_through: 8,
                policy_version: 1,
            })
        } else {
            Body::TransitionAck(TransitionAck {
                agent_id: "a0".into(),
                stream: 1,
                next_expected: 8,
                durable_through: 0,
            })
        };
        Envelope::new(h, body)
    }

    struct Read {
        topic: String,
        schema: String,
        schema_encoding: String,
        schema_data: Vec<u8>,
        encoding: String,
        meta: BTreeMap<String, String>,
        sequence: u32,
        log_time: u64,
        publish_time: u64,
        data: Vec<u8>,
    }

    fn read_all(bytes: &[u8]) -> Vec<Read> {
        MessageStream::new(bytes)
            .unwrap()
            .map(|m| {
                let m = m.unwrap();
                let s = m.channel.schema.as_ref().unwrap();
                Read {
                    topic: m.channel.topic.clone(),
                    schema: s.name.clone(),
                    schema_encoding: s.encoding.clone(),
                    schema_data: s.data.to_vec(),
                    encoding: m.channel.message_encoding.clone(),
                    meta: m.channel.metadata.clone(),
                    sequence: m.sequence,
                    log_time: m.log_time,
                    publish_time: m.publish_time,
                    data: m.data.to_vec(),
                }
            })
            .collect()
    }

    #[test]
    fn mcap_writer_round_trips_payloads_schemas_sequences_and_rejects() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("log.mcap");
        let mut w = McapLogWriter::create(&path, "test-proc", Some("lab")).unwrap();
        assert!(part_path(&path).is_file() && !path.exists(), "written to PATH.part until finished");
        let e0 = episode("a0", 0, 7, 1_000);
        let e1 = episode("a0", 1, (1 << 32) + 9, 2_000); // seq truncated to its low 32 bits
        let a0 = ack(3, 3_000, false);
        let p0 = ack(4, 4_000, true);
        let sent = [
            ("lab/agent/a0/episodes", encode(&e0).unwrap(), 10),
            ("lab/agent/a0/ack", encode(&a0).unwrap(), 11),
            ("lab/agent/a0/ack", encode(&p0).unwrap(), 12),
            ("lab/agent/a0/episodes", encode(&e1).unwrap(), 13),
            ("lab/agent/a0/episodes", vec![PROTOCOL_VERSION as u8, 1, 2, 3], 14), // this version, then garbage
            ("lab/agent/a0/episodes", vec![], 15),
        ];
        let mut outcomes = Vec::new();
        for (k, p, t) in &sent {
            outcomes.push(w.write_sample(k, p, *t).unwrap());
        }
        assert_eq!(outcomes[0], Written::Message { kind: "EpisodeSummary" });
        assert_eq!(outcomes[2], Written::Message { kind: "TrainingProgress" });
        assert!(
            matches!(&outcomes[4], Written::Rejected { error } if error.starts_with("malformed message"))
        );
        assert!(matches!(&outcomes[5], Written::Rejected { error } if error.contains("no version field")));
        assert_eq!((w.written(), w.rejected()), (6, 2));
        let done = w.finish(&BTreeMap::new()).unwrap();
        assert_eq!(done, path);
        assert!(path.is_file() && !part_path(&path).exists(), "renamed on finish");

        let bytes = std::fs::read(&path).unwrap();
        let got = read_all(&bytes);
        assert_eq!(got.len(), sent.len());
        for (g, (k, p, t)) in got.iter().zip(&sent) {
            assert_eq!(&g.topic, k);
            assert_eq!(&g.data, p, "payload byte-identical");
            assert_eq!(g.log_time, *t);
            assert_eq!(g.encoding, "postcard");
            assert_eq!(g.schema_encoding, "kgrl-postcard");
            assert_eq!(g.schema_data, PROTOCOL_VERSION.to_string().as_bytes());
            assert_eq!(g.meta["process"], "test-proc");
            assert_eq!(g.meta["protocol_version"], PROTOCOL_VERSION.to_string());
            assert_eq!(g.meta["prefix"], "lab");
        }
        let names: Vec<&str> = got.iter().map(|g| g.schema.as_str()).collect();
        assert_eq!(
            names,
            [
                "kgrl_protocol/EpisodeSummary",
                "kgrl_protocol/TransitionAck",
                "kgrl_protocol/TrainingProgress",
                "kgrl_protocol/EpisodeSummary",
                "kgrl_protocol/Rejected",
                "kgrl_protocol/Rejected",
            ]
        );
        assert_eq!(got.iter().map(|g| g.sequence).collect::<Vec<_>>(), [7, 3, 4, 9, 1, 2]);
        assert_eq!(
            got.iter().map(|g| g.publish_time).collect::<Vec<_>>(),
            [1_000, 3_000, 4_000, 2_000, 14, 15]
        );
        assert!(got[4].meta["error"].starts_with("malformed message"), "{:?}", got[4].meta);
        assert!(!got[0].meta.contains_key("error"));

        // The summary: two channels on the ack key (one per kind), four topics' worth of channels.
        let summary = mcap::Summary::read(&bytes).unwrap().expect("a summary section");
        let stats = summary.stats.unwrap();
        assert_eq!(stats.message_count, 6);
        assert_eq!(stats.channel_count, 5, "episodes, ack×2, rejected×2 (two error texts)");
        let meta = summary.metadata_indexes.iter().find(|m| m.name == RECORDER_METADATA).unwrap();
        let meta = mcap::read::metadata(&bytes, meta).unwrap();
        assert_eq!(meta.metadata["written"], "6");
        assert_eq!(meta.metadata["rejected"], "2");
    }

    #[test]
    fn a_part_file_is_readable_up_to_the_last_flushed_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("crash.mcap");
        let mut w = McapLogWriter::create(&path, "p", None).unwrap();
        for i in 0..5 {
            w.write_sample("k/agent/a0/episodes", &encode(&episode("a0", i, i, i)).unwrap(), i).unwrap();
        }
        w.flush().unwrap();
        // Unflushed: in memory only, as if the process died now.
        w.write_sample("k/agent/a0/episodes", &encode(&episode("a0", 9, 9, 9)).unwrap(), 9).unwrap();
        let bytes = std::fs::read(part_path(&path)).unwrap();
        let opts = mcap::read::Options::IgnoreEndMagic.into();
        let got: Vec<_> =
            mcap::MessageStream::new_with_options(&bytes, opts).unwrap().map(|m| m.unwrap()).collect();
        assert_eq!(got.iter().map(|m| m.sequence).collect::<Vec<_>>(), [0, 1, 2, 3, 4]);
        drop(w);
        assert!(path.is_file(), "drop finishes and renames");
        assert_eq!(read_all(&std::fs::read(&path).unwrap()).len(), 6);
    }

    #[test]
    fn the_recorder_writes_what_a_zenoh_session_carries() {
        let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("rec.mcap");
        let opts = RecorderOptions { prefix: Some("rt".into()), ..Default::default() };
        let rec = McapRecorder::start_with(&session, &path, "tester", &["rt/**".to_string()], opts).unwrap();
        let msgs: Vec<Vec<u8>> =
            (0..20).map(|i| encode(&episode("a0", i, i + 1, 100 + i)).unwrap()).collect();
        for m in &msgs {
            session.put("rt/agent/a0/episodes", m.clone()).wait().unwrap();
        }
        session.put("rt/agent/a0/state", vec![0xff, 0xff, 0xff]).wait().unwrap();
        session.put("other/agent/a0/episodes", msgs[0].clone()).wait().unwrap();
        let deadline = Instant::now() + Duration::from_secs(10);
        while rec.stats().written < 21 {
            assert!(Instant::now() < deadline, "recorder stats {:?}", rec.stats());
            std::thread::sleep(Duration::from_millis(5));
        }
        let stats = rec.finish().unwrap();
        assert_eq!(stats, RecorderStats { received: 21, dropped: 0, written: 21, rejected: 1 });
        let got = read_all(&std::fs::read(&path).unwrap());
        let episodes: Vec<&Read> =
            got.iter().filter(|g| g.schema == "kgrl_protocol/EpisodeSummary").collect();
        assert_eq!(episodes.iter().map(|g| g.data.clone()).collect::<Vec<_>>(), msgs);
        assert_eq!(episodes.iter().map(|g| g.sequence).collect::<Vec<_>>(), (1..=20).collect::<Vec<u32>>());
        assert_eq!(
            episodes.iter().map(|g| g.publish_time).collect::<Vec<_>>(),
            (100..120).collect::<Vec<u64>>()
        );
        assert!(episodes.iter().all(|g| g.topic == "rt/agent/a0/episodes" && g.meta["process"] == "tester"));
        let rejected: Vec<&Read> = got.iter().filter(|g| g.schema == "kgrl_protocol/Rejected").collect();
        assert_eq!(rejected.len(), 1);
        assert_eq!(rejected[0].topic, "rt/agent/a0/state");
        assert_eq!(rejected[0].data, [0xff, 0xff, 0xff]);
        assert!(!got.iter().any(|g| g.topic.starts_with("other/")), "only the recorded keys");
    }

    #[test]
    fn a_full_queue_drops_and_counts_instead_of_blocking() {
        let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("q.mcap");
        let opts = RecorderOptions { queue_capacity: 1, ..Default::default() };
        let rec = McapRecorder::start_with(&session, &path, "t", &["q/**".to_string()], opts).unwrap();
        let payload = encode(&episode("a0", 0, 0, 0)).unwrap();
        let n = 2000u64;
        for _ in 0..n {
            session.put("q/agent/a0/episodes", payload.clone()).wait().unwrap();
        }
        let deadline = Instant::now() + Duration::from_secs(10);
        while rec.stats().received < n {
            assert!(Instant::now() < deadline, "{:?}", rec.stats());
            std::thread::sleep(Duration::from_millis(5));
        }
        let s = rec.finish().unwrap();
        assert_eq!(s.received, n);
        assert_eq!(s.written + s.dropped, n, "{s:?}");
        let got = read_all(&std::fs::read(&path).unwrap());
        assert_eq!(got.len() as u64, s.written);
    }

    #[test]
    fn a_missing_folder_is_named() {
        let err = McapLogWriter::create(Path::new("/nonexistent/dir/x.mcap"), "p", None).err().unwrap();
        assert!(err.to_string().contains("/nonexistent/dir/x.mcap.part"), "{err}");
        let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            McapRecorder::start(&session, dir.path().join("x"), "p", &[]),
            Err(McapLogError::NoKeys)
        ));
    }
}
