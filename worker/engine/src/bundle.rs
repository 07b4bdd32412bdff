//! A job and every file it needs, as text: the unit a render reads, whether from disk, from the
//! embedded example, or (in a cluster) from the coordinator.

use crate::budget;
use crate::error::{InputError, Result};
use crate::files;
use crate::job::Job;
use crate::obj::{self, Material};
use crate::scene::Scene;
use crate::trace::Renderer;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The example scene compiled into the binary: the Cornell box animation.
pub mod embedded {
    pub const JOB_NAME: &str = "cornell/job.toml";
    pub const JOB: &str = include_str!("../../../scenes/cornell/job.toml");
    pub const FILES: &[(&str, &str)] = &[
        ("cornell.obj", include_str!("../../../scenes/cornell/cornell.obj")),
        ("cornell.mtl", include_str!("../../../scenes/cornell/cornell.mtl")),
    ];
}

/// A job file's text and the texts of the files it names, keyed by their path relative to the
/// job file's folder.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Bundle {
    /// The job file's path, used in messages and to name relative files in messages.
    pub job_path: PathBuf,
    pub job_text: String,
    pub files: BTreeMap<String, String>,
}

impl Bundle {
    /// Reads a job file, its OBJ and the OBJ's MTL libraries from disk.
    pub fn load(job_path: &Path) -> Result<Bundle> {
        let job_text = obj::read_text(job_path)?;
        let job = Job::parse(job_path, &job_text)?;
        let mut files = BTreeMap::new();
        let obj_text = obj::read_scene_text(&job.scene_path, files::MAX_OBJ_BYTES, "OBJ file")?;
        let dir = job_path.parent().unwrap_or(Path::new("."));
        let obj_dir = Path::new(&job.scene).parent().unwrap_or(Path::new("")).to_path_buf();
        // Parse once with a loader that reads each MTL from disk, so the bundle holds exactly
        // the files the scene uses and every error is found here, with its line.
        obj::parse_obj(&job.scene_path, &obj_text, &mut |name, line| {
            let relative = obj_dir.join(name).to_string_lossy().into_owned();
            let path = dir.join(&relative);
            let text = obj::read_scene_text(&path, files::MAX_MTL_BYTES, "MTL file").map_err(|e| {
                InputError::line(
                    &job.scene_path,
                    line,
                    format!("cannot read material library `{name}` ({}): check the `mtllib` name", e.message),
                )
            })?;
            let materials = obj::parse_mtl(&path, &text)?;
            files.insert(relative, text);
            Ok(materials)
        })?;
        files.insert(job.scene.clone(), obj_text);
        Ok(Bundle { job_path: job_path.to_path_buf(), job_text, files })
    }

    /// The embedded Cornell box example.
    pub fn embedded() -> Bundle {
        Bundle {
            job_path: PathBuf::from(format!("(embedded)/{}", embedded::JOB_NAME)),
            job_text: embedded::JOB.to_string(),
            files: embedded::FILES.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect(),
        }
    }

    fn dir(&self) -> &Path {
        self.job_path.parent().unwrap_or(Path::new("."))
    }

    /// Parses the job (validated).
    pub fn job(&self) -> Result<Job> {
        Job::parse(&self.job_path, &self.job_text)
    }

    fn text(&self, relative: &str, path: &Path) -> Result<&str> {
        self.files
            .get(relative)
            .map(String::as_str)
            .ok_or_else(|| InputError::file(path, "not in the job's bundle: check the file name"))
    }

    /// Builds the patches of `job`'s scene from the bundle's texts, once their count is known to
    /// fit the patch limit and the machine's memory for the scene alone ([`crate::budget`]).
    pub fn scene(&self, job: &Job) -> Result<Scene> {
        self.scene_for(job, &budget::Run::scene_only())
    }

    /// [`Bundle::scene`], refused before the faces are split unless the job fits `run` (its
    /// sums, threads, pictures and local workers) on this machine.
    pub fn scene_for(&self, job: &Job, run: &budget::Run) -> Result<Scene> {
        let memory = budget::Memory::available();
        self.scene_within(job, &mut |patches| budget::check(job, patches, run, memory))
    }

    /// [`Bundle::scene`] with `fits(patches)` asked before the faces are split.
    pub fn scene_within(&self, job: &Job, fits: &mut dyn FnMut(u128) -> Result<()>) -> Result<Scene> {
        let obj_text = self.text(&job.scene, &job.scene_path)?;
        let obj_dir = Path::new(&job.scene).parent().unwrap_or(Path::new("")).to_path_buf();
        let mesh = obj::parse_obj(&job.scene_path, obj_text, &mut |name, line| -> Result<Vec<Material>> {
            let relative = obj_dir.join(name).to_string_lossy().into_owned();
            let path = self.dir().join(&relative);
            let text = self.text(&relative, &path).map_err(|e| {
                InputError::line(
                    &job.scene_path,
                    line,
                    format!("cannot read material library `{name}` ({})", e.message),
                )
            })?;
            obj::parse_mtl(&path, text)
        })?;
        Scene::from_obj_within(&mesh, job.patch_size, fits)
    }

    /// SHA-256 of the texts (job text, then each file's name and text, in name order, each
    /// length-prefixed): the job's identity between coordinator, workers and checkpoints.
    pub fn content_hash(&self) -> [u8; 32] {
        use sha2::{Digest, Sha256};
        let mut h = Sha256::new();
        let mut field = |bytes: &[u8]| {
            h.update((bytes.len() as u64).to_le_bytes());
            h.update(bytes);
        };
        field(self.job_text.as_bytes());
        for (name, text) in &self.files {
            field(name.as_bytes());
            field(text.as_bytes());
        }
        h.finalize().into()
    }
}

/// Builds the renderer for `job` (already parsed from `bundle`, possibly with overrides).
pub fn prepare(bundle: &Bundle, job: &Job) -> Result<Renderer> {
    let scene = bundle.scene(job)?;
    Ok(Renderer::new(scene, job.light.clone(), job.settings()))
}
