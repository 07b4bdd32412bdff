//! Input errors: one line that names the file, the line or key, what is wrong and the fix.
//!
//! Every problem a user can cause (a missing file, a malformed OBJ line, a reflectance out of
//! range …) becomes an [`InputError`]. The `relight` binary prints it on one line and exits with
//! code 2; nothing in the engine panics on bad input.

use std::fmt;
use std::path::{Path, PathBuf};

/// Where in the user's input a problem is.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Location {
    /// The file as a whole (e.g. it cannot be read).
    File,
    /// A 1-based line of a text file (OBJ, MTL, TOML).
    Line(usize),
    /// A key of the job file, dotted (`light.power`).
    Key(String),
    /// A line and the key on it.
    LineKey(usize, String),
}

/// A problem with the user's input, reported as one line.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct InputError {
    pub file: PathBuf,
    pub location: Location,
    pub message: String,
}

impl InputError {
    pub fn new(file: impl AsRef<Path>, location: Location, message: impl Into<String>) -> Self {
        InputError { file: file.as_ref().to_path_buf(), location, message: message.into() }
    }
    pub fn file(file: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Self::new(file, Location::File, message)
    }
    pub fn line(file: impl AsRef<Path>, line: usize, message: impl Into<String>) -> Self {
        Self::new(file, Location::Line(line), message)
    }
    pub fn key(file: impl AsRef<Path>, key: &str, message: impl Into<String>) -> Self {
        Self::new(file, Location::Key(key.to_string()), message)
    }
}

impl fmt::Display for InputError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let file = self.file.display();
        // One line, always: fold any newline a lower layer put into the message.
        let message = self.message.replace('\n', " ");
        match &self.location {
            Location::File => write!(f, "{file}: {message}"),
            Location::Line(line) => write!(f, "{file}:{line}: {message}"),
            Location::Key(key) => write!(f, "{file}: key `{key}`: {message}"),
            Location::LineKey(line, key) => write!(f, "{file}:{line}: key `{key}`: {message}"),
        }
    }
}

impl std::error::Error for InputError {}

pub type Result<T> = std::result::Result<T, InputError>;
