//! The coordinator's merge cost per result, on the real path (`Sum::add`: the exact merge into
//! the rolling sum, then into the ledger's subtotal), against the rolling sum's merge alone
//! (`RollingSum::try_merge`: what a result would cost with no ledger), and the ledger's bytes,
//! for results of the paper room's size from 1, 7 and 1,000 worker keys. docs/reliability.md
//! ("Cost") has the numbers; run `cargo run -p relight-cluster --example merge_cost` (the dev
//! profile is optimised) on a quiet machine and read ratios within one run.
//!
//! Two shapes: full reuse (every batch spans every frame: one subtotal per shard) and a reuse
//! window (each batch spans a few frames, spans shifting by one frame a batch).

use relight_cluster::sum::Sum;
use relight_engine::rolling::RollingSum;
use relight_engine::Partial;
use std::time::Instant;

/// Rows of the paper room (11k patches, one side each).
const ROWS: usize = 11_000;
/// Results merged per measurement.
const RESULTS: usize = 48;

struct Shape {
    name: &'static str,
    frames: usize,
    spans: Vec<(usize, usize)>,
}

fn shapes() -> [Shape; 2] {
    [
        Shape { name: "full reuse, 16 frames", frames: 16, spans: vec![(0, 16); RESULTS] },
        Shape { name: "window, 9-frame spans", frames: RESULTS + 8, spans: (0..RESULTS).map(|b| (b, 9)).collect() },
    ]
}

/// Batch `b`'s result over its span: values a real result could hold (well below overflow).
fn result(shape: &Shape, b: usize) -> Partial {
    let (first, count) = shape.spans[b];
    let mut p = Partial::zeroed_span(ROWS, first, count);
    let mut x = 0x9E37_79B9_7F4A_7C15u64 ^ b as u64;
    for v in &mut p.values {
        x = relight_engine::rng::splitmix64(x);
        *v = x >> 24;
    }
    p.stats.paths = 1000;
    p
}

/// Nanoseconds per result of `merge` over every result, best of three runs (each on a fresh sum).
fn best_of_three(results: &[Partial], mut merge: impl FnMut(usize, &Partial) -> usize) -> (f64, usize) {
    let mut best = (f64::MAX, 0);
    for _ in 0..3 {
        let start = Instant::now();
        let mut bytes = 0;
        for (b, r) in results.iter().enumerate() {
            bytes = merge(b, r);
        }
        let ns = start.elapsed().as_nanos() as f64 / results.len() as f64;
        if ns < best.0 {
            best = (ns, bytes);
        }
    }
    best
}

fn main() {
    println!("| shape | result MB | keys | rolling merge alone, ms/result | Sum::add (sum + ledger), ms/result | ratio | ledger MB at the end |");
    println!("|---|---:|---:|---:|---:|---:|---:|");
    for shape in shapes() {
        let results: Vec<Partial> = (0..RESULTS).map(|b| result(&shape, b)).collect();
        let mb = results[0].values.len() as f64 * 8.0 / 1e6;
        let fresh = || RollingSum::new(ROWS, shape.frames, shape.spans.clone());
        let mut rolling = fresh();
        let (alone, _) = best_of_three(&results, |b, r| {
            if b == 0 {
                rolling = fresh();
            }
            assert!(rolling.try_merge(b, r));
            0
        });
        for keys in [1u32, 7, 1000] {
            let mut sum = Sum::new(fresh(), Vec::new());
            let (added, ledger) = best_of_three(&results, |b, r| {
                if b == 0 {
                    sum = Sum::new(fresh(), Vec::new());
                }
                // Key `b mod keys`, as many keys sharing the work in turn.
                sum.add(b as u64, [0; 32], r, 1 + b as u32 % keys).expect("no overflow");
                sum.ledger.bytes()
            });
            println!(
                "| {} | {mb:.1} | {keys} | {:.2} | {:.2} | {:.2} | {:.0} |",
                shape.name,
                alone / 1e6,
                added / 1e6,
                added / alone,
                ledger as f64 / 1e6
            );
        }
    }
}
