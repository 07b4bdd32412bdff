//! Who the workers are, for the live page: what each said when it registered (name, threads),
//! where it connected from, and what it has had merged. The scheduler keeps what decides
//! (leases, heartbeats, blocklist); this keeps what is only shown.

use super::scheduler::WorkerId;
use std::collections::BTreeMap;
use std::net::SocketAddr;
use std::sync::Mutex;

/// Longest worker name kept (names come from the workers).
pub const MAX_NAME_CHARS: usize = 128;

#[derive(Clone, Debug, Default, PartialEq)]
pub struct Entry {
    pub name: String,
    pub address: Option<SocketAddr>,
    pub threads: u32,
    /// Milliseconds since the coordinator started, when it registered.
    pub joined_millis: u64,
    pub merged_batches: u64,
    pub merged_paths: u64,
}

/// One entry per registered worker: at most the scheduler's `max_workers`, since only
/// registered workers are added.
#[derive(Debug, Default)]
pub struct Roster {
    entries: Mutex<BTreeMap<WorkerId, Entry>>,
}

impl Roster {
    pub fn joined(&self, worker: WorkerId, name: &str, address: Option<SocketAddr>, threads: u32, now: u64) {
        let name: String = name.chars().filter(|c| !c.is_control()).take(MAX_NAME_CHARS).collect();
        let entry = Entry { name, address, threads, joined_millis: now, ..Entry::default() };
        self.entries.lock().expect("roster lock").insert(worker, entry);
    }

    /// A batch of `paths` path ids from `worker` was merged.
    pub fn merged(&self, worker: WorkerId, paths: u64) {
        if let Some(entry) = self.entries.lock().expect("roster lock").get_mut(&worker) {
            entry.merged_batches += 1;
            entry.merged_paths += paths;
        }
    }

    pub fn entries(&self) -> BTreeMap<WorkerId, Entry> {
        self.entries.lock().expect("roster lock").clone()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_are_bounded_and_merges_counted() {
        let roster = Roster::default();
        roster.joined(3, &format!("host\n{}", "x".repeat(500)), None, 4, 10);
        roster.merged(3, 100);
        roster.merged(3, 50);
        roster.merged(9, 1); // never registered: ignored
        let entries = roster.entries();
        assert_eq!(entries.len(), 1);
        let entry = &entries[&3];
        assert_eq!(entry.name.chars().count(), MAX_NAME_CHARS);
        assert!(!entry.name.contains('\n'));
        assert_eq!((entry.merged_batches, entry.merged_paths, entry.threads), (2, 150, 4));
    }
}
