//! ONNX models through ONNX Runtime.

use std::path::Path;

use ort::session::Session;
use ort::value::Tensor;

use crate::VisionError;

/// One loaded ONNX model with a single float input and a single float output.
pub struct OnnxModel {
    session: Session,
    input: String,
    output: String,
}

impl OnnxModel {
    /// Loads `path`. The ONNX Runtime library comes from `ORT_DYLIB_PATH`.
    pub fn load(path: &Path) -> Result<Self, VisionError> {
        if !path.is_file() {
            return Err(VisionError::Invalid(format!("onnx model {} does not exist", path.display())));
        }
        let env = ort::init().with_name("kgrl-vision").build()?;
        let session = Session::builder(&env)?.commit_from_file(path)?;
        let input = session.inputs().first().map(|i| i.name().to_string());
        let output = session.outputs().first().map(|o| o.name().to_string());
        match (input, output) {
            (Some(input), Some(output)) => Ok(Self { session, input, output }),
            _ => Err(VisionError::Invalid(format!("onnx model {} has no input or output", path.display()))),
        }
    }

    /// Runs the model on a row-major f32 tensor of `shape`; returns the output shape and data.
    pub fn run(&mut self, shape: &[usize], data: Vec<f32>) -> Result<(Vec<usize>, Vec<f32>), VisionError> {
        let n: usize = shape.iter().product();
        if n != data.len() {
            return Err(VisionError::Invalid(format!(
                "onnx input: shape {shape:?} needs {n} values, got {}",
                data.len()
            )));
        }
        let tensor = Tensor::from_array((shape.to_vec(), data.into_boxed_slice()))?;
        let outputs = self.session.run(ort::inputs![self.input.as_str() => tensor])?;
        let (out_shape, values) = outputs[self.output.as_str()].try_extract_tensor::<f32>()?;
        Ok((out_shape.iter().map(|&d| d as usize).collect(), values.to_vec()))
    }
}
