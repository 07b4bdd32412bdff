//! Reading the files a user names: regular files only, and never more than a stated cap.
//!
//! A job, OBJ or MTL that is a device or a pipe (`scene = "/dev/zero"`, `mtllib /dev/urandom`)
//! never ends, and one that is merely huge would be read whole before any check: both ran the
//! machine out of memory. So a file is opened without blocking (a FIFO with no writer would
//! hang `open`), must be a regular file by its own handle's metadata (no window between the
//! check and the read), and is read through `take(cap + 1)`, so that a file growing while it is
//! read cannot exceed its cap either.

use crate::error::{InputError, Result};
use std::io::Read;
use std::path::Path;

/// Largest job file (TOML): 100,000 light positions take about 4 MiB.
pub const MAX_JOB_BYTES: u64 = 16 << 20;
/// Largest OBJ file: a scene of `scene::MAX_PATCHES` faces is about that size.
pub const MAX_OBJ_BYTES: u64 = 1 << 30;
/// Largest MTL file.
pub const MAX_MTL_BYTES: u64 = 16 << 20;

/// A byte count in the unit a person reads (`16 MiB`, `1.5 GiB`).
pub fn human_bytes(bytes: u128) -> String {
    const UNITS: [&str; 7] = ["bytes", "KiB", "MiB", "GiB", "TiB", "PiB", "EiB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < UNITS.len() {
        value /= 1024.0;
        unit += 1;
    }
    let tenths = format!("{value:.1}");
    match unit {
        0 => format!("{bytes} bytes"),
        _ => format!("{} {}", tenths.strip_suffix(".0").unwrap_or(&tenths), UNITS[unit]),
    }
}

/// Reads all of `path`, a regular file of at most `cap` bytes; `what` names it in errors
/// ("job file", "OBJ file", ...). Every failure is one line naming the file and the fix.
pub fn read_capped(path: &Path, cap: u64, what: &str) -> Result<Vec<u8>> {
    let err = |message: String| InputError::file(path, message);
    let file = open_without_blocking(path).map_err(|e| err(format!("cannot read file: {e}")))?;
    let metadata = file.metadata().map_err(|e| err(format!("cannot read file: {e}")))?;
    if !metadata.is_file() {
        let kind = if metadata.is_dir() { "a folder" } else { "a device, pipe or socket" };
        return Err(err(format!("is {kind}, not a regular file: name the {what} itself")));
    }
    if metadata.len() > cap {
        return Err(err(too_large(metadata.len(), cap, what)));
    }
    let mut bytes = Vec::with_capacity(metadata.len() as usize);
    file.take(cap + 1).read_to_end(&mut bytes).map_err(|e| err(format!("cannot read file: {e}")))?;
    if bytes.len() as u64 > cap {
        return Err(err(too_large(bytes.len() as u64, cap, what)));
    }
    Ok(bytes)
}

fn too_large(size: u64, cap: u64, what: &str) -> String {
    format!(
        "{} is more than a {what} may be ({}): relight refuses it before reading it whole",
        human_bytes(size as u128),
        human_bytes(cap as u128)
    )
}

#[cfg(unix)]
fn open_without_blocking(path: &Path) -> std::io::Result<std::fs::File> {
    use std::os::unix::fs::OpenOptionsExt;
    std::fs::OpenOptions::new().read(true).custom_flags(libc::O_NONBLOCK).open(path)
}

#[cfg(not(unix))]
fn open_without_blocking(path: &Path) -> std::io::Result<std::fs::File> {
    std::fs::File::open(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_folders_and_large_files_are_refused() {
        let dir = std::env::temp_dir().join(format!("relight-files-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let file = dir.join("small.txt");
        std::fs::write(&file, b"0123456789").unwrap();
        assert_eq!(read_capped(&file, 10, "job file").unwrap(), b"0123456789");
        let big = read_capped(&file, 9, "job file").unwrap_err().to_string();
        assert!(big.contains("10 bytes is more than a job file may be (9 bytes)"), "{big}");
        let folder = read_capped(&dir, 1 << 20, "OBJ file").unwrap_err().to_string();
        assert!(folder.contains("is a folder, not a regular file"), "{folder}");
        #[cfg(unix)]
        for device in ["/dev/zero", "/dev/urandom"] {
            let e = read_capped(Path::new(device), 1 << 20, "MTL file").unwrap_err().to_string();
            assert!(e.contains("a device, pipe or socket, not a regular file"), "{e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn sizes_read_as_people_write_them() {
        assert_eq!(human_bytes(10), "10 bytes");
        assert_eq!(human_bytes(16 << 20), "16 MiB");
        assert_eq!(human_bytes(3 << 29), "1.5 GiB");
    }
}
