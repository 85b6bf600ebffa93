//! The one error type of the crate. Every message names what is wrong (file, tensor, shape, value)
//! so that a robotics engineer can fix the input without reading our code. Names that come from
//! files or the command line (paths, tensor names) are shown with control characters escaped
//! ([`escape`]), so a message is always one readable line.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
pub enum Error {
    #[error("{}: {}", shown(path), escape(&source.to_string()))]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{}: {msg}", shown(path))]
    Config { path: PathBuf, msg: String },
    #[error("{}: {msg}", shown(path))]
    Checkpoint { path: PathBuf, msg: String },
    #[error("{}: tensor `{name}`: {msg}", shown(path))]
    Tensor { path: PathBuf, name: String, msg: String },
    #[error("observation: {0}")]
    Observation(String),
    #[error("guidance: {0}")]
    Guidance(String),
    #[error("{0}")]
    InvalidArgument(String),
    #[error("GPU: {0}")]
    Gpu(String),
    #[error("{0}")]
    Unsupported(String),
    /// A bug in acg itself (an invariant of ours broken), never the caller's input: Python raises
    /// RuntimeError for it, C returns `ACG_STATUS_ERR_INTERNAL`.
    #[error("internal error (a bug in acg, please report it): {0}")]
    Internal(String),
}

pub type Result<T> = std::result::Result<T, Error>;

/// What an error is about, for bindings that map errors onto their language's classes (Python's
/// ValueError / OSError / RuntimeError, the C API's status codes). Decided by the variant alone.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ErrorClass {
    /// The caller's input: an observation, guidance, argument, config, checkpoint or tensor problem.
    Input,
    /// Reading or writing a file failed ([`Error::Io`]).
    Io,
    /// The device: no usable GPU, a GPU failure, or something this build cannot run.
    Device,
    /// A bug in acg ([`Error::Internal`]).
    Internal,
}

impl Error {
    pub fn class(&self) -> ErrorClass {
        match self {
            Error::Io { .. } => ErrorClass::Io,
            Error::Gpu(_) | Error::Unsupported(_) => ErrorClass::Device,
            Error::Internal(_) => ErrorClass::Internal,
            Error::Config { .. }
            | Error::Checkpoint { .. }
            | Error::Tensor { .. }
            | Error::Observation(_)
            | Error::Guidance(_)
            | Error::InvalidArgument(_) => ErrorClass::Input,
        }
    }

    pub fn io(path: impl Into<PathBuf>, source: std::io::Error) -> Self {
        Error::Io { path: path.into(), source }
    }
    pub fn checkpoint(path: impl Into<PathBuf>, msg: impl Into<String>) -> Self {
        Error::Checkpoint { path: path.into(), msg: msg.into() }
    }
    /// An error about one tensor of a file; the name is escaped (it comes from the file).
    pub fn tensor(path: impl Into<PathBuf>, name: impl AsRef<str>, msg: impl Into<String>) -> Self {
        Error::Tensor { path: path.into(), name: escape(name.as_ref()), msg: msg.into() }
    }
}

/// A path for a message, control characters escaped.
pub fn shown(path: &Path) -> String {
    escape(&path.display().to_string())
}

/// `s` with every control character (NUL, newline, escape, …) written as a Rust escape (`\0`,
/// `\n`, `\u{1b}`) and everything else, non-ASCII letters included, as it is.
pub fn escape(s: &str) -> String {
    if !s.chars().any(char::is_control) {
        return s.to_string();
    }
    s.chars().map(|c| if c.is_control() { c.escape_debug().to_string() } else { c.to_string() }).collect()
}

#[cfg(test)]
mod tests {
    use super::escape;

    #[test]
    fn control_characters_are_escaped() {
        assert_eq!(escape("a\0b\nc\u{1b}[31m σ"), "a\\0b\\nc\\u{1b}[31m σ");
        assert_eq!(escape("plain σ"), "plain σ");
    }
}
