//! Demonstration loaders and validation errors (file, demo, row).

use kgrl_robot_agent::primitives::demos::{load_csv, parse_npy};
use kgrl_robot_agent::primitives::*;
use std::io::Write;
use std::path::Path;

fn npy_bytes(shape: &[usize], data: &[f64], f4: bool) -> Vec<u8> {
    let shape_s = match shape.len() {
        1 => format!("({},)", shape[0]),
        _ => format!("({})", shape.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")),
    };
    let descr = if f4 { "<f4" } else { "<f8" };
    let mut header = format!("{{'descr': '{descr}', 'fortran_order': False, 'shape': {shape_s}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend_from_slice(&(header.len() as u16).to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for v in data {
        if f4 {
            out.extend_from_slice(&(*v as f32).to_le_bytes());
        } else {
            out.extend_from_slice(&v.to_le_bytes());
        }
    }
    out
}

fn demo_data(m: usize, n: usize, o: usize) -> Vec<f64> {
    let mut v = Vec::new();
    for k in 0..m {
        for i in 0..n {
            v.push(i as f64 / (n - 1) as f64);
            for d in 0..o {
                v.push((i as f64 * 0.1 + d as f64 + k as f64 * 0.01).sin());
            }
        }
    }
    v
}

#[test]
fn loads_csv_json_npy_npz_consistently() {
    let dir = tempfile::tempdir().unwrap();
    let (m, n, o) = (3, 20, 6);
    let data = demo_data(m, n, o);
    // CSV, one file per demo, with a header.
    let mut csv_paths = Vec::new();
    for k in 0..m {
        let p = dir.path().join(format!("d{k}.csv"));
        let mut f = std::fs::File::create(&p).unwrap();
        writeln!(f, "t,x,y,z,az,ay,ax").unwrap();
        for i in 0..n {
            let row = &data[(k * n + i) * (o + 1)..(k * n + i + 1) * (o + 1)];
            writeln!(f, "{}", row.iter().map(|v| format!("{v:.17e}")).collect::<Vec<_>>().join(",")).unwrap();
        }
        csv_paths.push(p);
    }
    let a = DemoSet::load(&csv_paths).unwrap();
    // JSON.
    let demos: Vec<Vec<Vec<f64>>> = (0..m)
        .map(|k| (0..n).map(|i| data[(k * n + i) * (o + 1)..(k * n + i + 1) * (o + 1)].to_vec()).collect())
        .collect();
    let jp = dir.path().join("demos.json");
    std::fs::write(&jp, serde_json::to_string(&serde_json::json!({ "demos": demos })).unwrap()).unwrap();
    let b = DemoSet::load(&[&jp]).unwrap();
    // NPY (3-D, f8).
    let np = dir.path().join("demos.npy");
    std::fs::write(&np, npy_bytes(&[m, n, o + 1], &data, false)).unwrap();
    let c = DemoSet::load(&[&np]).unwrap();
    // NPZ with one 2-D member per demo (deflated).
    let zp = dir.path().join("demos.npz");
    {
        let f = std::fs::File::create(&zp).unwrap();
        let mut z = zip::ZipWriter::new(f);
        let opts =
            zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Deflated);
        for k in 0..m {
            z.start_file(format!("arr_{k}.npy"), opts).unwrap();
            z.write_all(&npy_bytes(&[n, o + 1], &data[k * n * (o + 1)..(k + 1) * n * (o + 1)], false))
                .unwrap();
        }
        z.finish().unwrap();
    }
    let d = DemoSet::load(&[&zp]).unwrap();
    assert_eq!(a.demos.len(), m);
    assert_eq!(a.o(), o);
    for set in [&b, &c, &d] {
        assert_eq!(set.demos.len(), m);
        for k in 0..m {
            assert!((&set.demos[k] - &a.demos[k]).amax() < 1e-15);
        }
    }
    assert_eq!(a.data_matrix().nrows(), m * n);
    assert_eq!(a.time_grid().len(), n);
    // f4 npy: equal up to single precision.
    let np4 = dir.path().join("demos4.npy");
    std::fs::write(&np4, npy_bytes(&[m, n, o + 1], &data, true)).unwrap();
    let e = DemoSet::load(&[&np4]).unwrap();
    assert!((&e.demos[1] - &a.demos[1]).amax() < 1e-6);
}

fn err_string(e: PrimitiveError) -> String {
    e.to_string()
}

#[test]
fn validation_errors_name_file_demo_and_row() {
    let dir = tempfile::tempdir().unwrap();
    let good = dir.path().join("good.csv");
    std::fs::write(&good, "0,0,0\n0.5,1,1\n1,2,2\n").unwrap();
    // Non-monotone time at data row 3.
    let bad_t = dir.path().join("bad_t.csv");
    std::fs::write(&bad_t, "t,x,y\n0,0,0\n0.5,1,1\n0.4,2,2\n").unwrap();
    match DemoSet::load(&[&good, &bad_t]) {
        Err(PrimitiveError::NonMonotoneTime { file, demo, row, .. }) => {
            assert_eq!(file, bad_t);
            assert_eq!((demo, row), (0, 3));
        }
        other => panic!("{other:?}"),
    }
    // Non-finite value.
    let nan = dir.path().join("nan.csv");
    std::fs::write(&nan, "0,0,0\n0.5,NaN,1\n1,2,2\n").unwrap();
    let e = DemoSet::load(&[&good, &nan]).unwrap_err();
    assert!(matches!(e, PrimitiveError::NonFinite { row: 2, col: 2, .. }), "{e:?}");
    assert!(err_string(e).contains("nan.csv"));
    // Ragged row.
    let ragged = dir.path().join("ragged.csv");
    std::fs::write(&ragged, "0,0,0\n0.5,1\n1,2,2\n").unwrap();
    let e = load_csv(&ragged).unwrap_err();
    assert!(matches!(e, PrimitiveError::DemoDims { row: 2, expected: 3, found: 2, .. }), "{e:?}");
    // Unequal output dimensions across demos.
    let wide = dir.path().join("wide.csv");
    std::fs::write(&wide, "0,0,0,0\n1,1,1,1\n").unwrap();
    let e = DemoSet::load(&[&good, &wide]).unwrap_err();
    match e {
        PrimitiveError::DemoDims { file, demo: 0, expected: 3, found: 4, .. } => assert_eq!(file, wide),
        other => panic!("{other:?}"),
    }
    // Too few demos.
    assert!(matches!(DemoSet::load(&[&good]), Err(PrimitiveError::TooFew(_))));
    // Unparsable number after data started.
    let junk = dir.path().join("junk.csv");
    std::fs::write(&junk, "0,0,0\n0.5,abc,1\n").unwrap();
    match load_csv(&junk) {
        Err(PrimitiveError::Parse { row: Some(2), .. }) => {}
        other => panic!("{other:?}"),
    }
    // JSON: demo index in a multi-demo file.
    let jp = dir.path().join("d.json");
    std::fs::write(&jp, "[[[0,0],[1,1]], [[0,0],[0,1]]]").unwrap();
    match DemoSet::load(&[&jp]) {
        Err(PrimitiveError::NonMonotoneTime { demo: 1, row: 2, .. }) => {}
        other => panic!("{other:?}"),
    }
    // NPY: unsupported dtype and truncated data.
    let mut bytes = npy_bytes(&[2, 3], &[0.0; 6], false);
    let p = Path::new("x.npy");
    let pos = bytes.windows(3).position(|w| w == b"<f8").unwrap();
    let mut swapped = bytes.clone();
    swapped[pos] = b'>';
    let e = parse_npy(&swapped, p).unwrap_err();
    assert!(e.to_string().contains("dtype"), "{e}");
    bytes.truncate(bytes.len() - 8);
    assert!(parse_npy(&bytes, p).unwrap_err().to_string().contains("truncated"));
    assert!(parse_npy(b"not numpy", p).is_err());
    // A crafted shape whose product overflows: a named error, not a panic.
    let crafted = npy_bytes(&[1 << 32, 1 << 32], &[], false);
    let e = parse_npy(&crafted, p).unwrap_err();
    assert!(e.to_string().contains("more values than memory"), "{e}");
    // Unknown extension.
    assert!(DemoSet::load(&[dir.path().join("x.txtx")]).is_err());
}

#[test]
fn demos_fit_and_gmr_give_a_reference_near_the_demos() {
    let (m, n, o) = (5, 100, 2);
    let mut data = Vec::new();
    for k in 0..m {
        for i in 0..n {
            let t = i as f64 / (n - 1) as f64;
            data.push(t);
            for d in 0..o {
                data.push((3.0 * t + d as f64).sin() + 0.01 * k as f64);
            }
        }
    }
    let arrays = (0..m)
        .map(|k| nalgebra::DMatrix::from_row_slice(n, o + 1, &data[k * n * (o + 1)..(k + 1) * n * (o + 1)]))
        .collect();
    let set = DemoSet::from_arrays(arrays, "mem").unwrap();
    let fit = fit_gmm(&set.data_matrix(), &GmmFitConfig { n_components: 6, seed: 1, ..Default::default() })
        .unwrap();
    let r = gmr(&fit.gmm, &set.time_grid()).unwrap();
    assert_eq!(r.n(), n);
    let mean0 = &set.demos[2];
    let err = (0..n).map(|i| (r.mu[(i, 0)] - mean0[(i, 1)]).abs()).fold(0.0, f64::max);
    assert!(err < 0.05, "GMR mean far from the demos: {err}");
    assert!(r.sigma.iter().all(|s| s.symmetric_eigenvalues().min() > 0.0));
}

/// The loaders never panic on damaged input: thousands of seeded mutations (bytes overwritten
/// with noise or digits, truncations, inserted bytes) of valid `.npy`, CSV and JSON files each
/// give a demonstration set or a named error. (A fuzzing pass CI can run: `cargo-fuzz` needs a
/// nightly toolchain.)
#[test]
fn damaged_demonstration_files_give_errors_never_panics() {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(31);
    let mut mutate = |good: &[u8]| -> Vec<u8> {
        let mut b = good.to_vec();
        for _ in 0..rng.random_range(1..4) {
            match rng.random_range(0..4) {
                0 if !b.is_empty() => {
                    let i = rng.random_range(0..b.len());
                    b[i] = rng.random();
                }
                1 if !b.is_empty() => {
                    let i = rng.random_range(0..b.len());
                    b[i] = b"0123456789-,.e("[rng.random_range(0..15)];
                }
                2 => b.truncate(rng.random_range(0..=b.len())),
                _ => {
                    let i = rng.random_range(0..=b.len());
                    let digits: Vec<u8> =
                        (0..rng.random_range(1..12)).map(|_| b'0' + rng.random_range(0..10)).collect();
                    b.splice(i..i, digits);
                }
            }
        }
        b
    };
    let npy = npy_bytes(&[3, 3], &[0.0, 0.0, 0.0, 0.5, 0.1, 0.2, 1.0, 0.2, 0.4], false);
    let p = Path::new("m.npy");
    let mut refused = 0;
    for _ in 0..5000 {
        refused += parse_npy(&mutate(&npy), p).is_err() as usize;
    }
    assert!(refused > 1000, "mutations reached the checks: {refused} refused");
    let dir = tempfile::tempdir().unwrap();
    let csv = b"t,x,y\n0.0,0.0,0.0\n0.5,0.1,0.2\n1.0,0.2,0.4\n".to_vec();
    let json = b"[[[0.0,0.0,0.0],[0.5,0.1,0.2],[1.0,0.2,0.4]]]".to_vec();
    for (ext, good) in [("csv", &csv), ("json", &json)] {
        let path = dir.path().join(format!("m.{ext}"));
        for _ in 0..800 {
            std::fs::write(&path, mutate(good)).unwrap();
            let _ = DemoSet::load(&[&path]);
        }
    }
}
