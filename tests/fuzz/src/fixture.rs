//! Small real runs the seeds come from: a job, its scene and renderer, its plan, every batch
//! traced by the engine, and a coordinator [`State`] built as `relight serve` builds it. The
//! small one (a unit room of 6 patches, 3 frames, 3 batches) makes executions cheap; the large
//! one (10,584 patches, 9 frames: 285,768 values a result) has results of two chunks.

use relight_cluster::checkpoint::{Key, Plan};
use relight_cluster::scheduler::Config;
use relight_cluster::service::State;
use relight_engine::identity::Identity;
use relight_engine::{Bundle, Job, Partial, Renderer};
use relight_proto::convert::{self, Assembly, Shape};
use relight_proto::v1::ResultChunk;
use std::collections::BTreeMap;
use std::ops::Range;
use std::path::PathBuf;

/// A job over the unit room, `frames` light positions along a line under the ceiling.
fn job_text(paths: u64, frames: usize) -> String {
    format!(
        "scene = \"room.obj\"\nmethod = \"reuse\"\npaths = {paths}\nseed = 7\n\n[light]\nu = [0.2, 0.0, 0.0]\n\
         v = [0.0, 0.0, 0.2]\npower = [10.0, 8.0, 6.0]\npath = {{ from = [0.3, 0.9, 0.4], to = [0.7, 0.9, 0.6], frames = {frames} }}\n"
    )
}

pub struct Fixture {
    pub bundle: Bundle,
    pub job: Job,
    pub renderer: Renderer,
    pub batch_size: u64,
    pub plan: Vec<Range<u64>>,
    /// Every batch's result as the engine traces it.
    pub results: Vec<Partial>,
}

impl Fixture {
    /// The unit room split `k x k` per wall, `frames` frames, `paths` paths, batches of `batch_size`.
    pub fn new(k: usize, frames: usize, paths: u64, batch_size: u64) -> Fixture {
        let files = BTreeMap::from([
            ("room.obj".to_string(), relight_tests::box_room_obj(k)),
            ("room.mtl".to_string(), relight_tests::grey_mtl(0.6)),
        ]);
        let bundle = Bundle { job_path: PathBuf::from("fuzz/job.toml"), job_text: job_text(paths, frames), files };
        let job = bundle.job().expect("the fixture's job is valid");
        let renderer = relight_engine::prepare(&bundle, &job).expect("the fixture's scene is valid");
        let plan = relight_engine::render::plan(renderer.frames() as u64 * job.paths, batch_size);
        let results = plan.iter().map(|range| renderer.trace_range(range.clone(), None)).collect();
        Fixture { bundle, job, renderer, batch_size, plan, results }
    }

    pub fn small() -> Fixture {
        Fixture::new(1, 3, 8, 8)
    }

    pub fn large() -> Fixture {
        Fixture::new(42, 9, 4, 12)
    }

    /// The run's checkpoint key, as `serve` makes it.
    pub fn key(&self) -> Key {
        Key {
            identity: Identity::of(&self.bundle, &self.job),
            plan: Plan {
                total_paths: self.renderer.frames() as u64 * self.job.paths,
                batch_size: self.batch_size,
                batches: self.plan.len() as u64,
                patches: self.renderer.rows() as u64,
                frames: self.renderer.frames() as u64,
            },
        }
    }

    /// A fresh coordinator state for this run, as `serve` builds it (nothing summed, nobody
    /// registered), logging nowhere (to stderr with `RELIGHT_FUZZ_LOG=1`, for a replay).
    pub fn state(&self) -> State {
        let log: Box<dyn Fn(String) + Send + Sync> = match std::env::var_os("RELIGHT_FUZZ_LOG") {
            Some(_) => Box::new(|line| eprintln!("coordinator: {line}")),
            None => Box::new(|_| {}),
        };
        let mut state = State::of_job(&self.bundle, &self.job, &self.renderer, self.batch_size, Config::default(), log);
        state.verbose = false;
        state
    }

    /// Batch `batch`'s result as worker `worker` sends it (`relight_proto::convert::chunks`).
    pub fn chunks(&self, worker: u64, batch: u64) -> Vec<ResultChunk> {
        convert::chunks(worker, batch, &self.results[batch as usize])
    }

    /// Batch `batch`'s digest as the coordinator computes it on receipt (`convert::Assembly`).
    pub fn digest(&self, batch: u64) -> [u8; 32] {
        let chunks = self.chunks(1, batch);
        let (frame_offset, frames) = self.renderer.frame_span(&self.plan[batch as usize]);
        let shape = Shape { patches: self.renderer.rows(), frame_offset, frames };
        let mut assembly = Assembly::start(&chunks[0], shape, Vec::new).expect("the batch's shape");
        for chunk in &chunks {
            assembly.add(chunk).expect("the worker's own chunks");
        }
        assembly.finish(drop).expect("a whole result").digest
    }
}
