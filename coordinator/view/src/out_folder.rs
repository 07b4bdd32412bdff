//! An output folder as the viewer reads it: `view.json` and `mesh.bin` (or, for a run written
//! before they existed, rebuilt from `run.json`'s job), and the frames of `radiosity.npy` that
//! are final.
//!
//! The streaming contract: `radiosity.npy` is written frame by frame in frame order; its header
//! always carries the final shape `(frames, rows, 3)`, so the frames final at any moment are
//! `floor((file length - header length) / (rows * 3 * 4))`, at most the header's frames. A file
//! written whole at the end (a rename) gives 0, then all of them. Every read opens the file
//! afresh and takes the header and the frame from the same handle.

use super::scene_file::{self, SceneFiles, ViewInfo, MESH_FILE, VIEW_FILE};
use relight_engine::Bundle;
use relight_output::npy;
use serde::Serialize;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

pub const RADIOSITY_FILE: &str = "radiosity.npy";
pub const RUN_FILE: &str = "run.json";

/// An opened output folder.
pub struct OutFolder {
    pub dir: PathBuf,
    pub info: ViewInfo,
    /// `mesh.bin`'s bytes, shared with the answers that send them (no copy per request).
    pub mesh: std::sync::Arc<[u8]>,
    /// Whether `view.json` and `mesh.bin` were rebuilt from the job (an older run).
    pub rebuilt: bool,
}

/// How much of `radiosity.npy` can be shown now.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct Status {
    pub frames: usize,
    pub rows: usize,
    pub final_frames: usize,
}

impl OutFolder {
    /// Opens `dir`; the error is one line naming the file and what to do.
    pub fn open(dir: &Path) -> Result<OutFolder, String> {
        if !dir.is_dir() {
            return Err(format!(
                "{}: not a folder (give the --out folder of a `relight render` or `serve`)",
                dir.display()
            ));
        }
        let (files, rebuilt) = match read_files(dir)? {
            Some(files) => (files, false),
            None => (rebuild(dir)?, true),
        };
        let folder = OutFolder { dir: dir.to_path_buf(), info: files.info, mesh: files.mesh.into(), rebuilt };
        folder.status()?;
        Ok(folder)
    }

    pub fn radiosity_path(&self) -> PathBuf {
        self.dir.join(RADIOSITY_FILE)
    }

    /// The frames final now (0 while the file does not exist or its header is not written).
    pub fn status(&self) -> Result<Status, String> {
        Ok(match self.open_radiosity()? {
            Some((_, header, length)) => self.final_status(&header, length),
            None => Status { frames: self.info.frames, rows: self.info.rows, final_frames: 0 },
        })
    }

    /// Frame `k`'s values (0-based) as the file's little-endian float32 bytes, `[row][rgb]`;
    /// `None` while it is not final.
    pub fn frame_bytes(&self, k: usize) -> Result<Option<Vec<u8>>, String> {
        let Some((mut file, header, length)) = self.open_radiosity()? else { return Ok(None) };
        if k >= self.final_status(&header, length).final_frames {
            return Ok(None);
        }
        let frame_bytes = self.info.rows * 3 * 4;
        let mut bytes = vec![0u8; frame_bytes];
        let path = self.radiosity_path();
        file.seek(SeekFrom::Start((header.values_offset + k * frame_bytes) as u64))
            .and_then(|_| file.read_exact(&mut bytes))
            .map_err(|e| format!("{}: cannot read frame {}: {e}", path.display(), k + 1))?;
        Ok(Some(bytes))
    }

    /// The exposure of the run's PNG frames, from `run.json` (written at the end of a run).
    pub fn png_exposure(&self) -> Option<f32> {
        let text = std::fs::read_to_string(self.dir.join(RUN_FILE)).ok()?;
        let run: serde_json::Value = serde_json::from_str(&text).ok()?;
        run.get("png_exposure")?.as_f64().map(|e| e as f32).filter(|e| e.is_finite() && *e > 0.0)
    }

    fn final_status(&self, header: &npy::Header, length: u64) -> Status {
        let frame_bytes = (self.info.rows * 3 * 4) as u64;
        let written = length.saturating_sub(header.values_offset as u64) / frame_bytes.max(1);
        Status {
            frames: self.info.frames,
            rows: self.info.rows,
            final_frames: (written as usize).min(self.info.frames),
        }
    }

    /// The open file, its header and its length; `None` while it does not exist or its header is
    /// still being written. A header of another shape than `view.json`'s is an error.
    fn open_radiosity(&self) -> Result<Option<(std::fs::File, npy::Header, u64)>, String> {
        let path = self.radiosity_path();
        let mut file = match std::fs::File::open(&path) {
            Ok(file) => file,
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(format!("{}: cannot read: {e}", path.display())),
        };
        let length = file.metadata().map_err(|e| format!("{}: {e}", path.display()))?.len();
        let mut start = Vec::new();
        (&mut file)
            .take((npy::MAX_HEADER_BYTES + 12) as u64)
            .read_to_end(&mut start)
            .map_err(|e| format!("{}: cannot read: {e}", path.display()))?;
        let Some(header) = npy::parse_header(&start).map_err(|e| format!("{}: {e}", path.display()))? else {
            return Ok(None);
        };
        let expected = [self.info.frames, self.info.rows, 3];
        if header.shape != expected {
            return Err(format!(
                "{}: shape {:?}, but {} says {expected:?}: the files are of different runs (render again)",
                path.display(),
                header.shape,
                self.dir.join(VIEW_FILE).display()
            ));
        }
        Ok(Some((file, header, length)))
    }
}

/// `view.json` and `mesh.bin` if `dir` has them (checked against each other).
fn read_files(dir: &Path) -> Result<Option<SceneFiles>, String> {
    let (view_path, mesh_path) = (dir.join(VIEW_FILE), dir.join(MESH_FILE));
    let text = match std::fs::read_to_string(&view_path) {
        Ok(text) => text,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(None),
        Err(e) => return Err(format!("{}: cannot read: {e}", view_path.display())),
    };
    let info: ViewInfo = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", view_path.display()))?;
    let mesh = std::fs::read(&mesh_path).map_err(|e| {
        format!("{}: cannot read ({e}); {} needs it: render again", mesh_path.display(), view_path.display())
    })?;
    scene_file::check(&info, &mesh).map_err(|e| format!("{}: {e}", mesh_path.display()))?;
    Ok(Some(SceneFiles { info, mesh }))
}

/// The viewer's files of a run written before `render` wrote them: rebuilt from the job that
/// `run.json` names, if it still loads and still has the run's frames and patches.
fn rebuild(dir: &Path) -> Result<SceneFiles, String> {
    let run_path = dir.join(RUN_FILE);
    let missing = dir.join(VIEW_FILE);
    let text = match std::fs::read_to_string(&run_path) {
        Ok(text) => text,
        Err(_) if !dir.join(RADIOSITY_FILE).exists() => {
            return Err(format!(
                "{}: not a relight output folder (no {VIEW_FILE}, {RUN_FILE} or {RADIOSITY_FILE}): give the --out folder of `relight render` or `serve`",
                dir.display()
            ))
        }
        Err(e) => {
            return Err(format!(
                "{} is missing and {} cannot be read ({e}) to rebuild it: render the job again into this folder",
                missing.display(),
                run_path.display()
            ))
        }
    };
    let run: serde_json::Value = serde_json::from_str(&text).map_err(|e| format!("{}: {e}", run_path.display()))?;
    let field = |name: &str| run.get(name).ok_or_else(|| format!("{}: no `{name}`", run_path.display()));
    let job_path = field("job")?.as_str().unwrap_or_default().to_string();
    let unusable = |why: String| {
        format!("{} is missing and the run's job {job_path} cannot rebuild it ({why}): render the job again into this folder", missing.display())
    };
    let bundle = if job_path.starts_with("(embedded)") {
        Bundle::embedded()
    } else {
        Bundle::load(Path::new(&job_path)).map_err(|e| unusable(e.to_string()))?
    };
    let job = bundle.job().map_err(|e| unusable(e.to_string()))?;
    let scene = bundle.scene(&job).map_err(|e| unusable(e.to_string()))?;
    let light = job.light.relative_to(scene.origin);
    let files = SceneFiles::of(&scene, &light, job.camera.as_ref(), job.sides);
    let (frames, patches) = (field("frames")?.as_u64(), field("patches")?.as_u64());
    if (frames, patches) != (Some(files.info.frames as u64), Some(files.info.patches as u64)) {
        return Err(unusable(format!(
            "it now has {} frames and {} patches, the run {frames:?} and {patches:?}",
            files.info.frames, files.info.patches
        )));
    }
    Ok(files)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn scratch(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("relight-out-folder-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    /// An OUT of the embedded example with the first `bytes_written(header, frame)` bytes of its
    /// `radiosity.npy` on disk (the header always says all frames), frame `k` filled with `k + 1`.
    fn folder(name: &str, bytes_written: impl Fn(usize, usize) -> usize) -> (OutFolder, usize) {
        let dir = scratch(name);
        let bundle = Bundle::embedded();
        let job = bundle.job().unwrap();
        let scene = bundle.scene(&job).unwrap();
        let light = job.light.relative_to(scene.origin);
        scene_file::write(&dir, &scene, &light, job.camera.as_ref(), job.sides).unwrap();
        let (frames, rows) = (light.poses.len(), scene.patches.len());
        let mut bytes = Vec::new();
        npy::write_header(&mut bytes, &[frames, rows, 3]).unwrap();
        let header = bytes.len();
        for k in 0..frames {
            npy::write_values(&mut bytes, &vec![(k + 1) as f32; rows * 3]).unwrap();
        }
        bytes.truncate(bytes_written(header, rows * 12));
        std::fs::write(dir.join(RADIOSITY_FILE), bytes).unwrap();
        (OutFolder::open(&dir).unwrap(), frames)
    }

    /// Final frames follow the file's length: whole frames only, and a frame's bytes are its own.
    #[test]
    fn final_frames_are_the_whole_frames_written() {
        let (out, frames) = folder("partial", |header, frame| header + 2 * frame + frame / 2);
        assert_eq!(out.status().unwrap(), Status { frames, rows: out.info.rows, final_frames: 2 });
        let second = out.frame_bytes(1).unwrap().unwrap();
        assert_eq!(second.len(), out.info.rows * 12);
        assert!(second.chunks_exact(4).all(|c| f32::from_le_bytes(c.try_into().unwrap()) == 2.0));
        assert_eq!(out.frame_bytes(2).unwrap(), None, "frame 3 is half written");
        let (header_only, _) = folder("header", |header, _| header);
        assert_eq!(header_only.status().unwrap().final_frames, 0);
        let (torn_header, _) = folder("torn-header", |header, _| header - 1);
        assert_eq!(torn_header.status().unwrap().final_frames, 0, "a header being written is no frame yet");
        let (whole, _) = folder("whole", |_, _| usize::MAX);
        assert_eq!(whole.status().unwrap().final_frames, frames);
        assert!(whole.frame_bytes(frames - 1).unwrap().is_some());
        std::fs::remove_file(whole.radiosity_path()).unwrap();
        assert_eq!(whole.status().unwrap().final_frames, 0, "no file yet: nothing final");
    }

    /// A folder that is not an OUT, or whose files disagree, is refused with one line naming
    /// the file.
    #[test]
    fn foreign_folders_are_refused_in_one_line() {
        let empty = scratch("empty");
        let error = OutFolder::open(&empty).err().unwrap();
        assert!(error.contains("not a relight output folder") && !error.contains('\n'), "{error}");
        assert!(OutFolder::open(&empty.join("nope")).err().unwrap().contains("not a folder"));
        let (out, frames) = folder("other-shape", |_, _| usize::MAX);
        let mut bytes = Vec::new();
        npy::write_header(&mut bytes, &[frames, out.info.rows + 1, 3]).unwrap();
        std::fs::write(out.radiosity_path(), bytes).unwrap();
        let error = OutFolder::open(&out.dir).err().unwrap();
        assert!(error.contains("radiosity.npy") && error.contains("different runs"), "{error}");
        std::fs::remove_file(out.dir.join(MESH_FILE)).unwrap();
        let error = OutFolder::open(&out.dir).err().unwrap();
        assert!(error.contains("mesh.bin"), "{error}");
    }

    /// An older run's folder (no view.json) is rebuilt from its run.json's job; a job that is
    /// gone is named.
    #[test]
    fn older_runs_are_rebuilt_from_their_job() {
        let (out, frames) = folder("older", |_, _| usize::MAX);
        let expected = out.info.clone();
        std::fs::remove_file(out.dir.join(VIEW_FILE)).unwrap();
        std::fs::remove_file(out.dir.join(MESH_FILE)).unwrap();
        let run = serde_json::json!({"job": "(embedded)/cornell.toml", "frames": frames, "patches": expected.patches});
        std::fs::write(out.dir.join(RUN_FILE), run.to_string()).unwrap();
        let rebuilt = OutFolder::open(&out.dir).unwrap();
        assert!(rebuilt.rebuilt);
        assert_eq!(rebuilt.info, expected);
        assert_eq!(rebuilt.mesh[..], out.mesh[..]);
        let gone = serde_json::json!({"job": "/no/such/job.toml", "frames": frames, "patches": expected.patches});
        std::fs::write(out.dir.join(RUN_FILE), gone.to_string()).unwrap();
        let error = OutFolder::open(&out.dir).err().unwrap();
        assert!(error.contains("view.json is missing") && error.contains("/no/such/job.toml"), "{error}");
    }
}
