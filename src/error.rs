//! The crate's error type for user data: every error names the file (when there is one) and the problem.

use std::fmt;
use std::path::{Path, PathBuf};

/// An error about user input: which file, and what is wrong with it.
#[derive(Debug)]
pub struct Error {
    /// The file or directory concerned, if any.
    pub path: Option<PathBuf>,
    /// What is wrong, in words.
    pub message: String,
}

/// Result with [`Error`].
pub type Result<T> = std::result::Result<T, Error>;

impl Error {
    /// An error about a file.
    pub fn at(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Self {
            path: Some(path.as_ref().to_path_buf()),
            message: message.into(),
        }
    }
    /// An error not tied to a file (bad arguments, configs given inline).
    pub fn msg(message: impl Into<String>) -> Self {
        Self {
            path: None,
            message: message.into(),
        }
    }
}

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.path {
            Some(p) => write!(f, "{}: {}", p.display(), self.message),
            None => write!(f, "{}", self.message),
        }
    }
}

impl std::error::Error for Error {}

/// Attaches a path to I/O and parse errors.
pub trait Context<T> {
    /// Maps the error to an [`Error`] about `path`.
    fn at(self, path: &Path) -> Result<T>;
}

impl<T, E: fmt::Display> Context<T> for std::result::Result<T, E> {
    fn at(self, path: &Path) -> Result<T> {
        self.map_err(|e| Error::at(path, e.to_string()))
    }
}
