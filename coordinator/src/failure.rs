//! How a `relight` command fails: bad input (exit code 2: the file, line or key is wrong, and
//! the message says how to fix it) or anything else (exit code 1).

/// An error and the exit code it maps to.
#[derive(Debug)]
pub enum Failure {
    Input(String),
    Other(String),
}

impl From<relight_engine::InputError> for Failure {
    fn from(e: relight_engine::InputError) -> Self {
        Failure::Input(e.to_string())
    }
}

impl From<relight_cluster::serve::ServeError> for Failure {
    fn from(e: relight_cluster::serve::ServeError) -> Self {
        match e {
            relight_cluster::serve::ServeError::BadInput(message) => Failure::Input(message),
            relight_cluster::serve::ServeError::Failed(message) => Failure::Other(message),
        }
    }
}

#[cfg(feature = "study")]
impl From<relight_study::Failure> for Failure {
    fn from(e: relight_study::Failure) -> Self {
        match e {
            relight_study::Failure::Input(message) => Failure::Input(message),
            relight_study::Failure::Other(message) => Failure::Other(message),
        }
    }
}

impl Failure {
    /// The exit code: 2 for bad input, 1 for anything else.
    pub fn code(&self) -> i32 {
        match self {
            Failure::Input(_) => 2,
            Failure::Other(_) => 1,
        }
    }
}
