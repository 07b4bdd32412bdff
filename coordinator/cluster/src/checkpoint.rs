//! Checkpoints: the summed accumulators and which batches are in, written atomically (write,
//! fsync, rename) so `relight serve --resume` after a kill -9 continues and ends with identical
//! output. Nothing already summed is lost. What makes one resumable (the same run, a possible
//! state) is `resume.rs`.
//!
//! Format (little-endian): magic `RLCKPT04`, the run's identity (its length, then its text:
//! `relight_engine::identity`, every input that changes the sum's bits, engine version
//! included), then total paths, batch size, batches, patches, frames, done count, then per done
//! batch its id and digest (32: BLAKE3 of the result's encoding, see `receive.rs`), the six
//! counters, the values, and last a SHA-256 of everything before it. Formats `01` and `02`, whose
//! keys did not cover the command line's overrides, and `03`, whose batch digests were another
//! hash, are refused with their own messages.

use super::scheduler::{BatchId, Digest};
use relight_engine::identity::{Identity, MAX_IDENTITY_BYTES};
use relight_engine::{Partial, TraceStats};
use sha2::{Digest as _, Sha256};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 8] = b"RLCKPT04";
/// The magics of earlier formats: `01` had no engine hash, `02` keyed the job files but not the
/// flags that override them (a seed-7 checkpoint was resumed by `--seed 8`).
const OLDER: [(&[u8; 8], &str); 2] = [(b"RLCKPT01", "01"), (b"RLCKPT02", "02")];
/// The magic of the format whose batch digests were a multiply-xorshift of the values, not the
/// BLAKE3 of their encoding: its digests cannot be compared with new results'.
const MAGIC_03: &[u8; 8] = b"RLCKPT03";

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
    pub sum: Partial,
}

/// The largest checkpoint worth reading for a run with `plan`: a header (an identity of at most
/// [`MAX_IDENTITY_BYTES`]), as many done batches as any plan may have (one of another
/// `--batch-size` is read, to be refused by name), and the sum.
pub fn max_bytes(plan: &Plan) -> u64 {
    let header = 8 + 8 + MAX_IDENTITY_BYTES as u64 + 6 * 8 + 6 * 8 + 32;
    let values = plan.patches.saturating_mul(plan.frames).saturating_mul(3 * 8);
    header.saturating_add(relight_engine::budget::MAX_BATCHES * 40).saturating_add(values)
}

/// Streams the checkpoint to `writer` (no copy of the sum in memory), hashing as it goes.
pub fn encode_to(writer: &mut impl Write, key: &Key, done: &[(BatchId, Digest)], sum: &Partial) -> std::io::Result<()> {
    let mut out = Hashing { inner: writer, hash: Sha256::new() };
    let identity = key.identity.to_text();
    let plan = &key.plan;
    out.write_all(MAGIC)?;
    out.write_all(&(identity.len() as u64).to_le_bytes())?;
    out.write_all(identity.as_bytes())?;
    for word in [plan.total_paths, plan.batch_size, plan.batches, plan.patches, plan.frames, done.len() as u64] {
        out.write_all(&word.to_le_bytes())?;
    }
    for (id, digest) in done {
        out.write_all(&id.to_le_bytes())?;
        out.write_all(digest)?;
    }
    for word in sum.stats.to_words() {
        out.write_all(&word.to_le_bytes())?;
    }
    for chunk in sum.values.chunks(1 << 13) {
        let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
        out.write_all(&bytes)?;
    }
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

/// Reads a checkpoint's bytes, checking their integrity (magic, checksum, lengths); whether it
/// may be resumed is `resume.rs`'s to say.
pub fn decode(bytes: &[u8]) -> Result<Checkpoint, String> {
    if let Some((_, format)) = OLDER.iter().find(|(magic, _)| bytes.starts_with(*magic)) {
        return Err(format!(
            "written by an older relight (checkpoint format {format}), whose key does not cover the command line's \
             overrides (--seed, --method): it cannot be resumed safely"
        ));
    }
    if bytes.starts_with(MAGIC_03) {
        return Err("written by an older relight (checkpoint format 03), whose batch digests differ".into());
    }
    if bytes.len() < 8 + 8 + 48 + 48 + 32 || &bytes[..8] != MAGIC {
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
    let plan = Plan { total_paths, batch_size, batches, patches, frames };
    if done_count > batches {
        return Err(format!("{done_count} batches done of {batches}"));
    }
    let done = (0..done_count).map(|_| Ok((r.word()?, r.digest()?))).collect::<Result<Vec<_>, String>>()?;
    let stats = TraceStats::from_words([r.word()?, r.word()?, r.word()?, r.word()?, r.word()?, r.word()?]);
    let count =
        (patches as usize).checked_mul(frames as usize).and_then(|n| n.checked_mul(3)).ok_or("shape overflows")?;
    if (body.len() - r.at) as u128 != count as u128 * 8 {
        return Err("accumulator size does not match its shape".into());
    }
    let values = body[r.at..].chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect();
    let sum = Partial {
        patches: patches as usize,
        frames: frames as usize,
        frame_offset: 0,
        values,
        stats,
        overflowed: false,
    };
    Ok(Checkpoint { key: Key { identity, plan }, done, sum })
}

/// Writes atomically (temporary file, fsync, rename, fsync of the folder).
pub fn write(path: &Path, key: &Key, done: &[(BatchId, Digest)], sum: &Partial) -> Result<(), String> {
    relight_output::write_atomic_with(path, |file| encode_to(file, key, done, sum))?;
    if let Some(dir) = path.parent() {
        if let Ok(d) = std::fs::File::open(dir) {
            let _ = d.sync_all();
        }
    }
    Ok(())
}

/// Reads the checkpoint at `path` for a run of `plan`: a regular file, at most as large as a
/// checkpoint of that plan can be ([`max_bytes`]), whose bytes are intact.
pub fn read(path: &Path, plan: &Plan) -> Result<Checkpoint, String> {
    let bytes = relight_engine::files::read_capped(path, max_bytes(plan), "checkpoint of this job")
        .map_err(|e| format!("{e}: delete it to start over"))?;
    decode(&bytes).map_err(|e| format!("{}: {e}: delete it to start over", path.display()))
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    pub(crate) fn sample() -> (Key, Vec<(BatchId, Digest)>, Partial) {
        let identity = Identity::parse("engine = 0.4.0\nseed = 7\nmethod = reuse\n").unwrap();
        let plan = Plan { total_paths: 1000, batch_size: 100, batches: 10, patches: 2, frames: 3 };
        let mut sum = Partial::zeroed(2, 3);
        sum.values.iter_mut().enumerate().for_each(|(i, v)| *v = i as u64 * 977);
        sum.stats.paths = 300;
        sum.stats.hits = 300;
        sum.stats.rays_nearest = 600;
        (Key { identity, plan }, vec![(0, [1; 32]), (4, [2; 32]), (9, [3; 32])], sum)
    }

    pub(crate) fn encoded(key: &Key, done: &[(BatchId, Digest)], sum: &Partial) -> Vec<u8> {
        let mut bytes = Vec::new();
        encode_to(&mut bytes, key, done, sum).expect("writing to memory");
        bytes
    }

    #[test]
    fn round_trip_keeps_key_batches_and_sum() {
        let (key, done, sum) = sample();
        let back = decode(&encoded(&key, &done, &sum)).expect("a valid checkpoint");
        assert_eq!(back.key, key);
        assert_eq!(back.done, done);
        assert_eq!(back.sum, sum);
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
        for (magic, format) in OLDER {
            let mut old = bytes.clone();
            old[..8].copy_from_slice(magic);
            let message = decode(&old).err().expect("older formats are refused");
            assert!(message.contains(&format!("older relight (checkpoint format {format})")), "{message}");
        }
        let mut old = bytes.clone();
        old[..8].copy_from_slice(MAGIC_03);
        let message = decode(&old).err().expect("format 03 is refused");
        assert!(message.contains("format 03") && message.contains("digests"), "{message}");
    }
}
