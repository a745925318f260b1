//! ONNX Runtime for real: a tiny model built by scripts/make_onnx_models.py (the `onnx` package),
//! run through `ort` with the PyPI onnxruntime library, numbers checked against a Rust reference.

use kgrl_vision::onnx::OnnxModel;

use crate::common;

#[test]
fn tiny_dense_relu_model_gives_exact_numbers() {
    let dir = common::models();
    let mut model = OnnxModel::load(&dir.path().join("dense_relu.onnx")).unwrap();

    let x: Vec<f32> = vec![1.0, 2.0, 3.0, 4.0, -1.0, 0.5, 2.0, -3.0];
    let (shape, y) = model.run(&[2, 4], x.clone()).unwrap();
    assert_eq!(shape, vec![2, 3]);
    // Reference: the same W, B as the script, in plain Rust.
    let w = |i: usize, j: usize| (i as f32 + 1.0) * (j as f32 - 1.0) + 0.5 * j as f32;
    let b = |j: usize| 0.25 * j as f32 - 0.5;
    let mut expected = Vec::new();
    for r in 0..2 {
        for j in 0..3 {
            let z: f32 = (0..4).map(|i| x[r * 4 + i] * w(i, j)).sum::<f32>() + b(j);
            expected.push(z.max(0.0));
        }
    }
    assert_eq!(y, expected);
    assert!(y.contains(&0.0) && y.iter().any(|&v| v > 0.0), "exercise both Relu branches: {y:?}");

    // Shape errors are named.
    assert!(model.run(&[2, 4], vec![0.0; 7]).unwrap_err().to_string().contains("needs 8 values"));
    assert!(OnnxModel::load(&dir.path().join("missing.onnx")).is_err());
}
