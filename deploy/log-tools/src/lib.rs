//! # kgrl-log-tools
//!
//! `kgrl log` and `resim`: reading the MCAP logs that [`kgrl_log::recorder`] writes (with the
//! `mcap` crate, which is why this is a crate of its own: the processes that only write logs,
//! the robot agent among them, do not link it).
//!
//! * [`list`] — the channels: key, kind, count, first / last time, rate;
//! * [`summarize`] — episodes per agent (from `EpisodeSummary`), policy versions seen
//!   (`PolicyWeights`, `TrainingProgress`), gaps in the per-sender sequence numbers, rejected
//!   messages by error, time span, the recorder's own counts;
//! * [`filter`] — a new MCAP with the messages of some keys / one kind / a time window;
//! * [`replay`] — re-publishes every message onto Zenoh with its original relative timing (or
//!   faster), optionally under another key prefix; payloads are unchanged.
//!
//! A file that ends early (a `.part` left by a crashed recorder, a copy cut short) or is damaged
//! part-way is read up to the last complete chunk: every command works on what was readable and
//! says what was not ([`ScanEnd::problem`]); only a file that is not MCAP at all is an error.
//!
//! ## Sequence numbers
//!
//! The header's `seq` is per sender, but a sender may share one counter between several keys
//! (an agent numbers all its streams with one counter; the learner numbers acks and training
//! progress of every agent with one) or keep one per key (learner metrics). [`summarize`]
//! therefore groups, per sender, the channels whose sequence numbers interleave into one stream
//! (a channel joins the stream it fills best, never one it overlaps) and counts the numbers
//! missing inside each stream. `PolicyWeights` is left out: its `seq` is the policy version and
//! the learner publishes latest-only, so skipped versions are expected (reported as
//! `versions_skipped`). Numbers before the first one seen are not counted (a recorder that
//! started late).

use std::collections::{BTreeMap, BTreeSet, HashMap, HashSet};
use std::fmt;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::{Duration, Instant};

use kgrl_protocol::{decode, Body, KeySpace};
use mcap::records::{Metadata, Record};
use mcap::sans_io::{LinearReadEvent, LinearReader, LinearReaderOptions};
use serde::Serialize;
use thiserror::Error;
use zenoh::Wait;

use kgrl_log::mcap_writer::{McapWriteError, McapWriter, MessageHeader};
use kgrl_log::recorder::{
    McapLogError, PartFile, RecorderOptions, RECORDER_METADATA, REJECTED_KIND, SCHEMA_PREFIX,
};

/// Why a log could not be read, filtered or replayed.
#[derive(Debug, Error)]
pub enum LogError {
    #[error("reading {path}: {source}")]
    Read {
        path: PathBuf,
        #[source]
        source: std::io::Error,
    },
    #[error("{path} is empty (0 bytes), not an MCAP file")]
    Empty { path: PathBuf },
    #[error("{path} is not an MCAP file (it does not start with the MCAP magic bytes)")]
    NotMcap { path: PathBuf },
    #[error(
        "--key `{glob}` is not a valid key expression: {reason} (`*` matches one chunk, `**` any number, e.g. `kgrl/agent/*/episodes`)"
    )]
    BadKey { glob: String, reason: String },
    #[error("--kind `{kind}`: no channel of that kind in {path}; kinds present: {present}")]
    UnknownKind { kind: String, path: PathBuf, present: String },
    #[error("{0}")]
    BadTime(String),
    #[error("--speed must be a positive, finite number, got {0}")]
    BadSpeed(f64),
    #[error("{flag} `{prefix}`: {reason}")]
    BadPrefix { flag: &'static str, prefix: String, reason: String },
    #[error("key `{key}` is not under the prefix `{prefix}`; give the prefix to replace with --from-prefix")]
    NotUnderPrefix { key: String, prefix: String },
    #[error("{path} does not record its key prefix{found}; give the prefix to replace with --from-prefix")]
    NoPrefix { path: PathBuf, found: String },
    #[error("--out {0} is the input file")]
    SameFile(PathBuf),
    #[error(transparent)]
    Write(#[from] McapLogError),
    #[error("zenoh: {0}")]
    Zenoh(String),
}

// ------------------------------------------------------------------------------------------------
// Reading
// ------------------------------------------------------------------------------------------------

/// A channel of a log.
#[derive(Debug, Clone, PartialEq)]
pub struct ChannelInfo {
    pub id: u16,
    /// The Zenoh key (MCAP topic).
    pub key: String,
    /// The schema name, e.g. `kgrl_protocol/EpisodeSummary` (empty: no schema).
    pub schema: String,
    /// The kind: the schema name without `kgrl_protocol/` (`EpisodeSummary`, `Rejected`, …).
    pub kind: String,
    pub schema_id: u16,
    pub schema_encoding: String,
    pub schema_data: Vec<u8>,
    pub message_encoding: String,
    pub metadata: BTreeMap<String, String>,
}

/// One message as [`LogFile::scan`] hands it over.
#[derive(Debug)]
pub struct LogMessage<'a> {
    pub channel: &'a Arc<ChannelInfo>,
    pub sequence: u32,
    pub log_time: u64,
    pub publish_time: u64,
    pub data: &'a [u8],
}

/// How a scan ended.
#[derive(Debug, Clone, Default)]
pub struct ScanEnd {
    /// Messages read.
    pub messages: u64,
    /// The data section ended properly (a finished file).
    pub complete: bool,
    /// What could not be read, when the file ends early or is damaged.
    pub problem: Option<String>,
    /// The metadata records read (`kgrl.recorder`, …).
    pub metadata: Vec<Metadata>,
}

/// An MCAP file in memory.
pub struct LogFile {
    pub path: PathBuf,
    bytes: Vec<u8>,
}

impl LogFile {
    /// Reads `path`; an error names a missing, empty or non-MCAP file.
    pub fn open(path: &Path) -> Result<Self, LogError> {
        let bytes =
            std::fs::read(path).map_err(|source| LogError::Read { path: path.to_path_buf(), source })?;
        Self::from_bytes(path, bytes)
    }

    /// A log from bytes (`path` names it in messages).
    pub fn from_bytes(path: &Path, bytes: Vec<u8>) -> Result<Self, LogError> {
        if bytes.is_empty() {
            return Err(LogError::Empty { path: path.to_path_buf() });
        }
        if !bytes.starts_with(mcap::MAGIC) {
            return Err(LogError::NotMcap { path: path.to_path_buf() });
        }
        Ok(Self { path: path.to_path_buf(), bytes })
    }

    /// Reads the data section in file order, calling `on` for each message, up to the end of the
    /// data section or the first thing that cannot be read.
    pub fn scan(&self, mut on: impl FnMut(&LogMessage<'_>)) -> ScanEnd {
        let mut end = ScanEnd::default();
        let mut schemas: HashMap<u16, (String, String, Vec<u8>)> = HashMap::new();
        let mut channels: HashMap<u16, Arc<ChannelInfo>> = HashMap::new();
        // Chunk CRCs are checked before any record of a chunk is handed out, so a damaged or
        // cut chunk yields nothing; a missing end magic (a `.part`) is not an error by itself.
        let mut reader = LinearReader::new_with_options(
            LinearReaderOptions::default()
                .with_skip_end_magic(true)
                .with_prevalidate_chunk_crcs(true)
                .with_record_length_limit(self.bytes.len()),
        );
        let mut rest: &[u8] = &self.bytes;
        while let Some(event) = reader.next_event() {
            let record = match event {
                Ok(LinearReadEvent::ReadRequest(need)) => {
                    let n = need.min(rest.len());
                    reader.insert(n).copy_from_slice(&rest[..n]);
                    reader.notify_read(n);
                    rest = &rest[n..];
                    continue;
                }
                Ok(LinearReadEvent::Record { data, opcode }) => mcap::parse_record(opcode, data),
                Err(e) => Err(e),
            };
            let record = match record {
                Ok(r) => r,
                Err(e) => {
                    end.problem = Some(format!(
                        "unreadable after {} message(s): {} (the file was cut short or is damaged; \
                         what came before is used)",
                        end.messages,
                        mcap_error_text(&e)
                    ));
                    return end;
                }
            };
            match record {
                Record::Schema { header, data } => {
                    schemas.insert(header.id, (header.name, header.encoding, data.into_owned()));
                }
                Record::Channel(c) => {
                    let (schema, schema_encoding, schema_data) =
                        schemas.get(&c.schema_id).cloned().unwrap_or_default();
                    let kind = schema.strip_prefix(SCHEMA_PREFIX).unwrap_or(&schema).to_string();
                    channels.insert(
                        c.id,
                        Arc::new(ChannelInfo {
                            id: c.id,
                            key: c.topic,
                            schema,
                            kind,
                            schema_id: c.schema_id,
                            schema_encoding,
                            schema_data,
                            message_encoding: c.message_encoding,
                            metadata: c.metadata,
                        }),
                    );
                }
                Record::Message { header, data } => {
                    let Some(channel) = channels.get(&header.channel_id) else {
                        end.problem = Some(format!(
                            "message {} refers to channel {}, which was not declared before it",
                            end.messages + 1,
                            header.channel_id
                        ));
                        return end;
                    };
                    on(&LogMessage {
                        channel,
                        sequence: header.sequence,
                        log_time: header.log_time,
                        publish_time: header.publish_time,
                        data: &data,
                    });
                    end.messages += 1;
                }
                Record::Metadata(m) => end.metadata.push(m),
                Record::DataEnd(_) => {
                    end.complete = true;
                    return end;
                }
                _ => {}
            }
        }
        end.problem = Some(
            "the file ends before its data-end record: it was not finished (the `.part` of a recorder \
             that crashed or is still running?); everything up to its last complete chunk is used"
                .to_string(),
        );
        end
    }
}

fn mcap_error_text(e: &mcap::McapError) -> String {
    let mut s = e.to_string();
    let mut src = std::error::Error::source(e);
    while let Some(inner) = src {
        s.push_str(": ");
        s.push_str(&inner.to_string());
        src = inner.source();
    }
    s
}

fn secs(ns: u64, since: u64) -> f64 {
    ns.saturating_sub(since) as f64 * 1e-9
}

// ------------------------------------------------------------------------------------------------
// list
// ------------------------------------------------------------------------------------------------

/// One (key, kind) of a log.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct ChannelStats {
    pub key: String,
    pub kind: String,
    pub count: u64,
    pub bytes: u64,
    /// First / last receive time, ns since the UNIX epoch.
    pub first_ns: u64,
    pub last_ns: u64,
    /// The same, s since the log's first message.
    pub first_s: f64,
    pub last_s: f64,
    /// Messages per second between the first and the last (`None`: fewer than two).
    pub rate_hz: Option<f64>,
}

/// `kgrl log list`.
#[derive(Debug, Clone, Serialize)]
pub struct Listing {
    pub file: PathBuf,
    pub complete: bool,
    pub problem: Option<String>,
    pub messages: u64,
    pub start_ns: u64,
    pub end_ns: u64,
    pub channels: Vec<ChannelStats>,
}

/// The channels of `file`, grouped by (key, kind), sorted by key.
pub fn list(file: &LogFile) -> Listing {
    let mut per: BTreeMap<(String, String), ChannelStats> = BTreeMap::new();
    let (mut start, mut stop) = (u64::MAX, 0u64);
    let end = file.scan(|m| {
        start = start.min(m.log_time);
        stop = stop.max(m.log_time);
        let c = per.entry((m.channel.key.clone(), m.channel.kind.clone())).or_insert_with(|| ChannelStats {
            key: m.channel.key.clone(),
            kind: m.channel.kind.clone(),
            count: 0,
            bytes: 0,
            first_ns: m.log_time,
            last_ns: m.log_time,
            first_s: 0.0,
            last_s: 0.0,
            rate_hz: None,
        });
        c.count += 1;
        c.bytes += m.data.len() as u64;
        c.first_ns = c.first_ns.min(m.log_time);
        c.last_ns = c.last_ns.max(m.log_time);
    });
    if start == u64::MAX {
        start = 0;
    }
    let channels = per
        .into_values()
        .map(|mut c| {
            c.first_s = secs(c.first_ns, start);
            c.last_s = secs(c.last_ns, start);
            let span = secs(c.last_ns, c.first_ns);
            c.rate_hz = (c.count >= 2 && span > 0.0).then(|| (c.count - 1) as f64 / span);
            c
        })
        .collect();
    Listing {
        file: file.path.clone(),
        complete: end.complete,
        problem: end.problem,
        messages: end.messages,
        start_ns: start,
        end_ns: stop,
        channels,
    }
}

impl fmt::Display for Listing {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} message(s), {} channel(s), {:.3} s{}",
            self.file.display(),
            self.messages,
            self.channels.len(),
            secs(self.end_ns, self.start_ns),
            if self.complete { "" } else { " (incomplete)" }
        )?;
        let w = self.channels.iter().map(|c| c.key.len()).max().unwrap_or(3).max(3);
        writeln!(
            f,
            "{:<w$}  {:<20} {:>8} {:>12} {:>10} {:>10} {:>10}",
            "key", "kind", "count", "bytes", "first_s", "last_s", "rate_hz"
        )?;
        for c in &self.channels {
            let rate = c.rate_hz.map(|r| format!("{r:.2}")).unwrap_or_else(|| "-".into());
            writeln!(
                f,
                "{:<w$}  {:<20} {:>8} {:>12} {:>10.3} {:>10.3} {:>10}",
                c.key, c.kind, c.count, c.bytes, c.first_s, c.last_s, rate
            )?;
        }
        if let Some(p) = &self.problem {
            writeln!(f, "warning: {}: {p}", self.file.display())?;
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// summary
// ------------------------------------------------------------------------------------------------

/// Episodes of one agent (from its `EpisodeSummary` messages; a re-published summary of an
/// episode, e.g. an operator's label, replaces the earlier one).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct AgentEpisodes {
    /// Distinct episodes.
    pub episodes: u64,
    /// `EpisodeSummary` messages (re-published ones included).
    pub summaries: u64,
    pub successes: u64,
    pub success_rate: f64,
    pub mean_return: f64,
    pub min_return: f64,
    pub max_return: f64,
    pub first_episode: u64,
    pub last_episode: u64,
    pub last_return: f64,
    /// Policy versions the episodes acted with (first, last).
    pub policy_versions: [u64; 2],
}

/// Policy versions seen.
#[derive(Debug, Clone, Default, Serialize, PartialEq)]
pub struct PolicySeen {
    /// `PolicyWeights` messages.
    pub weights_messages: u64,
    pub weights_versions: u64,
    pub first_version: Option<u64>,
    pub last_version: Option<u64>,
    /// Versions between the first and the last that were never seen (the learner publishes
    /// latest-only, so these are expected when it trains faster than it publishes).
    pub versions_skipped: u64,
    /// `TrainingProgress` messages and the newest `policy_version` they announced.
    pub training_progress_messages: u64,
    pub training_progress_max_version: Option<u64>,
}

/// One sequence-number stream of a sender (see the module docs).
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct SequenceStream {
    pub sender: String,
    /// The channels it runs over, as `key (kind)`.
    pub channels: Vec<String>,
    pub received: u64,
    pub first: u64,
    pub last: u64,
    /// Numbers missing between the first and the last.
    pub missing: u64,
    /// The same number received more than once.
    pub duplicates: u64,
    /// A number lower than the one before it on the same channel.
    pub out_of_order: u64,
    /// The first missing ranges, inclusive.
    pub gaps: Vec<[u64; 2]>,
}

/// `kgrl log summary`.
#[derive(Debug, Clone, Serialize)]
pub struct LogSummary {
    pub file: PathBuf,
    pub complete: bool,
    pub problem: Option<String>,
    pub messages: u64,
    pub channels: usize,
    pub start_ns: u64,
    pub end_ns: u64,
    pub duration_s: f64,
    /// Recording processes (channel metadata `process`).
    pub processes: Vec<String>,
    pub episodes: BTreeMap<String, AgentEpisodes>,
    pub policy: PolicySeen,
    pub sequences: Vec<SequenceStream>,
    /// Sum of [`SequenceStream::missing`].
    pub sequence_gaps: u64,
    /// Messages the recorder could not decode, by error text.
    pub rejected: BTreeMap<String, u64>,
    pub rejected_total: u64,
    /// Messages on typed channels that this build cannot decode (e.g. another protocol
    /// version), by error.
    pub undecodable: BTreeMap<String, u64>,
    /// The recorder's `kgrl.recorder` metadata (`received`, `dropped`, …; absent in a `.part`).
    pub recorder: Option<BTreeMap<String, String>>,
}

const MAX_GAPS_LISTED: usize = 20;

/// Everything `kgrl log summary` reports.
pub fn summarize(file: &LogFile) -> LogSummary {
    struct Ep {
        success: bool,
        ret: f64,
        version: u64,
    }
    let mut episodes: BTreeMap<String, (u64, BTreeMap<u64, Ep>)> = BTreeMap::new();
    let mut policy = PolicySeen::default();
    let mut versions = BTreeSet::new();
    // (sender, channel label) → seqs in arrival order.
    let mut seqs: BTreeMap<String, BTreeMap<String, Vec<u64>>> = BTreeMap::new();
    let mut rejected: BTreeMap<String, u64> = BTreeMap::new();
    let mut undecodable: BTreeMap<String, u64> = BTreeMap::new();
    let mut processes = BTreeSet::new();
    let mut channel_ids = HashSet::new();
    let (mut start, mut stop) = (u64::MAX, 0u64);
    let end = file.scan(|m| {
        start = start.min(m.log_time);
        stop = stop.max(m.log_time);
        if channel_ids.insert(m.channel.id) {
            if let Some(p) = m.channel.metadata.get("process") {
                processes.insert(p.clone());
            }
        }
        if m.channel.kind == REJECTED_KIND {
            let e = m.channel.metadata.get("error").cloned().unwrap_or_else(|| "(no error recorded)".into());
            *rejected.entry(e).or_default() += 1;
            return;
        }
        let env = match decode(m.data) {
            Ok(env) => env,
            Err(e) => {
                *undecodable.entry(e.to_string()).or_default() += 1;
                return;
            }
        };
        match &env.body {
            Body::EpisodeSummary(e) => {
                let a = episodes.entry(e.agent_id.clone()).or_default();
                a.0 += 1;
                a.1.insert(
                    e.episode_id,
                    Ep { success: e.success, ret: e.episode_return, version: e.policy_version },
                );
            }
            Body::PolicyWeights(w) => {
                policy.weights_messages += 1;
                versions.insert(w.version);
            }
            Body::TrainingProgress(p) => {
                policy.training_progress_messages += 1;
                policy.training_progress_max_version =
                    Some(policy.training_progress_max_version.unwrap_or(0).max(p.policy_version));
            }
            _ => {}
        }
        if !matches!(env.body, Body::PolicyWeights(_)) {
            let label = format!("{} ({})", m.channel.key, m.channel.kind);
            seqs.entry(env.header.sender.clone()).or_default().entry(label).or_default().push(env.header.seq);
        }
    });
    if start == u64::MAX {
        start = 0;
    }
    policy.weights_versions = versions.len() as u64;
    policy.first_version = versions.first().copied();
    policy.last_version = versions.last().copied();
    if let (Some(a), Some(b)) = (policy.first_version, policy.last_version) {
        policy.versions_skipped = (b - a + 1) - versions.len() as u64;
    }
    let episodes = episodes
        .into_iter()
        .map(|(agent, (summaries, eps))| {
            let n = eps.len() as u64;
            let rets: Vec<f64> = eps.values().map(|e| e.ret).collect();
            let successes = eps.values().filter(|e| e.success).count() as u64;
            let (first, last) = (eps.first_key_value().unwrap(), eps.last_key_value().unwrap());
            let a = AgentEpisodes {
                episodes: n,
                summaries,
                successes,
                success_rate: successes as f64 / n as f64,
                mean_return: rets.iter().sum::<f64>() / n as f64,
                min_return: rets.iter().copied().fold(f64::INFINITY, f64::min),
                max_return: rets.iter().copied().fold(f64::NEG_INFINITY, f64::max),
                first_episode: *first.0,
                last_episode: *last.0,
                last_return: last.1.ret,
                policy_versions: [first.1.version, last.1.version],
            };
            (agent, a)
        })
        .collect();
    let mut sequences = Vec::new();
    for (sender, channels) in seqs {
        sequences.extend(sequence_streams(&sender, channels));
    }
    let recorder =
        end.metadata.iter().rev().find(|m| m.name == RECORDER_METADATA).map(|m| m.metadata.clone());
    LogSummary {
        file: file.path.clone(),
        complete: end.complete,
        problem: end.problem,
        messages: end.messages,
        channels: channel_ids.len(),
        start_ns: start,
        end_ns: stop,
        duration_s: secs(stop, start),
        processes: processes.into_iter().collect(),
        episodes,
        policy,
        sequence_gaps: sequences.iter().map(|s| s.missing).sum(),
        sequences,
        rejected_total: rejected.values().sum(),
        rejected,
        undecodable,
        recorder,
    }
}

/// Numbers missing inside a set (between its first and last).
fn missing_in(set: &BTreeSet<u64>) -> u64 {
    match (set.first(), set.last()) {
        (Some(a), Some(b)) => (b - a + 1) - set.len() as u64,
        _ => 0,
    }
}

/// Groups one sender's channels into sequence streams (module docs): largest channels first,
/// each joins the disjoint stream whose missing count it lowers most, or starts its own when
/// that is no worse.
pub fn sequence_streams(sender: &str, channels: BTreeMap<String, Vec<u64>>) -> Vec<SequenceStream> {
    struct Group {
        set: BTreeSet<u64>,
        channels: Vec<String>,
        received: u64,
        duplicates: u64,
        out_of_order: u64,
    }
    let mut chans: Vec<(String, Vec<u64>)> = channels.into_iter().collect();
    chans.sort_by(|a, b| b.1.len().cmp(&a.1.len()).then(a.0.cmp(&b.0)));
    let mut groups: Vec<Group> = Vec::new();
    for (label, list) in chans {
        let mut set = BTreeSet::new();
        let (mut duplicates, mut out_of_order) = (0, 0);
        for (i, &s) in list.iter().enumerate() {
            if !set.insert(s) {
                duplicates += 1;
            }
            if i > 0 && s < list[i - 1] {
                out_of_order += 1;
            }
        }
        let alone = missing_in(&set);
        let best = groups
            .iter()
            .enumerate()
            .filter(|(_, g)| g.set.is_disjoint(&set))
            .map(|(i, g)| {
                let union: BTreeSet<u64> = g.set.union(&set).copied().collect();
                (i, missing_in(&union) as i64 - missing_in(&g.set) as i64)
            })
            .min_by_key(|&(i, cost)| (cost, i));
        match best {
            Some((i, cost)) if cost <= alone as i64 => {
                let g = &mut groups[i];
                g.set.extend(set);
                g.channels.push(label);
                g.received += list.len() as u64;
                g.duplicates += duplicates;
                g.out_of_order += out_of_order;
            }
            _ => groups.push(Group {
                set,
                channels: vec![label],
                received: list.len() as u64,
                duplicates,
                out_of_order,
            }),
        }
    }
    groups
        .into_iter()
        .map(|mut g| {
            g.channels.sort();
            let mut gaps = Vec::new();
            let mut prev: Option<u64> = None;
            for &s in &g.set {
                if let Some(p) = prev {
                    if s > p + 1 && gaps.len() < MAX_GAPS_LISTED {
                        gaps.push([p + 1, s - 1]);
                    }
                }
                prev = Some(s);
            }
            SequenceStream {
                sender: sender.to_string(),
                channels: g.channels,
                received: g.received,
                first: g.set.first().copied().unwrap_or(0),
                last: g.set.last().copied().unwrap_or(0),
                missing: missing_in(&g.set),
                duplicates: g.duplicates,
                out_of_order: g.out_of_order,
                gaps,
            }
        })
        .collect()
}

impl fmt::Display for LogSummary {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(f, "file      {}{}", self.file.display(), if self.complete { "" } else { " (incomplete)" })?;
        writeln!(
            f,
            "span      {:.3} s, {} message(s) on {} channel(s), recorded by {}",
            self.duration_s,
            self.messages,
            self.channels,
            if self.processes.is_empty() { "?".to_string() } else { self.processes.join(", ") }
        )?;
        if let Some(r) = &self.recorder {
            let get = |k: &str| r.get(k).map(String::as_str).unwrap_or("?");
            writeln!(
                f,
                "recorder  received {}, written {}, rejected {}, dropped (queue full) {}",
                get("received"),
                get("written"),
                get("rejected"),
                get("dropped")
            )?;
        }
        writeln!(f, "episodes")?;
        if self.episodes.is_empty() {
            writeln!(f, "  (none)")?;
        }
        for (agent, a) in &self.episodes {
            writeln!(
                f,
                "  {agent}: {} episode(s) ({}..{}), success {}/{} ({:.2}), return mean {:.3} min {:.3} max {:.3} last {:.3}, policy v{}..v{}",
                a.episodes,
                a.first_episode,
                a.last_episode,
                a.successes,
                a.episodes,
                a.success_rate,
                a.mean_return,
                a.min_return,
                a.max_return,
                a.last_return,
                a.policy_versions[0],
                a.policy_versions[1]
            )?;
        }
        let p = &self.policy;
        match (p.first_version, p.last_version) {
            (Some(a), Some(b)) => writeln!(
                f,
                "policy    {} PolicyWeights message(s), versions {a}..{b} ({} distinct, {} skipped)",
                p.weights_messages, p.weights_versions, p.versions_skipped
            )?,
            _ => writeln!(f, "policy    no PolicyWeights")?,
        }
        if let Some(v) = p.training_progress_max_version {
            writeln!(
                f,
                "          {} TrainingProgress message(s), newest version {v}",
                p.training_progress_messages
            )?;
        }
        writeln!(f, "sequences {} missing in {} stream(s)", self.sequence_gaps, self.sequences.len())?;
        for s in &self.sequences {
            writeln!(
                f,
                "  {}: {} received, seq {}..{}, {} missing, {} duplicate(s), {} out of order: {}",
                s.sender,
                s.received,
                s.first,
                s.last,
                s.missing,
                s.duplicates,
                s.out_of_order,
                s.channels.join(", ")
            )?;
            for g in &s.gaps {
                writeln!(f, "    missing {}..{}", g[0], g[1])?;
            }
        }
        writeln!(f, "rejected  {}", self.rejected_total)?;
        for (e, n) in &self.rejected {
            writeln!(f, "  {n} × {e}")?;
        }
        if !self.undecodable.is_empty() {
            writeln!(f, "undecodable by this build")?;
            for (e, n) in &self.undecodable {
                writeln!(f, "  {n} × {e}")?;
            }
        }
        if let Some(p) = &self.problem {
            writeln!(f, "warning: {}: {p}", self.file.display())?;
        }
        Ok(())
    }
}

// ------------------------------------------------------------------------------------------------
// filter
// ------------------------------------------------------------------------------------------------

/// What `kgrl log filter` keeps (all given conditions must hold).
#[derive(Debug, Clone, Default)]
pub struct FilterSpec {
    /// A Zenoh key expression the message's key must be included in (`*`, `**`).
    pub key: Option<String>,
    /// The message kind (`EpisodeSummary`, …, `Rejected`).
    pub kind: Option<String>,
    /// Window in seconds since the log's first message, inclusive.
    pub from_s: Option<f64>,
    pub to_s: Option<f64>,
}

/// What `filter` wrote.
#[derive(Debug, Clone, Serialize)]
pub struct FilterReport {
    pub out: PathBuf,
    pub kept: u64,
    pub of: u64,
    /// The input's problem, if it was not read to its end.
    pub problem: Option<String>,
}

/// A key expression for `--key`, validated.
pub fn key_filter(glob: &str) -> Result<zenoh::key_expr::OwnedKeyExpr, LogError> {
    zenoh::key_expr::OwnedKeyExpr::try_from(glob.to_string())
        .map_err(|e| LogError::BadKey { glob: glob.to_string(), reason: e.to_string() })
}

fn check_window(from_s: Option<f64>, to_s: Option<f64>) -> Result<(), LogError> {
    for (flag, v) in [("--from-s", from_s), ("--to-s", to_s)] {
        if let Some(v) = v {
            if !v.is_finite() || v < 0.0 {
                return Err(LogError::BadTime(format!(
                    "{flag} must be a finite number of seconds ≥ 0, got {v}"
                )));
            }
        }
    }
    if let (Some(a), Some(b)) = (from_s, to_s) {
        if a > b {
            return Err(LogError::BadTime(format!("--from-s {a} is after --to-s {b}")));
        }
    }
    Ok(())
}

/// Writes the messages of `file` that `spec` keeps to `out` (channels, schemas and metadata
/// records as they were, plus a `kgrl.filter` metadata record naming the source and the filter).
pub fn filter(file: &LogFile, spec: &FilterSpec, out: &Path) -> Result<FilterReport, LogError> {
    let key = spec.key.as_deref().map(key_filter).transpose()?;
    check_window(spec.from_s, spec.to_s)?;
    if same_file(&file.path, out) {
        return Err(LogError::SameFile(out.to_path_buf()));
    }
    let mut start = None;
    let mut kinds = BTreeSet::new();
    file.scan(|m| {
        start.get_or_insert(m.log_time);
        kinds.insert(m.channel.kind.clone());
    });
    if let Some(k) = &spec.kind {
        if !kinds.contains(k) {
            let present = if kinds.is_empty() {
                "none".into()
            } else {
                kinds.into_iter().collect::<Vec<_>>().join(", ")
            };
            return Err(LogError::UnknownKind { kind: k.clone(), path: file.path.clone(), present });
        }
    }
    let start = start.unwrap_or(0);
    let mut part = PartFile::create(out, RecorderOptions::DEFAULT_CHUNK_SIZE)?;
    // Source schema / channel id → the id in the filtered file (added when first kept).
    let mut schema_ids: HashMap<u16, u16> = HashMap::new();
    let mut channel_ids: HashMap<u16, u16> = HashMap::new();
    let mut matches_key: HashMap<u16, bool> = HashMap::new();
    let (mut kept, mut failed) = (0u64, None);
    let end = file.scan(|m| {
        if failed.is_some() {
            return;
        }
        let c = m.channel;
        let key_ok = *matches_key.entry(c.id).or_insert_with(|| match &key {
            None => true,
            Some(k) => zenoh::key_expr::keyexpr::new(c.key.as_str()).is_ok_and(|key| k.includes(key)),
        });
        let t = secs(m.log_time, start);
        if !key_ok
            || spec.kind.as_ref().is_some_and(|k| *k != c.kind)
            || spec.from_s.is_some_and(|a| t < a)
            || spec.to_s.is_some_and(|b| t > b)
        {
            return;
        }
        let written = copy_channel(part.w(), c, &mut schema_ids, &mut channel_ids).and_then(|channel_id| {
            let h = MessageHeader {
                channel_id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            };
            part.w().write_message(&h, m.data)
        });
        match written {
            Ok(()) => kept += 1,
            Err(e) => failed = Some(part.mcap_err(e)),
        }
    });
    if let Some(e) = failed {
        return Err(e.into());
    }
    for meta in &end.metadata {
        part.w().write_metadata(&meta.name, &meta.metadata).map_err(|e| part.mcap_err(e))?;
    }
    let mut m = BTreeMap::new();
    m.insert("source".to_string(), file.path.display().to_string());
    m.insert("key".to_string(), spec.key.clone().unwrap_or_default());
    m.insert("kind".to_string(), spec.kind.clone().unwrap_or_default());
    m.insert("from_s".to_string(), spec.from_s.map(|v| v.to_string()).unwrap_or_default());
    m.insert("to_s".to_string(), spec.to_s.map(|v| v.to_string()).unwrap_or_default());
    m.insert("kept".to_string(), kept.to_string());
    m.insert("of".to_string(), end.messages.to_string());
    part.w().write_metadata("kgrl.filter", &m).map_err(|e| part.mcap_err(e))?;
    let out = part.finish()?;
    Ok(FilterReport { out, kept, of: end.messages, problem: end.problem })
}

fn same_file(a: &Path, b: &Path) -> bool {
    match (a.canonicalize(), b.canonicalize()) {
        (Ok(a), Ok(b)) => a == b,
        _ => a == b,
    }
}

/// The id of `c` in `w`, adding its schema and channel there on first use.
fn copy_channel<W: std::io::Write>(
    w: &mut McapWriter<W>,
    c: &ChannelInfo,
    schema_ids: &mut HashMap<u16, u16>,
    channel_ids: &mut HashMap<u16, u16>,
) -> Result<u16, McapWriteError> {
    if let Some(&id) = channel_ids.get(&c.id) {
        return Ok(id);
    }
    let schema = match (c.schema_id, schema_ids.get(&c.schema_id)) {
        (0, _) => 0,
        (_, Some(&id)) => id,
        (source, None) => {
            let id = w.add_schema(&c.schema, &c.schema_encoding, &c.schema_data)?;
            schema_ids.insert(source, id);
            id
        }
    };
    let id = w.add_channel(schema, &c.key, &c.message_encoding, &c.metadata)?;
    channel_ids.insert(c.id, id);
    Ok(id)
}

// ------------------------------------------------------------------------------------------------
// replay
// ------------------------------------------------------------------------------------------------

/// How `kgrl log replay` publishes.
#[derive(Debug, Clone)]
pub struct ReplayOptions {
    /// Playback speed (2.0: twice as fast); `None`: as fast as possible.
    pub speed: Option<f64>,
    /// Publish under this key prefix instead of the recorded one.
    pub prefix: Option<String>,
    /// The recorded prefix to replace (default: the channels' `prefix` metadata).
    pub from_prefix: Option<String>,
    /// Before publishing, wait up to this long for a subscriber to match one of the keys.
    pub wait_for_subscribers: Duration,
}

impl Default for ReplayOptions {
    fn default() -> Self {
        Self {
            speed: Some(1.0),
            prefix: None,
            from_prefix: None,
            wait_for_subscribers: Duration::from_secs(5),
        }
    }
}

/// What `replay` did.
#[derive(Debug, Clone, Serialize)]
pub struct ReplayReport {
    pub published: u64,
    pub keys: usize,
    pub elapsed_s: f64,
    /// A subscriber matched before publishing started.
    pub matched: bool,
    pub problem: Option<String>,
}

/// Checks `--speed`.
pub fn check_speed(speed: f64) -> Result<f64, LogError> {
    if speed.is_finite() && speed > 0.0 {
        Ok(speed)
    } else {
        Err(LogError::BadSpeed(speed))
    }
}

/// When each message is due, relative to the start of the replay: its receive time since the
/// first message, divided by `speed` (`None`: all at once). A clock step backwards in the log
/// never makes a message due before the one before it.
pub fn replay_schedule(log_times: &[u64], speed: Option<f64>) -> Vec<Duration> {
    let Some(speed) = speed else { return vec![Duration::ZERO; log_times.len()] };
    let first = log_times.first().copied().unwrap_or(0);
    let mut latest = Duration::ZERO;
    log_times
        .iter()
        .map(|&t| {
            let d = Duration::from_secs_f64(t.saturating_sub(first) as f64 * 1e-9 / speed);
            latest = latest.max(d);
            latest
        })
        .collect()
}

/// `key` with its leading `old` prefix replaced by `new`.
pub fn rewrite_key(key: &str, old: &str, new: &str) -> Result<String, LogError> {
    if key == old {
        return Ok(new.to_string());
    }
    match key.strip_prefix(old).and_then(|rest| rest.strip_prefix('/')) {
        Some(rest) => Ok(format!("{new}/{rest}")),
        None => Err(LogError::NotUnderPrefix { key: key.to_string(), prefix: old.to_string() }),
    }
}

fn check_prefix(flag: &'static str, p: &str) -> Result<(), LogError> {
    KeySpace::new(p).map(|_| ()).map_err(|e| LogError::BadPrefix {
        flag,
        prefix: p.to_string(),
        reason: e.to_string(),
    })
}

/// Re-publishes every message of `file` on `session` (see [`ReplayOptions`]).
pub fn replay(
    file: &LogFile,
    session: &zenoh::Session,
    opts: &ReplayOptions,
) -> Result<ReplayReport, LogError> {
    if let Some(s) = opts.speed {
        check_speed(s)?;
    }
    let mut keys: Vec<String> = Vec::new();
    let mut key_index: HashMap<u16, usize> = HashMap::new();
    let mut by_key: HashMap<String, usize> = HashMap::new();
    let mut recorded_prefixes = BTreeSet::new();
    let mut msgs: Vec<(usize, u64, Vec<u8>)> = Vec::new();
    let end = file.scan(|m| {
        let i = *key_index.entry(m.channel.id).or_insert_with(|| {
            if let Some(p) = m.channel.metadata.get("prefix") {
                recorded_prefixes.insert(p.clone());
            }
            *by_key.entry(m.channel.key.clone()).or_insert_with(|| {
                keys.push(m.channel.key.clone());
                keys.len() - 1
            })
        });
        msgs.push((i, m.log_time, m.data.to_vec()));
    });
    if let Some(new) = &opts.prefix {
        check_prefix("--prefix", new)?;
        let old = match &opts.from_prefix {
            Some(p) => p.clone(),
            None if recorded_prefixes.len() == 1 => recorded_prefixes.first().unwrap().clone(),
            None => {
                let found = if recorded_prefixes.is_empty() {
                    String::new()
                } else {
                    format!(
                        " unambiguously (it names {})",
                        recorded_prefixes.iter().map(|p| format!("`{p}`")).collect::<Vec<_>>().join(", ")
                    )
                };
                return Err(LogError::NoPrefix { path: file.path.clone(), found });
            }
        };
        check_prefix("--from-prefix", &old)?;
        for k in keys.iter_mut() {
            *k = rewrite_key(k, &old, new)?;
        }
    }
    let mut publishers = Vec::with_capacity(keys.len());
    for k in &keys {
        let p = session
            .declare_publisher(k.clone())
            .congestion_control(zenoh::qos::CongestionControl::Block)
            .wait()
            .map_err(|e| LogError::Zenoh(format!("declaring a publisher on `{k}`: {e}")))?;
        publishers.push(p);
    }
    let deadline = Instant::now() + opts.wait_for_subscribers;
    let matched = loop {
        let any = publishers.iter().any(|p| p.matching_status().wait().is_ok_and(|s| s.matching()));
        if any || Instant::now() >= deadline {
            break any;
        }
        std::thread::sleep(Duration::from_millis(20));
    };
    if !matched && !publishers.is_empty() {
        tracing::warn!(
            "no subscriber matched the replayed keys within {:.1} s; publishing anyway",
            opts.wait_for_subscribers.as_secs_f64()
        );
    }
    let times: Vec<u64> = msgs.iter().map(|m| m.1).collect();
    let schedule = replay_schedule(&times, opts.speed);
    let started = Instant::now();
    let mut published = 0u64;
    for ((i, _, data), due) in msgs.into_iter().zip(schedule) {
        let wait = due.saturating_sub(started.elapsed());
        if !wait.is_zero() {
            std::thread::sleep(wait);
        }
        publishers[i]
            .put(data)
            .wait()
            .map_err(|e| LogError::Zenoh(format!("publishing on `{}`: {e}", keys[i])))?;
        published += 1;
    }
    Ok(ReplayReport {
        published,
        keys: keys.len(),
        elapsed_s: started.elapsed().as_secs_f64(),
        matched,
        problem: end.problem,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use kgrl_log::recorder::{part_path, McapLogWriter};
    use kgrl_protocol::*;

    fn episode(agent: &str, episode_id: u64, seq: u64, success: bool, ret: f64) -> Vec<u8> {
        let body = Body::EpisodeSummary(EpisodeSummary {
            agent_id: agent.into(),
            episode_id,
            method: Method::EuKgrl,
            episode_return: ret,
            success,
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
        });
        let mut h = Header::new(agent, seq);
        h.stamp_ns = 1_000 * seq; // deterministic bytes
        encode(&Envelope::new(h, body)).unwrap()
    }

    fn status(agent: &str, seq: u64) -> Vec<u8> {
        let body = Body::AgentStatus(AgentStatus {
            agent_id: agent.into(),
            phase: Phase::Running,
            method: Method::EuKgrl,
            loop_rate_hz: 100.0,
            deadline_misses: 0,
            weight_version: 0,
            weight_age_s: None,
            null_space_fallback: false,
            learner_link: LinkState::Connected,
            episodes_done: 0,
            unacked_transitions: 0,
            dropped_transitions: 0,
            rejected_weights: 0,
            corrected_actions: 0,
            rejected_messages: 0,
            fault: None,
            link_errors: 0,
            last_link_error: None,
        });
        encode(&Envelope::new(Header::new(agent, seq), body)).unwrap()
    }

    fn weights(version: u64) -> Vec<u8> {
        let arch = PolicyArchitecture::unit_range(2, 2, &[3], Activation::Relu);
        let w = PolicyWeights::from_fn(version, 8 * version, arch, |_, i| i as f32 * 0.1);
        encode(&Envelope::new(Header::new("learner", version), Body::PolicyWeights(w))).unwrap()
    }

    fn metrics(seq: u64) -> Vec<u8> {
        let m = LearnerMetrics {
            updates: seq,
            transitions: seq,
            rejected: 0,
            critic_loss: 0.0,
            actor_loss: 0.0,
            ent_coef: 0.1,
            ent_coef_loss: 0.0,
            buffer_len: 0,
            buffer_capacity: 10,
            update_to_data: 1.0,
            policy_version: 0,
            updates_per_s: 0.0,
            fault: None,
        };
        encode(&Envelope::new(Header::new("learner", seq), Body::LearnerMetrics(m))).unwrap()
    }

    /// A log of a small run: agent a0 numbers its episodes and status with one counter (1..=8,
    /// seq 6 lost), the learner publishes weights 1, 2, 4 and metrics 0..3; two rejected payloads.
    fn sample_log(dir: &Path) -> PathBuf {
        let path = dir.join("run.mcap");
        let mut w = McapLogWriter::create(&path, "kgrl", Some("p")).unwrap();
        let s = 1_000_000_000u64;
        let mut t = 10 * s;
        let mut put = |w: &mut McapLogWriter, key: &str, bytes: Vec<u8>| {
            w.write_sample(key, &bytes, t).unwrap();
            t += s / 10;
        };
        put(&mut w, "p/agent/a0/status", status("a0", 1));
        put(&mut w, "p/learner/metrics", metrics(0));
        put(&mut w, "p/agent/a0/episodes", episode("a0", 0, 2, false, -3.0));
        put(&mut w, "p/learner/policy", weights(1));
        put(&mut w, "p/agent/a0/status", status("a0", 3));
        put(&mut w, "p/learner/metrics", metrics(1));
        put(&mut w, "p/agent/a0/episodes", episode("a0", 1, 4, true, 1.0));
        put(&mut w, "p/learner/policy", weights(2));
        put(&mut w, "p/agent/a0/status", status("a0", 5));
        put(&mut w, "p/agent/a0/state", vec![PROTOCOL_VERSION as u8, 0xff]);
        put(&mut w, "p/learner/metrics", metrics(2));
        put(&mut w, "p/agent/a0/episodes", episode("a0", 2, 7, true, 2.0));
        put(&mut w, "p/learner/policy", weights(4));
        put(&mut w, "p/agent/a0/status", status("a0", 8));
        put(&mut w, "p/learner/metrics", metrics(3));
        put(&mut w, "p/agent/a0/state", vec![PROTOCOL_VERSION as u8, 0xff]);
        w.finish(&BTreeMap::new()).unwrap();
        path
    }

    #[test]
    fn list_counts_channels_with_times_and_rates() {
        let dir = tempfile::tempdir().unwrap();
        let log = LogFile::open(&sample_log(dir.path())).unwrap();
        let l = list(&log);
        assert!(l.complete && l.problem.is_none());
        assert_eq!(l.messages, 16);
        let get = |k: &str| l.channels.iter().find(|c| c.key == k).unwrap();
        let ep = get("p/agent/a0/episodes");
        assert_eq!((ep.kind.as_str(), ep.count), ("EpisodeSummary", 3));
        assert!((ep.first_s - 0.2).abs() < 1e-9 && (ep.last_s - 1.1).abs() < 1e-9, "{ep:?}");
        assert!((ep.rate_hz.unwrap() - 2.0 / 0.9).abs() < 1e-9);
        assert_eq!(get("p/agent/a0/state").kind, "Rejected");
        assert_eq!(get("p/learner/policy").kind, "PolicyWeights");
        let text = l.to_string();
        assert!(text.contains("p/learner/metrics") && text.contains("LearnerMetrics"), "{text}");
    }

    #[test]
    fn summary_reports_episodes_versions_gaps_and_rejects() {
        let dir = tempfile::tempdir().unwrap();
        let s = summarize(&LogFile::open(&sample_log(dir.path())).unwrap());
        assert!(s.complete);
        assert_eq!(s.processes, ["kgrl"]);
        let a = &s.episodes["a0"];
        assert_eq!((a.episodes, a.successes, a.first_episode, a.last_episode), (3, 2, 0, 2));
        assert!((a.mean_return - 0.0).abs() < 1e-12 && a.last_return == 2.0 && a.min_return == -3.0);
        assert_eq!(s.policy.first_version, Some(1));
        assert_eq!(s.policy.last_version, Some(4));
        assert_eq!((s.policy.weights_messages, s.policy.versions_skipped), (3, 1));
        // a0: status and episodes share one counter; 6 is missing. Learner metrics: own stream.
        assert_eq!(s.sequence_gaps, 1, "{:#?}", s.sequences);
        let a0 = s.sequences.iter().find(|x| x.sender == "a0").unwrap();
        assert_eq!(a0.channels.len(), 2);
        assert_eq!((a0.first, a0.last, a0.received, a0.gaps.clone()), (1, 8, 7, vec![[6, 6]]));
        let l = s.sequences.iter().find(|x| x.sender == "learner").unwrap();
        assert_eq!((l.first, l.last, l.missing), (0, 3, 0));
        assert_eq!(s.rejected_total, 2);
        assert_eq!(s.rejected.len(), 1);
        assert!(s.rejected.keys().next().unwrap().starts_with("malformed message"), "{:?}", s.rejected);
        assert_eq!(s.recorder.as_ref().unwrap()["written"], "16");
        let text = s.to_string();
        assert!(text.contains("a0: 3 episode(s)") && text.contains("missing 6..6"), "{text}");
    }

    #[test]
    fn sequence_streams_join_interleaved_channels_and_keep_overlapping_ones_apart() {
        let ch = |v: &[(&str, Vec<u64>)]| v.iter().map(|(k, s)| (k.to_string(), s.clone())).collect();
        // The learner's ack stream over two kinds and two agents, metrics on their own.
        let s = sequence_streams(
            "learner",
            ch(&[
                ("a0 ack", vec![0, 2, 4, 6]),
                ("a0 progress", vec![7, 9]),
                ("a1 ack", vec![1, 3, 5, 8]),
                ("metrics", vec![0, 1, 2, 3]),
            ]),
        );
        assert_eq!(s.len(), 2, "{s:#?}");
        assert!(s.iter().all(|x| x.missing == 0), "{s:#?}");
        // Late-starting progress numbers (disjoint from the metrics) still go to the ack stream.
        let s = sequence_streams(
            "l",
            ch(&[("ack", vec![0, 1, 2, 4, 6]), ("progress", vec![3, 5]), ("metrics", vec![0, 1])]),
        );
        assert_eq!(s.len(), 2, "{s:#?}");
        assert_eq!(s.iter().map(|x| x.missing).sum::<u64>(), 0);
        // Duplicates and reordering are counted, not hidden.
        let s = sequence_streams("x", ch(&[("k", vec![1, 2, 2, 4, 3])]));
        assert_eq!((s[0].duplicates, s[0].out_of_order, s[0].missing), (1, 1, 0));
    }

    #[test]
    fn filter_keeps_keys_kinds_and_windows_and_names_bad_input() {
        let dir = tempfile::tempdir().unwrap();
        let log = LogFile::open(&sample_log(dir.path())).unwrap();
        let out = dir.path().join("f.mcap");
        let spec = FilterSpec { key: Some("p/agent/*/episodes".into()), ..Default::default() };
        let r = filter(&log, &spec, &out).unwrap();
        assert_eq!((r.kept, r.of), (3, 16));
        let f = LogFile::open(&out).unwrap();
        let s = summarize(&f);
        assert_eq!(s.episodes["a0"].episodes, 3);
        assert!(s.complete);
        assert_eq!(s.recorder.unwrap()["written"], "16", "metadata records are copied");
        // Exact payloads and headers survive.
        let mut a = Vec::new();
        log.scan(|m| {
            if m.channel.kind == "EpisodeSummary" {
                a.push((m.data.to_vec(), m.sequence, m.log_time, m.publish_time, m.channel.metadata.clone()))
            }
        });
        let mut b = Vec::new();
        f.scan(|m| {
            b.push((m.data.to_vec(), m.sequence, m.log_time, m.publish_time, m.channel.metadata.clone()))
        });
        assert_eq!(a, b);

        let spec = FilterSpec {
            kind: Some("PolicyWeights".into()),
            from_s: Some(0.5),
            to_s: Some(1.2),
            ..Default::default()
        };
        assert_eq!(filter(&log, &spec, &out).unwrap().kept, 1, "only v2 at 0.7 s");
        let spec = FilterSpec { key: Some("p/learner/**".into()), from_s: Some(1.0), ..Default::default() };
        assert_eq!(filter(&log, &spec, &out).unwrap().kept, 3, "v4, metrics 2 and 3");

        let bad = |spec: FilterSpec| filter(&log, &spec, &out).unwrap_err().to_string();
        let e = bad(FilterSpec { key: Some("p//x".into()), ..Default::default() });
        assert!(e.contains("--key `p//x` is not a valid key expression"), "{e}");
        let e = bad(FilterSpec { kind: Some("Episode".into()), ..Default::default() });
        assert!(e.contains("--kind `Episode`") && e.contains("EpisodeSummary, LearnerMetrics"), "{e}");
        let e = bad(FilterSpec { from_s: Some(2.0), to_s: Some(1.0), ..Default::default() });
        assert!(e.contains("--from-s 2 is after --to-s 1"), "{e}");
        let e = bad(FilterSpec { to_s: Some(f64::NAN), ..Default::default() });
        assert!(e.contains("--to-s must be"), "{e}");
        let e = filter(&log, &FilterSpec::default(), &log.path).unwrap_err().to_string();
        assert!(e.contains("is the input file"), "{e}");
    }

    #[test]
    fn missing_empty_and_foreign_files_are_named() {
        let dir = tempfile::tempdir().unwrap();
        let e = LogFile::open(&dir.path().join("nope.mcap")).err().unwrap().to_string();
        assert!(e.contains("nope.mcap") && e.contains("No such file"), "{e}");
        std::fs::write(dir.path().join("empty.mcap"), b"").unwrap();
        let e = LogFile::open(&dir.path().join("empty.mcap")).err().unwrap().to_string();
        assert!(e.contains("is empty"), "{e}");
        std::fs::write(dir.path().join("x.mcap"), b"episode,agent\n1,a0\n").unwrap();
        let e = LogFile::open(&dir.path().join("x.mcap")).err().unwrap().to_string();
        assert!(e.contains("is not an MCAP file"), "{e}");
    }

    #[test]
    fn a_truncated_log_gives_a_partial_summary_not_a_panic() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("big.mcap");
        // Small chunks: many complete chunks before any cut.
        let mut w = McapLogWriter::create(&path, "kgrl", Some("p")).unwrap();
        for i in 0..200u64 {
            w.write_sample("p/agent/a0/episodes", &episode("a0", i, i + 1, i % 2 == 0, i as f64), i).unwrap();
            if i % 10 == 9 {
                w.flush().unwrap();
            }
        }
        w.finish(&BTreeMap::new()).unwrap();
        let full = std::fs::read(&path).unwrap();
        let mut last_seen = 0;
        for cut in (9..full.len()).step_by(97) {
            let log = LogFile::from_bytes(Path::new("cut.mcap.part"), full[..cut].to_vec()).unwrap();
            let s = summarize(&log);
            let n = s.episodes.get("a0").map_or(0, |a| a.episodes);
            if s.complete {
                // Cut inside the summary section, after the data: every message is there.
                assert_eq!(n, 200, "cut at {cut} of {}", full.len());
            } else {
                let p = s.problem.clone().expect("an incomplete file says so");
                assert!(p.contains("unreadable after") || p.contains("not finished"), "{p}");
            }
            assert_eq!(n % 10, 0, "whole chunks only: {n} at cut {cut}");
            assert_eq!(s.sequence_gaps, 0, "the chunks read are whole");
            assert!(n >= last_seen, "a longer prefix reads no less");
            last_seen = n;
        }
        assert_eq!(last_seen, 200);
        // A `.part` as a crashed recorder leaves it: 10 flushed chunks read back, the rest lost.
        let path2 = dir.path().join("crash.mcap");
        let mut w = McapLogWriter::create(&path2, "kgrl", Some("p")).unwrap();
        for i in 0..105u64 {
            w.write_sample("p/agent/a0/episodes", &episode("a0", i, i + 1, true, 0.0), i).unwrap();
            if i % 10 == 9 {
                w.flush().unwrap();
            }
        }
        let part = LogFile::open(&part_path(&path2)).unwrap();
        let s = summarize(&part);
        assert_eq!(s.episodes["a0"].episodes, 100);
        assert!(s.problem.unwrap().contains("not finished"));
        assert!(s.recorder.is_none());
        std::mem::forget(w); // as if the process died: no finish, no rename
                             // A damaged byte inside episode 100's payload: the chunks before it are still read.
        let mut bad = full.clone();
        let needle = episode("a0", 100, 101, true, 100.0);
        let at =
            bad.windows(needle.len()).position(|w| w == needle.as_slice()).expect("payload stored as is");
        bad[at + needle.len() / 2] ^= 0xff;
        let s = summarize(&LogFile::from_bytes(Path::new("bad.mcap"), bad).unwrap());
        assert!(!s.complete);
        assert!(s.problem.as_deref().unwrap().contains("CRC"), "{:?}", s.problem);
        assert_eq!(s.episodes["a0"].episodes, 100, "the ten chunks before the damaged one");
    }

    #[test]
    fn replay_schedule_keeps_relative_timing() {
        let s = 1_000_000_000u64;
        let t = [5 * s, 5 * s + s / 2, 7 * s, 6 * s];
        let d = replay_schedule(&t, Some(2.0));
        assert_eq!(
            d,
            [0.0, 0.25, 1.0, 1.0].map(Duration::from_secs_f64),
            "a clock step back waits for nothing"
        );
        assert_eq!(replay_schedule(&t, None), vec![Duration::ZERO; 4]);
        assert!(
            check_speed(0.0).is_err() && check_speed(f64::INFINITY).is_err() && check_speed(-1.0).is_err()
        );
        assert_eq!(rewrite_key("a/b/agent/x", "a/b", "r").unwrap(), "r/agent/x");
        assert!(matches!(rewrite_key("ab/agent", "a", "r"), Err(LogError::NotUnderPrefix { .. })));
    }

    #[test]
    fn replay_republishes_identical_payloads_with_their_spacing() {
        let dir = tempfile::tempdir().unwrap();
        let log = LogFile::open(&sample_log(dir.path())).unwrap();
        let session = kgrl_session::ConnectArgs::default().open_blocking().unwrap();
        let got = Arc::new(std::sync::Mutex::new(Vec::new()));
        let g = got.clone();
        let _sub = session
            .declare_subscriber("new/pre/**")
            .callback(move |s| {
                g.lock().unwrap().push((
                    s.key_expr().as_str().to_string(),
                    s.payload().to_bytes().into_owned(),
                    Instant::now(),
                ))
            })
            .wait()
            .unwrap();
        // 16 messages 0.1 s apart: 1.5 s of log at speed 5 is ≥ 0.3 s.
        let opts = ReplayOptions { speed: Some(5.0), prefix: Some("new/pre".into()), ..Default::default() };
        let r = replay(&log, &session, &opts).unwrap();
        assert!(r.matched);
        assert_eq!(r.published, 16);
        assert!(r.elapsed_s >= 0.29, "{r:?}");
        let got = got.lock().unwrap();
        assert_eq!(got.len(), 16);
        let mut want = Vec::new();
        log.scan(|m| want.push((m.channel.key.replacen("p/", "new/pre/", 1), m.data.to_vec())));
        assert_eq!(got.iter().map(|(k, d, _)| (k.clone(), d.clone())).collect::<Vec<_>>(), want);
        let spacing = got[15].2 - got[0].2;
        assert!(spacing >= Duration::from_millis(290), "{spacing:?}");

        let bad = |o: ReplayOptions| replay(&log, &session, &o).unwrap_err().to_string();
        assert!(bad(ReplayOptions { speed: Some(0.0), ..Default::default() }).contains("--speed must be"));
        let e = bad(ReplayOptions { prefix: Some("a/*".into()), ..Default::default() });
        assert!(e.contains("--prefix `a/*`"), "{e}");
        let e = bad(ReplayOptions {
            prefix: Some("x".into()),
            from_prefix: Some("q".into()),
            ..Default::default()
        });
        assert!(e.contains("key `p/agent/a0/status` is not under the prefix `q`"), "{e}");
    }
}
