//! The error type of gac-nn: file I/O and tensor-level problems, always naming the tensor.

use std::fmt;

#[derive(Debug)]
pub enum NnError {
    Io {
        path: String,
        source: std::io::Error,
    },
    /// The file is not valid safetensors (truncated, corrupt header, ...).
    Format {
        path: String,
        message: String,
    },
    MissingTensor {
        path: String,
        name: String,
    },
    UnexpectedTensor {
        path: String,
        name: String,
    },
    ShapeMismatch {
        path: String,
        name: String,
        expected: Vec<usize>,
        found: Vec<usize>,
    },
    DtypeMismatch {
        path: String,
        name: String,
        expected: String,
        found: String,
    },
    NonFinite {
        path: String,
        name: String,
        index: usize,
    },
    Invalid(String),
}

impl fmt::Display for NnError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            NnError::Io { path, source } => write!(f, "{path}: {source}"),
            NnError::Format { path, message } => {
                write!(f, "{path}: not a valid safetensors file (truncated or corrupt?): {message}")
            }
            NnError::MissingTensor { path, name } => write!(f, "{path}: tensor `{name}` is missing"),
            NnError::UnexpectedTensor { path, name } => {
                write!(f, "{path}: tensor `{name}` is not a parameter of this network")
            }
            NnError::ShapeMismatch { path, name, expected, found } => {
                write!(f, "{path}: tensor `{name}` has shape {found:?}, expected {expected:?}")
            }
            NnError::DtypeMismatch { path, name, expected, found } => {
                write!(f, "{path}: tensor `{name}` has dtype {found}, expected {expected}")
            }
            NnError::NonFinite { path, name, index } => {
                write!(f, "{path}: tensor `{name}` holds a NaN or infinite value at index {index}")
            }
            NnError::Invalid(message) => f.write_str(message),
        }
    }
}

impl std::error::Error for NnError {
    fn source(&self) -> Option<&(dyn std::error::Error + 'static)> {
        match self {
            NnError::Io { source, .. } => Some(source),
            _ => None,
        }
    }
}
