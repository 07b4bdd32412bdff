//! What a study's points time: wall seconds (the default), or the process's CPU seconds (user +
//! system, every thread) for a study on a machine shared with other work, where a render's wall
//! time depends on what else runs (docs/qmc.md measured the same bits 0.44x and 1.50x of
//! classical in wall time within one run at load 15 on 2 cores). CPU seconds count the work done,
//! not the waiting; where they cannot be read (not unix), the wall clock.

use serde::Deserialize;
use std::time::Instant;

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Clock {
    #[default]
    Wall,
    Cpu,
}

impl Clock {
    /// A stopwatch started now.
    pub fn start(self) -> Stopwatch {
        Stopwatch { clock: self, wall: Instant::now(), cpu: cpu_seconds() }
    }
}

pub struct Stopwatch {
    clock: Clock,
    wall: Instant,
    cpu: Option<f64>,
}

impl Stopwatch {
    /// Seconds since the start, on the stopwatch's clock.
    pub fn seconds(&self) -> f64 {
        match (self.clock, self.cpu, cpu_seconds()) {
            (Clock::Cpu, Some(start), Some(now)) => now - start,
            _ => self.wall.elapsed().as_secs_f64(),
        }
    }
}

/// The process's CPU seconds, every thread (the engine's clock, which the plan's pilot reads too).
fn cpu_seconds() -> Option<f64> {
    relight_engine::cpu::process_seconds()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_seconds_count_work_not_sleep() {
        let watch = Clock::Cpu.start();
        std::thread::sleep(std::time::Duration::from_millis(200));
        let slept = watch.seconds();
        // Work until 0.1 CPU seconds are counted, however loaded the machine (a fixed 200 ms of
        // wall clock gave a thread under a load of 9 on 2 cores less than 0.1 s of CPU); the wall
        // deadline only keeps a broken clock from hanging the test.
        let mut x = 0u64;
        let spin = Instant::now();
        while watch.seconds() - slept < 0.1 && spin.elapsed().as_secs() < 120 {
            for _ in 0..100_000 {
                x = std::hint::black_box(x.wrapping_mul(6364136223846793005).wrapping_add(1));
            }
        }
        let worked = watch.seconds() - slept;
        assert!(slept < 0.1, "sleeping counted {slept} CPU seconds");
        assert!(worked >= 0.1, "{:.1} s of work counted {worked} CPU seconds", spin.elapsed().as_secs_f64());
    }
}
