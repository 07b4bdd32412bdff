//! The frame writer: each frame's outputs as soon as it is final, in frame order, so that nothing
//! of a frame is held once it is written.
//!
//! - `radiosity.npy` is written in place: its header carries the final shape `(frames, patches,
//!   3)` from the start, rows follow in frame order, and a reader counts the final frames as
//!   `floor((file length - header length) / (patches * 3 * 4))`, at most the header's frame count.
//!   It is flushed after every write and fsynced at checkpoints; `--resume` truncates it to the
//!   frames its checkpoint says are final (those bytes are final: identical anyway) and goes on.
//! - `frames/frame.NNNN.exr` as each frame is final; `frame.NNNN.png` with one exposure for the
//!   whole animation, which must not depend on how the job was split: it is taken from the first
//!   `min(frames, EXPOSURE_FRAMES)` frames (the 99th percentile of their scene pixels maps to 1),
//!   whose images are held until the last of them is final. `run.json` records it.

use crate::image::{self, Image, View};
use crate::npy;
use rayon::prelude::*;
use relight_engine::job::Camera;
use relight_engine::rolling::FinalFrames;
use relight_engine::Renderer;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// The PNG exposure is taken from this many first frames (all of them if fewer).
pub const EXPOSURE_FRAMES: usize = relight_engine::budget::EXPOSURE_FRAMES;
/// Frames converted and shaded at once (their radiosity and pictures are all that is held): at
/// most this many, and at most [`BLOCK_BYTES`] of radiosity (one frame at least).
const FRAME_BLOCK: usize = 8;
const BLOCK_BYTES: u64 = 16 << 20;

/// Writes final frames' outputs into an output folder.
pub struct FrameWriter<'a> {
    renderer: &'a Renderer,
    path: PathBuf,
    npy: BufWriter<File>,
    written: usize,
    pictures: Option<Pictures>,
}

/// The camera's view, where frames go, and the PNG exposure.
struct Pictures {
    dir: PathBuf,
    view: View,
    exposure: Exposure,
}

enum Exposure {
    /// The first frames' pictures (with their emitter masks), until enough are final.
    Pending(Vec<(Image, Vec<bool>)>),
    Decided(f32),
}

impl<'a> FrameWriter<'a> {
    /// Starts `out/radiosity.npy` (its header with the final shape) and, with a camera,
    /// `out/frames/`.
    pub fn create(out: &Path, renderer: &'a Renderer, camera: Option<&Camera>) -> Result<FrameWriter<'a>, String> {
        let path = out.join("radiosity.npy");
        let mut npy = File::create(&path).map(BufWriter::new).map_err(|e| cannot(&path, "create", e))?;
        npy.write_all(&header(renderer)).and_then(|_| npy.flush()).map_err(|e| cannot(&path, "write", e))?;
        let pictures = camera.map(|c| Pictures::new(out, renderer, c)).transpose()?;
        Ok(FrameWriter { renderer, path, npy, written: 0, pictures })
    }

    /// Continues after the first `frames_final` frames, written by an earlier run of the same job:
    /// `radiosity.npy` is cut to them, and the PNG exposure's first frames are read back from it.
    pub fn resume(
        out: &Path,
        renderer: &'a Renderer,
        camera: Option<&Camera>,
        frames_final: usize,
    ) -> Result<FrameWriter<'a>, String> {
        let path = out.join("radiosity.npy");
        let mut file =
            std::fs::OpenOptions::new().read(true).write(true).open(&path).map_err(|e| cannot(&path, "open", e))?;
        let header = header(renderer);
        let row = row_bytes(renderer);
        let wanted = header.len() as u64 + frames_final as u64 * row;
        let mut found = vec![0u8; header.len()];
        let length = file.metadata().map_err(|e| cannot(&path, "read", e))?.len();
        if length < wanted || file.read_exact(&mut found).is_err() || found != header {
            return Err(format!(
                "{}: holds fewer than the {frames_final} final frames of this job the checkpoint names, or another shape: \
                 delete the checkpoint to start over",
                path.display()
            ));
        }
        let mut pictures = camera.map(|c| Pictures::new(out, renderer, c)).transpose()?;
        if let Some(pictures) = pictures.as_mut() {
            for k in 0..frames_final.min(EXPOSURE_FRAMES) {
                let mut bytes = vec![0u8; row as usize];
                file.seek(SeekFrom::Start(header.len() as u64 + k as u64 * row))
                    .and_then(|_| file.read_exact(&mut bytes))
                    .map_err(|e| cannot(&path, "read", e))?;
                let values: Vec<f32> =
                    bytes.chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect();
                let written = frames_final >= renderer.frames().min(EXPOSURE_FRAMES);
                let picture = pictures.view.shade(renderer, &values, k);
                pictures.hold(renderer, picture, written)?;
            }
        }
        file.set_len(wanted)
            .and_then(|_| file.seek(SeekFrom::Start(wanted)))
            .map_err(|e| cannot(&path, "truncate", e))?;
        Ok(FrameWriter { renderer, path, npy: BufWriter::new(file), written: frames_final, pictures })
    }

    /// Frames written so far (`0..frames_written()`).
    pub fn frames_written(&self) -> usize {
        self.written
    }

    /// Writes the outputs of `finals`, which must be the next frames.
    pub fn write(&mut self, finals: &FinalFrames) -> Result<(), String> {
        let range = finals.range();
        assert_eq!(range.start, self.written, "frames are written in order");
        let step = ((BLOCK_BYTES / row_bytes(self.renderer)) as usize).clamp(1, FRAME_BLOCK);
        for first in range.clone().step_by(step) {
            let block = first..(first + step).min(range.end);
            let radiosity = self.renderer.radiosity_final(finals, block.clone());
            // Pictures first: a frame whose rows a reader sees has its EXR too.
            if let Some(pictures) = self.pictures.as_mut() {
                pictures.write(self.renderer, &radiosity, block.clone())?;
            }
            npy::write_values(&mut self.npy, &radiosity).map_err(|e| cannot(&self.path, "write", e))?;
            self.written = block.end;
        }
        self.npy.flush().map_err(|e| cannot(&self.path, "write", e))
    }

    /// Makes the rows written durable (before a checkpoint says they are final). A file that
    /// cannot be synced by nature (`EINVAL`: a device, as `/dev/null` behind a link) is taken as is.
    pub fn sync(&mut self) -> Result<(), String> {
        let synced = self.npy.flush().and_then(|_| self.npy.get_ref().sync_data());
        match synced {
            Err(e) if e.kind() != std::io::ErrorKind::InvalidInput => Err(cannot(&self.path, "sync", e)),
            _ => Ok(()),
        }
    }

    /// Ends a job whose every frame is written; returns the PNG exposure (with a camera).
    pub fn finish(mut self) -> Result<Option<f32>, String> {
        assert_eq!(self.written, self.renderer.frames(), "every frame is written before the end");
        self.sync()?;
        match self.pictures {
            None => Ok(None),
            Some(Pictures { exposure: Exposure::Decided(e), .. }) => Ok(Some(e)),
            Some(Pictures { exposure: Exposure::Pending(_), .. }) => {
                unreachable!("decided when the last frame is held")
            }
        }
    }
}

impl Pictures {
    fn new(out: &Path, renderer: &Renderer, camera: &Camera) -> Result<Pictures, String> {
        let dir = out.join("frames");
        std::fs::create_dir_all(&dir).map_err(|e| cannot(&dir, "create", e))?;
        Ok(Pictures { dir, view: View::new(renderer, camera), exposure: Exposure::Pending(Vec::new()) })
    }

    fn file(&self, frame: usize, extension: &str) -> PathBuf {
        self.dir.join(format!("frame.{:04}.{extension}", frame + 1))
    }

    /// Shades the frames `block` (`radiosity` frame-major) and writes their EXR, and their PNG
    /// once the exposure is known.
    fn write(&mut self, renderer: &Renderer, radiosity: &[f32], block: std::ops::Range<usize>) -> Result<(), String> {
        let per_frame = renderer.rows() * 3;
        let images: Vec<(Image, Vec<bool>)> = block
            .clone()
            .into_par_iter()
            .map(|k| self.view.shade(renderer, &radiosity[(k - block.start) * per_frame..][..per_frame], k))
            .collect();
        images.par_iter().zip(block.clone()).try_for_each(|((im, _), k)| image::write_exr(&self.file(k, "exr"), im))?;
        for (picture, k) in images.into_iter().zip(block) {
            if let Exposure::Decided(e) = self.exposure {
                image::write_png(&self.file(k, "png"), &picture.0, e)?;
            } else {
                self.hold(renderer, picture, false)?;
            }
        }
        Ok(())
    }

    /// Holds one of the first frames' pictures; once the first `EXPOSURE_FRAMES` (or all) are
    /// held, decides the exposure and writes their PNGs, unless `written` says they exist (a
    /// resumed run whose checkpoint had them final: the exposure was decided, and they written,
    /// before the checkpoint counted them).
    fn hold(&mut self, renderer: &Renderer, picture: (Image, Vec<bool>), written: bool) -> Result<(), String> {
        let Exposure::Pending(held) = &mut self.exposure else { return Ok(()) };
        held.push(picture);
        if held.len() < renderer.frames().min(EXPOSURE_FRAMES) {
            return Ok(());
        }
        let exposure = image::exposure(held);
        let Exposure::Pending(held) = std::mem::replace(&mut self.exposure, Exposure::Decided(exposure)) else {
            unreachable!("pending above")
        };
        if written {
            return Ok(());
        }
        held.par_iter().enumerate().try_for_each(|(k, (im, _))| image::write_png(&self.file(k, "png"), im, exposure))
    }
}

/// The `.npy` header of the job's final shape.
fn header(renderer: &Renderer) -> Vec<u8> {
    let mut bytes = Vec::new();
    npy::write_header(&mut bytes, &[renderer.frames(), renderer.rows(), 3]).expect("writing to memory");
    bytes
}

/// Bytes of one frame's rows in `radiosity.npy`.
fn row_bytes(renderer: &Renderer) -> u64 {
    renderer.rows() as u64 * 3 * 4
}

fn cannot(path: &Path, what: &str, e: std::io::Error) -> String {
    format!("{}: cannot {what}: {e}", path.display())
}
