//! Checkpoints: the accumulators of the frames not yet written, how many frames are final (and
//! written), and which batches are in, written atomically (write, fsync, rename) so `relight
//! serve --resume` after a kill -9 continues after the frames already written and ends with
//! identical output. Nothing already summed is lost. The batch size is in the key, so a resumed
//! run without `--batch-size` takes the checkpoint's (the pilot's timing is not repeated).
//!
//! Format (little-endian): magic `RLCKPT03`, job content hash (32), engine hash (32: a SHA-256
//! of `relight_engine::ENGINE_VERSION`, so that a sum is never resumed by an engine whose bits
//! differ), total paths, batch size, batches, patches, frames, done count, frames final (written to
//! `radiosity.npy`), frames held, layout (0: frame after frame, 1: the whole sum patch-major),
//! then per done batch its id and digest (32), the six counters, the held values, and last a
//! SHA-256 of everything before it. Formats `01` (no engine hash) and `02` (the whole sum, before
//! frames streamed) are refused with their own message.

use super::scheduler::{BatchId, Digest};
use relight_engine::rolling::{Held, RollingSum};
use relight_engine::TraceStats;
use sha2::{Digest as _, Sha256};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 8] = b"RLCKPT03";
/// The magic of the format before the engine hash; its sums came from engines with other bits.
const MAGIC_01: &[u8; 8] = b"RLCKPT01";
/// The format before frames streamed (the whole sum, no frames written).
const MAGIC_02: &[u8; 8] = b"RLCKPT02";

/// What identifies the plan a checkpoint belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PlanKey {
    pub content_hash: [u8; 32],
    /// [`engine_hash`] of the engine that wrote the sum.
    pub engine_hash: [u8; 32],
    pub total_paths: u64,
    pub batch_size: u64,
    pub batches: u64,
    pub patches: u64,
    pub frames: u64,
}

/// The SHA-256 of this engine's version: partial sums of engines with other versions may differ
/// in their bits (the version changes whenever output bits do), so they must not be mixed.
pub fn engine_hash() -> [u8; 32] {
    Sha256::digest(relight_engine::ENGINE_VERSION.as_bytes()).into()
}

pub struct Checkpoint {
    pub key: PlanKey,
    pub done: Vec<(BatchId, Digest)>,
    /// The rolling sum's held frames, where they start (frames final and written), its counters.
    pub held: Held,
}

/// Streams the checkpoint to `writer` (no copy of the sum in memory), hashing as it goes.
pub fn encode_to(
    writer: &mut impl Write,
    key: &PlanKey,
    done: &[(BatchId, Digest)],
    sum: &RollingSum,
) -> std::io::Result<()> {
    let mut out = Hashing { inner: writer, hash: Sha256::new() };
    out.write_all(MAGIC)?;
    out.write_all(&key.content_hash)?;
    out.write_all(&key.engine_hash)?;
    let layout = [key.total_paths, key.batch_size, key.batches, key.patches, key.frames, done.len() as u64];
    let held = [sum.first_held() as u64, sum.held_frames() as u64, sum.is_whole() as u64];
    for word in layout.into_iter().chain(held) {
        out.write_all(&word.to_le_bytes())?;
    }
    for (id, digest) in done {
        out.write_all(&id.to_le_bytes())?;
        out.write_all(digest)?;
    }
    for word in sum.stats().to_words() {
        out.write_all(&word.to_le_bytes())?;
    }
    sum.for_each_held_chunk(|values| {
        values.chunks(1 << 13).try_for_each(|chunk| {
            let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
            out.write_all(&bytes)
        })
    })?;
    let hash: [u8; 32] = out.hash.finalize().into();
    out.inner.write_all(&hash)
}

/// A writer that hashes everything written through it.
struct Hashing<'a, W: Write> {
    inner: &'a mut W,
    hash: Sha256,
}

impl<W: Write> Write for Hashing<'_, W> {
    fn write(&mut self, bytes: &[u8]) -> std::io::Result<usize> {
        let written = self.inner.write(bytes)?;
        self.hash.update(&bytes[..written]);
        Ok(written)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.inner.flush()
    }
}

struct Reader<'a> {
    bytes: &'a [u8],
    at: usize,
}

impl Reader<'_> {
    fn take(&mut self, n: usize) -> Result<&[u8], String> {
        let slice = self.bytes.get(self.at..self.at + n).ok_or("truncated")?;
        self.at += n;
        Ok(slice)
    }
    fn word(&mut self) -> Result<u64, String> {
        Ok(u64::from_le_bytes(self.take(8)?.try_into().expect("8 bytes")))
    }
    fn digest(&mut self) -> Result<[u8; 32], String> {
        Ok(self.take(32)?.try_into().expect("32 bytes"))
    }
}

pub fn decode(bytes: &[u8]) -> Result<Checkpoint, String> {
    if bytes.starts_with(MAGIC_01) {
        return Err("written by an older relight engine (checkpoint format 01), whose bits differ".into());
    }
    if bytes.starts_with(MAGIC_02) {
        return Err("written by an older relight (checkpoint format 02, before frames streamed out)".into());
    }
    if bytes.len() < 8 + 32 + 32 + 72 + 48 + 32 || &bytes[..8] != MAGIC {
        return Err("not a relight checkpoint".into());
    }
    let (body, hash) = bytes.split_at(bytes.len() - 32);
    if Sha256::digest(body).as_slice() != hash {
        return Err("checksum mismatch (the file is damaged)".into());
    }
    let mut r = Reader { bytes: body, at: 8 };
    let (content_hash, engine_hash) = (r.digest()?, r.digest()?);
    let [total_paths, batch_size, batches, patches, frames, done_count] =
        [r.word()?, r.word()?, r.word()?, r.word()?, r.word()?, r.word()?];
    let [first_held, held_frames, whole] = [r.word()?, r.word()?, r.word()?];
    let key = PlanKey { content_hash, engine_hash, total_paths, batch_size, batches, patches, frames };
    if first_held + held_frames > frames || whole > 1 {
        return Err("its held frames lie outside the job's".into());
    }
    if done_count > batches {
        return Err("more done batches than batches".into());
    }
    let done = (0..done_count).map(|_| Ok((r.word()?, r.digest()?))).collect::<Result<Vec<_>, String>>()?;
    if done.iter().any(|(id, _)| *id >= batches) {
        return Err("a done batch id is out of range".into());
    }
    let stats = TraceStats::from_words([r.word()?, r.word()?, r.word()?, r.word()?, r.word()?, r.word()?]);
    let count =
        (patches as usize).checked_mul(held_frames as usize).and_then(|n| n.checked_mul(3)).ok_or("shape overflows")?;
    if body.len() - r.at != count * 8 {
        return Err("accumulator size does not match its shape".into());
    }
    let values = body[r.at..].chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    let held = Held { first_held: first_held as usize, frames: held_frames as usize, whole: whole == 1, stats, values };
    Ok(Checkpoint { key, done, held })
}

/// Writes atomically (temporary file, fsync, rename, fsync of the folder).
pub fn write(path: &Path, key: &PlanKey, done: &[(BatchId, Digest)], sum: &RollingSum) -> Result<(), String> {
    relight_output::write_atomic_with(path, |file| encode_to(file, key, done, sum))?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

pub fn read(path: &Path) -> Result<Checkpoint, String> {
    let bytes = std::fs::read(path).map_err(|e| format!("{}: cannot read the checkpoint: {e}", path.display()))?;
    decode(&bytes).map_err(|e| format!("{}: {e}: delete it to start over", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Ten batches of one frame each over 10 frames, the first three and the fifth merged (so
    /// frames 0..3 are final and taken, frames 3..5 held).
    fn sample() -> (PlanKey, Vec<(BatchId, Digest)>, RollingSum) {
        let key = PlanKey {
            content_hash: [7; 32],
            engine_hash: engine_hash(),
            total_paths: 1000,
            batch_size: 100,
            batches: 10,
            patches: 2,
            frames: 10,
        };
        let mut sum = RollingSum::new(2, 10, (0..10).map(|f| (f, 1)).collect());
        for b in [0, 1, 2, 4] {
            let mut partial = relight_engine::Partial::zeroed_span(2, b, 1);
            partial.values.iter_mut().enumerate().for_each(|(i, v)| *v = (i + b) as u64 * 977);
            partial.stats.paths = 100;
            sum.merge(b, partial);
        }
        assert_eq!(sum.take_final_frames().range(), 0..3);
        (key, vec![(0, [1; 32]), (1, [2; 32]), (2, [3; 32]), (4, [4; 32])], sum)
    }

    fn encoded(key: &PlanKey, done: &[(BatchId, Digest)], sum: &RollingSum) -> Vec<u8> {
        let mut bytes = Vec::new();
        encode_to(&mut bytes, key, done, sum).expect("writing to memory");
        bytes
    }

    #[test]
    fn round_trip_keeps_key_batches_frames_and_sum() {
        let (key, done, sum) = sample();
        let back = decode(&encoded(&key, &done, &sum)).expect("a valid checkpoint");
        assert_eq!(back.key, key);
        assert_eq!(back.done, done);
        assert_eq!(back.held, sum.held());
        assert_eq!((back.held.first_held, back.held.frames, back.held.stats.paths), (3, 2, 400));
    }

    /// Every damaged byte is caught by the checksum, every truncation by the checksum or the
    /// shape, and a checkpoint of the format before engine hashes by its own message.
    #[test]
    fn damaged_truncated_and_old_checkpoints_are_refused() {
        let (key, done, sum) = sample();
        let bytes = encoded(&key, &done, &sum);
        for at in 0..bytes.len() {
            let mut bad = bytes.clone();
            bad[at] ^= 0x10;
            assert!(decode(&bad).is_err(), "a flipped bit at byte {at} was accepted");
        }
        for len in 0..bytes.len() {
            assert!(decode(&bytes[..len]).is_err(), "a checkpoint cut to {len} bytes was accepted");
        }
        let mut old = bytes.clone();
        old[..8].copy_from_slice(MAGIC_01);
        let message = decode(&old).err().expect("format 01 is refused");
        assert!(message.contains("older relight engine"), "{message}");
        old[..8].copy_from_slice(MAGIC_02);
        let message = decode(&old).err().expect("format 02 is refused");
        assert!(message.contains("before frames streamed"), "{message}");
    }

    /// Another engine's sum is told apart by the key, so `serve --resume` refuses it.
    #[test]
    fn another_engine_gives_another_key() {
        let (key, done, sum) = sample();
        let other = PlanKey { engine_hash: Sha256::digest(b"0.0.0").into(), ..key };
        assert_ne!(decode(&encoded(&other, &done, &sum)).expect("valid").key, key);
    }
}
