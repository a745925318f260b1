//! The secured deployment end to end: the committed `deploy/zenoh/router.json5` and
//! `client.json5` with certificates and passwords from `deploy/security/make-certs.sh`.
//!
//! The real `learner` is the TLS router with access control on loopback; a real `robot-agent`
//! trains through it as a client (`agent-a0`). Client sessions with the fleet's certificates then
//! probe what the access control lets through, always against a control message that must pass:
//! an agent cannot put on another agent's keys or the learner's weights, nor hear another agent's
//! transitions; a certificate the access control does not know can connect but put nothing; a
//! certificate from another CA, a missing client certificate, or a wrong password cannot connect
//! at all.
//!
//! Needs the workspace binaries (`learner`, `robot-agent`) and `openssl`.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use kgrl_session::{ConnectArgs, SecurityArgs};
use kgrl_tests::{bin, repo_root, small_learner_settings, wait_for_port, wait_until, Proc};
use zenoh::Wait;

fn make_certs(dir: &Path, ids: &[&str]) {
    let status = Command::new(repo_root().join("deploy/security/make-certs.sh"))
        .arg(dir)
        .args(ids)
        .status()
        .expect("running make-certs.sh");
    assert!(status.success(), "make-certs.sh exited with {status}");
}

fn client_args(certs: &Path, identity: &str, endpoint: &str) -> ConnectArgs {
    ConnectArgs {
        config: Some(repo_root().join("deploy/zenoh/client.json5")),
        connect: vec![endpoint.to_string()],
        security: SecurityArgs {
            tls_certs: Some(certs.to_path_buf()),
            identity: Some(identity.to_string()),
            password_file: Some(certs.join(format!("{identity}.password"))),
            users_file: None,
        },
        ..Default::default()
    }
}

/// The learner host's flags: the router `config`, listening on `endpoint`, TLS with mutual
/// authentication as `learner`, the fleet's password dictionary.
fn router_args(certs: &Path, config: PathBuf, endpoint: &str) -> ConnectArgs {
    ConnectArgs {
        config: Some(config),
        listen: vec![endpoint.to_string()],
        security: SecurityArgs {
            tls_certs: Some(certs.to_path_buf()),
            identity: Some("learner".into()),
            password_file: None,
            users_file: Some(certs.join("users.txt")),
        },
        ..Default::default()
    }
}

/// A client session that must reach the router.
fn client(certs: &Path, identity: &str, endpoint: &str) -> zenoh::Session {
    let s = client_args(certs, identity, endpoint).open_blocking().unwrap();
    wait_until(&format!("{identity} connected to the router"), Duration::from_secs(20), || {
        s.info().routers_zid().wait().count() == 1
    });
    s
}

/// Opening fails when the router refuses the link (the client gives up after 3 s here).
fn refused(args: &ConnectArgs) -> String {
    let mut c = args.zenoh_config().unwrap();
    c.insert_json5("connect/timeout_ms", "3000").unwrap();
    c.insert_json5("connect/exit_on_failure", "true").unwrap();
    match zenoh::open(c).wait() {
        Ok(s) => {
            panic!("the router accepted the session (routers: {})", s.info().routers_zid().wait().count())
        }
        Err(e) => e.to_string(),
    }
}

type Seen = Arc<Mutex<Vec<(String, Vec<u8>)>>>;

fn record(session: &zenoh::Session, key: &str) -> (Seen, zenoh::pubsub::Subscriber<()>) {
    let seen: Seen = Arc::default();
    let s = seen.clone();
    let sub = session
        .declare_subscriber(key)
        .callback(move |sample| {
            s.lock().unwrap().push((sample.key_expr().to_string(), sample.payload().to_bytes().to_vec()))
        })
        .wait()
        .unwrap();
    (seen, sub)
}

fn count(seen: &Seen, key: &str) -> usize {
    seen.lock().unwrap().iter().filter(|(k, _)| k == key).count()
}

fn has_payload(seen: &Seen, payload: &[u8]) -> Vec<String> {
    seen.lock().unwrap().iter().filter(|(_, p)| p == payload).map(|(k, _)| k.clone()).collect()
}

#[test]
fn access_control_admits_each_role_to_its_own_keys_only() {
    let tmp = tempfile::tempdir().unwrap();
    let certs = tmp.path().join("certs");
    make_certs(&certs, &["learner", "viz", "agent-a0", "agent-a1", "stranger"]);
    let other_ca = tmp.path().join("other-ca");
    make_certs(&other_ca, &["agent-a0"]);
    let port = kgrl_session::free_loopback_port().unwrap();
    let endpoint = format!("tls/127.0.0.1:{port}");

    // The learner host: router, TLS with mutual authentication, passwords, access control.
    let router = router_args(&certs, repo_root().join("deploy/zenoh/router.json5"), &endpoint);
    let mut learner = Proc::spawn(
        Command::new(bin("learner"))
            .args(router.to_args())
            .args(["--no-progress", "--threads", "1", "--seed", "0"])
            .arg("--settings")
            .arg(small_learner_settings(tmp.path()))
            .arg("--checkpoint-dir")
            .arg(tmp.path().join("ckpt"))
            .env("RUST_LOG", "info,zenoh=warn"),
    );
    wait_for_port(port, Duration::from_secs(60));

    // Observers: viz reads everything; agent a1 listens to the weights and tries a0's transitions.
    let viz = client(&certs, "viz", &endpoint);
    let (everything, _all) = record(&viz, "kgrl/**");
    let a1 = client(&certs, "agent-a1", &endpoint);
    let (a1_weights, _w) = record(&a1, "kgrl/learner/policy");
    let (a1_snoops, _t) = record(&a1, "kgrl/agent/a0/transitions");
    // The learner's service is up once its metrics flow (its listener opens before that).
    wait_until("the learner's metrics at viz", Duration::from_secs(60), || {
        count(&everything, "kgrl/learner/metrics") >= 1
    });

    // A real agent trains through the router as agent-a0.
    let agent_net = client_args(&certs, "agent-a0", &endpoint);
    let mut agent = Proc::spawn(
        Command::new(bin("robot-agent"))
            .args(["run", "--adapter", "sim2d", "--method", "eu-kgrl", "--episodes", "4", "--agent-id", "a0"])
            .args(agent_net.to_args())
            .env("RUST_LOG", "info,zenoh=warn"),
    );
    wait_until("a0's first episode through the router", Duration::from_secs(120), || {
        count(&everything, "kgrl/agent/a0/episodes") >= 1
    });

    // Impersonation by an authenticated agent, then a control message on its own key: puts from
    // one session arrive in order, so once the control is seen the others would have been too.
    a1.put("kgrl/agent/a0/episodes", b"a1 as a0".to_vec()).wait().unwrap();
    a1.put("kgrl/agent/a0/transitions", b"a1 as a0".to_vec()).wait().unwrap();
    a1.put("kgrl/learner/policy", b"a1 as the learner".to_vec()).wait().unwrap();
    a1.put("kgrl/command", b"a1 as the operator".to_vec()).wait().unwrap();
    a1.put("kgrl/vision/cam0/target/port", b"a1 as vision".to_vec()).wait().unwrap();
    a1.put("kgrl/agent/a1/status", b"a1 control".to_vec()).wait().unwrap();
    wait_until("a1's own status", Duration::from_secs(10), || {
        !has_payload(&everything, b"a1 control").is_empty()
    });

    // A certificate of the fleet's CA that the access control does not know: connected, mute.
    let stranger = client(&certs, "stranger", &endpoint);
    let (stranger_hears, _s) = record(&stranger, "kgrl/**");
    stranger.put("kgrl/learner/policy", b"stranger as the learner".to_vec()).wait().unwrap();
    stranger.put("kgrl/agent/a0/episodes", b"stranger as a0".to_vec()).wait().unwrap();
    let metrics_then = count(&everything, "kgrl/learner/metrics");
    wait_until("two more learner metrics after the stranger's puts", Duration::from_secs(30), || {
        count(&everything, "kgrl/learner/metrics") >= metrics_then + 2
    });

    let status = agent.wait_exit(Duration::from_secs(300));
    assert!(status.success(), "the agent exited with {status}");

    // What got through.
    assert_eq!(count(&everything, "kgrl/agent/a0/episodes"), 4, "a0's own episodes reach the fleet");
    assert!(count(&everything, "kgrl/agent/a0/transitions") > 0);
    assert!(count(&everything, "kgrl/learner/policy") > 0, "the learner's weights reach viz");
    // (a1's own fake reaches its own subscriber locally, inside its session: never the router.)
    assert!(
        a1_weights.lock().unwrap().iter().any(|(_, p)| p != b"a1 as the learner"),
        "an agent hears the learner's weights"
    );
    // What did not.
    for fake in [&b"a1 as a0"[..], b"a1 as the learner", b"a1 as the operator", b"a1 as vision"] {
        assert_eq!(has_payload(&everything, fake), Vec::<String>::new(), "{}", String::from_utf8_lossy(fake));
    }
    assert!(
        a1_snoops.lock().unwrap().iter().all(|(_, p)| p == b"a1 as a0"),
        "a1 heard a0's transitions (only its own local fake may show)"
    );
    for fake in [&b"stranger as the learner"[..], b"stranger as a0"] {
        assert_eq!(has_payload(&everything, fake), Vec::<String>::new(), "{}", String::from_utf8_lossy(fake));
    }
    assert!(
        stranger_hears.lock().unwrap().iter().all(|(_, p)| p.starts_with(b"stranger as")),
        "an unknown identity hears nothing (but its own puts, locally)"
    );

    // Refused at the door: a certificate from another CA, no client certificate, a wrong password.
    let err = refused(&client_args(&other_ca, "agent-a0", &endpoint));
    assert!(!err.is_empty());
    let mut no_cert = client_args(&certs, "agent-a0", &endpoint);
    no_cert.security.tls_certs = None;
    let mut c = no_cert.zenoh_config().unwrap();
    let ca = serde_json::to_string(&certs.join("ca.pem").display().to_string()).unwrap();
    c.insert_json5("transport/link/tls/root_ca_certificate", &ca).unwrap();
    c.insert_json5("connect/timeout_ms", "3000").unwrap();
    c.insert_json5("connect/exit_on_failure", "true").unwrap();
    assert!(zenoh::open(c).wait().is_err(), "a client without a certificate connected");
    let wrong: PathBuf = tmp.path().join("wrong.password");
    std::fs::write(&wrong, "not-the-password\n").unwrap();
    let mut bad_password = client_args(&certs, "agent-a0", &endpoint);
    bad_password.security.password_file = Some(wrong);
    refused(&bad_password);

    learner.terminate();
    assert!(learner.wait_exit(Duration::from_secs(60)).success(), "the learner stops cleanly");
}

/// A compromised robot host cannot pose as the router: its certificate is for clients only (no
/// `serverAuth`, no router address), so a fleet client refuses a "router" presenting it, and
/// connects to one presenting the learner's.
#[test]
fn a_robot_certificate_cannot_pose_as_the_router() {
    let tmp = tempfile::tempdir().unwrap();
    let certs = tmp.path().join("certs");
    make_certs(&certs, &["learner", "agent-a0", "agent-a1"]);
    let serve_as = |identity: &str| {
        let port = kgrl_session::free_loopback_port().unwrap();
        let endpoint = format!("tls/127.0.0.1:{port}");
        let mut args = router_args(&certs, repo_root().join("deploy/zenoh/router.json5"), &endpoint);
        args.security.identity = Some(identity.into());
        let session = args.open_blocking().unwrap();
        wait_for_port(port, Duration::from_secs(20));
        (session, endpoint)
    };
    let (_impostor, endpoint) = serve_as("agent-a1");
    let err = refused(&client_args(&certs, "agent-a0", &endpoint));
    assert!(!err.is_empty());
    let (_real, endpoint) = serve_as("learner");
    drop(client(&certs, "agent-a0", &endpoint));
}

#[test]
fn bad_security_flags_are_named() {
    let tmp = tempfile::tempdir().unwrap();
    let out = Command::new(bin("robot-agent"))
        .args(["run", "--episodes", "1", "--tls-certs"])
        .arg(tmp.path())
        .args(["--identity", "agent-a0"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--tls-certs") && err.contains("ca.pem"), "{err}");
    let out = Command::new(bin("learner"))
        .args(["--identity", "a/b", "--password-file"])
        .arg(tmp.path().join("none"))
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--identity `a/b`"), "{err}");
    let out = Command::new(bin("robot-agent")).args(["run", "--tls-certs", "/tmp"]).output().unwrap();
    assert!(!out.status.success());
    assert!(String::from_utf8_lossy(&out.stderr).contains("--identity"), "clap names the missing flag");
}

/// A fleet the committed file does not describe: `kgrl config router` for the prefix `lab/b`,
/// agents a0 and a1, a0 driving robot controller r0. On a router with that config, each role
/// reaches exactly its keys: a0 and r0 talk over `robot/r0/{target,state}`, a1 can neither drive
/// r0 nor hear it, r0 cannot put as an agent, and rules for the old prefix `kgrl` are gone.
#[test]
fn a_generated_fleet_lets_each_agent_drive_only_its_own_robot() {
    let tmp = tempfile::tempdir().unwrap();
    let certs = tmp.path().join("certs");
    make_certs(&certs, &["learner", "viz", "agent-a0", "agent-a1", "robot-r0"]);
    let config = tmp.path().join("router.json5");
    let out = Command::new(bin("kgrl"))
        .args(["config", "router", "--prefix", "lab/b", "--agents", "a0,a1", "--robot", "a0=r0", "--out"])
        .arg(&config)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));

    // The router: the generated file with the learner host's identity (this test's own session:
    // the access control is the Zenoh router's, whichever process opens it).
    let port = kgrl_session::free_loopback_port().unwrap();
    let endpoint = format!("tls/127.0.0.1:{port}");
    let _router = router_args(&certs, config, &endpoint).open_blocking().unwrap();
    wait_for_port(port, Duration::from_secs(20));

    let viz = client(&certs, "viz", &endpoint);
    let (everything, _all) = record(&viz, "lab/b/**");
    let (old_prefix, _old) = record(&viz, "kgrl/**");
    let a0 = client(&certs, "agent-a0", &endpoint);
    let a1 = client(&certs, "agent-a1", &endpoint);
    let r0 = client(&certs, "robot-r0", &endpoint);
    let (r0_targets, _rt) = record(&r0, "lab/b/robot/r0/target");
    let (a0_state, _a0s) = record(&a0, "lab/b/robot/r0/state");
    let (a1_state, _a1s) = record(&a1, "lab/b/robot/r0/state");

    // Subscriptions propagate to the router asynchronously: repeat the control put until heard.
    wait_until("r0's state at a0 and viz", Duration::from_secs(20), || {
        r0.put("lab/b/robot/r0/state", b"r0 state".to_vec()).wait().unwrap();
        !has_payload(&a0_state, b"r0 state").is_empty() && !has_payload(&everything, b"r0 state").is_empty()
    });
    a1.put("lab/b/robot/r0/target", b"a1 drives r0".to_vec()).wait().unwrap();
    wait_until("a0's target at r0", Duration::from_secs(20), || {
        a0.put("lab/b/robot/r0/target", b"a0 drives r0".to_vec()).wait().unwrap();
        !has_payload(&r0_targets, b"a0 drives r0").is_empty()
    });
    r0.put("lab/b/agent/a0/transitions", b"r0 as a0".to_vec()).wait().unwrap();
    r0.put("lab/b/robot/r1/state", b"r0 as r1".to_vec()).wait().unwrap();
    a0.put("kgrl/agent/a0/transitions", b"a0 on the old prefix".to_vec()).wait().unwrap();
    a0.put("lab/b/agent/a0/transitions", b"a0 control".to_vec()).wait().unwrap();
    r0.put("lab/b/robot/r0/state", b"r0 control".to_vec()).wait().unwrap();
    wait_until("the controls at viz", Duration::from_secs(20), || {
        !has_payload(&everything, b"a0 control").is_empty()
            && !has_payload(&everything, b"r0 control").is_empty()
    });

    assert!(r0_targets.lock().unwrap().iter().all(|(_, p)| p == b"a0 drives r0"), "a1 drove r0");
    assert!(a1_state.lock().unwrap().is_empty(), "a1 heard r0's state");
    for fake in [&b"r0 as a0"[..], b"r0 as r1"] {
        assert_eq!(has_payload(&everything, fake), Vec::<String>::new(), "{}", String::from_utf8_lossy(fake));
    }
    assert!(old_prefix.lock().unwrap().is_empty(), "a put on the old prefix got through");
}
