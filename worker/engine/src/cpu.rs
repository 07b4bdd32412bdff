//! CPU time where the system keeps it: what the plan's pilot and the coordinator's report measure
//! (on a shared machine the wall clock also counts the time other processes held the core).

/// This thread's CPU seconds so far (`CLOCK_THREAD_CPUTIME_ID`), where the system has it.
pub fn thread_seconds() -> Option<f64> {
    clock_seconds(Clock::Thread)
}

/// This process's CPU seconds so far, all its threads (`CLOCK_PROCESS_CPUTIME_ID`), where the
/// system has it.
pub fn process_seconds() -> Option<f64> {
    clock_seconds(Clock::Process)
}

enum Clock {
    Thread,
    Process,
}

fn clock_seconds(clock: Clock) -> Option<f64> {
    #[cfg(unix)]
    {
        let id = match clock {
            Clock::Thread => libc::CLOCK_THREAD_CPUTIME_ID,
            Clock::Process => libc::CLOCK_PROCESS_CPUTIME_ID,
        };
        let mut time = libc::timespec { tv_sec: 0, tv_nsec: 0 };
        // SAFETY: `time` is a valid timespec to write; the call reads nothing else.
        let status = unsafe { libc::clock_gettime(id, &mut time) };
        (status == 0).then(|| time.tv_sec as f64 + time.tv_nsec as f64 * 1e-9)
    }
    #[cfg(not(unix))]
    {
        let _ = clock;
        None
    }
}

/// CPU seconds of this thread that `work` took (0 where the system keeps none), and its value.
pub fn thread_seconds_of<T>(work: impl FnOnce() -> T) -> (f64, T) {
    let before = thread_seconds();
    let value = work();
    let seconds = match (before, thread_seconds()) {
        (Some(a), Some(b)) if b > a => b - a,
        _ => 0.0,
    };
    (seconds, value)
}

#[cfg(test)]
mod tests {
    /// Work shows as this thread's CPU time, and in the process's.
    #[test]
    #[cfg(unix)]
    fn work_takes_cpu_time() {
        let process = super::process_seconds().unwrap();
        let (seconds, sum) = super::thread_seconds_of(|| (0..20_000_000u64).map(std::hint::black_box).sum::<u64>());
        assert!(sum > 0 && seconds > 0.0, "{seconds}");
        assert!(super::process_seconds().unwrap() - process >= seconds * 0.99);
    }
}
