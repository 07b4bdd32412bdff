//! What makes a checkpoint resumable: it was written by this very run (the same identity:
//! every input that changes the sum's bits, command-line overrides included; and the same
//! plan), and what it holds is possible (each done batch once, in range, and a sum whose path
//! count is the done batches'). A checksum catches damage; these catch a checkpoint of another
//! run, and one a tool edited and re-checksummed (duplicated batch ids, every batch marked done).

use super::checkpoint::{Checkpoint, Key, Plan};
use super::service::check_plausible;
use relight_engine::identity::Difference;
use relight_engine::render;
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
/// listed twice or out of order, a sum of another shape, a path count other than the done
/// batches', counters or values no honest sum of them can have (a hit deposits at most
/// `weight_per_hit` units over the frames: `Renderer::most_weight_per_hit`).
pub fn check_consistent(checkpoint: &Checkpoint, weight_per_hit: u64) -> Result<(), String> {
    let Checkpoint { key, done, sum } = checkpoint;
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
    if (sum.patches as u64, sum.frames as u64, sum.frame_offset) != (plan.patches, plan.frames, 0) {
        return Err(format!("a sum of {} patches x {} frames for a plan of {plan:?}", sum.patches, sum.frames));
    }
    let paths: u64 = done.iter().map(|(id, _)| sizes[*id as usize].end - sizes[*id as usize].start).sum();
    if sum.stats.paths != paths {
        return Err(format!("the sum counts {} paths, its {} done batches hold {paths}", sum.stats.paths, done.len()));
    }
    check_plausible(sum, paths, done.len() as u64, weight_per_hit)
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
        let duplicated = vec![(0, [1; 32]), (4, [2; 32]), (4, [2; 32])];
        let all_done: Vec<_> = (0..10).map(|b| (b, [b as u8; 32])).collect();
        let mut more_paths = sum.clone();
        more_paths.stats.paths = 400;
        let mut too_bright = sum.clone();
        too_bright.values[0] = u64::MAX / 2;
        let mut other_plan = key.clone();
        other_plan.plan.batches = 11;
        let cases: Vec<(&str, Key, Vec<_>, relight_engine::Partial)> = vec![
            ("batch 4 is listed as done twice", key.clone(), duplicated, sum.clone()),
            ("done batches out of order (batch 0 after 4)", key.clone(), vec![(4, [2; 32]), (0, [1; 32])], sum.clone()),
            (
                "done batch 10 is out of range",
                key.clone(),
                vec![(0, [1; 32]), (4, [2; 32]), (10, [3; 32])],
                sum.clone(),
            ),
            ("the sum counts 300 paths, its 10 done batches hold 1000", key.clone(), all_done, sum.clone()),
            ("the sum counts 400 paths, its 3 done batches hold 300", key.clone(), done.clone(), more_paths),
            ("values of channel 0 exceed what 300 hits can deposit", key.clone(), done.clone(), too_bright),
            ("a plan of 11 batches of 100 for 1000 paths", other_plan, done.clone(), sum.clone()),
        ];
        for (message, key, done, sum) in cases {
            let Checkpoint { key, done, sum } = decode(&encoded(&key, &done, &sum)).expect("the checksum is right");
            let refused = check_consistent(&Checkpoint { key, done, sum }, 1).expect_err(message);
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
