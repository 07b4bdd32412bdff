//! What makes a checkpoint resumable: it was written by this very run (the same identity:
//! every input that changes the sum's bits, command-line overrides included; and the same
//! plan), and what it holds is possible (each done batch once, in range, a rolling sum whose path
//! count is the done batches' and whose held frames are those its done batches leave unwritten).
//! A checksum catches damage; these catch a checkpoint of another run, and one a tool edited and
//! re-checksummed (duplicated batch ids, every batch marked done, frames written that are not).

use super::checkpoint::{Checkpoint, Key, Plan};
use super::service::{channel_totals, check_plausible_totals};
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
/// listed twice or out of order, a path count other than the done batches', counters or held
/// values no honest sum of them can have (a hit deposits at most `weight_per_hit` units over the
/// frames: `Renderer::most_weight_per_hit`; the held frames are part of the sum).
pub fn check_consistent(checkpoint: &Checkpoint, weight_per_hit: u64) -> Result<(), String> {
    let Checkpoint { key, done, held } = checkpoint;
    let plan = &key.plan;
    check_plan(plan)?;
    let sizes = render::plan(plan.total_paths, plan.batch_size);
    for pair in done.windows(2) {
        let (a, b) = (pair[0].0, pair[1].0);
        if b == a {
            return Err(format!("batch {a} is listed as done twice"));
        }
        if b < a {
            return Err(format!("done batches out of order (batch {b} after {a})"));
        }
    }
    if let Some((id, _)) = done.iter().find(|(id, _)| *id >= plan.batches) {
        return Err(format!("done batch {id} is out of range (the plan has {} batches)", plan.batches));
    }
    if held.values.len() as u128 != held.frames as u128 * plan.patches as u128 * 3 {
        return Err(format!("{} held values for {} frames x {} patches", held.values.len(), held.frames, plan.patches));
    }
    let paths: u64 = done.iter().map(|(id, _)| sizes[*id as usize].end - sizes[*id as usize].start).sum();
    if held.stats.paths != paths {
        return Err(format!("the sum counts {} paths, its {} done batches hold {paths}", held.stats.paths, done.len()));
    }
    let totals = channel_totals(&held.values);
    check_plausible_totals(&held.stats, plan.frames as usize, &totals, paths, done.len() as u64, weight_per_hit)
}

/// The rolling sum a checkpoint of this run resumes (`spans`: each batch's frames), once
/// [`check_consistent`]: refused unless its held frames are exactly those its done batches leave
/// unwritten (frames before the first held are final, every one after it up to the farthest
/// frame a done batch reaches is held) in the layout this plan sums in.
pub fn restore(checkpoint: Checkpoint, spans: Vec<(usize, usize)>, weight_per_hit: u64) -> Result<RollingSum, String> {
    check_consistent(&checkpoint, weight_per_hit)?;
    let Checkpoint { key, done, held } = checkpoint;
    let done: Vec<usize> = done.iter().map(|&(b, _)| b as usize).collect();
    RollingSum::restore(key.plan.patches as usize, key.plan.frames as usize, spans, &done, held)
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
    use super::super::checkpoint::{decode, Checkpoint};
    use super::*;
    use relight_engine::identity::Identity;

    fn path() -> &'static Path {
        Path::new("out/checkpoint.bin")
    }

    /// A checkpoint edited by a tool and re-checksummed (`encode_to` recomputes the checksum)
    /// is refused when what it holds is impossible, each with its own message.
    #[test]
    fn edited_checkpoints_with_a_recomputed_checksum_are_refused() {
        let (key, done, sum) = sample();
        let valid = decode(&encoded(&key, &done, &sum)).unwrap();
        assert_eq!(check_consistent(&valid, 1), Ok(()));
        let held = valid.held.clone();
        let all_done: Vec<_> = (0..10).map(|b| (b, [b as u8; 32])).collect();
        let mut other_plan = key.clone();
        other_plan.plan.batches = 11;
        let edit = |change: &dyn Fn(&mut Checkpoint)| {
            let mut edited = Checkpoint { key: key.clone(), done: done.clone(), held: held.clone() };
            change(&mut edited);
            edited
        };
        let cases: Vec<(&str, Checkpoint)> = vec![
            ("batch 4 is listed as done twice", edit(&|c| c.done.push((4, [4; 32])))),
            ("done batches out of order (batch 0 after 4)", edit(&|c| c.done = vec![(4, [2; 32]), (0, [1; 32])])),
            ("done batch 10 is out of range", edit(&|c| c.done.push((10, [3; 32])))),
            ("the sum counts 400 paths, its 10 done batches hold 1000", edit(&|c| c.done = all_done.clone())),
            ("the sum counts 500 paths, its 4 done batches hold 400", edit(&|c| c.held.stats.paths = 500)),
            ("values of channel 0 exceed what 400 hits can deposit", edit(&|c| c.held.values[0] = u64::MAX / 2)),
            ("a plan of 11 batches of 100 for 1000 paths", edit(&|c| c.key = other_plan.clone())),
            (
                "11 held values for 2 frames x 2 patches",
                edit(&|c| {
                    c.held.values.pop();
                }),
            ),
        ];
        for (message, edited) in cases {
            let (key, done, held) = (edited.key.clone(), edited.done.clone(), edited.held.clone());
            // Through the bytes: the checksum is recomputed, so only these checks can refuse it.
            let bytes = encoded_held(&key, &done, &held);
            assert!(decode(&bytes).map_or(true, |back| check_consistent(&back, 1).is_err()), "{message}: resumed");
            let refused = check_consistent(&edited, 1).expect_err(message);
            assert!(refused.contains(message), "{message}: {refused}");
        }
    }

    /// A checkpoint's bytes with `held` as its sum, as a tool that rewrote one writes them.
    fn encoded_held(key: &Key, done: &[(u64, [u8; 32])], held: &relight_engine::rolling::Held) -> Vec<u8> {
        let mut bytes = Vec::new();
        super::super::checkpoint::encode_held_to(&mut bytes, key, done, held).expect("writing to memory");
        bytes
    }

    /// Frames held must be exactly those the done batches leave unwritten: a checkpoint that
    /// says frames are written that its batches do not make final, or that holds too few, is
    /// refused; the checkpoint as written restores.
    #[test]
    fn held_frames_other_than_the_done_batches_leave_are_refused() {
        let (key, done, sum) = sample();
        let spans: Vec<(usize, usize)> = (0..10).map(|f| (f, 1)).collect();
        let restored = restore(decode(&encoded(&key, &done, &sum)).unwrap(), spans.clone(), 1).unwrap();
        assert_eq!((restored.first_held(), restored.held_frames()), (3, 2));
        let held = sum.held();
        let written_too_far = relight_engine::rolling::Held {
            first_held: 4,
            frames: 1,
            values: held.values[6..].to_vec(),
            ..held.clone()
        };
        let too_few = relight_engine::rolling::Held { frames: 1, values: held.values[..6].to_vec(), ..held };
        for (held, message) in [
            (written_too_far, "it holds frames 4..5, but its done batches make frames before 3 final"),
            (too_few, "it holds frames 3..4"),
        ] {
            let checkpoint = Checkpoint { key: key.clone(), done: done.clone(), held };
            let refused = restore(checkpoint, spans.clone(), 1).err().expect(message);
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
}
