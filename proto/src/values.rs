//! The encoding of a result's accumulator values on the wire (`ResultChunk.encoded`).
//!
//! Values are `[patch][frame][rgb]` u64 fixed-point sums: neighbours three apart (the same
//! channel, the next frame of a patch) are close, and many are zero (patches no path reached,
//! frames a batch does not serve). So each value is sent as its difference from the value three
//! before it (wrapping, zigzag-folded so small negative differences stay small), in blocks of
//! [`BLOCK`]: a header byte `1..=8` is the byte width of the block's widest difference, followed
//! by every difference in that many little-endian bytes; a header `9..=255` stands for `h - 8`
//! blocks whose differences are all zero. A dense reuse result costs about as many bytes as
//! varints, a run of zeros 1 byte per 3,952 values, and decoding is a few loads and adds per
//! value with no branch on the value.
//!
//! The encoding is canonical (one byte string per value array: the narrowest width, the longest
//! zero runs), and [`Decoder`] refuses any other, so a hash of the bytes identifies the values.
//! The differences run across chunks (a chunk continues the previous one); zero runs do not
//! (each chunk's bytes stand alone), and every chunk but the last holds a multiple of `BLOCK`
//! values.

/// Values per block.
pub const BLOCK: usize = 16;
/// Distance of the value a difference is taken from (the same channel, one frame back).
const STRIDE: usize = 3;
/// Longest zero run one header byte says.
const MAX_ZERO_BLOCKS: usize = 255 - 8;

fn zigzag(d: u64) -> u64 {
    (d << 1) ^ ((d as i64 >> 63) as u64)
}

fn unzigzag(z: u64) -> u64 {
    (z >> 1) ^ (z & 1).wrapping_neg()
}

/// Byte width of `x` (0 for 0).
fn width(x: u64) -> usize {
    (64 - x.leading_zeros() as usize).div_ceil(8)
}

/// Encodes chunk after chunk of one value array.
#[derive(Default)]
pub struct Encoder {
    /// The last `STRIDE` values, oldest first.
    previous: [u64; STRIDE],
}

impl Encoder {
    /// Appends the encoding of the next `values` (a multiple of `BLOCK` unless they are the last).
    pub fn encode(&mut self, values: &[u64], out: &mut Vec<u8>) {
        let mut zero_blocks = 0usize;
        for block in values.chunks(BLOCK) {
            let mut differences = [0u64; BLOCK];
            for (d, &v) in differences.iter_mut().zip(block) {
                *d = zigzag(v.wrapping_sub(self.previous[0]));
                self.previous = [self.previous[1], self.previous[2], v];
            }
            let w = width(differences.iter().fold(0, |a, &d| a | d));
            if w == 0 {
                zero_blocks += 1;
                continue;
            }
            push_zero_runs(zero_blocks, out);
            zero_blocks = 0;
            out.push(w as u8);
            for d in &differences[..block.len()] {
                out.extend_from_slice(&d.to_le_bytes()[..w]);
            }
        }
        push_zero_runs(zero_blocks, out);
    }
}

fn push_zero_runs(mut blocks: usize, out: &mut Vec<u8>) {
    while blocks > 0 {
        let run = blocks.min(MAX_ZERO_BLOCKS);
        out.push((run + 8) as u8);
        blocks -= run;
    }
}

/// The whole encoding of `values` as one chunk.
pub fn encode(values: &[u64]) -> Vec<u8> {
    let mut out = Vec::with_capacity(values.len() * 5 + 16);
    Encoder::default().encode(values, &mut out);
    out
}

/// Decodes chunk after chunk of one value array, refusing any encoding but the canonical one,
/// and sums every third value on the way (the values of one channel, in a `[..][rgb]` array).
#[derive(Default)]
pub struct Decoder {
    /// The last `STRIDE` values, oldest first, and the sums of the values at their positions
    /// modulo `STRIDE` (the oldest's first: the next value adds to `sums[0]`).
    previous: [u64; STRIDE],
    sums: [u128; STRIDE],
    decoded: usize,
}

impl Decoder {
    /// Decodes the next chunk's values from `bytes` into `out` (as many as it holds). Errors name
    /// what is wrong; `out` is not to be used after one.
    pub fn decode(&mut self, bytes: &[u8], out: &mut [u64]) -> Result<(), String> {
        let mut at = 0usize;
        // Whether the last header was a zero run short of the longest (another may not follow).
        let mut short_run = false;
        let mut blocks = out.chunks_mut(BLOCK);
        while let Some(block) = blocks.next() {
            let header = *bytes.get(at).ok_or("encoded values end early")? as usize;
            at += 1;
            if header > 8 {
                let run = header - 8;
                if short_run || run > 1 + blocks.len() {
                    return Err("encoded values: a zero run that is split or runs past the values".into());
                }
                self.zeros(block);
                (1..run).for_each(|_| self.zeros(blocks.next().expect("counted above")));
                short_run = run < MAX_ZERO_BLOCKS;
                continue;
            }
            let end = at + header * block.len();
            if end > bytes.len() {
                return Err("encoded values end early".into());
            }
            self.literal(&bytes[at..], header, block)?;
            (at, short_run) = (end, false);
        }
        if at != bytes.len() {
            return Err(format!("{} bytes after the encoded values", bytes.len() - at));
        }
        self.decoded += out.len();
        Ok(())
    }

    /// Per position modulo 3 (per channel), the sum of every value decoded so far.
    pub fn sums_by_channel(&self) -> [u128; STRIDE] {
        let shift = self.decoded % STRIDE;
        std::array::from_fn(|channel| self.sums[(channel + STRIDE - shift) % STRIDE])
    }

    /// A block of zero differences: each value repeats the one three before it.
    fn zeros(&mut self, block: &mut [u64]) {
        let ([mut a, mut b, mut c], [mut sa, mut sb, mut sc]) = (self.previous, self.sums);
        for v in block {
            *v = a;
            (a, b, c, sa, sb, sc) = (b, c, a, sb, sc, sa + a as u128);
        }
        (self.previous, self.sums) = ([a, b, c], [sa, sb, sc]);
    }

    /// One literal block, `w` bytes a difference, from the start of `rest` (which holds it and
    /// may run on: a full block far from the chunk's end is read in whole words, by a loop
    /// compiled for its width).
    #[inline(always)]
    fn literal(&mut self, rest: &[u8], w: usize, block: &mut [u64]) -> Result<(), String> {
        let n = block.len();
        let differences = match rest.get(..(BLOCK - 1) * w + 8) {
            Some(words) if n == BLOCK => match w {
                1 => words_of::<1>(words),
                2 => words_of::<2>(words),
                3 => words_of::<3>(words),
                4 => words_of::<4>(words),
                5 => words_of::<5>(words),
                6 => words_of::<6>(words),
                7 => words_of::<7>(words),
                8 => words_of::<8>(words),
                _ => return Err("encoded values: header 0".into()),
            },
            _ if w == 0 => return Err("encoded values: header 0".into()),
            _ => {
                let mask = if w == 8 { u64::MAX } else { (1u64 << (8 * w)) - 1 };
                std::array::from_fn(|i| if i < n { read_le(&rest[..n * w], i * w) & mask } else { 0 })
            }
        };
        let widest = differences.iter().fold(0, |a, &d| a | d);
        if width(widest) != w {
            return Err(format!(
                "encoded values: a block {w} bytes wide whose widest difference needs {}",
                width(widest)
            ));
        }
        match <&mut [u64; BLOCK]>::try_from(&mut *block) {
            Ok(full) => self.add_up(full, &differences),
            Err(_) => self.add_up(block, &differences[..n]),
        }
        Ok(())
    }

    /// Each value is the one three before it plus its difference; the sums follow.
    #[inline(always)]
    fn add_up(&mut self, block: &mut [u64], differences: &[u64]) {
        let ([mut a, mut b, mut c], [mut sa, mut sb, mut sc]) = (self.previous, self.sums);
        for (v, &d) in block.iter_mut().zip(differences) {
            let value = a.wrapping_add(unzigzag(d));
            *v = value;
            (a, b, c, sa, sb, sc) = (b, c, value, sb, sc, sa + value as u128);
        }
        (self.previous, self.sums) = ([a, b, c], [sa, sb, sc]);
    }
}

/// A full block's differences `W` bytes wide from `words` (which holds `15 W + 8` bytes).
#[inline(always)]
fn words_of<const W: usize>(words: &[u8]) -> [u64; BLOCK] {
    let words = &words[..(BLOCK - 1) * W + 8];
    let mask = if W == 8 { u64::MAX } else { (1u64 << (8 * W)) - 1 };
    std::array::from_fn(|i| u64::from_le_bytes(words[i * W..i * W + 8].try_into().expect("8 bytes")) & mask)
}

/// The 8 bytes at `at` as a little-endian word, zero past the end of `bytes` (the caller masks).
#[inline(always)]
fn read_le(bytes: &[u8], at: usize) -> u64 {
    match bytes.get(at..at + 8) {
        Some(eight) => u64::from_le_bytes(eight.try_into().expect("8 bytes")),
        None => {
            let mut eight = [0u8; 8];
            let tail = &bytes[at.min(bytes.len())..];
            eight[..tail.len()].copy_from_slice(tail);
            u64::from_le_bytes(eight)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_all(chunks: &[(Vec<u8>, usize)]) -> Result<Vec<u64>, String> {
        let (mut decoder, mut out) = (Decoder::default(), Vec::new());
        for (bytes, count) in chunks {
            let at = out.len();
            out.resize(at + count, 0);
            decoder.decode(bytes, &mut out[at..])?;
        }
        let sums: [u128; 3] = std::array::from_fn(|c| out.iter().skip(c).step_by(3).map(|&v| v as u128).sum());
        assert_eq!(decoder.sums_by_channel(), sums, "the channel sums");
        Ok(out)
    }

    /// Arrays of every kind (zeros, runs longer than one header says, spans, noise, extremes,
    /// lengths off the block) come back exactly, in one chunk or several.
    #[test]
    fn values_round_trip_in_one_chunk_or_many() {
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        let mut noise = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            state
        };
        let mut arrays: Vec<Vec<u64>> = vec![vec![], vec![0; 5], vec![0; 16 * 600 + 3], vec![u64::MAX; 33]];
        arrays.push((0..1000).map(|i| if i % 97 < 40 { 0 } else { (1 << 33) + noise() % (1 << 20) }).collect());
        arrays.push((0..777).map(|_| noise()).collect());
        arrays.push((0..100).map(|i| [0, u64::MAX, 1][i % 3]).collect());
        for values in &arrays {
            assert_eq!(&decode_all(&[(encode(values), values.len())]).unwrap(), values);
            let mut encoder = Encoder::default();
            let chunks: Vec<(Vec<u8>, usize)> = values
                .chunks(BLOCK * 4)
                .map(|piece| {
                    let mut bytes = Vec::new();
                    encoder.encode(piece, &mut bytes);
                    (bytes, piece.len())
                })
                .collect();
            assert_eq!(&decode_all(&chunks).unwrap(), values);
        }
        assert_eq!(encode(&vec![0; 16 * 600]).len(), 3, "600 zero blocks take three headers");
    }

    /// Every other byte string for the same values is refused: a wider block, a zero block said
    /// as a literal, a split zero run, a header 0, bytes past the end, too few bytes.
    #[test]
    fn non_canonical_and_damaged_encodings_are_refused() {
        let values: Vec<u64> = (0..48).map(|i| i * 5).collect();
        let good = encode(&values);
        let widened: Vec<u8> = {
            let mut v = vec![2u8];
            v.extend(encode(&values[..16])[1..].iter().flat_map(|&b| [b, 0]));
            v.extend_from_slice(&encode(&values)[1 + 16..]);
            v
        };
        let cases: Vec<(&str, Vec<u8>, usize)> = vec![
            ("widened block", widened, 48),
            ("zero block as a literal", [vec![1u8], vec![0; 16]].concat(), 16),
            ("split zero run", vec![9, 9], 32),
            ("header 0", vec![0], 16),
            ("trailing bytes", [good.clone(), vec![9]].concat(), 48),
            ("too few bytes", good[..good.len() - 1].to_vec(), 48),
            ("zero run past the end", vec![10], 16),
        ];
        for (what, bytes, count) in cases {
            assert!(decode_all(&[(bytes, count)]).is_err(), "{what} was accepted");
        }
        let longest_then_one = decode_all(&[(vec![255, 9], 16 * 248)]).expect("a longest run may be followed");
        assert!(longest_then_one.len() == 16 * 248 && longest_then_one.iter().all(|&v| v == 0));
    }
}

#[cfg(test)]
mod speed {
    use super::*;

    /// Decoding speed on a dense reuse-like array (values near 2^33 that drift frame to frame):
    /// `cargo test -p relight-proto --lib speed -- --ignored --nocapture`.
    #[test]
    #[ignore]
    fn decode_speed() {
        let mut state = 1u64;
        let values: Vec<u64> = (0..1_000_350u64)
            .map(|i| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                (1 << 33) + (i % 90) * (1 << 24) + (state >> 40)
            })
            .collect();
        let bytes = encode(&values);
        let mut out = vec![0; values.len()];
        let start = std::time::Instant::now();
        let rounds = 50;
        for _ in 0..rounds {
            Decoder::default().decode(&bytes, &mut out).unwrap();
        }
        let ns = start.elapsed().as_nanos() as f64 / (rounds * values.len()) as f64;
        assert_eq!(out, values);
        eprintln!("{} bytes for {} values; decode {ns:.2} ns/value", bytes.len(), values.len());
    }
}
