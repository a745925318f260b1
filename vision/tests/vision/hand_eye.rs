//! Hand-eye calibration (`kgrl_vision::hand_eye`, `vision hand-eye`): synthetic pairs with a
//! known transform and noise (recovery error against noise, both setups), the synthetic board
//! camera end to end through the CLI into a file the vision host loads, and pair sets that cannot
//! give a transform refused by name.

use std::process::Command;

use kgrl_vision::board::{render_board_view, BoardDetector, BoardEstimator, BoardEstimatorParams, BoardSpec};
use kgrl_vision::calibration::load_extrinsics;
use kgrl_vision::estimator::PoseEstimator;
use kgrl_vision::geometry::isometry_from_pose;
use kgrl_vision::hand_eye::{
    calibrate_hand_eye, HandEyeMethod, HandEyePair, HandEyePairs, HandEyeSetup, PoseRecord,
};
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::{Distribution, Normal};

fn iso(t: [f64; 3], axis_angle: [f64; 3]) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(Vector3::from(t)),
        UnitQuaternion::from_scaled_axis(Vector3::from(axis_angle)),
    )
}

/// A random rotation of up to `max_deg` about a random axis.
fn tilt(rng: &mut impl Rng, max_deg: f64) -> UnitQuaternion<f64> {
    let axis =
        Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
    UnitQuaternion::from_scaled_axis(axis.normalize() * rng.random_range(5.0..max_deg).to_radians())
}

/// A small random pose error: translation σ `mm`, rotation σ `deg` per axis.
fn noise(rng: &mut impl Rng, mm: f64, deg: f64) -> Isometry3<f64> {
    if mm == 0.0 && deg == 0.0 {
        return Isometry3::identity();
    }
    let (nt, nr) = (Normal::new(0.0, mm * 1e-3).unwrap(), Normal::new(0.0, deg.to_radians()).unwrap());
    let mut s = |d: &Normal<f64>| d.sample(rng);
    let t = [s(&nt), s(&nt), s(&nt)];
    let r = [s(&nr), s(&nr), s(&nr)];
    iso(t, r)
}

/// `n` pairs for `setup` with the true transform `x`, the camera's board poses perturbed by
/// `noise(mm, deg)`.
fn synthetic_pairs(
    setup: HandEyeSetup,
    x: &Isometry3<f64>,
    n: usize,
    mm: f64,
    deg: f64,
    seed: u64,
) -> HandEyePairs {
    let mut rng = rand::rngs::StdRng::seed_from_u64(seed);
    // Flange poses around a point 0.5 m in front of the base, tool pointing down, tilted up to 30°.
    let down = UnitQuaternion::from_scaled_axis(Vector3::x() * std::f64::consts::PI);
    let base_t_board = iso([0.5, 0.05, 0.0], [0.0, 0.0, 0.3]); // eye-in-hand: the board on the table
    let flange_t_board = iso([0.0, 0.02, 0.06], [0.1, -0.05, 0.2]); // eye-to-hand: the board on the flange
    let pairs = (0..n)
        .map(|_| {
            let p = Vector3::new(
                rng.random_range(0.35..0.6),
                rng.random_range(-0.15..0.15),
                rng.random_range(0.3..0.5),
            );
            let flange = Isometry3::from_parts(Translation3::from(p), tilt(&mut rng, 30.0) * down);
            let camera_t_board = match setup {
                HandEyeSetup::EyeInHand => (flange * x).inverse() * base_t_board,
                HandEyeSetup::EyeToHand => x.inverse() * flange * flange_t_board,
            };
            let measured = camera_t_board * noise(&mut rng, mm, deg);
            HandEyePair {
                flange: PoseRecord::from_isometry(&flange),
                board: PoseRecord::from_isometry(&measured),
            }
        })
        .collect();
    HandEyePairs { pairs }
}

fn error(a: &Isometry3<f64>, b: &Isometry3<f64>) -> (f64, f64) {
    ((a.translation.vector - b.translation.vector).norm(), a.rotation.angle_to(&b.rotation).to_degrees())
}

#[test]
fn synthetic_pairs_recover_the_transform_and_the_error_follows_the_noise() {
    // 15 pairs per calibration, 5 pair sets per noise level, Park's method, 100 resamplings.
    const SETS: u64 = 5;
    let truths = [
        (HandEyeSetup::EyeInHand, iso([0.04, -0.01, 0.09], [0.05, 0.1, -1.5])),
        (HandEyeSetup::EyeToHand, iso([0.45, -0.6, 0.7], [2.0, 0.3, 0.4])),
    ];
    for (setup, x) in truths {
        let mut last_rms = 0.0;
        for (k, (mm, deg)) in [(0.0, 0.0), (0.5, 0.05), (1.0, 0.1), (2.0, 0.2)].into_iter().enumerate() {
            let (mut ss_t, mut ss_r, mut ss_sd, mut worst_res) = (0.0, 0.0, 0.0, 0.0f64);
            for set in 0..SETS {
                let pairs = synthetic_pairs(setup, &x, 15, mm, deg, 100 * k as u64 + set);
                let c = calibrate_hand_eye(&pairs, setup, HandEyeMethod::Park, 100, set).unwrap();
                let (dt, dr) = error(&c.isometry(), &x);
                let var_t: f64 = (0..3).map(|i| c.covariance[i * 7]).sum();
                (ss_t, ss_r, ss_sd) = (ss_t + dt * dt, ss_r + dr * dr, ss_sd + var_t);
                worst_res = c.residual_mm.iter().copied().fold(worst_res, f64::max);
            }
            let n = SETS as f64;
            let (rms_t, rms_r, sd_t) = ((ss_t / n).sqrt(), (ss_r / n).sqrt(), (ss_sd / n).sqrt());
            println!(
                "{setup:?}, board-pose noise σ {mm} mm / {deg}° per axis: RMS error of the transform {:.3} mm, {rms_r:.4}°; \
                 bootstrap σ_t {:.3} mm; residuals up to {worst_res:.3} mm",
                rms_t * 1e3,
                sd_t * 1e3
            );
            if mm == 0.0 {
                assert!(rms_t < 1e-6 && rms_r < 1e-4, "{setup:?}: exact pairs gave {rms_t} m, {rms_r}°");
                assert!(worst_res < 1e-3, "{setup:?}: residuals up to {worst_res} mm");
            } else {
                // The error grows with the noise, stays on the millimetre scale of the noise, and
                // the bootstrap's spread is of its size.
                assert!(rms_t > last_rms, "{setup:?}: RMS error {rms_t} at {mm} mm is not above {last_rms}");
                assert!(
                    rms_t < 5.0 * mm * 1e-3 && rms_r < 3.0 * deg,
                    "{setup:?}, {mm} mm: {rms_t} m, {rms_r}°"
                );
                assert!(
                    (rms_t / 3.0..rms_t * 3.0).contains(&sd_t),
                    "{setup:?}, {mm} mm: RMS {rms_t} m, bootstrap σ {sd_t} m"
                );
            }
            last_rms = rms_t;
        }
    }
}

#[test]
fn eye_to_hand_on_the_synthetic_board_camera_through_the_cli_gives_robot_t_camera() {
    // The camera fixed above the table, a 9×6 chessboard on the flange; 14 poses.
    let x = iso([0.5, -0.45, 0.55], [2.1, 0.2, 0.3]);
    let flange_t_board = iso([-0.1, -0.0625, 0.01], [0.0, 0.0, 0.0]);
    let spec: BoardSpec = "chessboard:9x6:0.025".parse().unwrap();
    let mut detector = BoardDetector::new(spec).unwrap();
    let mut estimator = BoardEstimator::new(spec, BoardEstimatorParams::default()).unwrap();
    let k = Matrix3::new(600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0);
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let centre = Vector3::new(0.1, 0.0625, 0.0);
    let mut pairs = Vec::new();
    for i in 0..14 {
        // The board in view: its centre 0.4–0.6 m ahead, tilted up to 30°.
        let r = tilt(&mut rng, 30.0);
        let ahead = Vector3::new(
            rng.random_range(-0.05..0.05),
            rng.random_range(-0.04..0.04),
            rng.random_range(0.4..0.6),
        );
        let camera_t_board = Isometry3::from_parts(Translation3::from(ahead - r * centre), r);
        let flange = x * camera_t_board * flange_t_board.inverse();
        let img =
            render_board_view(&mut detector, &k, &camera_t_board, (640, 480), 0.8, 3.0, 40 + i).unwrap();
        let est = estimator.estimate(&img, &k, None).unwrap();
        pairs.push(HandEyePair {
            flange: PoseRecord::from_isometry(&flange),
            board: PoseRecord::from_isometry(&isometry_from_pose(&est.pose)),
        });
    }
    let dir = tempfile::tempdir().unwrap();
    let file = dir.path().join("pairs.json");
    std::fs::write(&file, serde_json::to_string(&HandEyePairs { pairs }).unwrap()).unwrap();
    let out = dir.path().join("cam0_robot.yaml");
    let run = Command::new(env!("CARGO_BIN_EXE_vision"))
        .args(["hand-eye", "--pairs"])
        .arg(&file)
        .args(["--setup", "eye-to-hand", "--out"])
        .arg(&out)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&run.stdout);
    assert!(run.status.success(), "{stdout}{}", String::from_utf8_lossy(&run.stderr));
    println!("{stdout}");
    let robot_t_camera = load_extrinsics(&out).expect("the vision host reads what hand-eye wrote");
    let (dt, dr) = error(&robot_t_camera, &x);
    println!(
        "eye-to-hand on the synthetic camera: robot_T_camera within {:.3} mm and {dr:.4}° of the truth",
        dt * 1e3
    );
    assert!(dt < 1e-3 && dr < 0.1, "{} mm, {dr}°", dt * 1e3);
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("cam0_robot.report.json")).unwrap()).unwrap();
    assert_eq!(report["residual_mm"].as_array().map(Vec::len), Some(14));
    assert_eq!(report["setup"], "eye-to-hand");

    // Bad input through the CLI: named, nothing written.
    let bad = Command::new(env!("CARGO_BIN_EXE_vision"))
        .args(["hand-eye", "--pairs"])
        .arg(&file)
        .args(["--setup", "eye-on-hand", "--out"])
        .arg(dir.path().join("never.yaml"))
        .output()
        .unwrap();
    assert!(!bad.status.success());
    assert!(String::from_utf8_lossy(&bad.stderr).contains("--setup `eye-on-hand`"));
    assert!(!dir.path().join("never.yaml").exists());
}

#[test]
fn pair_sets_that_cannot_give_a_transform_are_refused_by_name() {
    let x = iso([0.04, -0.01, 0.09], [0.05, 0.1, -1.5]);
    let setup = HandEyeSetup::EyeInHand;
    let err =
        |p: &HandEyePairs| calibrate_hand_eye(p, setup, HandEyeMethod::Tsai, 0, 0).unwrap_err().to_string();
    let good = synthetic_pairs(setup, &x, 8, 0.0, 0.0, 3);
    assert!(calibrate_hand_eye(&good, setup, HandEyeMethod::Tsai, 0, 0).is_ok());
    let two = HandEyePairs { pairs: good.pairs[..2].to_vec() };
    assert!(err(&two).contains("at least 3"), "{}", err(&two));
    let mut not_unit = good.clone();
    not_unit.pairs[4].board.orientation = [0.1, 0.2, 0.3, 0.4];
    assert!(
        err(&not_unit).contains("pair 4: board: orientation is not a unit quaternion"),
        "{}",
        err(&not_unit)
    );
    let mut nan = good.clone();
    nan.pairs[1].flange.position[2] = f64::NAN;
    assert!(err(&nan).contains("pair 1: flange: non-finite"), "{}", err(&nan));
    // The board moved between pairs 5 and 6 (turned by 20°): not one rigid setup.
    let mut moved = good.clone();
    for p in &mut moved.pairs[6..] {
        let b = p.board.to_isometry("b").unwrap() * iso([0.0, 0.0, 0.0], [0.0, 0.0, 20f64.to_radians()]);
        p.board = PoseRecord::from_isometry(&b);
    }
    assert!(err(&moved).contains("not from one rigid setup"), "{}", err(&moved));
    // The wrong setup keeps every rotation angle (A and its inverse's conjugate turn alike), so
    // it passes the rigidity check, but its residuals give it away.
    let wrong = calibrate_hand_eye(&good, HandEyeSetup::EyeToHand, HandEyeMethod::Tsai, 0, 0).unwrap();
    let worst = wrong.residual_mm.iter().copied().fold(0.0f64, f64::max);
    assert!(worst > 10.0, "the wrong setup's residuals are only {worst} mm");
    // Every motion about one axis: the transform is not determined.
    let base_t_board = iso([0.5, 0.05, 0.0], [0.0, 0.0, 0.3]);
    let one_axis = HandEyePairs {
        pairs: (0..6)
            .map(|i| {
                let flange = iso([0.5, 0.0, 0.4], [std::f64::consts::PI, 0.0, 0.0])
                    * iso([0.0, 0.0, 0.0], [0.0, 0.0, 0.2 * i as f64]);
                let board = (flange * x).inverse() * base_t_board;
                HandEyePair {
                    flange: PoseRecord::from_isometry(&flange),
                    board: PoseRecord::from_isometry(&board),
                }
            })
            .collect(),
    };
    assert!(err(&one_axis).contains("do not turn about two axes"), "{}", err(&one_axis));
    // A pairs file that is not JSON of pairs is named with its path.
    let dir = tempfile::tempdir().unwrap();
    let f = dir.path().join("p.json");
    std::fs::write(&f, r#"{"pairs": [{"flange": {"position": [0, 0, 0]}}]}"#).unwrap();
    let e = HandEyePairs::load(&f).unwrap_err().to_string();
    assert!(e.contains("p.json") && e.contains("orientation"), "{e}");
}
