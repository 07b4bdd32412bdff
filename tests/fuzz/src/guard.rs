//! What outlives a crash: the input being executed is saved when the process aborts (a failed
//! allocation, a stack overflow, a panic while panicking) and when an execution hangs, so every
//! finding can be replayed. The abort handler does only async-signal-safe things (`open`,
//! `write`, `close` on a path prepared before the run).

use std::ffi::CString;
use std::sync::atomic::{AtomicPtr, AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

static INPUT: AtomicPtr<u8> = AtomicPtr::new(std::ptr::null_mut());
static INPUT_LEN: AtomicUsize = AtomicUsize::new(0);
/// Where an aborting run's input goes (a leaked `CString`: the handler reads it).
static ABORT_PATH: AtomicPtr<libc::c_char> = AtomicPtr::new(std::ptr::null_mut());
/// Where a hanging run's input goes.
static HANG_PATH: AtomicPtr<libc::c_char> = AtomicPtr::new(std::ptr::null_mut());
static WATCHDOG: std::sync::Once = std::sync::Once::new();
/// Milliseconds since [`EPOCH`] when the current execution started, 0 between executions.
static STARTED: AtomicU64 = AtomicU64::new(0);
static EPOCH: std::sync::OnceLock<Instant> = std::sync::OnceLock::new();

/// Marks `input` as the one executing (it must stay alive and unmoved until [`finished`]).
pub fn executing(input: &[u8]) {
    INPUT_LEN.store(0, Ordering::SeqCst);
    INPUT.store(input.as_ptr() as *mut u8, Ordering::SeqCst);
    INPUT_LEN.store(input.len(), Ordering::SeqCst);
    let epoch = EPOCH.get_or_init(Instant::now);
    STARTED.store(epoch.elapsed().as_millis() as u64 + 1, Ordering::SeqCst);
}

pub fn finished() {
    STARTED.store(0, Ordering::SeqCst);
    INPUT_LEN.store(0, Ordering::SeqCst);
}

/// Writes the executing input to `path` with raw system calls only.
fn dump(path: *const libc::c_char) {
    let (data, len) = (INPUT.load(Ordering::SeqCst), INPUT_LEN.load(Ordering::SeqCst));
    if path.is_null() || data.is_null() {
        return;
    }
    // SAFETY: `path` is a leaked NUL-terminated string; `data..data+len` is the input slice the
    // main thread keeps alive while it executes (see `executing`).
    unsafe {
        let fd = libc::open(path, libc::O_WRONLY | libc::O_CREAT | libc::O_TRUNC, 0o644);
        if fd >= 0 {
            libc::write(fd, data as *const libc::c_void, len as _);
            libc::close(fd);
        }
    }
}

extern "C" fn on_abort(_: libc::c_int) {
    dump(ABORT_PATH.load(Ordering::SeqCst));
    let note = b"relight-fuzz: aborted; the input is saved as the target's -abort.bin finding\n";
    // SAFETY: writing a static buffer to stderr, then the default action (the abort goes on).
    unsafe {
        libc::write(2, note.as_ptr() as *const libc::c_void, note.len() as _);
        libc::signal(libc::SIGABRT, libc::SIG_DFL);
        libc::raise(libc::SIGABRT);
    }
}

/// Installs the abort handler (the input goes to `abort_path`) and a watchdog that saves the
/// input to `hang_path` and exits with status 3 when one execution runs longer than `limit`
/// (once per process; later calls change the paths).
pub fn install(abort_path: &str, hang_path: &str, limit: Duration) {
    EPOCH.get_or_init(Instant::now);
    let leak = |path: &str| CString::new(path).expect("a path without NUL").into_raw();
    ABORT_PATH.store(leak(abort_path), Ordering::SeqCst);
    HANG_PATH.store(leak(hang_path), Ordering::SeqCst);
    // SAFETY: installing a handler that only makes async-signal-safe calls.
    unsafe {
        libc::signal(libc::SIGABRT, on_abort as *const () as libc::sighandler_t);
    }
    WATCHDOG.call_once(|| {
        std::thread::spawn(move || loop {
            std::thread::sleep(Duration::from_millis(100));
            let started = STARTED.load(Ordering::SeqCst);
            let now = EPOCH.get().expect("set above").elapsed().as_millis() as u64 + 1;
            if started != 0 && now.saturating_sub(started) > limit.as_millis() as u64 {
                let path = HANG_PATH.load(Ordering::SeqCst);
                dump(path);
                // SAFETY: a leaked NUL-terminated string (set above).
                let shown = unsafe { std::ffi::CStr::from_ptr(path) }.to_string_lossy();
                eprintln!("relight-fuzz: an execution ran over {limit:?} (a hang); its input is {shown}");
                // SAFETY: ending the process at once; the main thread is stuck in the execution.
                unsafe { libc::_exit(3) };
            }
        });
    });
}
