//! Error type of the primitives module.

use std::path::PathBuf;

/// Everything that can go wrong building or evaluating a movement primitive.
///
/// Demonstration errors name the file, the demo (0-based, in load order) and the row (1-based
/// data row, header excluded) where that is meaningful; case-file errors name the offending key.
#[derive(Debug, thiserror::Error)]
pub enum PrimitiveError {
    /// I/O failure while reading a file.
    #[error("{file}: {source}")]
    Io {
        /// The file.
        file: PathBuf,
        /// The underlying error.
        #[source]
        source: std::io::Error,
    },
    /// A file could not be parsed (CSV/JSON/NPY syntax).
    #[error("{file}: demo {demo:?}, row {row:?}: {msg}")]
    Parse {
        /// The file.
        file: PathBuf,
        /// The demo, if known.
        demo: Option<usize>,
        /// The 1-based row, if known.
        row: Option<usize>,
        /// What is wrong.
        msg: String,
    },
    /// A demo row has a different number of columns than expected.
    #[error("{file}: demo {demo}, row {row}: expected {expected} columns (time + outputs), found {found}")]
    DemoDims {
        /// The file.
        file: PathBuf,
        /// The demo.
        demo: usize,
        /// The 1-based row.
        row: usize,
        /// Expected number of columns.
        expected: usize,
        /// Found number of columns.
        found: usize,
    },
    /// A non-finite value in a demo.
    #[error("{file}: demo {demo}, row {row}, column {col}: non-finite value {value}")]
    NonFinite {
        /// The file.
        file: PathBuf,
        /// The demo.
        demo: usize,
        /// The 1-based row.
        row: usize,
        /// The 1-based column.
        col: usize,
        /// The value.
        value: f64,
    },
    /// Time column not strictly increasing.
    #[error("{file}: demo {demo}, row {row}: time {t} is not greater than the previous time {prev}")]
    NonMonotoneTime {
        /// The file.
        file: PathBuf,
        /// The demo.
        demo: usize,
        /// The 1-based row.
        row: usize,
        /// The time at `row`.
        t: f64,
        /// The time at `row - 1`.
        prev: f64,
    },
    /// Fewer than two demos or fewer than two samples in a demo.
    #[error("{0}")]
    TooFew(String),
    /// An invalid argument / configuration; the string names the offending key or parameter.
    #[error("invalid `{key}`: {msg}")]
    Invalid {
        /// The key or parameter name.
        key: String,
        /// What is wrong.
        msg: String,
    },
    /// A matrix that must be symmetric positive definite is not (Cholesky failed).
    #[error("matrix not positive definite: {0}")]
    NotPositiveDefinite(String),
    /// The constraint set admits no output (the dual QP is unbounded below).
    #[error("infeasible constraints: {0}")]
    InfeasibleConstraints(String),
    /// The QP solver did not reach its tolerance.
    #[error("QP solver did not converge (reference index {index}, KKT residual {kkt:e})")]
    QpNotConverged {
        /// The 1-based reference index of the step.
        index: usize,
        /// The KKT residual reached.
        kkt: f64,
    },
    /// A per-step call with wrongly sized buffers.
    #[error("dimension mismatch in `{what}`: expected {expected}, got {got}")]
    Dimension {
        /// What was mis-sized.
        what: &'static str,
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
}

/// Result alias of the module.
pub type Result<T, E = PrimitiveError> = std::result::Result<T, E>;

pub(crate) fn invalid(key: impl Into<String>, msg: impl Into<String>) -> PrimitiveError {
    PrimitiveError::Invalid { key: key.into(), msg: msg.into() }
}
