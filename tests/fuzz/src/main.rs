//! `relight-fuzz TARGET|all [--executions N] [--seconds S] [--seed N] [--findings DIR]
//! [--hang-seconds S]`: fuzzes each target until N executions or S seconds (whichever comes
//! first) and prints one JSON object per target on stdout; exits 1 if anything was found (a
//! panic, an oracle's finding, an execution over its allocation limit; a hang exits 3 and an
//! abort by signal, each with its input saved in DIR). `relight-fuzz replay TARGET FILE...`
//! runs saved inputs once each; `relight-fuzz seeds TARGET DIR` writes a target's seeds. `tests/fuzz/run.py` runs the campaign and writes its table.

use relight_fuzz::driver::{self, Options, Outcome, Report};
use relight_fuzz::targets;
use std::path::PathBuf;
use std::time::Duration;

const USAGE: &str = "usage: relight-fuzz TARGET|all [--executions N] [--seconds S] [--seed N] [--findings DIR] \
     [--hang-seconds S] | relight-fuzz replay TARGET FILE... | relight-fuzz seeds TARGET DIR; targets: job obj mtl checkpoint values messages";

fn json(r: &Report) -> String {
    let findings: Vec<String> = r
        .findings
        .iter()
        .map(|f| {
            format!(
                "{{\"kind\":\"{}\",\"message\":{:?},\"file\":{:?}}}",
                f.kind,
                f.message,
                f.file.display().to_string()
            )
        })
        .collect();
    format!(
        "{{\"target\":\"{}\",\"executions\":{},\"seconds\":{:.2},\"accepted\":{},\"refused\":{},\"corpus\":{},\
         \"guided\":{},\"edges\":{},\"reached\":{},\"most_bytes\":{},\"memory_limit\":{},\"findings\":[{}]}}",
        r.target,
        r.executions,
        r.seconds,
        r.accepted,
        r.refused,
        r.corpus,
        r.guided,
        r.edges,
        r.reached,
        r.most_bytes,
        r.memory_limit,
        findings.join(",")
    )
}

fn parse(args: &[String]) -> Result<(Vec<&'static str>, Options), String> {
    let mut options = Options {
        executions: u64::MAX,
        seconds: f64::INFINITY,
        seed: 1,
        findings: PathBuf::from("target/fuzz-findings"),
        hang_limit: Duration::from_secs(10),
        quiet: false,
    };
    let which = args.first().ok_or(USAGE)?;
    let names: Vec<&'static str> = match which.as_str() {
        "all" => targets::NAMES.to_vec(),
        name => {
            vec![*targets::NAMES.iter().find(|n| **n == name).ok_or(format!("unknown target `{name}`: {USAGE}"))?]
        }
    };
    let mut rest = args[1..].iter();
    while let Some(flag) = rest.next() {
        let value = rest.next().ok_or(format!("{flag} needs a value: {USAGE}"))?;
        let bad = || format!("{flag} {value}: not a number");
        match flag.as_str() {
            "--executions" => options.executions = value.parse().map_err(|_| bad())?,
            "--seconds" => options.seconds = value.parse().map_err(|_| bad())?,
            "--seed" => options.seed = value.parse().map_err(|_| bad())?,
            "--hang-seconds" => options.hang_limit = Duration::from_secs_f64(value.parse().map_err(|_| bad())?),
            "--findings" => options.findings = PathBuf::from(value),
            _ => return Err(format!("unknown flag {flag}: {USAGE}")),
        }
    }
    Ok((names, options))
}

fn replay(args: &[String]) -> i32 {
    let Some(mut target) = args.first().and_then(|n| targets::by_name(n)) else {
        eprintln!("error: {USAGE}");
        return 2;
    };
    let mut failed = false;
    for file in &args[1..] {
        let input = match std::fs::read(file) {
            Ok(input) => input,
            Err(e) => {
                eprintln!("error: {file}: {e}");
                return 2;
            }
        };
        let (outcome, peak) = driver::guarded(target.as_mut(), &input);
        match outcome {
            Ok(Outcome::Accepted) => println!("{file}: accepted ({peak} bytes at most)"),
            Ok(Outcome::Refused) => println!("{file}: refused ({peak} bytes at most)"),
            Err((kind, message)) => {
                println!("{file}: {kind}: {message}");
                failed = true;
            }
        }
    }
    i32::from(failed)
}

/// Writes a target's seeds to a folder (to read them, or replay one).
fn seeds(args: &[String]) -> i32 {
    let (Some(target), Some(dir)) = (args.first().and_then(|n| targets::by_name(n)), args.get(1)) else {
        eprintln!("error: {USAGE}");
        return 2;
    };
    for (i, seed) in target.seeds().iter().enumerate() {
        let file = PathBuf::from(dir).join(format!("{}-seed-{i}.bin", target.name()));
        if let Err(e) = std::fs::create_dir_all(dir).and_then(|()| std::fs::write(&file, seed)) {
            eprintln!("error: {}: {e}", file.display());
            return 2;
        }
    }
    0
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    match args.first().map(String::as_str) {
        Some("replay") => std::process::exit(replay(&args[1..])),
        Some("seeds") => std::process::exit(seeds(&args[1..])),
        _ => {}
    }
    let (names, options) = match parse(&args) {
        Ok(parsed) => parsed,
        Err(message) => {
            eprintln!("error: {message}");
            std::process::exit(2);
        }
    };
    let mut found = false;
    for name in names {
        let mut target = targets::by_name(name).expect("a listed target");
        let report = driver::run(target.as_mut(), &options);
        found |= !report.findings.is_empty();
        println!("{}", json(&report));
    }
    std::process::exit(i32::from(found));
}
