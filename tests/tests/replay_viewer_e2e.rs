//! A logged run replayed into the viewer, as README.md says ("Replay a run into the viewer"):
//! `kgrl run` writes `run.mcap`; `viz --save` listens; `kgrl log replay --connect` re-publishes
//! the log; the recording then holds the run's agent entities (demonstrations, episodes) and
//! its learner metrics — with no robot and no learner running.

use std::process::{Command, Stdio};
use std::time::Duration;

use kgrl_tests::{bin, wait_for_port, Proc};

#[test]
fn a_logged_run_replays_into_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    let settings = kgrl_tests::small_learner_settings(dir.path());
    let run = dir.path().join("run");
    let st = Command::new(bin("kgrl"))
        .args(["run", "--episodes", "2", "--no-recording", "--out"])
        .arg(&run)
        .arg("--learner-settings")
        .arg(&settings)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "kgrl run: {st}");
    let log = run.join("eu-kgrl/seed-0/run.mcap");
    assert!(log.is_file(), "no {}", log.display());

    let port = kgrl_session::free_loopback_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let rrd = dir.path().join("replay.rrd");
    let mut viz = Proc(
        Command::new(bin("viz"))
            .arg("--save")
            .arg(&rrd)
            .args(["--listen", &ep, "--prefix", "kgrl/eu-kgrl/s0"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    wait_for_port(port, Duration::from_secs(30));
    let st = Command::new(bin("kgrl"))
        .args(["log", "replay"])
        .arg(&log)
        .args(["--as-fast-as-possible", "--wait-for-subscribers", "10", "--connect", &ep])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "kgrl log replay: {st}");
    viz.terminate();
    assert!(viz.wait_exit(Duration::from_secs(30)).success());

    let text = kgrl_tests::rrd_print(&rrd);
    for entity in [
        "/world/agents/a0/demos",
        "/world/agents/a0/episode/before_ts",
        "/curves/a0/return",
        "/learner/updates_per_s",
    ] {
        assert!(
            text.lines().any(|l| l.starts_with("Chunk(") && l.contains(entity)),
            "{entity} missing from the replayed recording"
        );
    }
}
