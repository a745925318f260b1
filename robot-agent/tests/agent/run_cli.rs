//! Bad flags of `robot-agent run` and `robot-agent point-mass` stop with a message that names
//! the problem (and nothing runs).

use std::process::Command;

fn agent(args: &[&str]) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_robot-agent")).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn bad_run_flags_are_named() {
    for (args, expect) in [
        (&["run", "--sigma-e", "0.001,0.0002,0.0,0.00025"][..], "not symmetric"),
        (&["run", "--sigma-e", "0.001,0,0,-0.1"][..], "not positive definite"),
        (&["run", "--sigma-e", "0.001,0,0"][..], "sigma-e"),
        (&["run", "--c-mod=-3"][..], "--c-mod"),
        (&["run", "--t-s", "900"][..], "--t-s"),
        (&["run", "--rate-hz", "0"][..], "--rate-hz"),
        (&["run", "--adapter", "robot9000"][..], "robot9000"),
        (&["run", "--agent-id", "a/b"][..], "--agent-id"),
        (&["run", "--adapter", "external", "--robot-id", "r#1"][..], "--robot-id"),
        (&["run", "--target-camera", "cam0"][..], "--target-object"),
    ] {
        let (ok, err) = agent(args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(expect), "{args:?}: `{expect}` not in: {err}");
    }
}

#[test]
fn bad_point_mass_flags_are_named() {
    for (args, expect) in [
        (&["point-mass", "--dims", "7"][..], "dims"),
        (&["point-mass", "--stiffness-n-m=-1"][..], "stiffness_n_m"),
        (&["point-mass", "--start", "0.1"][..], "start"),
        (&["point-mass", "--robot-id", "r*"][..], "--robot-id"),
    ] {
        let (ok, err) = agent(args);
        assert!(!ok, "{args:?} was accepted");
        assert!(err.contains(expect), "{args:?}: `{expect}` not in: {err}");
    }
}

/// The keys of `deploy/configs/agent.toml` (commented out or not) in file order.
fn example_keys(text: &str) -> Vec<(String, String)> {
    text.lines()
        .filter_map(|l| l.trim_start_matches("# ").split_once(" = "))
        .filter(|(k, _)| {
            !k.is_empty() && k.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
        })
        .map(|(k, v)| (k.to_string(), v.split("   #").next().unwrap().trim().to_string()))
        .collect()
}

/// The committed example names every flag of `run` (and nothing else), and its defaults are
/// what the flags' own defaults are: with every defaulted key uncommented it runs, with a flag
/// overriding one key (`--episodes 1`).
#[test]
fn the_example_settings_name_every_flag_and_run_as_they_stand() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let text = std::fs::read_to_string(root.join("deploy/configs/agent.toml")).unwrap();
    let keys = example_keys(&text);
    let help = Command::new(env!("CARGO_BIN_EXE_robot-agent")).args(["run", "--help"]).output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    let flags: Vec<String> = help
        .lines()
        .filter_map(|l| l.trim_start().strip_prefix("--"))
        .map(|l| l.split([' ', '=']).next().unwrap().replace('-', "_"))
        .filter(|f| f != "settings" && f != "help")
        .collect();
    let names: Vec<&str> = keys.iter().map(|(k, _)| k.as_str()).collect();
    for f in &flags {
        assert!(names.contains(&f.as_str()), "run's flag --{f} is not in deploy/configs/agent.toml");
    }
    for k in &names {
        assert!(flags.iter().any(|f| f == k), "deploy/configs/agent.toml has `{k}`, which is no flag of run");
    }
    let tmp = tempfile::tempdir().unwrap();
    let defaults: String = text
        .lines()
        .filter(|l| l.starts_with("# ") && l.contains(" = ") && !l.contains("an example"))
        .filter(|l| example_keys(l).len() == 1)
        .map(|l| format!("{}\n", &l[2..]))
        .collect();
    assert!(defaults.lines().count() >= 20, "{defaults}");
    let file = tmp.path().join("agent.toml");
    std::fs::write(&file, defaults).unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_robot-agent"))
        .args([
            "run",
            "--settings",
            file.to_str().unwrap(),
            "--episodes",
            "1",
            "--eval",
            "--ack-grace-s",
            "0",
        ])
        .args(["--prefix", "settings-test"])
        .env("RUST_LOG", "warn")
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
}

/// Unknown keys, wrong types and lists for one-value flags are refused with the key and the
/// file named; a flag on the command line overrides a key (here: one that would be refused).
#[test]
fn bad_settings_are_named_and_flags_override_keys() {
    let tmp = tempfile::tempdir().unwrap();
    let write = |name: &str, text: &str| {
        let p = tmp.path().join(name);
        std::fs::write(&p, text).unwrap();
        p.to_str().unwrap().to_string()
    };
    for (text, expect) in [
        ("rate = 5\n", "unknown key `rate`"),
        ("episodes = \"many\"\n", "invalid value 'many' for '--episodes"),
        ("seed = [1, 2]\n", "`seed` takes one value, not a list"),
        ("[net]\nprefix = \"x\"\n", "unknown key `net`"),
        ("prefix = { a = 1 }\n", "`prefix` must be a string, number or boolean, got a table"),
        ("settings = \"other.toml\"\n", "unknown key `settings`"),
        ("rate_hz = -1\n", "--rate-hz must be a positive number"),
        ("episodes = 1\n= 2\n", "not TOML"),
    ] {
        let path = write("bad.toml", text);
        let (ok, err) = agent(&["run", "--settings", &path, "--ack-grace-s", "0"]);
        assert!(!ok, "{text:?} was accepted");
        assert!(err.contains(expect), "{text:?}: `{expect}` not in: {err}");
    }
    let missing = tmp.path().join("missing.toml");
    let (ok, err) = agent(&["run", "--settings", missing.to_str().unwrap()]);
    assert!(!ok && err.contains("missing.toml"), "{err}");
    // The refused key `rate_hz = -1` is overridden by the flag, and the run goes through.
    let path = write("override.toml", "rate_hz = -1\nepisodes = 1\nack_grace_s = 0\nprefix = \"override\"\n");
    let (ok, err) = agent(&["run", "--settings", &path, "--rate-hz", "2000", "--eval"]);
    assert!(ok, "{err}");
}
