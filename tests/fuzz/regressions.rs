//! Every finding of the fuzzer, kept: each saved input under `tests/fuzz/regressions/TARGET/`
//! runs through its target and must be refused or accepted cleanly (no panic, within the
//! allocation limit, the oracle content); then a short seeded run of every target.

use relight_fuzz::driver::{self, Options};
use relight_fuzz::targets;
use std::path::Path;
use std::time::Duration;

#[test]
fn saved_findings_are_refused_cleanly() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions");
    let mut replayed = 0;
    for name in targets::NAMES {
        let Ok(entries) = std::fs::read_dir(root.join(name)) else { continue };
        let mut target = targets::by_name(name).expect("a listed target");
        for entry in entries {
            let path = entry.expect("a directory entry").path();
            let input = std::fs::read(&path).expect("a saved finding");
            let (outcome, _) = driver::guarded(target.as_mut(), &input);
            assert!(outcome.is_ok(), "{}: {:?}", path.display(), outcome.err());
            replayed += 1;
        }
    }
    eprintln!("{replayed} saved findings replayed");
}

/// A few hundred executions of each target from its seeds: the fuzzer itself works (its seeds
/// are valid and accepted, mutants are refused cleanly).
#[test]
fn every_target_runs_cleanly_from_its_seeds() {
    let options = Options {
        executions: 300,
        seconds: 60.0,
        seed: 25,
        findings: std::env::temp_dir().join(format!("relight-fuzz-test-{}", std::process::id())),
        hang_limit: Duration::from_secs(60),
        quiet: true,
    };
    for name in targets::NAMES {
        let mut target = targets::by_name(name).expect("a listed target");
        let seeds = target.seeds().len() as u64;
        let report = driver::run(target.as_mut(), &options);
        assert!(report.findings.is_empty(), "{name}: {:?}", report.findings);
        assert!(report.accepted >= 1, "{name}: no seed was accepted: {report:?}");
        assert!(report.refused >= 1, "{name}: no mutant was refused: {report:?}");
        assert_eq!(report.executions, 300, "{name}: {seeds} seeds");
    }
    let _ = std::fs::remove_dir_all(&options.findings);
}

/// A target that does what the guards are there to catch, by its input's first byte.
struct Misbehaving;

impl driver::Target for Misbehaving {
    fn name(&self) -> &'static str {
        "misbehaving"
    }
    fn seeds(&self) -> Vec<Vec<u8>> {
        vec![vec![0]]
    }
    fn dictionary(&self) -> &[&'static [u8]] {
        &[]
    }
    fn max_len(&self) -> usize {
        16
    }
    fn memory_limit(&self) -> usize {
        1 << 20
    }
    fn execute(&mut self, input: &[u8]) -> Result<driver::Outcome, String> {
        match input.first() {
            Some(1) => {
                let big = std::hint::black_box(vec![1u8; 2 << 20]);
                Ok(if big[12345] == 1 { driver::Outcome::Accepted } else { driver::Outcome::Refused })
            }
            Some(2) => panic!("a parser's bug"),
            Some(3) => Err("an oracle's finding".into()),
            _ => Ok(driver::Outcome::Refused),
        }
    }
}

/// The guards see what they must: an execution over its memory limit (counted by the global
/// allocator), a panic (with its place), an oracle's finding; and nothing in a clean one.
#[test]
fn the_guards_catch_memory_panics_and_oracle_findings() {
    let mut target = Misbehaving;
    let kind = |target: &mut Misbehaving, byte: u8| driver::guarded(target, &[byte]).0.err().map(|(k, m)| (k, m));
    assert_eq!(kind(&mut target, 0), None);
    let (k, m) = kind(&mut target, 1).expect("over the limit");
    assert!(k == "memory" && m.ends_with("bytes live at once, the limit is 1048576"), "{k}: {m}");
    let (k, m) = kind(&mut target, 2).expect("a panic");
    assert!(k == "panic" && m.contains("a parser's bug") && m.contains("regressions.rs"), "{k}: {m}");
    assert_eq!(kind(&mut target, 3), Some(("oracle", "an oracle's finding".to_string())));
}
