//! MCAP logs end to end: `kgrl run` (a real learner and a real robot agent over Zenoh) writes
//! `run.mcap` with every message under the run's prefix; `kgrl log list / summary / filter` read
//! it; `kgrl log replay` puts it back onto Zenoh, received by this test's own subscriber
//! byte-identical under a new prefix. Bad input to `kgrl log` gets errors that name the problem.
//!
//! Needs the workspace binaries (`kgrl`, `learner`, `robot-agent`), which `cargo test --workspace`
//! builds.

use std::process::{Command, Output};
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kgrl_log_tools::LogFile;
use kgrl_session::{free_loopback_port, ConnectArgs};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

/// A received or logged message: key and payload.
type Sample = (String, Vec<u8>);

fn kgrl(args: &[&str]) -> Output {
    Command::new(bin("kgrl")).args(args).env("RUST_LOG", "info,zenoh=warn").output().unwrap()
}

fn ok_json(args: &[&str]) -> serde_json::Value {
    let out = kgrl(args);
    assert!(out.status.success(), "kgrl {args:?}: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("kgrl {args:?} printed no JSON: {e}"))
}

fn fails_naming(args: &[&str], needle: &str) {
    let out = kgrl(args);
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "kgrl {args:?} succeeded");
    assert!(err.contains(needle), "kgrl {args:?}: expected `{needle}` in: {err}");
}

#[test]
fn the_main_job_logs_every_message_and_the_log_replays_onto_zenoh() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_learner_settings(tmp.path());
    let out = tmp.path().join("run");
    let episodes = 3u64;
    let status = Command::new(bin("kgrl"))
        .args([
            "run",
            "--method",
            "eu-kgrl",
            "--seed",
            "1",
            "--episodes",
            &episodes.to_string(),
            "--no-recording",
        ])
        .arg("--out")
        .arg(&out)
        .arg("--learner-settings")
        .arg(&settings)
        .env("RUST_LOG", "info,zenoh=warn")
        .status()
        .unwrap();
    assert!(status.success(), "kgrl run exited with {status}");
    let run = out.join("eu-kgrl").join("seed-1");
    let mcap = run.join("run.mcap");
    assert!(mcap.is_file(), "{} missing", mcap.display());
    assert!(!run.join("run.mcap.part").exists(), "the finished log was renamed");
    let file = mcap.to_str().unwrap();

    // list: the agent's and the learner's channels, with their kinds.
    let list = ok_json(&["log", "list", "--json", file]);
    assert_eq!(list["complete"], true, "{list:#}");
    let channels = list["channels"].as_array().unwrap();
    let count = |key: &str, kind: &str| -> u64 {
        let c = channels.iter().find(|c| c["key"] == format!("kgrl/eu-kgrl/s1/{key}") && c["kind"] == kind);
        c.unwrap_or_else(|| panic!("no channel {key} ({kind}) in {list:#}"))["count"].as_u64().unwrap()
    };
    assert_eq!(count("agent/a0/episodes", "EpisodeSummary"), episodes);
    assert!(count("agent/a0/transitions", "TransitionBatch") > 0);
    assert!(count("agent/a0/status", "AgentStatus") > 0);
    assert!(count("agent/a0/state", "AgentState") > 0);
    assert!(count("agent/a0/ack", "TransitionAck") > 0);
    assert!(count("agent/a0/ack", "TrainingProgress") > 0);
    assert!(count("learner/policy", "PolicyWeights") > 0);
    assert!(count("learner/metrics", "LearnerMetrics") > 0);
    assert!(!channels.iter().any(|c| c["kind"] == "Rejected"), "{list:#}");

    // summary: the episodes of episodes.csv, no sequence gaps, nothing rejected or dropped.
    let s = ok_json(&["log", "summary", "--json", file]);
    assert_eq!(s["complete"], true);
    let a0 = &s["episodes"]["a0"];
    assert_eq!(a0["episodes"].as_u64(), Some(episodes), "{s:#}");
    let csv = std::fs::read_to_string(run.join("episodes.csv")).unwrap();
    let csv_successes = csv.lines().skip(1).filter(|l| l.split(',').nth(3) == Some("1")).count() as u64;
    assert_eq!(a0["successes"].as_u64(), Some(csv_successes));
    assert_eq!(s["sequence_gaps"].as_u64(), Some(0), "{:#}", s["sequences"]);
    assert_eq!(s["rejected_total"].as_u64(), Some(0));
    assert_eq!(s["recorder"]["dropped"], "0");
    assert_eq!(s["processes"], serde_json::json!(["kgrl"]));
    assert!(s["policy"]["last_version"].as_u64().unwrap() >= 1);
    let text = String::from_utf8(kgrl(&["log", "summary", file]).stdout).unwrap();
    assert!(text.contains(&format!("a0: {episodes} episode(s)")), "{text}");

    // filter: the episodes alone, a valid MCAP of its own.
    let eps = tmp.path().join("episodes.mcap");
    let f =
        kgrl(&["log", "filter", file, "--key", "kgrl/*/*/agent/*/episodes", "--out", eps.to_str().unwrap()]);
    assert!(f.status.success(), "{}", String::from_utf8_lossy(&f.stderr));
    let l = ok_json(&["log", "list", "--json", eps.to_str().unwrap()]);
    assert_eq!(l["messages"].as_u64(), Some(episodes), "{l:#}");
    assert_eq!(l["channels"].as_array().unwrap().len(), 1);

    // A log cut in half: a partial summary with a warning, not a failure.
    let bytes = std::fs::read(&mcap).unwrap();
    let cut = tmp.path().join("cut.mcap.part");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).unwrap();
    let out_cut = kgrl(&["log", "summary", cut.to_str().unwrap()]);
    assert!(out_cut.status.success(), "{}", String::from_utf8_lossy(&out_cut.stderr));
    let text = String::from_utf8_lossy(&out_cut.stdout);
    assert!(text.contains("(incomplete)") && text.contains("warning:"), "{text}");

    // replay at full speed under a new prefix, into this test's subscriber.
    let port = free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let session = ConnectArgs::listening(&endpoint).open_blocking().unwrap();
    let got: Arc<Mutex<Vec<Sample>>> = Arc::default();
    let g = got.clone();
    let _sub = session
        .declare_subscriber("replayed/**")
        .callback(move |s| {
            g.lock().unwrap().push((s.key_expr().as_str().to_string(), s.payload().to_bytes().into_owned()))
        })
        .wait()
        .unwrap();
    let log = LogFile::open(&mcap).unwrap();
    let mut want = Vec::new();
    log.scan(|m| want.push((m.channel.key.replacen("kgrl/eu-kgrl/s1/", "replayed/", 1), m.data.to_vec())));
    let mut replay = Proc::spawn(
        Command::new(bin("kgrl"))
            .args(["log", "replay", file, "--as-fast-as-possible", "--prefix", "replayed"])
            .args(["--wait-for-subscribers", "30", "--connect", &endpoint])
            .env("RUST_LOG", "info,zenoh=warn"),
    );
    let st = replay.wait_exit(Duration::from_secs(120));
    assert!(st.success(), "kgrl log replay exited with {st}");
    wait_until("every replayed message", Duration::from_secs(30), || got.lock().unwrap().len() >= want.len());
    let got = got.lock().unwrap().clone();
    let episodes_of = |v: &[Sample]| -> Vec<Vec<u8>> {
        v.iter().filter(|(k, _)| k == "replayed/agent/a0/episodes").map(|(_, d)| d.clone()).collect()
    };
    assert_eq!(episodes_of(&got).len() as u64, episodes);
    assert_eq!(episodes_of(&got), episodes_of(&want), "EpisodeSummary payloads byte-identical, in order");
    assert_eq!(got.len(), want.len());
    assert_eq!(got, want, "every message, key rewritten, payload unchanged, in order");
}

#[test]
fn bad_log_commands_name_the_problem() {
    let tmp = tempfile::tempdir().unwrap();
    let missing = tmp.path().join("missing.mcap");
    fails_naming(&["log", "summary", missing.to_str().unwrap()], "missing.mcap");
    let not = tmp.path().join("episodes.csv");
    std::fs::write(&not, "episode,agent_id\n0,a0\n").unwrap();
    fails_naming(&["log", "list", not.to_str().unwrap()], "is not an MCAP file");
    // A valid (empty) log to aim the other errors at.
    let empty = tmp.path().join("empty.mcap");
    drop(kgrl_log::recorder::McapLogWriter::create(&empty, "test", Some("kgrl")).unwrap());
    let e = empty.to_str().unwrap();
    fails_naming(&["log", "replay", e, "--speed", "0"], "--speed must be a positive, finite number, got 0");
    fails_naming(&["log", "replay", e, "--speed", "fast"], "invalid value 'fast' for '--speed <X>'");
    fails_naming(&["log", "replay", e, "--speed", "2", "--as-fast-as-possible"], "cannot be used with");
    fails_naming(&["log", "replay", e, "--prefix", "a//b"], "--prefix `a//b`");
    // `--from-prefix` needs a `--prefix` given (the connection flags' default does not count).
    fails_naming(&["log", "replay", e, "--from-prefix", "kgrl"], "--prefix <PREFIX>");
    let out = tmp.path().join("out.mcap");
    let o = out.to_str().unwrap();
    fails_naming(&["log", "replay", e, "--mcap", o], "--mcap is not taken here");
    fails_naming(
        &["log", "filter", e, "--key", "kgrl/**/", "--out", o],
        "--key `kgrl/**/` is not a valid key expression",
    );
    fails_naming(
        &["log", "filter", e, "--kind", "Episodes", "--out", o],
        "--kind `Episodes`: no channel of that kind",
    );
    fails_naming(
        &["log", "filter", e, "--from-s", "5", "--to-s", "1", "--out", o],
        "--from-s 5 is after --to-s 1",
    );
    assert!(!out.exists(), "nothing written for a refused filter");
}

/// `--mcap FILE` on the binaries that flatten the connection flags: a viz and a learner linked
/// over Zenoh each log what they see (the learner its own metrics, viz the learner's).
#[test]
fn learner_and_viz_log_with_the_mcap_flag() {
    let tmp = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_learner_settings(tmp.path());
    let port = free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let (lfile, vfile) = (tmp.path().join("learner.mcap"), tmp.path().join("viz.mcap"));
    // viz listens, the learner connects (as in `kgrl run`).
    let mut viz = Proc::spawn(
        Command::new(bin("viz"))
            .arg("--save")
            .arg(tmp.path().join("v.rrd"))
            .arg("--mcap")
            .arg(&vfile)
            .args(["--prefix", "mc", "--listen", &endpoint])
            .env("RUST_LOG", "info,zenoh=warn"),
    );
    kgrl_tests::wait_for_port(port, Duration::from_secs(60));
    let mut learner = Proc::spawn(
        Command::new(bin("learner"))
            .arg("--settings")
            .arg(&settings)
            .arg("--checkpoint-dir")
            .arg(tmp.path().join("ck"))
            .arg("--mcap")
            .arg(&lfile)
            .args(["--no-progress", "--exit-after-seconds", "3", "--prefix", "mc", "--connect", &endpoint])
            .env("RUST_LOG", "info,zenoh=warn"),
    );
    assert!(learner.wait_exit(Duration::from_secs(120)).success(), "learner failed");
    assert!(lfile.is_file() && !vfile.exists(), "the learner's log is finished, viz's still being written");
    viz.terminate();
    assert!(viz.wait_exit(Duration::from_secs(60)).success(), "viz failed");
    for (file, process) in [(&lfile, "learner"), (&vfile, "viz")] {
        assert!(file.is_file(), "{} missing", file.display());
        let log = LogFile::open(file).unwrap();
        let (mut metrics, mut meta) = (0, None);
        let end = log.scan(|m| {
            if m.channel.key == "mc/learner/metrics" && m.channel.kind == "LearnerMetrics" {
                metrics += 1;
                meta = Some(m.channel.metadata.clone());
            }
        });
        assert!(end.complete, "{}: {:?}", file.display(), end.problem);
        assert!(metrics >= 2, "{} holds {metrics} LearnerMetrics", file.display());
        let meta = meta.unwrap();
        assert_eq!(meta["process"], process);
        assert_eq!(meta["prefix"], "mc");
    }
}
