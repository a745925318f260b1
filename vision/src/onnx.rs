//! ONNX models through ONNX Runtime.

use std::path::Path;
use std::sync::Mutex;

use ort::environment::Environment;
use ort::session::Session;
use ort::value::Tensor;

use crate::VisionError;

/// The process's ONNX Runtime environment: `ort` allows only one per process, ever (a second
/// `build` fails even after the first was dropped), so it is built on the first load and kept.
fn environment() -> Result<Environment, VisionError> {
    static ENV: Mutex<Option<Environment>> = Mutex::new(None);
    let mut env = ENV.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some(env) = env.as_ref() {
        return Ok(env.clone());
    }
    let built = ort::init().with_name("kgrl-vision").build()?;
    *env = Some(built.clone());
    Ok(built)
}

/// One loaded ONNX model with a single float input and a single float output.
pub struct OnnxModel {
    session: Session,
    input: String,
    output: String,
}

impl OnnxModel {
    /// Loads `path`. The ONNX Runtime library comes from `ORT_DYLIB_PATH`; any number of models
    /// may be loaded (they share one environment).
    pub fn load(path: &Path) -> Result<Self, VisionError> {
        if !path.is_file() {
            return Err(VisionError::Invalid(format!("onnx model {} does not exist", path.display())));
        }
        let env = environment()?;
        let session = Session::builder(&env)?.commit_from_file(path)?;
        let input = session.inputs().first().map(|i| i.name().to_string());
        let output = session.outputs().first().map(|o| o.name().to_string());
        match (input, output) {
            (Some(input), Some(output)) => Ok(Self { session, input, output }),
            _ => Err(VisionError::Invalid(format!("onnx model {} has no input or output", path.display()))),
        }
    }

    /// The declared shape of the model's input; `-1` marks a dynamic dimension (empty when the
    /// input is not a tensor).
    pub fn input_shape(&self) -> Vec<i64> {
        self.session
            .inputs()
            .first()
            .and_then(|i| i.dtype().tensor_shape())
            .map(|s| s.to_vec())
            .unwrap_or_default()
    }

    /// The declared shape of the model's output; `-1` marks a dynamic dimension (empty when the
    /// output is not a tensor).
    pub fn output_shape(&self) -> Vec<i64> {
        self.session
            .outputs()
            .first()
            .and_then(|o| o.dtype().tensor_shape())
            .map(|s| s.to_vec())
            .unwrap_or_default()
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
