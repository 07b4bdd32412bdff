//! Checkpoints: the accumulators of the frames not yet written, how many frames are final (and
//! written to `radiosity.npy`), and which batches are in, written atomically (write, fsync,
//! rename) so `relight serve --resume` after a kill -9 continues after the frames already
//! written and ends with identical output. Nothing already summed is lost. What makes one
//! resumable (the same run, a possible state) is `resume.rs`. The batch size is in the plan, so
//! a resumed run without `--batch-size` takes the checkpoint's (the pilot's timing is not
//! repeated).
//!
//! Format (little-endian): magic `RLCKPT05`, the run's identity (its length, then its text:
//! `relight_engine::identity`, every input that changes the sum's bits, engine version
//! included), then total paths, batch size, batches, patches (rows), frames, done count, frames
//! final (written), frames held, layout (0: frame after frame, 1: the whole sum patch-major),
//! then per done batch its id and digest (32: BLAKE3 of the result's encoding, see
//! `relight_proto::convert::Assembly`), the six counters, the held values, and last a SHA-256 of
//! everything before it. Earlier formats are refused, each with its own message ([`OLDER`]).

use super::scheduler::{BatchId, Digest};
use relight_engine::identity::{Identity, MAX_IDENTITY_BYTES};
use relight_engine::rolling::{Held, RollingSum};
use relight_engine::TraceStats;
use sha2::{Digest as _, Sha256};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 8] = b"RLCKPT05";
/// The magics of earlier formats and why none can be resumed.
const OLDER: [(&[u8; 8], &str); 4] = [
    (b"RLCKPT01", "format 01, whose key did not cover the command line's overrides (--seed, --method)"),
    (b"RLCKPT02", "format 02, whose key did not cover the command line's overrides (--seed, --method)"),
    (b"RLCKPT03", "format 03, whose batch digests differ"),
    (b"RLCKPT04", "format 04, which holds the whole sum: frames were not yet written as they were final"),
];

/// The plan a checkpoint's batch ids refer to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Plan {
    pub total_paths: u64,
    pub batch_size: u64,
    pub batches: u64,
    pub patches: u64,
    pub frames: u64,
}

/// What a checkpoint belongs to: the run's identity and its plan.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Key {
    pub identity: Identity,
    pub plan: Plan,
}

pub struct Checkpoint {
    pub key: Key,
    pub done: Vec<(BatchId, Digest)>,
    /// The rolling sum's held frames, where they start (frames final and written), its counters.
    pub held: Held,
}

/// Words of the header after the identity: the plan, the done count and the held frames.
const HEADER_WORDS: u64 = 9;

/// The largest checkpoint worth reading for a run of `patches` rows and `frames` frames: a header
/// (an identity of at most [`MAX_IDENTITY_BYTES`]), as many done batches as any plan may have
/// (one of another `--batch-size` is read, to be refused by name), and a sum of every frame.
pub fn max_bytes(patches: u64, frames: u64) -> u64 {
    let header = 8 + 8 + MAX_IDENTITY_BYTES as u64 + HEADER_WORDS * 8 + 6 * 8 + 32;
    let values = patches.saturating_mul(frames).saturating_mul(3 * 8);
    header.saturating_add(relight_engine::budget::MAX_BATCHES * 40).saturating_add(values)
}

/// Streams the checkpoint to `writer` (no copy of the sum in memory), hashing as it goes.
pub fn encode_to(
    writer: &mut impl Write,
    key: &Key,
    done: &[(BatchId, Digest)],
    sum: &RollingSum,
) -> std::io::Result<()> {
    let held = [sum.first_held() as u64, sum.held_frames() as u64, sum.is_whole() as u64];
    encode_parts(writer, key, done, held, &sum.stats(), &mut |write| sum.for_each_held_chunk(write))
}

/// [`encode_to`] of a sum's held part as a checkpoint read it ([`Checkpoint::held`]): what a
/// tool rewriting a checkpoint writes.
pub fn encode_held_to(
    writer: &mut impl Write,
    key: &Key,
    done: &[(BatchId, Digest)],
    held: &Held,
) -> std::io::Result<()> {
    let shape = [held.first_held as u64, held.frames as u64, held.whole as u64];
    encode_parts(writer, key, done, shape, &held.stats, &mut |write| write(&held.values))
}

/// Calls its argument with the held values, in storage order, a chunk at a time.
type HeldChunks<'a> = dyn FnMut(&mut dyn FnMut(&[u64]) -> std::io::Result<()>) -> std::io::Result<()> + 'a;

fn encode_parts(
    writer: &mut impl Write,
    key: &Key,
    done: &[(BatchId, Digest)],
    held: [u64; 3],
    stats: &TraceStats,
    values: &mut HeldChunks,
) -> std::io::Result<()> {
    let mut out = Hashing { inner: writer, hash: Sha256::new() };
    let identity = key.identity.to_text();
    let plan = &key.plan;
    out.write_all(MAGIC)?;
    out.write_all(&(identity.len() as u64).to_le_bytes())?;
    out.write_all(identity.as_bytes())?;
    let layout = [plan.total_paths, plan.batch_size, plan.batches, plan.patches, plan.frames, done.len() as u64];
    for word in layout.into_iter().chain(held) {
        out.write_all(&word.to_le_bytes())?;
    }
    for (id, digest) in done {
        out.write_all(&id.to_le_bytes())?;
        out.write_all(digest)?;
    }
    for word in stats.to_words() {
        out.write_all(&word.to_le_bytes())?;
    }
    values(&mut |chunk: &[u64]| {
        chunk.chunks(1 << 13).try_for_each(|part| {
            let bytes: Vec<u8> = part.iter().flat_map(|v| v.to_le_bytes()).collect();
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
        let slice = self.bytes.get(self.at..self.at.saturating_add(n)).ok_or("truncated")?;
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

/// Reads a checkpoint's bytes, checking their integrity (magic, checksum, lengths); whether it
/// may be resumed is `resume.rs`'s to say.
pub fn decode(bytes: &[u8]) -> Result<Checkpoint, String> {
    if let Some((_, why)) = OLDER.iter().find(|(magic, _)| bytes.starts_with(*magic)) {
        return Err(format!("written by an older relight (checkpoint {why}): it cannot be resumed"));
    }
    if bytes.len() < 8 + 8 + HEADER_WORDS as usize * 8 + 48 + 32 || &bytes[..8] != MAGIC {
        return Err("not a relight checkpoint".into());
    }
    let (body, hash) = bytes.split_at(bytes.len() - 32);
    if Sha256::digest(body).as_slice() != hash {
        return Err("checksum mismatch (the file is damaged)".into());
    }
    let mut r = Reader { bytes: body, at: 8 };
    let length = r.word()?;
    if length > MAX_IDENTITY_BYTES as u64 {
        return Err(format!("an identity of {length} bytes (at most {MAX_IDENTITY_BYTES})"));
    }
    let text = std::str::from_utf8(r.take(length as usize)?).map_err(|_| "an identity that is not UTF-8 text")?;
    let identity = Identity::parse(text)?;
    let [total_paths, batch_size, batches, patches, frames, done_count] =
        [r.word()?, r.word()?, r.word()?, r.word()?, r.word()?, r.word()?];
    let [first_held, held_frames, whole] = [r.word()?, r.word()?, r.word()?];
    let plan = Plan { total_paths, batch_size, batches, patches, frames };
    if first_held.checked_add(held_frames).is_none_or(|end| end > frames) || whole > 1 {
        return Err(format!("it holds frames {first_held} + {held_frames} (layout {whole}) of a job of {frames}"));
    }
    if done_count > batches {
        return Err(format!("{done_count} batches done of {batches}"));
    }
    let done = (0..done_count).map(|_| Ok((r.word()?, r.digest()?))).collect::<Result<Vec<_>, String>>()?;
    let stats = TraceStats::from_words([r.word()?, r.word()?, r.word()?, r.word()?, r.word()?, r.word()?]);
    let count = (patches as u128) * held_frames as u128 * 3;
    if (body.len() - r.at) as u128 != count * 8 {
        return Err("accumulator size does not match its shape".into());
    }
    let values = body[r.at..].chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    let held = Held { first_held: first_held as usize, frames: held_frames as usize, whole: whole == 1, stats, values };
    Ok(Checkpoint { key: Key { identity, plan }, done, held })
}

/// Writes atomically (temporary file, fsync, rename, fsync of the folder).
pub fn write(path: &Path, key: &Key, done: &[(BatchId, Digest)], sum: &RollingSum) -> Result<(), String> {
    relight_output::write_atomic_with(path, |file| encode_to(file, key, done, sum))?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Reads the checkpoint at `path` for a run of `patches` rows and `frames` frames: a regular
/// file, at most as large as a checkpoint of such a run can be ([`max_bytes`]), whose bytes are
/// intact (its plan is checked against the run's once that is chosen: `resume.rs`).
pub fn read(path: &Path, patches: u64, frames: u64) -> Result<Checkpoint, String> {
    let bytes = relight_engine::files::read_capped(path, max_bytes(patches, frames), "checkpoint of this job")
        .map_err(|e| format!("{e}: delete it to start over"))?;
    decode(&bytes).map_err(|e| format!("{}: {e}: delete it to start over", path.display()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// Ten batches of one frame each over 10 frames, the first three and the fifth merged (so
    /// frames 0..3 are final and taken, frames 3..5 held).
    pub(crate) fn sample() -> (Key, Vec<(BatchId, Digest)>, RollingSum) {
        let identity = Identity::parse("engine = 0.4.0\nseed = 7\nmethod = reuse\n").unwrap();
        let plan = Plan { total_paths: 1000, batch_size: 100, batches: 10, patches: 2, frames: 10 };
        let mut sum = RollingSum::new(2, 10, (0..10).map(|f| (f, 1)).collect());
        for b in [0, 1, 2, 4] {
            let mut partial = relight_engine::Partial::zeroed_span(2, b, 1);
            partial.values.iter_mut().enumerate().for_each(|(i, v)| *v = (i + b) as u64 * 977);
            (partial.stats.paths, partial.stats.hits, partial.stats.rays_nearest) = (100, 100, 200);
            sum.merge(b, partial);
        }
        assert_eq!(sum.take_final_frames().range(), 0..3);
        (Key { identity, plan }, vec![(0, [1; 32]), (1, [2; 32]), (2, [3; 32]), (4, [4; 32])], sum)
    }

    pub(crate) fn encoded(key: &Key, done: &[(BatchId, Digest)], sum: &RollingSum) -> Vec<u8> {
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
    /// shape, and checkpoints of the formats before this one by their own messages.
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
        for (magic, why) in OLDER {
            let mut old = bytes.clone();
            old[..8].copy_from_slice(magic);
            let message = decode(&old).err().expect("older formats are refused");
            let format = std::str::from_utf8(&magic[6..]).unwrap();
            assert!(message.contains(&format!("older relight (checkpoint format {format}")), "{message}");
            assert!(message.contains(why), "{message}");
        }
    }
}
