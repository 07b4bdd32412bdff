//! relight's fuzzer (issue #25 part 3): seeded structured mutation of every input the job, OBJ
//! and MTL readers, the checkpoint reader and the coordinator's handling of worker messages
//! take, with feedback from SanitizerCoverage counters when the binary is built with them
//! (`run.py --coverage`), and every execution held to a time limit (no hang), to a stated
//! allocation limit (counted by a global allocator: [`alloc`]), never panicking, and to each
//! target's own oracle (one-line errors naming the file; re-encoding what was accepted gives
//! the same bytes).
//!
//! - [`driver`]: the loop (corpus, mutation, coverage, findings).
//! - [`mutate`]: the mutator; [`coverage`]: the counters; [`guard`]: the input saved on abort
//!   or hang; [`alloc`]: the counting allocator.
//! - [`targets`]: one file per input; [`fixture`]: the small real runs their seeds come from.

pub mod alloc;
pub mod coverage;
pub mod driver;
pub mod fixture;
pub mod guard;
pub mod mutate;
pub mod targets;

#[global_allocator]
static ALLOCATOR: alloc::Counting = alloc::Counting;
