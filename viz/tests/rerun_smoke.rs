//! The real Rerun SDK: save points, line strips, ellipsoids and scalars to an `.rrd` file, then
//! read it back with the installed viewer's CLI (`rerun rrd print`, from the venv's rerun-sdk).

use std::path::PathBuf;
use std::process::Command;

use kgrl_viz::ellipsoid::covariance_ellipsoid;
use kgrl_viz::{open_recording, Sink};

fn rerun_cli() -> PathBuf {
    std::env::var_os("CARGO_MANIFEST_DIR")
        .map(PathBuf::from)
        .unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")))
        .parent()
        .unwrap()
        .join(".venv/bin/rerun")
}

#[test]
fn rrd_file_holds_every_entity_and_the_cli_reads_it() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let path = dir.path().join("smoke.rrd");
    let rec = open_recording("kgrl-smoke", &Sink::File(path.clone()))?;
    rec.log_static(
        "world/points",
        &rerun::Points3D::new([(0.0, 0.0, 0.0), (0.1, 0.2, 0.3)]).with_radii([0.01]),
    )?;
    let strip: Vec<[f32; 3]> =
        (0..50).map(|i| [i as f32 * 0.01, (i as f32 * 0.1).sin() * 0.1, 0.0]).collect();
    rec.log_static("world/trajectory", &rerun::LineStrips3D::new([strip]))?;
    let (half, q) = covariance_ellipsoid(&[1e-3, 0.0, 0.0, 0.0, 2.5e-4, 0.0, 0.0, 0.0, 1e-6], 2.0);
    rec.log_static(
        "world/target/cov_2sigma",
        &rerun::Ellipsoids3D::from_centers_and_half_sizes([(0.469, 0.088, 0.0)], [half])
            .with_quaternions([rerun::Quaternion::from_xyzw(q)]),
    )?;
    for i in 0..20 {
        rec.set_time_sequence("episode", i);
        rec.log("curves/return", &rerun::Scalars::single(-50.0 + i as f64))?;
    }
    rec.flush_blocking()?;
    drop(rec);
    assert!(std::fs::metadata(&path)?.len() > 0);

    let out = Command::new(rerun_cli()).args(["rrd", "print"]).arg(&path).output()?;
    assert!(out.status.success(), "rerun rrd print failed: {}", String::from_utf8_lossy(&out.stderr));
    let text = String::from_utf8_lossy(&out.stdout);
    for entity in ["/world/points", "/world/trajectory", "/world/target/cov_2sigma", "/curves/return"] {
        assert!(text.contains(entity), "entity {entity} missing from:\n{text}");
    }
    for component in ["Points3D", "LineStrips3D", "Ellipsoids3D", "Scalars"] {
        assert!(text.contains(component), "{component} missing from:\n{text}");
    }
    let verify = Command::new(rerun_cli()).args(["rrd", "verify"]).arg(&path).output()?;
    assert!(verify.status.success(), "{}", String::from_utf8_lossy(&verify.stderr));
    Ok(())
}
