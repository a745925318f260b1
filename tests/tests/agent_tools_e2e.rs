//! The robot binary carries the runtime only; its former offline subcommands run as
//! `robot-agent-tools …`, and `robot-agent <moved> …` hands them over unchanged.

use kgrl_tests::bin;
use std::process::Command;

#[test]
fn moved_subcommands_forward_to_the_tools_binary() {
    for args in [&["sim2d", "geometry"][..], &["insertion", "geometry"][..]] {
        let tools = Command::new(bin("robot-agent-tools")).args(args).output().unwrap();
        let agent = Command::new(bin("robot-agent")).args(args).output().unwrap();
        assert!(tools.status.success(), "{args:?}: {}", String::from_utf8_lossy(&tools.stderr));
        assert!(agent.status.success(), "robot-agent {args:?}: {}", String::from_utf8_lossy(&agent.stderr));
        assert_eq!(agent.stdout, tools.stdout, "robot-agent {args:?} prints what robot-agent-tools prints");
    }
    // An error comes from the tools binary, named as there.
    let o =
        Command::new(bin("robot-agent")).args(["resim", "--log", "/nonexistent/run.mcap"]).output().unwrap();
    assert!(!o.status.success());
    let err = String::from_utf8_lossy(&o.stderr);
    assert!(err.contains("/nonexistent/run.mcap"), "{err}");
    // The runtime's own help no longer lists them.
    let help = Command::new(bin("robot-agent")).arg("--help").output().unwrap();
    let help = String::from_utf8_lossy(&help.stdout);
    assert!(help.contains("run") && help.contains("record"), "{help}");
    for moved in ["resim", "insertion", "primitive"] {
        assert!(
            !help.lines().any(|l| l.trim_start().starts_with(moved)),
            "`{moved}` in robot-agent --help:\n{help}"
        );
    }
}
