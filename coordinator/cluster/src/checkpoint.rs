//! Checkpoints: the accumulators of the frames not yet written, how many frames are final (and
//! written to `radiosity.npy`), and which batches are in, written atomically (write, fsync,
//! rename) so `relight serve --resume` after a kill -9 continues after the frames already
//! written and ends with identical output. Nothing already summed is lost. What makes one
//! resumable (the same run, a possible state) is `resume.rs`. The batch size is in the plan, so
//! a resumed run without `--batch-size` takes the checkpoint's (the pilot's timing is not
//! repeated).
//!
//! Format (little-endian): magic `RLCKPT07`, the run's identity (its length, then its text:
//! `relight_engine::identity`, every input that changes the sum's bits, engine version
//! included), then [`HEADER_WORDS`] words: total paths, batch size, batches, patches (rows),
//! frames, done count, frames final (written), frames held, layout (0: frame after frame, 1: the
//! whole sum patch-major), identities, open audits, ledger shards holding frames, and the six audit counters
//! (`trust::Counters`). Then the verification (`trust.rs`): per identity its key (32 bytes) and
//! whether it was caught (0 or 1, then the reason's length and text); per done batch its id, its
//! path ids (start, end), its digest (32: BLAKE3 of the result's encoding, see
//! `relight_proto::convert::Assembly`) and its author (an identity's index); per open audit its
//! batch, whether disputed, its claims (identity, digest); per ledger shard holding frames its
//! index (`ledger::shard_of`, below `ledger::SHARDS`), its frames (first, count: from its batches'
//! first held frame to their last), six counters, values (patch-major over those frames), then
//! its batches' count and per batch its id and six counters. Last the
//! sum's six counters, the held values, and a SHA-256 of everything before it. Earlier formats
//! are refused, each with its own message ([`OLDER`]).

use super::audit::IdentityIndex;
use super::ledger::{Shard, SHARDS};
use super::trust::{
    Counters, DoneBatch, LedgerEntry, SavedAudit, SavedIdentity, Trust, MAX_CLAIMS, MAX_IDENTITIES, MAX_REASON_BYTES,
};
use relight_engine::identity::{Identity, MAX_IDENTITY_BYTES};
use relight_engine::rolling::{Held, RollingSum};
use relight_engine::{Partial, TraceStats};
use sha2::{Digest as _, Sha256};
use std::io::Write;
use std::path::Path;

const MAGIC: &[u8; 8] = b"RLCKPT07";
/// The magics of earlier formats and why none can be resumed.
const OLDER: [(&[u8; 8], &str); 6] = [
    (b"RLCKPT01", "format 01, whose key did not cover the command line's overrides (--seed, --method)"),
    (b"RLCKPT02", "format 02, whose key did not cover the command line's overrides (--seed, --method)"),
    (b"RLCKPT03", "format 03, whose batch digests differ"),
    (b"RLCKPT04", "format 04, which holds the whole sum: frames were not yet written as they were final"),
    (
        b"RLCKPT05",
        "format 05, which does not keep the caught keys, each batch's author or the open audits: a resumed run \
         could not take a caught worker's results back",
    ),
    (b"RLCKPT06", "format 06, whose ledger keeps a subtotal per worker key where format 07 keeps one per ledger shard"),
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
    /// The batches in the sum (those whose frames were written included), in id order.
    pub done: Vec<DoneBatch>,
    pub trust: Trust,
    /// The ledger's shards holding frames, in shard order.
    pub ledger: Vec<LedgerEntry>,
    /// The rolling sum's held frames, where they start (frames final and written), its counters.
    pub held: Held,
}

/// What a checkpoint holds besides its key and the sum: borrowed, for writing.
pub struct Parts<'a> {
    pub done: &'a [DoneBatch],
    pub trust: &'a Trust,
    /// Per ledger shard holding frames, its frames and batches (`Ledger::entries`: a copy of
    /// at most `ledger::SHARDS` x the held frames).
    pub ledger: Vec<LedgerEntry>,
}

impl Checkpoint {
    /// Its parts, borrowed (to write it again).
    pub fn parts(&self) -> Parts<'_> {
        Parts { done: &self.done, trust: &self.trust, ledger: self.ledger.clone() }
    }
}

/// Words of the header after the identity: the plan, the done count, the held frames, the
/// verification's counts and counters.
const HEADER_WORDS: u64 = 12 + Counters::WORDS as u64;
/// Bytes per done batch: id, path start and end, digest, author.
const DONE_BYTES: u64 = 3 * 8 + 32 + 8;
/// A checkpoint's ledger holds at most this many sums' worth of values (what [`max_bytes`]
/// reads): each of the `ledger::SHARDS` shards at most the held frames (whatever the number of
/// identities or results: `ledger.rs`).
pub const LEDGER_SUMS_READ: u64 = SHARDS as u64;

/// The largest checkpoint worth reading for a run of `patches` rows and `frames` frames: a header
/// (an identity of at most [`MAX_IDENTITY_BYTES`]), every identity, as many done batches (and
/// open audits) as any plan may have (one of another `--batch-size` is read, to be refused by
/// name), a sum of every frame, and a ledger of [`LEDGER_SUMS_READ`] such sums.
pub fn max_bytes(patches: u64, frames: u64) -> u64 {
    let header = 8 + 8 + MAX_IDENTITY_BYTES as u64 + HEADER_WORDS * 8 + 6 * 8 + 32;
    let identities = MAX_IDENTITIES as u64 * (32 + 16 + MAX_REASON_BYTES as u64);
    let batches = relight_engine::budget::MAX_BATCHES;
    // A batch is listed in at most one ledger shard: its id and six counters.
    let per_batch = DONE_BYTES + 3 * 8 + MAX_CLAIMS as u64 * 40 + 9 * 8 + 7 * 8;
    let values = patches.saturating_mul(frames).saturating_mul(3 * 8);
    header
        .saturating_add(identities)
        .saturating_add(batches.saturating_mul(per_batch))
        .saturating_add(values.saturating_mul(1 + LEDGER_SUMS_READ))
}

/// Streams the checkpoint to `writer` (no copy of the sum in memory), hashing as it goes.
pub fn encode_to(writer: &mut impl Write, key: &Key, parts: &Parts, sum: &RollingSum) -> std::io::Result<()> {
    let held = [sum.first_held() as u64, sum.held_frames() as u64, sum.is_whole() as u64];
    encode_parts(writer, key, parts, held, &sum.stats(), &mut |write| sum.for_each_held_chunk(write))
}

/// [`encode_to`] of a checkpoint as read ([`Checkpoint`]): what a tool rewriting one writes.
pub fn encode_checkpoint_to(writer: &mut impl Write, checkpoint: &Checkpoint) -> std::io::Result<()> {
    let held = &checkpoint.held;
    let shape = [held.first_held as u64, held.frames as u64, held.whole as u64];
    encode_parts(writer, &checkpoint.key, &checkpoint.parts(), shape, &held.stats, &mut |write| write(&held.values))
}

/// Calls its argument with the held values, in storage order, a chunk at a time.
type HeldChunks<'a> = dyn FnMut(&mut dyn FnMut(&[u64]) -> std::io::Result<()>) -> std::io::Result<()> + 'a;

fn encode_parts(
    writer: &mut impl Write,
    key: &Key,
    parts: &Parts,
    held: [u64; 3],
    stats: &TraceStats,
    values: &mut HeldChunks,
) -> std::io::Result<()> {
    let mut out = Hashing { inner: writer, hash: Sha256::new() };
    let identity = key.identity.to_text();
    let plan = &key.plan;
    let Parts { done, trust, ledger } = parts;
    out.write_all(MAGIC)?;
    out.write_all(&(identity.len() as u64).to_le_bytes())?;
    out.write_all(identity.as_bytes())?;
    let layout = [plan.total_paths, plan.batch_size, plan.batches, plan.patches, plan.frames, done.len() as u64];
    let counts = [trust.identities.len() as u64, trust.audits.len() as u64, ledger.len() as u64];
    for word in layout.into_iter().chain(held).chain(counts).chain(trust.counters.to_words()) {
        out.write_all(&word.to_le_bytes())?;
    }
    encode_trust(&mut out, done, trust)?;
    for LedgerEntry { shard, partial, batches } in ledger {
        let head = [*shard as u64, partial.frame_offset as u64, partial.frames as u64];
        write_words(&mut out, &head)?;
        write_words(&mut out, &partial.stats.to_words())?;
        write_words(&mut out, &partial.values)?;
        write_words(&mut out, &[batches.len() as u64])?;
        for (batch, stats) in batches {
            write_words(&mut out, &[*batch])?;
            write_words(&mut out, &stats.to_words())?;
        }
    }
    write_words(&mut out, &stats.to_words())?;
    values(&mut |chunk: &[u64]| write_words(&mut out, chunk))?;
    let hash: [u8; 32] = out.hash.finalize().into();
    out.inner.write_all(&hash)
}

/// The identities, the done batches and the open audits.
fn encode_trust(out: &mut impl Write, done: &[DoneBatch], trust: &Trust) -> std::io::Result<()> {
    for identity in &trust.identities {
        out.write_all(&identity.key)?;
        match &identity.caught {
            None => write_words(out, &[0])?,
            Some(reason) => {
                write_words(out, &[1, reason.len() as u64])?;
                out.write_all(reason.as_bytes())?;
            }
        }
    }
    for batch in done {
        write_words(out, &[batch.id, batch.paths.0, batch.paths.1])?;
        out.write_all(&batch.digest)?;
        write_words(out, &[batch.author as u64])?;
    }
    for audit in &trust.audits {
        write_words(out, &[audit.batch, audit.disputed as u64, audit.claims.len() as u64])?;
        for (identity, digest) in &audit.claims {
            write_words(out, &[*identity as u64])?;
            out.write_all(digest)?;
        }
    }
    Ok(())
}

/// Words, little-endian, a block at a time.
fn write_words(out: &mut impl Write, words: &[u64]) -> std::io::Result<()> {
    words.chunks(1 << 13).try_for_each(|part| {
        let bytes: Vec<u8> = part.iter().flat_map(|v| v.to_le_bytes()).collect();
        out.write_all(&bytes)
    })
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
    fn words<const N: usize>(&mut self) -> Result<[u64; N], String> {
        let mut words = [0; N];
        for word in &mut words {
            *word = self.word()?;
        }
        Ok(words)
    }
    fn digest(&mut self) -> Result<[u8; 32], String> {
        Ok(self.take(32)?.try_into().expect("32 bytes"))
    }
    /// `count` words, refused (before anything is allocated) unless the bytes are there.
    fn values(&mut self, count: u128, what: &str) -> Result<Vec<u64>, String> {
        let left = (self.bytes.len() - self.at) as u128;
        if count.saturating_mul(8) > left {
            return Err(format!("{what}: {count} values, but {} bytes are left", left));
        }
        let bytes = self.take(count as usize * 8)?;
        Ok(bytes.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes"))).collect())
    }
    /// An index into the `identities` listed, as the field `what` holds it.
    fn identity(&mut self, identities: usize, what: &str) -> Result<IdentityIndex, String> {
        let index = self.word()?;
        if index >= identities as u64 {
            return Err(format!("{what} is identity {index}, but {identities} are listed"));
        }
        Ok(index as IdentityIndex)
    }
}

/// Reads a checkpoint's bytes, checking their integrity (magic, checksum, lengths, every count
/// within its limit and every index within what it indexes); whether it may be resumed is
/// `resume.rs`'s to say.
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
    let [total_paths, batch_size, batches, patches, frames, done_count] = r.words()?;
    let [first_held, held_frames, whole] = r.words()?;
    let [identities, audits, ledger] = r.words()?;
    let counters = Counters::from_words(r.words()?);
    let plan = Plan { total_paths, batch_size, batches, patches, frames };
    if first_held.checked_add(held_frames).is_none_or(|end| end > frames) || whole > 1 {
        return Err(format!("it holds frames {first_held} + {held_frames} (layout {whole}) of a job of {frames}"));
    }
    if done_count > batches {
        return Err(format!("{done_count} batches done of {batches}"));
    }
    if identities == 0 || identities > MAX_IDENTITIES as u64 {
        return Err(format!("identities: {identities} listed (1 to {MAX_IDENTITIES})"));
    }
    for (field, count) in [("open audits", audits), ("ledger subtotals", ledger)] {
        if count > done_count {
            return Err(format!("{field}: {count}, more than its {done_count} done batches"));
        }
    }
    let identities = (0..identities).map(|i| read_identity(&mut r, i)).collect::<Result<Vec<_>, String>>()?;
    let known = identities.len();
    let done = (0..done_count).map(|_| read_done(&mut r, known)).collect::<Result<Vec<_>, String>>()?;
    let audits = (0..audits).map(|_| read_audit(&mut r, known)).collect::<Result<Vec<_>, String>>()?;
    let ledger = (0..ledger).map(|_| read_subtotal(&mut r, &plan)).collect::<Result<Vec<_>, String>>()?;
    let stats = TraceStats::from_words(r.words()?);
    let count = (patches as u128) * held_frames as u128 * 3;
    if (body.len() - r.at) as u128 != count * 8 {
        return Err("accumulator size does not match its shape".into());
    }
    let values = r.values(count, "held values")?;
    let held = Held { first_held: first_held as usize, frames: held_frames as usize, whole: whole == 1, stats, values };
    let trust = Trust { identities, audits, counters };
    Ok(Checkpoint { key: Key { identity, plan }, done, trust, ledger, held })
}

fn read_identity(r: &mut Reader, index: u64) -> Result<SavedIdentity, String> {
    let key = r.digest()?;
    let caught = match r.word()? {
        0 => None,
        1 => {
            let length = r.word()?;
            if length > MAX_REASON_BYTES as u64 {
                return Err(format!("identity {index}: a reason of {length} bytes (at most {MAX_REASON_BYTES})"));
            }
            let text = std::str::from_utf8(r.take(length as usize)?);
            Some(text.map_err(|_| format!("identity {index}: a reason that is not UTF-8 text"))?.to_string())
        }
        flag => return Err(format!("identity {index}: caught is {flag} (0 or 1)")),
    };
    Ok(SavedIdentity { key, caught })
}

fn read_done(r: &mut Reader, identities: usize) -> Result<DoneBatch, String> {
    let [id, start, end] = r.words()?;
    let digest = r.digest()?;
    let author = r.identity(identities, &format!("done batch {id}'s author"))?;
    Ok(DoneBatch { id, paths: (start, end), digest, author })
}

fn read_audit(r: &mut Reader, identities: usize) -> Result<SavedAudit, String> {
    let [batch, disputed, claims] = r.words()?;
    if disputed > 1 || claims > MAX_CLAIMS as u64 {
        return Err(format!(
            "the audit of batch {batch}: disputed {disputed} (0 or 1), {claims} claims (at most {MAX_CLAIMS})"
        ));
    }
    let what = format!("a claim in the audit of batch {batch}");
    let claims =
        (0..claims).map(|_| Ok((r.identity(identities, &what)?, r.digest()?))).collect::<Result<_, String>>()?;
    Ok(SavedAudit { batch, disputed: disputed == 1, claims })
}

fn read_subtotal(r: &mut Reader, plan: &Plan) -> Result<LedgerEntry, String> {
    let shard = r.word()?;
    if shard >= SHARDS as u64 {
        return Err(format!("a ledger subtotal is shard {shard}, but there are {SHARDS}"));
    }
    let shard = shard as Shard;
    let [first, frames] = r.words()?;
    if frames == 0 || first.checked_add(frames).is_none_or(|end| end > plan.frames) {
        return Err(format!("a ledger subtotal over frames {first} + {frames} of a job of {}", plan.frames));
    }
    let stats = TraceStats::from_words(r.words()?);
    let count = plan.patches as u128 * frames as u128 * 3;
    let values = r.values(count, "a ledger subtotal")?;
    let (patches, frames, frame_offset) = (plan.patches as usize, frames as usize, first as usize);
    let listed = r.word()?;
    if listed == 0 || listed > plan.batches {
        return Err(format!("a ledger shard lists {listed} batches, of a plan of {}", plan.batches));
    }
    let batches =
        (0..listed).map(|_| Ok((r.word()?, TraceStats::from_words(r.words()?)))).collect::<Result<Vec<_>, String>>()?;
    let partial = Partial { patches, frames, frame_offset, values, stats, overflowed: false };
    Ok(LedgerEntry { shard, partial, batches })
}

/// Writes atomically (temporary file, fsync, rename, fsync of the folder).
pub fn write(path: &Path, key: &Key, parts: &Parts, sum: &RollingSum) -> Result<(), String> {
    relight_output::write_atomic_with(path, |file| encode_to(file, key, parts, sum))?;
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
    use super::super::sum::Sum;
    use super::super::trust::{SavedAudit, SavedIdentity};
    use super::*;

    /// The plan's batches: ten of 100 paths.
    pub(crate) fn ranges() -> Vec<std::ops::Range<u64>> {
        (0..10).map(|b| b * 100..(b + 1) * 100).collect()
    }

    /// Ten batches of one frame each over 10 frames: 0, 1, 2 merged from identity 1 (so frames
    /// 0..3 are final and taken), 4 from identity 2 and 5 from identity 1 (frames 3..6 held, in
    /// the ledger); identity 3 was caught; batch 5 is under a disputed audit, identity 2 claimed
    /// other bits.
    pub(crate) fn sample() -> (Key, Sum, Trust) {
        let identity = Identity::parse("engine = 0.4.0\nseed = 7\nmethod = reuse\n").unwrap();
        let plan = Plan { total_paths: 1000, batch_size: 100, batches: 10, patches: 2, frames: 10 };
        let mut sum = Sum::new(RollingSum::new(2, 10, (0..10).map(|f| (f, 1)).collect()), Vec::new());
        for (b, author) in [(0, 1), (1, 1), (2, 1), (4, 2), (5, 1)] {
            let mut partial = relight_engine::Partial::zeroed_span(2, b, 1);
            partial.values.iter_mut().enumerate().for_each(|(i, v)| *v = (i + b) as u64 * 977);
            (partial.stats.paths, partial.stats.hits, partial.stats.rays_nearest) = (100, 100, 200);
            sum.add(b as u64, [b as u8 + 1; 32], &partial, author).unwrap();
        }
        assert_eq!(sum.take_final_frames(usize::MAX).range(), 0..3);
        let identities = [None, None, None, Some("its result for batch 8 differs".to_string())]
            .into_iter()
            .enumerate()
            .map(|(i, caught)| SavedIdentity { key: [i as u8 * 17; 32], caught })
            .collect();
        let audits = vec![SavedAudit { batch: 5, disputed: true, claims: vec![(2, [9; 32])] }];
        let counters =
            Counters { chosen: 3, opened_total: 4, confirmed_by_workers: 2, disputes: 1, ..Counters::default() };
        (Key { identity, plan }, sum, Trust { identities, audits, counters })
    }

    pub(crate) fn encoded(key: &Key, sum: &Sum, trust: &Trust) -> Vec<u8> {
        let done = sum.done_batches(&ranges());
        let parts = Parts { done: &done, trust, ledger: sum.ledger.entries() };
        let mut bytes = Vec::new();
        encode_to(&mut bytes, key, &parts, &sum.rolling).expect("writing to memory");
        bytes
    }

    #[test]
    fn round_trip_keeps_key_batches_verification_ledger_and_sum() {
        let (key, sum, trust) = sample();
        let bytes = encoded(&key, &sum, &trust);
        let back = decode(&bytes).expect("a valid checkpoint");
        assert_eq!(back.key, key);
        assert_eq!(back.done, sum.done_batches(&ranges()));
        assert_eq!(back.done[3], DoneBatch { id: 4, paths: (400, 500), digest: [5; 32], author: 2 });
        assert_eq!(back.trust, trust);
        let ledger: Vec<_> = back.ledger.iter().map(|e| (e.shard, e.span(), e.partial.stats.paths)).collect();
        assert_eq!(ledger, vec![(0, (5, 1), 100), (1, (4, 1), 100)]);
        assert_eq!(back.held, sum.rolling.held());
        assert_eq!((back.held.first_held, back.held.frames, back.held.stats.paths), (3, 3, 500));
        let mut again = Vec::new();
        encode_checkpoint_to(&mut again, &back).unwrap();
        assert_eq!(again, bytes, "a checkpoint read re-encodes to its own bytes");
    }

    /// Every damaged byte is caught by the checksum, every truncation by the checksum or the
    /// shape, and checkpoints of the formats before this one by their own messages.
    #[test]
    fn damaged_truncated_and_old_checkpoints_are_refused() {
        let (key, sum, trust) = sample();
        let bytes = encoded(&key, &sum, &trust);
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

    /// A field beyond its bound, or an index beyond what it indexes, re-checksummed, is refused
    /// naming the field, before anything of its size is allocated.
    #[test]
    fn counts_and_indices_beyond_their_bounds_are_refused_by_name() {
        let (key, sum, trust) = sample();
        let read = decode(&encoded(&key, &sum, &trust)).unwrap();
        let rewrite = |change: &dyn Fn(&mut Checkpoint)| {
            let mut edited = decode(&encoded(&key, &sum, &trust)).unwrap();
            change(&mut edited);
            let mut bytes = Vec::new();
            encode_checkpoint_to(&mut bytes, &edited).unwrap();
            decode(&bytes).err().unwrap_or_default()
        };
        let long = "x".repeat(MAX_REASON_BYTES + 1);
        let many: Vec<_> = (0..=MAX_CLAIMS).map(|i| (1, [i as u8; 32])).collect();
        let cases: Vec<(&str, Box<dyn Fn(&mut Checkpoint)>)> = vec![
            (
                "identity 3: a reason of 1025 bytes",
                Box::new(move |c| c.trust.identities[3].caught = Some(long.clone())),
            ),
            ("done batch 4's author is identity 9, but 4 are listed", Box::new(|c| c.done[3].author = 9)),
            ("a claim in the audit of batch 5 is identity 4", Box::new(|c| c.trust.audits[0].claims[0].0 = 4)),
            ("65 claims (at most 64)", Box::new(move |c| c.trust.audits[0].claims = many.clone())),
            ("a ledger subtotal is shard 4, but there are 4", Box::new(|c| c.ledger[0].shard = 4)),
            ("identities: 0 listed", Box::new(|c| c.trust.identities.clear())),
            (
                "open audits: 6, more than its 5 done batches",
                Box::new(|c| c.trust.audits = vec![c.trust.audits[0].clone(); 6]),
            ),
        ];
        for (message, change) in cases {
            let refused = rewrite(&*change);
            assert!(refused.contains(message), "{message}: {refused}");
        }
        assert_eq!(read.trust, trust);
    }
}
