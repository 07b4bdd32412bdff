//! Writing NumPy `.npy` files (format version 1.0): little-endian float32, C order.

use std::io::Write;

/// The `.npy` header of a float32 array of `shape`; the values follow with [`write_values`].
pub fn write_header(writer: &mut impl Write, shape: &[usize]) -> std::io::Result<()> {
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    // Magic (6) + version (2) + header length (2) + header, padded with spaces to a multiple
    // of 64 and ended by a newline.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat((64 - unpadded % 64) % 64));
    header.push('\n');
    writer.write_all(b"\x93NUMPY\x01\x00")?;
    writer.write_all(&(header.len() as u16).to_le_bytes())?;
    writer.write_all(header.as_bytes())
}

/// Appends float32 values (little-endian) after a [`write_header`].
pub fn write_values(writer: &mut impl Write, data: &[f32]) -> std::io::Result<()> {
    for chunk in data.chunks(1 << 14) {
        let bytes: Vec<u8> = chunk.iter().flat_map(|v| v.to_le_bytes()).collect();
        writer.write_all(&bytes)?;
    }
    Ok(())
}

/// What an `.npy` header says: the array's shape and where its values start. Only the arrays
/// relight writes are accepted: little-endian float32 (`'<f4'`) in C order.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Header {
    pub shape: Vec<usize>,
    /// Bytes before the first value (magic, version, length field and header text).
    pub values_offset: usize,
}

/// Most bytes of header text read (NumPy itself refuses headers above 10,000 bytes).
pub const MAX_HEADER_BYTES: usize = 65_536;

/// Parses the header at the start of `bytes` (format version 1.0, 2.0 or 3.0); `bytes` may stop
/// anywhere after it. `None`: `bytes` stop before the header's end (a file still being written).
/// The error says what is wrong, for a message naming the file.
pub fn parse_header(bytes: &[u8]) -> Result<Option<Header>, String> {
    const MAGIC: &[u8] = b"\x93NUMPY";
    if !MAGIC.starts_with(&bytes[..bytes.len().min(MAGIC.len())]) {
        return Err("not a NumPy .npy file (no \\x93NUMPY magic)".into());
    }
    if bytes.len() < 12 {
        return Ok(None); // every header is longer than this
    }
    let (length, start) = match bytes[6] {
        1 => (u16::from_le_bytes([bytes[8], bytes[9]]) as usize, 10),
        2 | 3 => (u32::from_le_bytes([bytes[8], bytes[9], bytes[10], bytes[11]]) as usize, 12),
        version => return Err(format!("unknown .npy format version {version}")),
    };
    if length > MAX_HEADER_BYTES {
        return Err(format!("a {length}-byte .npy header (at most {MAX_HEADER_BYTES})"));
    }
    let Some(text) = bytes.get(start..start + length) else { return Ok(None) };
    let text = std::str::from_utf8(text).map_err(|_| "the .npy header is not text")?;
    let field = |name: &str| text.split(&format!("'{name}':")).nth(1).map(str::trim_start);
    if !field("descr").is_some_and(|d| d.starts_with("'<f4'")) {
        return Err("the array is not little-endian float32 ('<f4')".into());
    }
    if !field("fortran_order").is_some_and(|d| d.starts_with("False")) {
        return Err("the array is not in C order (fortran_order is not False)".into());
    }
    let shape_text = field("shape").and_then(|s| s.strip_prefix('(')).and_then(|s| s.split(')').next());
    let shape = shape_text
        .ok_or("the .npy header has no shape")?
        .split(',')
        .map(str::trim)
        .filter(|s| !s.is_empty())
        .map(|s| s.parse().map_err(|_| format!("the .npy shape has a dimension `{s}`")))
        .collect::<Result<Vec<usize>, String>>()?;
    Ok(Some(Header { shape, values_offset: start + length }))
}

/// Decodes a float32 `.npy` written by [`write_header`] and [`write_values`]: `(shape, data)`.
pub fn decode_f32(bytes: &[u8]) -> Option<(Vec<usize>, Vec<f32>)> {
    let Header { shape, values_offset } = parse_header(bytes).ok()??;
    let data: Vec<f32> =
        bytes[values_offset..].chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    (shape.iter().product::<usize>() == data.len()).then_some((shape, data))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_aligns_the_header() {
        let data: Vec<f32> = (0..24).map(|i| i as f32 * 0.5).collect();
        let mut bytes = Vec::new();
        write_header(&mut bytes, &[2, 4, 3]).unwrap();
        write_values(&mut bytes, &data).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!((10 + header_len) % 64, 0);
        assert_eq!(decode_f32(&bytes), Some((vec![2, 4, 3], data)));
        let offset = 10 + header_len;
        assert_eq!(parse_header(&bytes[..offset]), Ok(Some(Header { shape: vec![2, 4, 3], values_offset: offset })));
    }

    /// A header is read from a file's first bytes alone (a file being written frame by frame), is
    /// not there yet while those are cut short, and what relight cannot read is refused.
    #[test]
    fn headers_are_read_alone_and_foreign_arrays_refused() {
        let mut bytes = Vec::new();
        write_header(&mut bytes, &[10_000, 7, 3]).unwrap();
        assert_eq!(parse_header(&bytes).unwrap().unwrap().shape, vec![10_000, 7, 3]);
        for cut in [0, 3, 11, 20, bytes.len() - 1] {
            assert_eq!(parse_header(&bytes[..cut]), Ok(None), "a header cut at {cut} bytes is not complete yet");
        }
        assert!(parse_header(b"PK\x03\x04 not an npy file").unwrap_err().contains("magic"));
        let swap = |from: &str, to: &str| {
            let mut changed = bytes.clone();
            let at = changed.windows(from.len()).position(|w| w == from.as_bytes()).unwrap();
            changed[at..at + from.len()].copy_from_slice(to.as_bytes());
            parse_header(&changed)
        };
        assert!(swap("'<f4'", "'<f8'").unwrap_err().contains("float32"));
        assert!(swap("False", "True ").unwrap_err().contains("C order"));
    }
}
