//! Local worker processes (`relight render --local-workers K`): `relight-worker`s started next
//! to this executable on loopback, which die with their coordinator. On Linux each asks the
//! kernel for SIGKILL when its parent dies (`PR_SET_PDEATHSIG`), so a coordinator killed with
//! SIGKILL leaves no orphans (1,500 were once left tracing for nobody); on every other exit
//! they are killed when [`LocalWorkers`] is dropped.

use std::net::SocketAddr;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Stdio};

/// The running local workers, and the token file they read.
pub struct LocalWorkers {
    children: Vec<Child>,
    token_file: Option<PathBuf>,
}

impl LocalWorkers {
    /// Starts `count` workers of `threads` threads each (default: the cores shared out), pointed at
    /// `address` with `token`. Called from the thread that lives as long as the coordinator (the
    /// kernel sends the parent-death signal when the thread that forked a child ends).
    pub fn spawn(count: usize, threads: Option<usize>, token: &str, address: SocketAddr) -> Result<Self, String> {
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
        for _ in 0..count {
            let mut command = Command::new(&worker);
            command
                .args(["--coordinator", &format!("http://{address}"), "--threads", &threads.to_string(), "--quiet"])
                .arg("--token-file")
                .arg(&token_file)
                .stdin(Stdio::null());
            die_with_parent(&mut command);
            // On an error the workers started so far are killed as `workers` drops.
            workers.children.push(command.spawn().map_err(|e| format!("cannot start {}: {e}", worker.display()))?);
        }
        Ok(workers)
    }

    pub fn is_empty(&self) -> bool {
        self.children.is_empty()
    }

    /// The exit status of a worker that failed, if one did.
    pub fn failed(&mut self) -> Option<ExitStatus> {
        self.children.iter_mut().find_map(|c| c.try_wait().ok().flatten().filter(|s| !s.success()))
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
