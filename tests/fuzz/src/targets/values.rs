//! The canonical block encoding of result values (`relight_proto::values`), chunk after chunk
//! as the coordinator decodes a chunked result. An input: the value count (2 bytes), the chunk
//! length in blocks (1 byte), then each chunk's encoded bytes with a 2-byte length before them.
//! Seeds are the fixtures' real results, encoded as workers encode them, in several chunkings.
//! Oracles: values decoded are encoded again, with the same chunking, to exactly the bytes
//! given (the encoding is canonical: one byte string per value array, and the decoder refuses
//! every other), and the channel sums the decoder keeps are the values' sums.

use crate::driver::{Outcome, Target};
use crate::fixture::Fixture;
use relight_proto::values::{Decoder, Encoder, BLOCK};

/// Most values an input decodes to.
const MAX_VALUES: usize = 1 << 16;
/// Live bytes one execution may reach: 64 Ki values decoded and encoded again, and their chunks.
const MEMORY_LIMIT: usize = 4 << 20;

const WORDS: [&[u8]; 8] = [&[0], &[1], &[8], &[9], &[10], &[254], &[255], &[255, 9]];

pub struct Values {
    seeds: Vec<Vec<u8>>,
}

/// The input for `values` cut into chunks of `blocks` blocks, encoded as a worker does.
pub fn input_of(values: &[u64], blocks: usize) -> Vec<u8> {
    let mut input = (values.len() as u16).to_le_bytes().to_vec();
    input.push(blocks as u8);
    let mut encoder = Encoder::default();
    for piece in values.chunks(blocks * BLOCK) {
        let mut bytes = Vec::new();
        encoder.encode(piece, &mut bytes);
        input.extend_from_slice(&(bytes.len() as u16).to_le_bytes());
        input.extend_from_slice(&bytes);
    }
    input
}

impl Values {
    pub fn new() -> Values {
        let (small, large) = (Fixture::small(), Fixture::large());
        let mut arrays: Vec<Vec<u64>> = small.results.iter().map(|p| p.values.clone()).collect();
        // A piece of a large result: many patches no path of the batch reached (zero runs).
        arrays.extend(large.results.iter().map(|p| p.values[..20_000].to_vec()));
        arrays.push(vec![u64::MAX; 35]);
        arrays.push((0..300).map(|i| [0, u64::MAX, 1][i % 3]).collect());
        let mut seeds = Vec::new();
        for values in &arrays {
            for blocks in [1, 4, 255] {
                seeds.push(input_of(values, blocks));
            }
        }
        Values { seeds }
    }
}

impl Default for Values {
    fn default() -> Self {
        Values::new()
    }
}

/// The chunks of an input: their encoded bytes, or `None` if the input ends early.
fn chunks_of(mut rest: &[u8], count: usize) -> Option<Vec<&[u8]>> {
    let mut chunks = Vec::new();
    for _ in 0..count {
        let (length, tail) = rest.split_at_checked(2)?;
        let length = u16::from_le_bytes([length[0], length[1]]) as usize;
        let (bytes, tail) = tail.split_at_checked(length)?;
        chunks.push(bytes);
        rest = tail;
    }
    Some(chunks)
}

impl Target for Values {
    fn name(&self) -> &'static str {
        "values"
    }

    fn seeds(&self) -> Vec<Vec<u8>> {
        self.seeds.clone()
    }

    fn dictionary(&self) -> &[&'static [u8]] {
        &WORDS
    }

    fn max_len(&self) -> usize {
        1 << 20
    }

    fn memory_limit(&self) -> usize {
        MEMORY_LIMIT
    }

    fn execute(&mut self, input: &[u8]) -> Result<Outcome, String> {
        let [a, b, blocks, ..] = *input else {
            return Ok(Outcome::Refused);
        };
        let count = (u16::from_le_bytes([a, b]) as usize).min(MAX_VALUES);
        let per_chunk = (blocks.max(1) as usize) * BLOCK;
        let pieces = count.div_ceil(per_chunk).max(1);
        let Some(chunks) = chunks_of(&input[3..], pieces) else {
            return Ok(Outcome::Refused);
        };
        let mut values = vec![0u64; count];
        let mut decoder = Decoder::default();
        for (i, bytes) in chunks.iter().enumerate() {
            let at = (i * per_chunk).min(count);
            let end = (at + per_chunk).min(count);
            if let Err(why) = decoder.decode(bytes, &mut values[at..end]) {
                return if why.contains('\n') {
                    Err(format!("a multi-line error: {why:?}"))
                } else {
                    Ok(Outcome::Refused)
                };
            }
        }
        let sums: [u128; 3] = std::array::from_fn(|c| values.iter().skip(c).step_by(3).map(|&v| v as u128).sum());
        if decoder.sums_by_channel() != sums {
            return Err(format!("channel sums {:?}, the values' are {sums:?}", decoder.sums_by_channel()));
        }
        let mut encoder = Encoder::default();
        for (i, bytes) in chunks.iter().enumerate() {
            let at = (i * per_chunk).min(count);
            let mut again = Vec::new();
            encoder.encode(&values[at..(at + per_chunk).min(count)], &mut again);
            if again != *bytes {
                return Err(format!("chunk {i} was accepted but is not the canonical encoding of its values"));
            }
        }
        Ok(Outcome::Accepted)
    }
}
