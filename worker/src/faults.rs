//! Fault injection for tests (docs/testing.md): `RELIGHT_FAULT_CORRUPT_EVERY=K` in a worker's
//! environment makes it add one unit (`Phi_ref / N`, one full-weight deposit: bit 36 of the
//! fixed point) to one accumulator of every K-th result it traces — a change no plausibility
//! bound can see (a hit deposits up to a unit), as a flipped bit in memory or a miscompiled
//! build would make, and large enough to show in radiosity.npy's f32 values (a change of the
//! last fixed-point bit alone mostly rounds away there) — so that tests can check the
//! coordinator's verification catches it.

use relight_engine::Partial;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::OnceLock;

pub const CORRUPT_EVERY: &str = "RELIGHT_FAULT_CORRUPT_EVERY";

/// `K` of `RELIGHT_FAULT_CORRUPT_EVERY`, if set: a positive integer, else a one-line error.
pub fn corrupt_every() -> Result<Option<u64>, String> {
    match std::env::var(CORRUPT_EVERY) {
        Err(_) => Ok(None),
        Ok(text) => match text.trim().parse::<u64>() {
            Ok(k) if k > 0 => Ok(Some(k)),
            _ => Err(format!("{CORRUPT_EVERY}={text}: give a positive whole number K (every K-th result is altered)")),
        },
    }
}

static EVERY: OnceLock<Option<u64>> = OnceLock::new();
static TRACED: AtomicU64 = AtomicU64::new(0);

/// Reads the switch once (the worker checks it at start).
pub fn init(every: Option<u64>) {
    let _ = EVERY.set(every);
}

/// Counts one traced result and alters it if it is a K-th: one value, one unit. Says so on
/// stderr (the worker's log), with the batch.
pub fn apply(batch: u64, partial: &mut Partial) {
    let Some(every) = EVERY.get().copied().flatten() else { return };
    let n = TRACED.fetch_add(1, Ordering::Relaxed) + 1;
    if n % every != 0 || partial.values.is_empty() {
        return;
    }
    let index = (n.wrapping_mul(0x9E37_79B9) % partial.values.len() as u64) as usize;
    partial.values[index] = partial.values[index].wrapping_add(1 << relight_engine::accum::FRACTION_BITS);
    eprintln!("relight-worker: fault injection: result {n} (batch {batch}) altered: value {index} + 1 unit");
}
