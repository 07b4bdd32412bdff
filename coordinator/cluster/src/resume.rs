//! What makes a checkpoint resumable: it was written by this very run (the same identity:
//! every input that changes the sum's bits, command-line overrides included; and the same
//! plan), and what it holds is possible (each done batch once, in range, a rolling sum whose path
//! count is the done batches' and whose held frames are those its done batches leave unwritten).
//! A checksum catches damage; these catch a checkpoint of another run, and one a tool edited and
//! re-checksummed (duplicated batch ids, every batch marked done, frames written that are not).

use super::checkpoint::{Checkpoint, Key, Plan};
use super::service::{channel_totals, check_plausible_totals};
use super::sum::Sum;
use relight_engine::identity::Difference;
use relight_engine::render;
use relight_engine::rolling::RollingSum;
use std::path::Path;

/// Keys the command line overrides: a checkpoint of another value is resumed with this flag.
const FLAGS: [&str; 3] = ["method", "paths", "seed"];

/// Refuses `written` unless it is a checkpoint of the run keyed `this`: one line naming the
/// first key that differs, both values and the fix.
pub fn check_same_run(path: &Path, written: &Key, this: &Key) -> Result<(), String> {
    let start_over = "or run without --resume to start over";
    if let Some(d) = this.identity.first_difference(&written.identity) {
        let Difference { key, written, this } = d;
        let fix = match key.as_str() {
            "engine" => format!("resume it with relight {written} (engines of other versions may give other bits)"),
            flag if FLAGS.contains(&flag) => format!("rerun with --{flag} {written}"),
            file if file.starts_with("file ") => format!("restore {} as it was", &file[5..]),
            "light" => "restore the job's [light] table as it was".to_string(),
            "camera" => {
                "restore the job's [camera] table as it was (frames already written were drawn with it)".to_string()
            }
            _ if written == "none" || written == "(none)" => format!("remove `{key}` from the job file"),
            _ => format!("restore `{key} = {}` in the job file", toml_value(&written)),
        };
        return Err(format!(
            "{}: written with {key} = {written}, this run has {key} = {this}: {fix}, {start_over}",
            path.display()
        ));
    }
    let (w, t) = (&written.plan, &this.plan);
    if w.batch_size != t.batch_size {
        return Err(format!(
            "{}: written with --batch-size {}, this run has --batch-size {}: rerun with --batch-size {}, {start_over}",
            path.display(),
            w.batch_size,
            t.batch_size,
            w.batch_size
        ));
    }
    if w != t {
        return Err(format!(
            "{}: its plan ({w:?}) is not this run's ({t:?}) for the same job: delete it to start over",
            path.display()
        ));
    }
    Ok(())
}

/// An identity's value as the job file writes it: numbers bare, words quoted.
fn toml_value(value: &str) -> String {
    match value.parse::<f64>() {
        Ok(_) => value.to_string(),
        Err(_) => format!("\"{value}\""),
    }
}

/// Refuses a checkpoint whose contents are impossible for its plan: batch ids out of range,
/// listed twice or out of order, path ranges other than the plan's, a path count other than the
/// done batches', counters or held values no honest sum of them can have (a hit deposits at most
/// `weight_per_hit` units over the frames: `Renderer::most_weight_per_hit`; the held frames are
/// part of the sum), and verification state that does not fit them (`rebuild.rs`).
pub fn check_consistent(checkpoint: &Checkpoint, weight_per_hit: u64) -> Result<(), String> {
    let Checkpoint { key, done, held, .. } = checkpoint;
    let plan = &key.plan;
    check_plan(plan)?;
    let sizes = render::plan(plan.total_paths, plan.batch_size);
    for pair in done.windows(2) {
        let (a, b) = (pair[0].id, pair[1].id);
        if b == a {
            return Err(format!("batch {a} is listed as done twice"));
        }
        if b < a {
            return Err(format!("done batches out of order (batch {b} after {a})"));
        }
    }
    if let Some(batch) = done.iter().find(|b| b.id >= plan.batches) {
        return Err(format!("done batch {} is out of range (the plan has {} batches)", batch.id, plan.batches));
    }
    if let Some(batch) = done.iter().find(|b| b.range() != sizes[b.id as usize]) {
        let planned = &sizes[batch.id as usize];
        return Err(format!(
            "done batch {} covers paths {}..{}, the plan's batch {} paths {}..{}",
            batch.id, batch.paths.0, batch.paths.1, batch.id, planned.start, planned.end
        ));
    }
    if held.values.len() as u128 != held.frames as u128 * plan.patches as u128 * 3 {
        return Err(format!("{} held values for {} frames x {} patches", held.values.len(), held.frames, plan.patches));
    }
    let paths: u64 = done.iter().map(|b| b.paths.1 - b.paths.0).sum();
    if held.stats.paths != paths {
        return Err(format!("the sum counts {} paths, its {} done batches hold {paths}", held.stats.paths, done.len()));
    }
    let totals = channel_totals(&held.values);
    check_plausible_totals(&held.stats, plan.frames as usize, &totals, paths, done.len() as u64, weight_per_hit)?;
    super::rebuild::check_identities(&checkpoint.trust, done)
}

/// The rolling sum a checkpoint of this run resumes (`spans`: each batch's frames), once
/// [`check_consistent`]: refused unless its held frames are exactly those its done batches leave
/// unwritten (frames before the first held are final, every one after it up to the farthest
/// frame a done batch reaches is held) in the layout this plan sums in, and its open audits and
/// ledger are those its done batches make (`rebuild.rs`).
pub fn restore(checkpoint: Checkpoint, spans: Vec<(usize, usize)>, weight_per_hit: u64) -> Result<Sum, String> {
    check_consistent(&checkpoint, weight_per_hit)?;
    let Checkpoint { key, done, held, trust, ledger } = checkpoint;
    let ids: Vec<usize> = done.iter().map(|b| b.id as usize).collect();
    let rolling = RollingSum::restore(key.plan.patches as usize, key.plan.frames as usize, spans.clone(), &ids, held)?;
    let ledger = super::rebuild::ledger(&done, &trust, ledger, &rolling, &spans)?;
    let merged = done.iter().map(|b| (b.id, b.digest, b.author)).collect();
    Ok(Sum::resumed(rolling, merged, ledger))
}

/// A plan's batches are the batch size's cut of its paths.
fn check_plan(plan: &Plan) -> Result<(), String> {
    if plan.batch_size == 0 || plan.batches != plan.total_paths.div_ceil(plan.batch_size) {
        return Err(format!(
            "a plan of {} batches of {} for {} paths",
            plan.batches, plan.batch_size, plan.total_paths
        ));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::super::checkpoint::tests::{encoded, sample};
    use super::super::checkpoint::{decode, encode_checkpoint_to, Checkpoint};
    use super::super::trust::DoneBatch;
    use super::*;
    use relight_engine::identity::Identity;

    fn path() -> &'static Path {
        Path::new("out/checkpoint.bin")
    }

    fn spans() -> Vec<(usize, usize)> {
        (0..10).map(|f| (f, 1)).collect()
    }

    fn checkpoint() -> Checkpoint {
        let (key, sum, trust) = sample();
        decode(&encoded(&key, &sum, &trust)).unwrap()
    }

    /// `edited` refused through its bytes (the checksum recomputed, so only the checks of
    /// `decode` and `restore` can refuse it), and by `restore` with `message`.
    fn assert_refused(edited: Checkpoint, message: &str) {
        let mut bytes = Vec::new();
        encode_checkpoint_to(&mut bytes, &edited).expect("writing to memory");
        assert!(decode(&bytes).map_or(true, |back| restore(back, spans(), 1).is_err()), "{message}: resumed");
        let refused = restore(edited, spans(), 1).err().unwrap_or_else(|| panic!("{message}: resumed"));
        assert!(refused.contains(message), "{message}: {refused}");
    }

    /// A checkpoint edited by a tool and re-checksummed (`encode_checkpoint_to` recomputes the
    /// checksum) is refused when what it holds is impossible, each with its own message.
    #[test]
    fn edited_checkpoints_with_a_recomputed_checksum_are_refused() {
        assert_eq!(check_consistent(&checkpoint(), 1), Ok(()));
        let edit = |change: &dyn Fn(&mut Checkpoint)| {
            let mut edited = checkpoint();
            change(&mut edited);
            edited
        };
        let cases: Vec<(&str, Checkpoint)> = vec![
            ("batch 5 is listed as done twice", edit(&|c| c.done.push(c.done[4]))),
            ("done batches out of order (batch 0 after 1)", edit(&|c| c.done.swap(0, 1))),
            ("done batch 10 is out of range", edit(&|c| c.done[4].id = 10)),
            (
                "done batch 4 covers paths 400..450, the plan's batch 4 paths 400..500",
                edit(&|c| c.done[3].paths.1 = 450),
            ),
            (
                "the sum counts 500 paths, its 6 done batches hold 600",
                edit(&|c| c.done.push(DoneBatch { id: 6, paths: (600, 700), ..c.done[4] })),
            ),
            ("the sum counts 600 paths, its 5 done batches hold 500", edit(&|c| c.held.stats.paths = 600)),
            ("values of channel 0 exceed what 500 hits can deposit", edit(&|c| c.held.values[0] = u64::MAX / 2)),
            ("a plan of 11 batches of 100 for 1000 paths", edit(&|c| c.key.plan.batches = 11)),
            ("identities 1 and 2 have the same key", edit(&|c| c.trust.identities[2].key = c.trust.identities[1].key)),
            ("an open audit of batch 3, which is not done", edit(&|c| c.trust.audits[0].batch = 3)),
            ("an open audit of batch 1, whose frames were written", edit(&|c| c.trust.audits[0].batch = 1)),
            ("an open audit of batch 5, whose author was caught", edit(&|c| c.done[4].author = 3)),
            (
                "batch 4 of caught identity 2 is in frames still held",
                edit(&|c| c.trust.identities[2].caught = Some("x".into())),
            ),
            (
                "its ledger has 1 shards, its done batches make 2",
                edit(&|c| {
                    c.ledger.pop();
                }),
            ),
            (
                "the first that differs: shard 0 frames 4+1 where they make shard 1 frames 4+1",
                edit(&|c| c.ledger[1].shard = 0),
            ),
            (
                "the ledger's shard 1 counts other totals than its batches",
                edit(&|c| c.ledger[1].partial.stats.paths = 99),
            ),
            (
                "the ledger counts 99 paths for batch 4, its plan 100",
                edit(&|c| {
                    c.ledger[1].partial.stats.paths = 99;
                    c.ledger[1].batches[0].1.paths = 99;
                }),
            ),
            (
                "the ledger's shard 1 lists 1 batches, its done batches reaching held frames are 1; the first that differs: batch 6 where they make batch 4",
                edit(&|c| c.ledger[1].batches[0].0 = 6),
            ),
            (
                "the ledger's subtotals exceed the sum at frame 4, row 1, channel 2",
                edit(&|c| c.ledger[1].partial.values[5] += 1),
            ),
            (
                "the ledger's subtotals count more than the sum",
                edit(&|c| {
                    c.ledger[1].partial.stats.hits = 1000;
                    c.ledger[1].batches[0].1.hits = 1000;
                }),
            ),
            (
                "17 held values for 3 frames x 2 patches",
                edit(&|c| {
                    c.held.values.pop();
                }),
            ),
        ];
        for (message, edited) in cases {
            assert_refused(edited, message);
        }
    }

    /// A checkpoint resumes to the sum, ledger and verification it was written from: a caught
    /// identity taken out after the resume leaves the held frames exactly as if it had never
    /// merged, and the scheduler refuses its key and keeps the disputed audit open.
    #[test]
    fn a_resumed_checkpoint_takes_back_exactly_what_the_uninterrupted_run_would() {
        let (_, mut uninterrupted, trust) = sample();
        let mut resumed = restore(checkpoint(), spans(), 1).expect("resumes");
        assert_eq!(resumed.rolling.held(), uninterrupted.rolling.held());
        assert_eq!(resumed.ledger.entries(), uninterrupted.ledger.entries());
        assert_eq!(resumed.take_out(1), uninterrupted.take_out(1));
        assert_eq!(resumed.take_out(1), Vec::<(u64, u32)>::new());
        assert_eq!(resumed.rolling.held(), uninterrupted.rolling.held());
        assert_eq!(resumed.ledger.is_caught(3), true, "a caught identity stays caught in the ledger");
        let mut scheduler = super::super::scheduler::Scheduler::new(10, Default::default());
        scheduler.restore_trusted(&checkpoint().done, &trust, 0);
        assert_eq!(scheduler.trust(), trust, "the scheduler keeps what it resumed");
        let refused = scheduler.register_keyed(0, trust.identities[3].key).expect_err("a caught key is refused");
        assert!(refused.to_string().contains("its result for batch 8 differs"), "{refused}");
        assert_eq!(scheduler.take_audit(0), Some(5), "the disputed audit is the coordinator's to trace");
        assert!(!scheduler.is_done());
    }

    /// Frames held must be exactly those the done batches leave unwritten: a checkpoint that
    /// says frames are written that its batches do not make final, or that holds too few, is
    /// refused; the checkpoint as written restores.
    #[test]
    fn held_frames_other_than_the_done_batches_leave_are_refused() {
        let restored = restore(checkpoint(), spans(), 1).unwrap();
        assert_eq!((restored.rolling.first_held(), restored.rolling.held_frames()), (3, 3));
        let mut written_too_far = checkpoint();
        written_too_far.trust.audits.clear();
        written_too_far.ledger.clear();
        written_too_far.done.retain(|b| b.id != 4 && b.id != 5);
        let held = written_too_far.held.clone();
        written_too_far.held =
            relight_engine::rolling::Held { first_held: 4, frames: 0, values: vec![], ..held.clone() };
        written_too_far.held.stats.paths = 300;
        let mut too_few = checkpoint();
        too_few.held = relight_engine::rolling::Held { frames: 2, values: held.values[..12].to_vec(), ..held };
        for (checkpoint, message) in [
            (written_too_far, "it holds frames 4..4, but its done batches make frames before 3 final"),
            (too_few, "it holds frames 3..5"),
        ] {
            let refused = restore(checkpoint, spans(), 1).err().expect(message);
            assert!(refused.contains(message), "{refused}");
        }
    }

    /// A checkpoint of another run is refused naming the key, both values and the fix.
    #[test]
    fn another_run_is_refused_naming_the_option_and_both_values() {
        let (key, _, _) = sample();
        let with = |text: &str| Key { identity: Identity::parse(text).unwrap(), ..key.clone() };
        let cases = [
            (
                "engine = 0.4.0\nseed = 8\nmethod = reuse\n",
                "written with seed = 7, this run has seed = 8: rerun with --seed 7",
            ),
            ("engine = 0.5.0\nseed = 7\nmethod = reuse\n", "written with engine = 0.4.0, this run has engine = 0.5.0"),
            (
                "engine = 0.4.0\nseed = 7\nmethod = reuse\nreuse_window = 3\n",
                "reuse_window = (none), this run has reuse_window = 3",
            ),
        ];
        for (this, message) in cases {
            let refused = check_same_run(path(), &key, &with(this)).expect_err(message);
            assert!(refused.starts_with("out/checkpoint.bin: ") && refused.contains(message), "{refused}");
            assert!(refused.ends_with("or run without --resume to start over"), "{refused}");
        }
        let mut batch = key.clone();
        batch.plan.batch_size = 50;
        let refused = check_same_run(path(), &key, &batch).unwrap_err();
        assert!(refused.contains("written with --batch-size 100, this run has --batch-size 50"), "{refused}");
        assert_eq!(check_same_run(path(), &key, &key), Ok(()));
    }

    /// A checkpoint taken after a catch that took back results whose first frames were written (a
    /// reuse window) resumes: those batches, merged again, add their held frames alone, and every
    /// frame after comes out as in the run that never stopped.
    #[test]
    fn a_checkpoint_after_taking_back_partly_written_results_resumes_to_the_same_frames() {
        use crate::checkpoint::{encode_to, Parts, Plan};
        use crate::trust::{SavedIdentity, Trust};
        let spans: Vec<(usize, usize)> =
            (0..12usize).map(|b| (b.saturating_sub(2), (b + 2).min(11) + 1 - b.saturating_sub(2))).collect();
        let result = |b: usize| {
            let mut p = relight_engine::Partial::zeroed_span(2, spans[b].0, spans[b].1);
            p.values.iter_mut().enumerate().for_each(|(i, v)| *v = (i + b) as u64 * 977);
            (p.stats.paths, p.stats.hits, p.stats.rays_nearest) = (100, 100, 200);
            p
        };
        let (key, _, _) = sample();
        let key = Key { plan: Plan { total_paths: 1200, batch_size: 100, batches: 12, patches: 2, frames: 12 }, ..key };
        let ranges: Vec<_> = (0..12).map(|b| b * 100..(b + 1) * 100).collect();
        let mut sum = Sum::new(RollingSum::new(2, 12, spans.clone()), Vec::new());
        let merge = |sum: &mut Sum, batches: &[usize], author: u32| {
            let mut written = Vec::new();
            for &b in batches {
                sum.add(b as u64, [b as u8; 32], &result(b), author).unwrap();
                let taken = sum.take_final_frames(usize::MAX);
                written.extend(taken.range().map(|k| taken.slab(k).unwrap().to_vec()));
            }
            written
        };
        for b in (0..7).chain(8..11) {
            merge(&mut sum, &[b], 1 + (b % 2) as u32);
        }
        assert_eq!(sum.take_out(2), vec![(3, 2), (5, 2), (9, 2)], "batch 3 reaches frames 1..6, 1..5 written");
        let identities = (0..3)
            .map(|i| SavedIdentity { key: [i as u8 * 17; 32], caught: (i == 2).then(|| "wrong".to_string()) })
            .collect();
        let trust = Trust { identities, audits: Vec::new(), counters: Default::default() };
        let done = sum.done_batches(&ranges);
        let parts = Parts { done: &done, trust: &trust, ledger: sum.ledger.entries() };
        let mut bytes = Vec::new();
        encode_to(&mut bytes, &key, &parts, &sum.rolling).expect("writing to memory");
        let mut resumed = restore(decode(&bytes).expect("decodes"), spans.clone(), 1).expect("resumes");
        assert_eq!(resumed.rolling.held(), sum.rolling.held());
        assert_eq!(resumed.ledger.entries(), sum.ledger.entries());
        let rest = [9, 7, 3, 5, 11];
        assert_eq!(merge(&mut resumed, &rest, 1), merge(&mut sum, &rest, 1), "the same frames after the resume");
        assert!(resumed.rolling.is_complete() && resumed.ledger.is_empty());
    }
}
