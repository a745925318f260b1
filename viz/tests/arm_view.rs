//! [`ArmView`] over the real Rerun SDK: a robot's model, its link poses and its wrench saved to
//! an `.rrd` file and read back with the installed viewer's CLI (`rerun rrd print`).

use std::path::PathBuf;
use std::process::Command;

use kgrl_protocol::{LinkVisual, RobotLink, RobotLinkPoses, RobotModel, RobotStateReport, VisualShape};
use kgrl_viz::arm::{ArmView, ArmViewError, TOOL_LOG_PERIOD_NS};
use kgrl_viz::{open_recording, Sink};

fn rerun_cli() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().unwrap().join(".venv/bin/rerun")
}

fn visual(shape: VisualShape) -> LinkVisual {
    LinkVisual { pose_in_link: [0.0, 0.0, 0.05, 0.0, 0.0, 0.0, 1.0], rgba: [0.9, 0.9, 0.9, 1.0], shape }
}

fn model() -> RobotModel {
    let tetra = VisualShape::Mesh {
        vertices: vec![[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.0, 0.1, 0.0], [0.0, 0.0, 0.1]],
        triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
    };
    RobotModel {
        robot_id: "arm1".into(),
        links: vec![
            RobotLink {
                name: "base".into(),
                visuals: vec![visual(VisualShape::Box { half_extents: [0.1, 0.1, 0.05] })],
            },
            RobotLink {
                name: "forearm".into(),
                visuals: vec![
                    visual(tetra),
                    visual(VisualShape::Capsule { radius: 0.03, half_length: 0.1 }),
                    visual(VisualShape::Cylinder { radius: 0.02, half_length: 0.05 }),
                    visual(VisualShape::Ellipsoid { semi_axes: [0.02; 3] }),
                ],
            },
        ],
    }
}

fn poses(n: usize, t: f64) -> RobotLinkPoses {
    RobotLinkPoses {
        robot_id: "arm1".into(),
        controller_time_s: t,
        poses: (0..n).map(|i| [0.0, 0.0, 0.3 * i as f64 + t, 0.0, 0.0, 0.0, 1.0]).collect(),
    }
}

fn state(t: f64) -> RobotStateReport {
    RobotStateReport {
        robot_id: "arm1".into(),
        pose: vec![0.3, 0.0, 0.4, 0.0, std::f64::consts::FRAC_PI_2, 0.0],
        velocity: vec![0.0; 6],
        wrench: Some([0.0, 0.0, -12.0, 0.0, 0.1, 0.0]),
        controller_time_s: t,
        last_target_seq: 0,
        fault: None,
        reflexes: 0,
        reflex_force_n: 0.0,
    }
}

#[test]
fn a_robots_links_move_and_its_wrench_is_drawn_in_the_rrd() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("arm.rrd");
    let rec = open_recording("kgrl-arm", &Sink::File(path.clone()))?;
    let mut view = ArmView::default();
    // Poses before the model are dropped (nothing to attach them to), not an error.
    view.on_link_poses(&rec, &poses(2, 0.0))?;
    assert_eq!(view.logged.link_poses, 0);
    assert!(!view.knows_model("arm1"));
    view.on_model(&rec, &model())?;
    assert!(view.knows_model("arm1"));
    for k in 0..5 {
        view.on_link_poses(&rec, &poses(2, k as f64 * 0.01))?;
    }
    // A pose list that does not match the model is named and logs nothing.
    let err = view.on_link_poses(&rec, &poses(3, 0.1)).unwrap_err();
    assert!(matches!(err, ArmViewError::LinkCount { expected: 2, found: 3, .. }), "{err}");
    assert!(err.to_string().contains("robot `arm1`: 3 link poses for a model of 2 links"));
    assert_eq!(view.logged.link_poses, 5);
    // State reports: at most one per period of wall time.
    view.on_state(&rec, &state(0.0), 1_000)?;
    view.on_state(&rec, &state(0.001), 1_000 + TOOL_LOG_PERIOD_NS / 2)?;
    view.on_state(&rec, &state(0.002), 1_000 + TOOL_LOG_PERIOD_NS)?;
    assert_eq!(view.logged.tool_poses, 2);
    rec.flush_blocking()?;
    drop(rec);

    let out = Command::new(rerun_cli()).args(["rrd", "print"]).arg(&path).output()?;
    assert!(out.status.success(), "rerun rrd print failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    for entity in [
        "/arm/arm1/links/base",
        "/arm/arm1/links/base/visual_0",
        "/arm/arm1/links/forearm/visual_3",
        "/arm/arm1/tool",
        "/arm/arm1/tool/force",
        "/arm/arm1/tool/torque",
    ] {
        assert!(text.contains(entity), "entity {entity} missing from:\n{text}");
    }
    for archetype in [
        "Mesh3D",
        "Boxes3D",
        "Capsules3D",
        "Cylinders3D",
        "Ellipsoids3D",
        "Transform3D",
        "TransformAxes3D",
        "Arrows3D",
    ] {
        assert!(text.contains(archetype), "{archetype} missing from:\n{text}");
    }
    let verify = Command::new(rerun_cli()).args(["rrd", "verify"]).arg(&path).output()?;
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stderr));
    Ok(())
}
