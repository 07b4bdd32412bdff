//! Local worker processes (`relight render --local-workers K`): `relight-worker`s started next
//! to this executable on loopback, which die with their coordinator. On Linux each asks the
//! kernel for SIGKILL when its parent dies (`PR_SET_PDEATHSIG`), so a coordinator killed with
//! SIGKILL leaves no orphans (1,500 were once left tracing for nobody); on every other exit
//! they are killed when [`LocalWorkers`] is dropped.
//!
//! Each is an identity of its own to the verification (its key file `OUT/local-worker-K.key`,
//! kept with the checkpoint so that `--resume` knows them again): another local worker, not the
//! coordinator, re-traces a local worker's audits (docs/reliability.md, "Local workers"). A worker
//! caught returning wrong results exits as blocklisted; the others finish the job.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

/// `relight-worker`'s exit code when the coordinator caught it and refused its key
/// (`ExitCode::Blocklisted`, README's table): the verification worked, the run goes on.
const CAUGHT: i32 = 5;
/// The worker's fault switch (docs/testing.md): set on this process, it reaches the first local
/// worker only, one faulty worker among healthy ones, as a faulty machine's would be.
const CORRUPT_EVERY: &str = "RELIGHT_FAULT_CORRUPT_EVERY";

/// The key file of local worker `index` in the output folder `out`.
pub fn key_file(out: &Path, index: usize) -> PathBuf {
    out.join(format!("local-worker-{index}.key"))
}

/// The running local workers, and the token file they read.
pub struct LocalWorkers {
    children: Vec<Child>,
    token_file: Option<PathBuf>,
}

impl LocalWorkers {
    /// Starts `count` workers of `threads` threads each (default: the cores shared out), pointed at
    /// `address` with `token`, each with its key file in `out` ([`key_file`]). Called from the thread that lives as long as the coordinator (the
    /// kernel sends the parent-death signal when the thread that forked a child ends).
    pub fn spawn(
        count: usize,
        threads: Option<usize>,
        token: &str,
        address: SocketAddr,
        out: &Path,
    ) -> Result<Self, String> {
        let mut workers = LocalWorkers { children: Vec::new(), token_file: None };
        if count == 0 {
            return Ok(workers);
        }
        let exe = std::env::current_exe().map_err(|e| e.to_string())?;
        let worker = exe.with_file_name("relight-worker");
        if !worker.exists() {
            return Err(format!("{} not found: build it with `cargo build -p relight-worker`", worker.display()));
        }
        let token_file = std::env::temp_dir().join(format!("relight-local-token-{}", std::process::id()));
        write_private(&token_file, token)?;
        workers.token_file = Some(token_file.clone());
        let threads = threads.unwrap_or((relight_engine::budget::cores() / count).max(1));
        for index in 0..count {
            let mut command = Command::new(&worker);
            command
                .args(["--coordinator", &format!("http://{address}"), "--threads", &threads.to_string(), "--quiet"])
                .arg("--token-file")
                .arg(&token_file)
                .arg("--key-file")
                .arg(key_file(out, index))
                .stdin(Stdio::null());
            if index > 0 {
                command.env_remove(CORRUPT_EVERY);
            }
            die_with_parent(&mut command);
            // On an error the workers started so far are killed as `workers` drops.
            workers.children.push(command.spawn().map_err(|e| format!("cannot start {}: {e}", worker.display()))?);
        }
        Ok(workers)
    }

    pub fn is_empty(&self) -> bool {
        self.children.is_empty()
    }

    /// The exit status of a worker that failed, if one did (one caught and blocklisted did not:
    /// its results left the sum, and the others trace them again).
    pub fn failed(&mut self) -> Option<ExitStatus> {
        let failure = |s: &ExitStatus| !s.success() && s.code() != Some(CAUGHT);
        self.children.iter_mut().find_map(|c| c.try_wait().ok().flatten().filter(failure))
    }

    /// Whether every worker has exited.
    pub fn all_exited(&mut self) -> bool {
        self.children.iter_mut().all(|c| matches!(c.try_wait(), Ok(Some(_))))
    }
}

impl Drop for LocalWorkers {
    fn drop(&mut self) {
        for child in &mut self.children {
            let _ = child.kill();
            let _ = child.wait();
        }
        if let Some(file) = &self.token_file {
            let _ = std::fs::remove_file(file);
        }
    }
}

/// Has the kernel SIGKILL the child when this process dies, and the child give up at once if
/// it already has (between fork and the request).
#[cfg(target_os = "linux")]
fn die_with_parent(command: &mut Command) {
    use std::os::unix::process::CommandExt;
    let parent = std::process::id() as libc::pid_t;
    // SAFETY: prctl and getppid are async-signal-safe; the closure allocates nothing on success.
    unsafe {
        command.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGKILL) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            if libc::getppid() != parent {
                return Err(std::io::Error::from_raw_os_error(libc::ESRCH));
            }
            Ok(())
        });
    }
}

#[cfg(not(target_os = "linux"))]
fn die_with_parent(_: &mut Command) {}

fn write_private(path: &Path, text: &str) -> Result<(), String> {
    use std::io::Write;
    #[cfg(unix)]
    use std::os::unix::fs::OpenOptionsExt;
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    options.mode(0o600);
    let mut file = options.open(path).map_err(|e| format!("{}: {e}", path.display()))?;
    file.write_all(text.as_bytes()).map_err(|e| format!("{}: {e}", path.display()))
}
