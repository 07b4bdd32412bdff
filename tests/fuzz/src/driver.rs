//! The fuzzing loop: seeds first, then mutants of corpus entries; each execution timed (a
//! watchdog saves a hang's input: [`crate::guard`]), its allocations measured against the
//! target's limit, its panics caught (with the message and place), its oracle asked; an input
//! that reaches new coverage joins the corpus. Findings are saved as files to replay.

use crate::coverage::Coverage;
use crate::mutate::{Mutator, Rng};
use std::panic::AssertUnwindSafe;
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

/// What one execution did with its input.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Outcome {
    /// Read and used.
    Accepted,
    /// Refused with an error (a one-line message, which the target checked).
    Refused,
}

/// One input format and the code that reads it.
pub trait Target {
    fn name(&self) -> &'static str;
    /// Inputs to start from (real files and recorded messages).
    fn seeds(&self) -> Vec<Vec<u8>>;
    /// Words worth inserting (statements, keys, boundary numbers).
    fn dictionary(&self) -> &[&'static [u8]];
    /// Longest input tried.
    fn max_len(&self) -> usize;
    /// Most bytes one execution may have live at once (beyond what was live before it).
    fn memory_limit(&self) -> usize;
    /// A last change to a mutant (e.g. a checkpoint's checksum recomputed, so that mutants
    /// reach the checks behind it).
    fn fix_up(&self, _rng: &mut Rng, _input: &mut Vec<u8>) {}
    /// Runs the real code on `input`. `Err` is an oracle's finding (a multi-line error, an
    /// accepted input that does not round-trip, state that disagrees with itself).
    fn execute(&mut self, input: &[u8]) -> Result<Outcome, String>;
}

#[derive(Clone, Debug)]
pub struct Options {
    pub executions: u64,
    pub seconds: f64,
    pub seed: u64,
    pub findings: PathBuf,
    pub hang_limit: Duration,
    pub quiet: bool,
}

#[derive(Clone, Debug)]
pub struct Finding {
    /// `panic`, `oracle` or `memory`.
    pub kind: &'static str,
    pub message: String,
    pub file: PathBuf,
}

#[derive(Clone, Debug)]
pub struct Report {
    pub target: &'static str,
    pub executions: u64,
    pub seconds: f64,
    pub accepted: u64,
    pub refused: u64,
    pub corpus: usize,
    pub guided: bool,
    pub edges: usize,
    pub reached: usize,
    pub most_bytes: usize,
    pub memory_limit: usize,
    pub findings: Vec<Finding>,
}

/// Findings of one kind and message saved at most once, and at most this many per run.
const MAX_FINDINGS: usize = 32;
/// Corpus entries kept (the seeds and the inputs that reached new coverage).
const MAX_CORPUS: usize = 20_000;

static PANIC: Mutex<Option<String>> = Mutex::new(None);

static QUIET: std::sync::Once = std::sync::Once::new();

thread_local! {
    static EXECUTING: std::cell::Cell<bool> = const { std::cell::Cell::new(false) };
}

/// Panics are caught per execution; the hook keeps the message and place instead of printing
/// (a panic outside an execution, on any thread, goes to the hook there was before).
fn quiet_panics() {
    QUIET.call_once(|| {
        let previous = std::panic::take_hook();
        std::panic::set_hook(Box::new(move |info| {
            if !EXECUTING.with(|e| e.get()) {
                return previous(info);
            }
            let message = match info.payload().downcast_ref::<&str>() {
                Some(s) => s.to_string(),
                None => info.payload().downcast_ref::<String>().cloned().unwrap_or_default(),
            };
            let place = info.location().map(|l| format!("{}:{}", l.file(), l.line())).unwrap_or_default();
            *PANIC.lock().unwrap_or_else(|e| e.into_inner()) = Some(format!("{message} at {place}"));
        }));
    });
}

/// One execution under the guards: the outcome, or a finding's kind and message.
pub fn guarded(target: &mut dyn Target, input: &[u8]) -> (Result<Outcome, (&'static str, String)>, usize) {
    quiet_panics();
    crate::guard::executing(input);
    crate::alloc::start_execution();
    EXECUTING.with(|e| e.set(true));
    let result = std::panic::catch_unwind(AssertUnwindSafe(|| target.execute(input)));
    EXECUTING.with(|e| e.set(false));
    let peak = crate::alloc::execution_peak();
    crate::guard::finished();
    let outcome = match result {
        Ok(Ok(_)) if peak > target.memory_limit() => {
            Err(("memory", format!("{peak} bytes live at once, the limit is {}", target.memory_limit())))
        }
        Ok(Ok(outcome)) => Ok(outcome),
        Ok(Err(why)) => Err(("oracle", why)),
        Err(_) => {
            let message = PANIC.lock().unwrap_or_else(|e| e.into_inner()).take().unwrap_or_default();
            Err(("panic", message))
        }
    };
    (outcome, peak)
}

fn save(dir: &Path, target: &str, kind: &str, number: usize, input: &[u8]) -> PathBuf {
    let file = dir.join(format!("{target}-{kind}-{number}.bin"));
    if let Err(e) = std::fs::create_dir_all(dir).and_then(|()| std::fs::write(&file, input)) {
        eprintln!("relight-fuzz: cannot save a finding to {}: {e}", file.display());
    }
    file
}

/// Fuzzes `target` until `options.executions` or `options.seconds`, whichever comes first.
pub fn run(target: &mut dyn Target, options: &Options) -> Report {
    let name = target.name();
    let dir = &options.findings;
    let _ = std::fs::create_dir_all(dir);
    let path = |kind: &str| dir.join(format!("{name}-{kind}.bin")).to_string_lossy().into_owned();
    crate::guard::install(&path("abort"), &path("hang"), options.hang_limit);
    let mut coverage = Coverage::new();
    let mut rng = Rng::new(options.seed ^ name.bytes().fold(0u64, |h, b| h.wrapping_mul(31).wrapping_add(b as u64)));
    let dictionary = target.dictionary().to_vec();
    let mutator = Mutator { dictionary: &dictionary, max_len: target.max_len() };
    let mut corpus: Vec<Vec<u8>> = Vec::new();
    let mut report = Report {
        target: name,
        executions: 0,
        seconds: 0.0,
        accepted: 0,
        refused: 0,
        corpus: 0,
        guided: coverage.guided(),
        edges: coverage.edges(),
        reached: 0,
        most_bytes: 0,
        memory_limit: target.memory_limit(),
        findings: Vec::new(),
    };
    let mut seen_findings = std::collections::BTreeSet::new();
    let start = Instant::now();
    let mut seeds = target.seeds().into_iter();
    let mut last_note = Instant::now();
    while report.executions < options.executions && start.elapsed().as_secs_f64() < options.seconds {
        let (input, is_seed) = match seeds.next() {
            Some(seed) => (seed, true),
            None => {
                let mut input = corpus[rng.below(corpus.len())].clone();
                let other = &corpus[rng.below(corpus.len())];
                mutator.mutate(&mut rng, &mut input, other);
                target.fix_up(&mut rng, &mut input);
                (input, false)
            }
        };
        coverage.clear();
        let (outcome, peak) = guarded(target, &input);
        report.executions += 1;
        report.most_bytes = report.most_bytes.max(peak);
        match outcome {
            Ok(Outcome::Accepted) => report.accepted += 1,
            Ok(Outcome::Refused) => report.refused += 1,
            Err((kind, message)) => {
                if seen_findings.insert((kind, message.clone())) && report.findings.len() < MAX_FINDINGS {
                    let file = save(dir, name, kind, report.findings.len(), &input);
                    if !options.quiet {
                        eprintln!("relight-fuzz: {name}: {kind}: {message} (saved as {})", file.display());
                    }
                    report.findings.push(Finding { kind, message, file });
                }
            }
        }
        let new = coverage.absorb();
        if (is_seed || new) && corpus.len() < MAX_CORPUS {
            corpus.push(input);
        }
        if !options.quiet && last_note.elapsed() > Duration::from_secs(30) {
            last_note = Instant::now();
            eprintln!(
                "relight-fuzz: {name}: {} executions, {:.0} s, corpus {}, edges {}/{}",
                report.executions,
                start.elapsed().as_secs_f64(),
                corpus.len(),
                coverage.reached(),
                coverage.edges()
            );
        }
    }
    report.seconds = start.elapsed().as_secs_f64();
    report.corpus = corpus.len();
    report.reached = coverage.reached();
    report
}
