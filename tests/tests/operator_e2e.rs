//! The human in the loop over real processes: a `robot-agent run --wait-for-start` holds until
//! `kgrl operator` sends `start`, re-publishes an episode's summary with the operator's label and
//! manual reward applied, ends its episode at once on `estop` (status `EStopped`, no more
//! episodes), and exits cleanly on `stop`. Real Zenoh session on loopback; no learner (the agent
//! then does not wait for one).

use std::io::Write;
use std::process::{Command, Stdio};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use kgrl_protocol::{decode, Body, EpisodeSummary, Phase, SuccessSource};
use kgrl_tests::{bin, wait_until};
use zenoh::Wait;

fn operator(endpoint: &str, lines: &str) {
    let mut child = Command::new(bin("kgrl"))
        .args(["operator", "--agent", "a3", "--connect", endpoint, "--prefix", "op"])
        .stdin(Stdio::piped())
        .stdout(Stdio::null())
        .spawn()
        .unwrap();
    child.stdin.take().unwrap().write_all(lines.as_bytes()).unwrap();
    assert!(child.wait().unwrap().success());
}

#[test]
fn start_estop_and_stop_from_the_operator_tool() {
    let port = kgrl_session::free_loopback_port().unwrap();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let mut agent = Command::new(bin("robot-agent"))
        .args(["run", "--wait-for-start", "--episodes", "100000", "--agent-id", "a3", "--state-every", "0"])
        .args(["--status-every-s", "0.1", "--ack-grace-s", "0", "--listen", &endpoint, "--prefix", "op"])
        // At 1 kHz (≤ 0.45 s an episode) the labelled episodes are still among the recent ones.
        .args(["--rate-hz", "1000"])
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();

    let mut cfg = kgrl_session::ConnectArgs::connecting(&endpoint);
    cfg.prefix = "op".into();
    let keys = cfg.key_space().unwrap();
    let session = cfg.open_blocking().unwrap();
    let episodes = Arc::new(Mutex::new(0u64));
    let summaries = Arc::new(Mutex::new(Vec::<EpisodeSummary>::new()));
    let phase = Arc::new(Mutex::new(None::<Phase>));
    let (e, all) = (episodes.clone(), summaries.clone());
    let _ep = session
        .declare_subscriber(keys.agent_episodes("a3").unwrap())
        .callback(move |s| {
            if let Ok(kgrl_protocol::Envelope { body: Body::EpisodeSummary(x), .. }) =
                decode(&s.payload().to_bytes())
            {
                let mut all = all.lock().unwrap_or_else(|p| p.into_inner());
                // A re-published (corrected) summary is not a new episode.
                if !all.iter().any(|y| y.episode_id == x.episode_id) {
                    *e.lock().unwrap_or_else(|p| p.into_inner()) += 1;
                }
                all.push(x);
            }
        })
        .wait()
        .unwrap();
    let ph = phase.clone();
    let _st = session
        .declare_subscriber(keys.agent_status("a3").unwrap())
        .callback(move |s| {
            if let Ok(env) = decode(&s.payload().to_bytes()) {
                if let Body::AgentStatus(st) = env.body {
                    *ph.lock().unwrap() = Some(st.phase);
                }
            }
        })
        .wait()
        .unwrap();

    // Before Start: the agent holds (status Paused) and runs no episode.
    wait_until("a Paused status", Duration::from_secs(30), || *phase.lock().unwrap() == Some(Phase::Paused));
    std::thread::sleep(Duration::from_millis(500));
    assert_eq!(*episodes.lock().unwrap(), 0, "no episode before Start");

    operator(&endpoint, "start\n");
    wait_until("episodes after Start", Duration::from_secs(30), || *episodes.lock().unwrap() >= 3);

    // Label and manual reward: the agent re-publishes the corrected summaries.
    let first = |id: u64| summaries.lock().unwrap().iter().find(|x| x.episode_id == id).cloned().unwrap();
    let (ep0, ep1) = (first(0), first(1));
    operator(
        &endpoint,
        &format!("label 0 {}\nreward 1 -5\n", if ep0.success { "failure" } else { "success" }),
    );
    wait_until("the corrected summaries", Duration::from_secs(10), || {
        let all = summaries.lock().unwrap();
        let labelled = all.iter().any(|x| {
            x.episode_id == 0 && x.success_source == SuccessSource::Operator && x.success != ep0.success
        });
        let rewarded = all
            .iter()
            .any(|x| x.episode_id == 1 && (x.episode_return - (ep1.episode_return - 5.0)).abs() < 1e-9);
        labelled && rewarded
    });

    // E-stop: the status says so and episodes stop coming (at most the one in flight ends).
    operator(&endpoint, "bogus line\nestop\n");
    wait_until("an EStopped status", Duration::from_secs(10), || {
        *phase.lock().unwrap() == Some(Phase::EStopped)
    });
    let after_estop = *episodes.lock().unwrap();
    std::thread::sleep(Duration::from_millis(600));
    assert!(*episodes.lock().unwrap() <= after_estop + 1, "episodes went on after the e-stop");
    assert!(agent.try_wait().unwrap().is_none(), "an e-stopped agent waits for the operator");

    // Stop: the agent leaves cleanly.
    operator(&endpoint, "stop\nquit\n");
    let deadline = Instant::now() + Duration::from_secs(30);
    let status = loop {
        if let Some(st) = agent.try_wait().unwrap() {
            break st;
        }
        assert!(Instant::now() < deadline, "agent did not stop");
        std::thread::sleep(Duration::from_millis(20));
    };
    assert!(status.success(), "agent exited with {status}");
    assert!(*episodes.lock().unwrap() < 100000);
}
