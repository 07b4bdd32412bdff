//! The job TOML, OBJ and MTL readers, through the `Bundle` a render reads: the job parsed and
//! validated, its identity, the scene built from the OBJ and its MTL libraries (patches
//! counted and checked by `budget::check` before any face is split), the renderer built on it
//! and a few paths traced. An input is one context
//! byte (which shipped scene the other files come from) and then the text being fuzzed. Oracle:
//! an error is one line that names a file of the bundle.

use crate::driver::{Outcome, Target};
use relight_engine::identity::Identity;
use relight_engine::{budget, Bundle, InputError, Renderer};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    Job,
    Obj,
    Mtl,
}

/// A shipped scene: its folder, job text, and the files the job names (keys as the bundle has them).
struct Scene {
    folder: &'static str,
    job: &'static str,
    obj: (&'static str, &'static str),
    mtl: (&'static str, &'static str),
}

macro_rules! scene_file {
    ($path:literal) => {
        include_str!(concat!("../../../../scenes/", $path))
    };
}

const SCENES: [Scene; 7] = [
    Scene {
        folder: "cornell",
        job: scene_file!("cornell/job.toml"),
        obj: ("cornell.obj", scene_file!("cornell/cornell.obj")),
        mtl: ("cornell.mtl", scene_file!("cornell/cornell.mtl")),
    },
    Scene {
        folder: "two_rooms",
        job: scene_file!("two_rooms/job.toml"),
        obj: ("room.obj", scene_file!("two_rooms/room.obj")),
        mtl: ("room.mtl", scene_file!("two_rooms/room.mtl")),
    },
    Scene {
        folder: "paper",
        job: scene_file!("paper/job.toml"),
        obj: ("room.obj", scene_file!("paper/room.obj")),
        mtl: ("room.mtl", scene_file!("paper/room.mtl")),
    },
    Scene {
        folder: "convex_room",
        job: scene_file!("convex_room/job.toml"),
        obj: ("room.obj", scene_file!("convex_room/room.obj")),
        mtl: ("room.mtl", scene_file!("convex_room/room.mtl")),
    },
    Scene {
        folder: "closed_room",
        job: scene_file!("closed_room/job.toml"),
        obj: ("../convex_room/room.obj", scene_file!("convex_room/room.obj")),
        mtl: ("../convex_room/room.mtl", scene_file!("convex_room/room.mtl")),
    },
    Scene { folder: "quad", job: SMALL_JOB, obj: ("room.obj", QUAD_OBJ), mtl: ("room.mtl", WHITE_MTL) },
    Scene { folder: "l", job: SMALL_JOB, obj: ("room.obj", L_OBJ), mtl: ("room.mtl", WHITE_MTL) },
];

/// Small texts of the bad-input tests: a quad, and an L-shaped face (ear clipping).
const QUAD_OBJ: &str = "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 1 0 0\nv 1 0 1\nv 0 0 1\nf 1 4 3 2\n";
const L_OBJ: &str =
    "mtllib room.mtl\nusemtl white\nv 0 0 0\nv 0 0 2\nv 1 0 2\nv 1 0 1\nv 2 0 1\nv 2 0 0\nf 1 2 3 4 5 6\n";
const WHITE_MTL: &str = "newmtl white\nKd 0.5 0.5 0.5\n";
/// The bad-input tests' job (with a camera, and a light path instead of positions).
const SMALL_JOB: &str = "scene = \"room.obj\"\nmethod = \"reuse\"\npaths = 10\nseed = 1\n\n[light]\n\
    u = [0.2, 0.0, 0.0]\nv = [0.0, 0.0, 0.2]\npower = [10.0, 10.0, 10.0]\npositions = [[0.5, 0.9, 0.5], [0.4, 0.9, 0.5]]\n\n\
    [camera]\neye = [0.5, 0.5, -1.0]\nlook_at = [0.5, 0.5, 0.0]\nwidth = 8\nheight = 8\n";

/// Most patches a fuzzed scene may have (a stated limit of the fuzzer, far under
/// `MAX_PATCHES`, so that an execution stays cheap; the hostile suite holds the real limits).
pub const MAX_FUZZ_PATCHES: u128 = 4_096;
/// Live bytes one execution may reach: a 64 KiB text, its scene of at most 4,096 patches, a
/// light path of up to 100,000 frames, the renderer (its first 2^20 light points: 8 MiB) and
/// what `budget::check` allows on a machine of 48 MiB fit.
const MEMORY_LIMIT: usize = 96 << 20;

const JOB_WORDS: [&[u8]; 46] = [
    b"scene = ",
    b"method = ",
    b"\"reuse\"",
    b"\"classical\"",
    b"paths = ",
    b"seed = ",
    b"patch_size = ",
    b"walk = ",
    b"\"discrete\"",
    b"\"hit_point\"",
    b"reuse_window = ",
    b"\"auto\"",
    b"\"full\"",
    b"sampling = ",
    b"continuations = ",
    b"\"qmc\"",
    b"\"mc\"",
    b"sides = ",
    b"\"split\"",
    b"\"one\"",
    b"[light]\n",
    b"[camera]\n",
    b"u = ",
    b"v = ",
    b"power = ",
    b"powers = ",
    b"positions = ",
    b"path = ",
    b"{ from = [0, 0, 0], to = [1, 0, 0], frames = 3 }",
    b"[[0.5, 0.9, 0.5]]",
    b"[0.2, 0.0, 0.0]",
    b"eye = ",
    b"look_at = ",
    b"up = ",
    b"fov_y_deg = ",
    b"width = ",
    b"height = ",
    b"shading = ",
    b"\"smooth\"",
    b"\n",
    b"\"",
    b"[",
    b"]",
    b"{",
    b"}",
    b" = ",
];
const OBJ_WORDS: [&[u8]; 27] = [
    b"v ",
    b"vt ",
    b"vn ",
    b"f ",
    b"o ",
    b"g ",
    b"s off",
    b"usemtl ",
    b"mtllib ",
    b"l ",
    b"p ",
    b"curv ",
    b"cstype bspline",
    b"end",
    b"#",
    b"/",
    b"//",
    b"-1",
    b" 0 0 0\n",
    b"\\\n",
    b"\n",
    b"f 1 2 3\n",
    b"f -1 -2 -3 -4\n",
    b"\xEF\xBB\xBF",
    b"v 1e-30 0 0\nv 0 1e-30 0\nv 0 0 1e-30\nf -1 -2 -3\n",
    b"v 1e30 0 0\nv 0 1e30 0\nv 1e30 1e30 1e-30\nf -1 -2 -3\n",
    b"f 1 2 3 4 5 6 7 8 9 10 11 12 13 14 15 16\n",
];
const MTL_WORDS: [&[u8]; 18] = [
    b"newmtl ",
    b"Kd ",
    b"Ka ",
    b"Ks ",
    b"Ke ",
    b"Ns ",
    b"d ",
    b"Tr ",
    b"illum ",
    b"map_Kd ",
    b"Ni ",
    b"Kd spectral ",
    b"Kd xyz ",
    b" 0.5 0.5 0.5\n",
    b"1.0000001",
    b"#",
    b"\n",
    b"\xEF\xBB\xBF",
];

pub struct Text {
    part: Part,
}

impl Text {
    pub fn new(part: Part) -> Text {
        Text { part }
    }

    /// The bundle for `context` with the fuzzed `text` in this target's place.
    fn bundle(&self, context: u8, text: &str) -> Bundle {
        let scene = &SCENES[context as usize % SCENES.len()];
        let job_path = PathBuf::from(format!("fuzz/{}/job.toml", scene.folder));
        let (mut job, mut obj, mut mtl) = (scene.job.to_string(), scene.obj.1.to_string(), scene.mtl.1.to_string());
        match self.part {
            Part::Job => job = text.to_string(),
            Part::Obj => obj = text.to_string(),
            Part::Mtl => mtl = text.to_string(),
        }
        if self.part != Part::Job {
            // The OBJ and MTL targets read the scene with its faces as they are (no patch_size:
            // the job target fuzzes splitting), so an execution costs what its text holds.
            job = job.lines().filter(|l| !l.starts_with("patch_size")).collect::<Vec<_>>().join("\n");
        }
        let files = BTreeMap::from([(scene.obj.0.to_string(), obj), (scene.mtl.0.to_string(), mtl)]);
        Bundle { job_path, job_text: job, files }
    }
}

/// The job's text as `obj::read_text` makes it of a file's bytes (UTF-8 or refused, BOM
/// dropped); OBJ and MTL bytes as `obj::read_scene_text` does (U+FFFD for bytes not UTF-8).
fn as_text(part: Part, bytes: &[u8]) -> Result<String, String> {
    let text = match part {
        Part::Job => String::from_utf8(bytes.to_vec()).map_err(|_| "not UTF-8".to_string())?,
        Part::Obj | Part::Mtl => String::from_utf8_lossy(bytes).into_owned(),
    };
    Ok(text.strip_prefix('\u{feff}').map(str::to_string).unwrap_or(text))
}

/// Paths traced for an accepted input (a few walks through the scene the input made).
const TRACED_PATHS: u64 = 8;
/// The memory `budget::check` is told the machine has: a run that needs more is refused by the
/// budget's own message, as it would be on a machine that small.
const FUZZ_MACHINE: budget::Memory = budget::Memory { bytes: 48 << 20, source: "the fuzzer's stated limit" };

/// Reads the bundle as a render does: the job, its identity, the scene (its patches counted and
/// checked by `budget::check` for a one-thread render of a few paths, on a machine of 48 MiB,
/// and capped for the fuzzer), then the renderer built and a few paths traced.
fn read(bundle: &Bundle) -> Result<(), InputError> {
    let job = bundle.job()?;
    let _ = Identity::of(bundle, &job);
    let total = job.light.poses.len() as u64 * job.paths;
    let run = budget::Run::in_process(1, TRACED_PATHS.min(total), total);
    let scene = bundle.scene_within(&job, &mut |patches| {
        budget::check(&job, patches, &run, FUZZ_MACHINE)?;
        if patches > MAX_FUZZ_PATCHES {
            return Err(InputError::file(&job.scene_path, format!("{patches} patches: over the fuzzer's cap")));
        }
        Ok(())
    })?;
    assert!(scene.patches.len() as u128 <= MAX_FUZZ_PATCHES);
    let renderer = Renderer::new(scene, job.light.clone(), job.settings());
    let partial = renderer.trace_range(0..TRACED_PATHS.min(renderer.total_paths()), None);
    assert!(!partial.overflowed, "a few paths overflowed the accumulators");
    Ok(())
}

/// An error is one line naming a file: the job, or one in or under the job's folder, or one the
/// job's texts name by an absolute path (`scene = "/./room.obj"` joins to itself: the first
/// campaign on checkpoint format 06 found this oracle refusing such a message, which names the
/// file as the job wrote it).
fn check_message(bundle: &Bundle, message: &str) -> Result<(), String> {
    if message.contains('\n') {
        return Err(format!("a refusal of several lines: {message:?}"));
    }
    let dir = bundle.job_path.parent().unwrap_or(Path::new(""));
    let named = message.split_once(": ").map(|(file, _)| file).filter(|file| file.starts_with('/'));
    let texts = || std::iter::once(&bundle.job_text).chain(bundle.files.values());
    let absolute_named = named.is_some_and(|file| texts().any(|text| text.contains(file)));
    if !message.starts_with(&format!("{}/", dir.display())) && !absolute_named {
        return Err(format!("a refusal that names no file of the job: {message:?}"));
    }
    Ok(())
}

impl Target for Text {
    fn name(&self) -> &'static str {
        match self.part {
            Part::Job => "job",
            Part::Obj => "obj",
            Part::Mtl => "mtl",
        }
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        (0..SCENES.len() as u8)
            .map(|c| {
                let s = &SCENES[c as usize];
                let text = match self.part {
                    Part::Job => s.job,
                    Part::Obj => s.obj.1,
                    Part::Mtl => s.mtl.1,
                };
                [&[c][..], text.as_bytes()].concat()
            })
            .collect()
    }

    fn dictionary(&self) -> &[&'static [u8]] {
        match self.part {
            Part::Job => &JOB_WORDS,
            Part::Obj => &OBJ_WORDS,
            Part::Mtl => &MTL_WORDS,
        }
    }

    fn max_len(&self) -> usize {
        64 << 10
    }

    fn memory_limit(&self) -> usize {
        MEMORY_LIMIT
    }

    fn execute(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let Some((&context, bytes)) = input.split_first() else {
            return Ok(Outcome::Refused);
        };
        let Ok(text) = as_text(self.part, bytes) else {
            return Ok(Outcome::Refused);
        };
        let bundle = self.bundle(context, &text);
        match read(&bundle) {
            Ok(()) => Ok(Outcome::Accepted),
            Err(e) => check_message(&bundle, &e.to_string()).map(|()| Outcome::Refused),
        }
    }
}
