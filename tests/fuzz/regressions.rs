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
