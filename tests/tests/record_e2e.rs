//! Recording demonstrations over real processes: `robot-agent record --operator keyboard` driven by
//! protocol `Command`s (what `kgrl operator` sends), with a discarded, a refused (too short) and
//! saved demonstrations; a scripted recording; then `robot-agent run --demos DIR` trains on them.

use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::Duration;

use kgrl_protocol::{decode, encode, Body, CommandKind, CommandTarget, Envelope, Header};
use kgrl_tests::{bin, wait_until, Proc};
use zenoh::Wait;

fn meta(dir: &std::path::Path) -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(dir.join("meta.json")).unwrap()).unwrap()
}

#[test]
fn keyboard_recording_keeps_saves_refuses_and_discards_then_trains() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let port = kgrl_session::free_loopback_port().unwrap();
    let ep = format!("tcp/127.0.0.1:{port}");
    let mut rec = Proc(
        Command::new(bin("robot-agent"))
            .args([
                "record",
                "--operator",
                "keyboard",
                "--demos",
                "2",
                "--rate-hz",
                "200",
                "--duration-s",
                "1.0",
            ])
            .arg("--out")
            .arg(&out)
            .args(["--agent-id", "rec", "--listen", &ep, "--prefix", "rt"])
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let mut cfg = kgrl_session::ConnectArgs::connecting(&ep);
    cfg.prefix = "rt".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();
    // Live poses of the demonstration being recorded: (demo number, samples so far).
    let live = Arc::new((AtomicU64::new(0), AtomicU64::new(0)));
    let l = live.clone();
    let _states = session
        .declare_subscriber(keys.agent_state("rec").unwrap())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::AgentState(st), .. }) = decode(&s.payload().to_bytes()) {
                l.0.store(st.episode_id, Ordering::Relaxed);
                l.1.store(st.step as u64, Ordering::Relaxed);
            }
        })
        .wait()
        .unwrap();
    let mut seq = 0;
    let mut send = |kind: CommandKind| {
        seq += 1;
        let c = kgrl_protocol::Command { target: CommandTarget::Agent("rec".into()), kind };
        let env = Envelope::new(Header::new("operator", seq), Body::Command(c));
        session.put(keys.agent_command("rec").unwrap(), encode(&env).unwrap()).wait().unwrap();
    };
    let recorded = |n: u64| {
        let live = live.clone();
        move || live.1.load(Ordering::Relaxed) >= n
    };
    // The recorder's command subscription must be up before the first Start: re-send until the
    // first live pose shows it started.
    wait_until("the recorder to start on `s`", Duration::from_secs(30), || {
        send(CommandKind::Start);
        std::thread::sleep(Duration::from_millis(100));
        live.1.load(Ordering::Relaxed) > 0
    });
    // 1: discarded after 100 samples.
    wait_until("100 samples", Duration::from_secs(10), recorded(100));
    send(CommandKind::Discard);
    wait_until("the discard in meta.json", Duration::from_secs(10), || {
        out.join("meta.json").is_file() && meta(&out)["discarded"].as_array().unwrap().len() == 1
    });
    // 2: stopped at once: too short, refused.
    live.1.store(0, Ordering::Relaxed);
    send(CommandKind::Start);
    wait_until("a first sample", Duration::from_secs(10), recorded(1));
    send(CommandKind::Stop);
    wait_until("the refusal in meta.json", Duration::from_secs(10), || {
        meta(&out)["refused"].as_array().unwrap().len() == 1
    });
    let reason = meta(&out)["refused"][0]["reason"].as_str().unwrap().to_string();
    assert!(reason.starts_with("too short"), "{reason}");
    // 3 and 4: kept (the scripted motion ends after ~1 s and holds; stop after 250 samples).
    for k in 1..=2 {
        live.1.store(0, Ordering::Relaxed);
        send(CommandKind::Start);
        wait_until("250 samples", Duration::from_secs(10), recorded(250));
        send(CommandKind::Stop);
        wait_until("the saved demo", Duration::from_secs(10), || {
            meta(&out)["demos"].as_array().unwrap().len() == k
        });
    }
    let status = rec.wait_exit(Duration::from_secs(60));
    assert!(status.success(), "recorder exited with {status}");
    let mut report = String::new();
    std::io::Read::read_to_string(rec.0.stdout.as_mut().unwrap(), &mut report).unwrap();
    assert!(report.contains("2 demonstrations × 400 steps") && report.contains("EU-KGRL bound"), "{report}");

    let m = meta(&out);
    assert_eq!(m["demos"].as_array().unwrap().len(), 2);
    assert_eq!(m["columns"], serde_json::json!(["t", "x", "y"]));
    for d in m["demos"].as_array().unwrap() {
        assert!(d["raw_samples"].as_u64().unwrap() >= 250);
        let csv = std::fs::read_to_string(out.join(d["file"].as_str().unwrap())).unwrap();
        assert_eq!(csv.lines().count(), 401, "header + 400 resampled steps");
        assert!(out.join(d["npy"].as_str().unwrap()).is_file());
    }
    let set = kgrl_robot_agent::record::load_demo_dir(std::slice::from_ref(&out)).unwrap();
    assert_eq!(set.demos.len(), 2);
    // The demonstrations differ (human-like variability) but end near the same target.
    let (a, b) = (&set.demos[0], &set.demos[1]);
    assert!((a[(120, 1)] - b[(120, 1)]).abs() + (a[(120, 2)] - b[(120, 2)]).abs() > 1e-4);
    assert!((a[(399, 1)] - b[(399, 1)]).abs() < 0.01 && (a[(399, 2)] - b[(399, 2)]).abs() < 0.01);

    // A scripted recording adds three more to the same folder, numbered after them.
    let st = Command::new(bin("robot-agent"))
        .args(["record", "--operator", "scripted", "--demos", "3", "--rate-hz", "400", "--duration-s", "1.0"])
        .arg("--out")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success());
    assert_eq!(meta(&out)["demos"].as_array().unwrap().len(), 5);
    // A scripted demonstrator too fast for the jump limit is refused, and says why.
    let o = Command::new(bin("robot-agent"))
        .args(["record", "--operator", "scripted", "--demos", "1", "--rate-hz", "400", "--duration-s", "0.2"])
        .arg("--out")
        .arg(dir.path().join("fast"))
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("jump at sample"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(out.join("demo_5.csv").is_file() && out.join("report.json").is_file());

    // Train on them: the agent fits its primitive on the recorded demonstrations.
    let st = Command::new(bin("robot-agent"))
        .args(["run", "--episodes", "2", "--free-running", "--ack-grace-s", "0", "--state-every", "0"])
        .arg("--demos")
        .arg(&out)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "robot-agent run --demos failed: {st}");
    // The main job trains on them: `kgrl run --demos` hands them to its agents.
    let settings = kgrl_tests::small_learner_settings(dir.path());
    let run = dir.path().join("run");
    let st = Command::new(bin("kgrl"))
        .args(["run", "--episodes", "2", "--no-recording", "--no-mcap", "--demos"])
        .arg(&out)
        .arg("--out")
        .arg(&run)
        .arg("--learner-settings")
        .arg(&settings)
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .unwrap();
    assert!(st.success(), "kgrl run --demos failed: {st}");
    let log = std::fs::read_to_string(run.join("eu-kgrl/seed-0/agent-a0.log")).unwrap();
    assert!(log.contains("primitive fitted on 5 demonstrations"), "{log}");
    // A folder without demonstrations is refused with the reason.
    let empty = dir.path().join("empty");
    std::fs::create_dir(&empty).unwrap();
    let o = Command::new(bin("robot-agent"))
        .args(["run", "--episodes", "1", "--demos"])
        .arg(&empty)
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("no demo_<k>.csv"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
}

#[test]
fn a_teleoperated_robot_is_recorded_through_the_external_adapter() {
    // The robot: the reference impedance controller. The "teleoperation": this test sends it
    // targets along x (0 → 0.2 m in 1 s). The recorder samples the controller's reports.
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("demos");
    let rec_ep = format!("tcp/127.0.0.1:{}", kgrl_session::free_loopback_port().unwrap());
    let ctrl_port = kgrl_session::free_loopback_port().unwrap();
    let ctrl_ep = format!("tcp/127.0.0.1:{ctrl_port}");
    let mut rec = Proc(
        Command::new(bin("robot-agent"))
            .args([
                "record",
                "--adapter",
                "external",
                "--robot-id",
                "r9",
                "--demos",
                "1",
                "--agent-id",
                "rec",
            ])
            .arg("--out")
            .arg(&out)
            .args(["--listen", &rec_ep, "--prefix", "rx"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    let _ctrl = Proc(
        Command::new(bin("robot-agent"))
            .args(["point-mass", "--robot-id", "r9", "--rate-hz", "500"])
            .args(["--listen", &ctrl_ep, "--connect", &rec_ep, "--prefix", "rx"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()
            .unwrap(),
    );
    kgrl_tests::wait_for_port(ctrl_port, Duration::from_secs(30));
    let mut cfg = kgrl_session::ConnectArgs::connecting(&rec_ep);
    cfg.connect.push(ctrl_ep.clone());
    cfg.prefix = "rx".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();
    let last_x = Arc::new(std::sync::Mutex::new(f64::NAN));
    let samples = Arc::new(AtomicU64::new(0));
    let (lx, n) = (last_x.clone(), samples.clone());
    let _states = session
        .declare_subscriber(keys.agent_state("rec").unwrap())
        .callback(move |s| {
            if let Ok(Envelope { body: Body::AgentState(st), .. }) = decode(&s.payload().to_bytes()) {
                *lx.lock().unwrap() = st.pose[0];
                n.store(st.step as u64, Ordering::Relaxed);
            }
        })
        .wait()
        .unwrap();
    let mut seq = 0;
    let mut command = |kind: CommandKind| {
        seq += 1;
        let c = kgrl_protocol::Command { target: CommandTarget::Agent("rec".into()), kind };
        let env = Envelope::new(Header::new("operator", seq), Body::Command(c));
        session.put(keys.agent_command("rec").unwrap(), encode(&env).unwrap()).wait().unwrap();
    };
    wait_until("the recorder to start on `s`", Duration::from_secs(30), || {
        command(CommandKind::Start);
        std::thread::sleep(Duration::from_millis(100));
        samples.load(Ordering::Relaxed) > 0
    });
    let target_key = keys.robot_target("r9").unwrap();
    for i in 0..=100u64 {
        let t = kgrl_protocol::TargetPose {
            robot_id: "r9".into(),
            seq: i + 1,
            pose: vec![0.002 * i as f64, 0.0],
            reflexes_seen: 0,
        };
        let env = Envelope::new(Header::new("teleop", i + 1), Body::TargetPose(t));
        session.put(&target_key, encode(&env).unwrap()).wait().unwrap();
        std::thread::sleep(Duration::from_millis(10)); // the teleoperator's 100 Hz
    }
    wait_until("the robot at the end of the motion", Duration::from_secs(10), || {
        *last_x.lock().unwrap() > 0.199
    });
    command(CommandKind::Stop);
    let status = rec.wait_exit(Duration::from_secs(30));
    assert!(status.success(), "recorder exited with {status}");
    let m = meta(&out);
    assert_eq!(m["robot"], "external:r9");
    assert_eq!(m["demos"].as_array().unwrap().len(), 1, "{m}");
    let set = kgrl_robot_agent::record::load_demo_dir(std::slice::from_ref(&out)).unwrap_err();
    assert!(set.to_string().contains("at least 2"), "one demonstration is not a set yet: {set}");
    let csv = std::fs::read_to_string(out.join("demo_1.csv")).unwrap();
    let rows: Vec<Vec<f64>> =
        csv.lines().skip(1).map(|l| l.split(',').map(|v| v.parse().unwrap()).collect()).collect();
    assert_eq!(rows.len(), 400);
    assert!(rows[0][1].abs() < 0.01, "starts near x = 0: {}", rows[0][1]);
    assert!((rows[399][1] - 0.2).abs() < 0.005, "ends near x = 0.2: {}", rows[399][1]);
    assert!(rows.windows(2).all(|w| w[1][1] >= w[0][1] - 1e-4), "a monotone motion along x");
}
