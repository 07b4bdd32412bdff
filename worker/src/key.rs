//! The worker's key: random bytes made once and kept in a file, presented at every
//! registration, so that a coordinator that caught this worker returning wrong results knows it
//! again when it reconnects or restarts. The default file is per user and machine
//! (`$XDG_STATE_HOME/relight/worker.key`, else `~/.local/state/relight/worker.key`): a machine's
//! faulty memory or build is its workers' fault, and workers sharing a key never audit each
//! other. A key is not a secret and no defence against a token holder who lies: with a new
//! file anyone can pose as new (the token is the trust boundary).

use std::io::Write;
use std::path::{Path, PathBuf};

/// Bytes of a new key.
const KEY_BYTES: usize = 32;
/// Largest key file read.
const MAX_KEY_FILE_BYTES: u64 = 4096;

/// The default key file, if a home or state folder is known.
pub fn default_path() -> Option<PathBuf> {
    let state = std::env::var_os("XDG_STATE_HOME")
        .map(PathBuf::from)
        .or_else(|| std::env::var_os("HOME").map(|home| PathBuf::from(home).join(".local/state")))?;
    Some(state.join("relight").join("worker.key"))
}

/// The key in `path`, made there (mode 0600) if the file does not exist.
pub fn load_or_create(path: &Path) -> Result<Vec<u8>, String> {
    if path.exists() {
        let bytes = relight_engine::files::read_capped(path, MAX_KEY_FILE_BYTES, "worker key file")
            .map_err(|e| e.to_string())?;
        if bytes.is_empty() {
            return Err(format!("{}: the worker key file is empty: delete it to make a new key", path.display()));
        }
        return Ok(bytes);
    }
    // Made aside and linked into place: a worker starting beside this one reads a whole key
    // or makes none (the link fails if the file appeared meanwhile; then that one is read).
    if let Some(folder) = path.parent() {
        std::fs::create_dir_all(folder).map_err(|e| format!("{}: {e}", folder.display()))?;
    }
    let aside = path.with_extension(format!("new-{}", std::process::id()));
    let mut options = std::fs::OpenOptions::new();
    options.write(true).create(true).truncate(true);
    #[cfg(unix)]
    std::os::unix::fs::OpenOptionsExt::mode(&mut options, 0o600);
    let written = options.open(&aside).and_then(|mut file| file.write_all(&fresh()));
    written.map_err(|e| format!("{}: cannot write a worker key: {e}", aside.display()))?;
    let linked = std::fs::hard_link(&aside, path);
    let _ = std::fs::remove_file(&aside);
    match linked {
        Ok(()) => load_or_create(path),
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => load_or_create(path),
        Err(e) => Err(format!("{}: cannot create the worker key file: {e}", path.display())),
    }
}

/// New random bytes: the kernel's, else the clock's and process id's mixed (a key needs to be
/// unique, not secret).
pub fn fresh() -> Vec<u8> {
    let mut key = vec![0u8; KEY_BYTES];
    let from_kernel = std::fs::File::open("/dev/urandom").and_then(|mut f| std::io::Read::read_exact(&mut f, &mut key));
    if from_kernel.is_err() {
        let nanos = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).map_or(0, |d| d.as_nanos());
        let mut state = nanos as u64 ^ ((std::process::id() as u64) << 32);
        for piece in key.chunks_mut(8) {
            state = relight_engine::rng::splitmix64(state);
            piece.copy_from_slice(&state.to_le_bytes()[..piece.len()]);
        }
    }
    key
}

/// This machine's name, for the coordinator's log.
pub fn host_name() -> String {
    std::fs::read_to_string("/proc/sys/kernel/hostname")
        .or_else(|_| std::fs::read_to_string("/etc/hostname"))
        .map(|name| name.trim().to_string())
        .ok()
        .filter(|name| !name.is_empty())
        .unwrap_or_else(|| "unknown host".into())
}
