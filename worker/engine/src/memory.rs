//! The memory a run may take: `RELIGHT_MEMORY_LIMIT` if set, else the least of Linux's
//! `MemAvailable` and what the cgroup's `memory.max` leaves (a container), else a default.

/// Where the machine's memory is unknown (no `/proc/meminfo`).
pub const DEFAULT_LIMIT: u64 = 16 << 30;

/// Bytes a run may take, and where that figure comes from (for messages).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Memory {
    pub bytes: u64,
    pub source: &'static str,
}

impl Memory {
    pub fn available() -> Memory {
        if let Some(bytes) = std::env::var("RELIGHT_MEMORY_LIMIT").ok().and_then(|v| parse_bytes(&v)) {
            return Memory { bytes, source: "RELIGHT_MEMORY_LIMIT" };
        }
        let system = meminfo_available().map(|bytes| Memory { bytes, source: "available on this machine" });
        let cgroup = cgroup_available().map(|bytes| Memory { bytes, source: "left under this container's memory.max" });
        match (system, cgroup) {
            (Some(a), Some(b)) => std::cmp::min_by_key(a, b, |m| m.bytes),
            (a, b) => a.or(b).unwrap_or(Memory { bytes: DEFAULT_LIMIT, source: "relight's default limit" }),
        }
    }
}

/// `123`, `64K`, `512M`, `2G`, `1T` (binary units; a trailing `B` or `iB` is allowed).
pub fn parse_bytes(text: &str) -> Option<u64> {
    let text = text.trim();
    let digits = text.trim_end_matches(|c: char| c.is_ascii_alphabetic());
    let unit = text[digits.len()..].to_ascii_uppercase();
    let shift = match unit.trim_end_matches("IB").trim_end_matches('B') {
        "" => 0,
        "K" => 10,
        "M" => 20,
        "G" => 30,
        "T" => 40,
        _ => return None,
    };
    digits.trim().parse::<u64>().ok()?.checked_mul(1 << shift)
}

/// A byte count as people read it: `1.5 GiB`.
pub fn human(bytes: u128) -> String {
    let units = ["bytes", "KiB", "MiB", "GiB", "TiB", "PiB"];
    let mut value = bytes as f64;
    let mut unit = 0;
    while value >= 1024.0 && unit + 1 < units.len() {
        value /= 1024.0;
        unit += 1;
    }
    if unit == 0 {
        format!("{bytes} bytes")
    } else {
        format!("{value:.1} {}", units[unit])
    }
}

fn meminfo_available() -> Option<u64> {
    let text = std::fs::read_to_string("/proc/meminfo").ok()?;
    let line = text.lines().find(|l| l.starts_with("MemAvailable:"))?;
    line.split_whitespace().nth(1)?.parse::<u64>().ok()?.checked_mul(1024)
}

fn cgroup_available() -> Option<u64> {
    let max: u64 = std::fs::read_to_string("/sys/fs/cgroup/memory.max").ok()?.trim().parse().ok()?;
    let current: u64 = std::fs::read_to_string("/sys/fs/cgroup/memory.current").ok()?.trim().parse().ok()?;
    Some(max.saturating_sub(current))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn byte_counts_parse_and_print() {
        assert_eq!(parse_bytes("123"), Some(123));
        assert_eq!(parse_bytes("64M"), Some(64 << 20));
        assert_eq!(parse_bytes("2GiB"), Some(2 << 30));
        assert_eq!(parse_bytes("lots"), None);
        assert_eq!(human(1536 << 20), "1.5 GiB");
        assert_eq!(human(12), "12 bytes");
    }
}
