//! The mutator: stacked byte-level edits (bit flips, interesting numbers, inserted, deleted,
//! duplicated and spliced ranges) plus the target's dictionary of words (statements, keys,
//! numbers that sit on a boundary). A seeded xorshift stream: the same seed, the same inputs.

/// Numbers at the edges of what parsers and sizes handle.
pub const INTERESTING_WORDS: [u64; 14] =
    [0, 1, 2, 3, 16, 255, 256, 65_535, 1 << 31, u32::MAX as u64, 1 << 32, 1 << 40, i64::MAX as u64, u64::MAX];

/// Xorshift64*: fast, seeded, portable.
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Rng {
        Rng(seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1)
    }

    pub fn next(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_F491_4F6C_DD1D)
    }

    /// Uniform in `0..n` (`n > 0`).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next() % n as u64) as usize
    }

    pub fn chance(&mut self, one_in: usize) -> bool {
        self.below(one_in) == 0
    }
}

/// How a target's inputs are mutated.
pub struct Mutator<'a> {
    pub dictionary: &'a [&'a [u8]],
    pub max_len: usize,
}

impl Mutator<'_> {
    /// Applies 1 to 8 edits to `input` (`other` is another corpus entry, for splicing).
    pub fn mutate(&self, rng: &mut Rng, input: &mut Vec<u8>, other: &[u8]) {
        let edits = 1 + rng.below(8).min(rng.below(8));
        for _ in 0..edits {
            self.edit(rng, input, other);
        }
        input.truncate(self.max_len);
    }

    fn edit(&self, rng: &mut Rng, input: &mut Vec<u8>, other: &[u8]) {
        let len = input.len();
        let at = rng.below(len + 1);
        match rng.below(12) {
            0 if at < len => input[at] ^= 1 << rng.below(8),
            1 if at < len => input[at] = rng.next() as u8,
            2 => input.insert(at, rng.next() as u8),
            3 if at < len => {
                let n = 1 + rng.below((len - at).min(64));
                input.drain(at..at + n);
            }
            4 if at < len => {
                // Duplicate a range (repeated statements, lines, blocks).
                let n = 1 + rng.below((len - at).min(256));
                let copy = input[at..at + n].to_vec();
                let to = rng.below(input.len() + 1);
                splice_in(input, to, &copy, 1 + rng.below(4).min(rng.below(64)));
            }
            5 if !other.is_empty() => {
                let from = rng.below(other.len());
                let n = 1 + rng.below((other.len() - from).min(512));
                splice_in(input, at, &other[from..from + n], 1);
            }
            6 | 7 if !self.dictionary.is_empty() => {
                let word = self.dictionary[rng.below(self.dictionary.len())];
                splice_in(input, at, word, 1);
            }
            8 if at + 8 <= len => {
                // An interesting little-endian word of 1, 2, 4 or 8 bytes.
                let width = [1, 2, 4, 8][rng.below(4)];
                let mut word = INTERESTING_WORDS[rng.below(INTERESTING_WORDS.len())];
                if rng.chance(2) {
                    word = word.wrapping_add(rng.below(3) as u64).wrapping_sub(1);
                }
                input[at..at + width].copy_from_slice(&word.to_le_bytes()[..width]);
            }
            9 if at < len => {
                // Arithmetic on a byte (a length or count off by a little).
                input[at] = input[at].wrapping_add((rng.below(33) as u8).wrapping_sub(16));
            }
            10 => replace_number(rng, input),
            11 if at < len => {
                // Cut: a truncated file.
                input.truncate(at);
            }
            _ => {}
        }
    }
}

/// Inserts `times` copies of `piece` at `at`.
fn splice_in(input: &mut Vec<u8>, at: usize, piece: &[u8], times: usize) {
    let tail = input.split_off(at);
    for _ in 0..times {
        input.extend_from_slice(piece);
    }
    input.extend_from_slice(&tail);
}

/// Replaces one run of ASCII digits with a number near a boundary (texts' numbers).
fn replace_number(rng: &mut Rng, input: &mut Vec<u8>) {
    const NUMBERS: [&str; 16] = [
        "0",
        "-0",
        "1e308",
        "1e-320",
        "-1",
        "4294967296",
        "18446744073709551616",
        "9223372036854775807",
        "nan",
        "inf",
        "-inf",
        "1e9",
        "65536",
        "0.000001",
        "100001",
        "16385",
    ];
    let digits: Vec<usize> = (0..input.len()).filter(|&i| input[i].is_ascii_digit()).collect();
    if digits.is_empty() {
        return;
    }
    let start = digits[rng.below(digits.len())];
    let mut end = start;
    while end < input.len() && (input[end].is_ascii_digit() || input[end] == b'.') {
        end += 1;
    }
    let number = NUMBERS[rng.below(NUMBERS.len())].as_bytes();
    input.splice(start..end, number.iter().copied());
}
