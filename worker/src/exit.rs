//! How `relight-worker` ends: its exit codes, and the failure that carries one.
//!
//! README.md's table of worker exit codes is checked against [`ExitCode::ALL`] and
//! [`ExitCode::meaning`] (`tests/exit_codes.rs`), so the two cannot drift apart.

use std::fmt;

/// The worker's exit code.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExitCode {
    /// The job is done.
    Done = 0,
    /// The coordinator is unreachable (after `--connect-timeout`), or another failure.
    Failed = 1,
    /// Bad arguments or token file.
    BadArguments = 2,
    /// The coordinator refused the token.
    WrongToken = 3,
    /// The coordinator runs another protocol or engine version, plans the job otherwise, or
    /// resolves it to another run (`relight_engine::identity`).
    IncompatibleVersion = 4,
    /// The coordinator blocklisted this worker (it returned bits that differ from another's).
    Blocklisted = 5,
}

impl ExitCode {
    /// Every exit code, in numeric order.
    pub const ALL: [ExitCode; 6] = [
        ExitCode::Done,
        ExitCode::Failed,
        ExitCode::BadArguments,
        ExitCode::WrongToken,
        ExitCode::IncompatibleVersion,
        ExitCode::Blocklisted,
    ];

    /// The process exit code.
    pub fn code(self) -> i32 {
        self as i32
    }

    /// What it means, as README.md's table says it.
    pub fn meaning(self) -> &'static str {
        match self {
            ExitCode::Done => "the job is done",
            ExitCode::Failed => "the coordinator is unreachable (after `--connect-timeout`, 60 s), or another failure",
            ExitCode::BadArguments => "bad arguments, token or key file, or fault switch",
            ExitCode::WrongToken => "the coordinator refused the token",
            ExitCode::IncompatibleVersion => {
                "incompatible version (protocol, engine, the job's plan, or the run's identity)"
            }
            ExitCode::Blocklisted => {
                "blocklisted: a result of this worker's key differed from the coordinator's own trace"
            }
        }
    }
}

/// Why the worker stopped before the job was done: one line for stderr and the exit code.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Failure {
    pub exit: ExitCode,
    pub message: String,
}

impl Failure {
    pub fn new(exit: ExitCode, message: impl Into<String>) -> Failure {
        Failure { exit, message: message.into() }
    }
}

impl fmt::Display for Failure {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.message)
    }
}

impl std::error::Error for Failure {}
