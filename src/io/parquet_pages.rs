//! The page headers of a Parquet column chunk, checked before the `parquet` crate decodes it.
//!
//! The `parquet` crate trusts two sizes of a page header that a crafted file can set at will:
//! a dictionary page's number of values (it sizes the dictionary's buffer by it: a 2 kB file
//! found by fuzzing asked for 43 GB, and the process aborted, which no `catch_unwind` can turn
//! into an error) and a page's uncompressed size (it allocates that much before decompressing:
//! 1.36 GB and seconds of work for another 2 kB file). Both headers are public only inside
//! the crate, so this module reads them itself: Thrift compact protocol, the `PageHeader` struct
//! of `parquet.thrift` (1: type, 2: uncompressed_page_size, 3: compressed_page_size,
//! 7: dictionary_page_header with 1: num_values), every other field skipped, walking the chunk
//! from page to page as the crate does (header, then `compressed_page_size` bytes).

use parquet::basic::Type as Physical;
use std::fs::File;
use std::os::unix::fs::FileExt;

/// A page may declare more than this many bytes uncompressed only within
/// [`MAX_EXPANSION`] of its compressed size (tables written here have pages of at most 128 kB).
pub const LARGE_PAGE_BYTES: i64 = 64 << 20;
/// The largest expansion of a large page's compressed bytes that is believed (zstd reaches a
/// few thousand on constant data, LZ4 255, Snappy 21).
pub const MAX_EXPANSION: i64 = 8192;
/// Pages walked per column chunk at most.
const MAX_PAGES: usize = 1 << 22;
/// Nesting of Thrift structures and lists at most.
const MAX_DEPTH: u32 = 32;

/// What one page header says.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct PageInfo {
    /// `PageType` (0 data, 1 index, 2 dictionary, 3 data v2).
    pub page_type: i64,
    /// Bytes after decompression.
    pub uncompressed: i64,
    /// Bytes of the page after its header.
    pub compressed: i64,
    /// A dictionary page's number of values.
    pub dictionary_values: Option<i64>,
    /// Bytes of the header itself.
    pub header_len: usize,
}

#[derive(Debug)]
enum ParseError {
    /// The bytes end inside the header: more are needed.
    Short,
    Bad(String),
}

struct Compact<'a> {
    b: &'a [u8],
    pos: usize,
}

impl Compact<'_> {
    fn byte(&mut self) -> Result<u8, ParseError> {
        let v = *self.b.get(self.pos).ok_or(ParseError::Short)?;
        self.pos += 1;
        Ok(v)
    }

    fn skip_bytes(&mut self, n: u64) -> Result<(), ParseError> {
        let end = (self.pos as u64).saturating_add(n);
        if end > self.b.len() as u64 {
            return Err(ParseError::Short);
        }
        self.pos = end as usize;
        Ok(())
    }

    fn varint(&mut self) -> Result<u64, ParseError> {
        let mut v = 0u64;
        for shift in (0..70).step_by(7) {
            let b = self.byte()?;
            v |= u64::from(b & 0x7f) << shift;
            if b & 0x80 == 0 {
                return Ok(v);
            }
        }
        Err(ParseError::Bad("a varint longer than 10 bytes".into()))
    }

    fn zigzag(&mut self) -> Result<i64, ParseError> {
        let v = self.varint()?;
        Ok((v >> 1) as i64 ^ -((v & 1) as i64))
    }

    /// The next field's id and type, or `None` at the struct's end.
    fn field(&mut self, last: &mut i64) -> Result<Option<(i64, u8)>, ParseError> {
        let b = self.byte()?;
        if b == 0 {
            return Ok(None);
        }
        let (delta, ty) = (i64::from(b >> 4), b & 0x0f);
        let id = if delta == 0 {
            self.zigzag()?
        } else {
            *last + delta
        };
        *last = id;
        Ok(Some((id, ty)))
    }

    /// Skip a value of compact type `ty`; `in_struct`: booleans carry their value in the type.
    fn skip(&mut self, ty: u8, in_struct: bool, depth: u32) -> Result<(), ParseError> {
        if depth > MAX_DEPTH {
            return Err(ParseError::Bad("Thrift structures nested too deep".into()));
        }
        match ty {
            1 | 2 if in_struct => Ok(()),
            1..=3 => self.skip_bytes(1),
            4..=6 => self.varint().map(|_| ()),
            7 => self.skip_bytes(8),
            8 => {
                let n = self.varint()?;
                self.skip_bytes(n)
            }
            9 | 10 => {
                let h = self.byte()?;
                let n = match h >> 4 {
                    15 => self.varint()?,
                    n => u64::from(n),
                };
                for _ in 0..n {
                    self.skip(h & 0x0f, false, depth + 1)?;
                }
                Ok(())
            }
            11 => {
                let n = self.varint()?;
                if n > 0 {
                    let kv = self.byte()?;
                    for _ in 0..n {
                        self.skip(kv >> 4, false, depth + 1)?;
                        self.skip(kv & 0x0f, false, depth + 1)?;
                    }
                }
                Ok(())
            }
            12 => {
                let mut last = 0;
                while let Some((_, t)) = self.field(&mut last)? {
                    self.skip(t, true, depth + 1)?;
                }
                Ok(())
            }
            t => Err(ParseError::Bad(format!("unknown Thrift type {t}"))),
        }
    }

    fn i32_field(&mut self, ty: u8, name: &str) -> Result<i64, ParseError> {
        if ty != 5 {
            return Err(ParseError::Bad(format!("{name} is not an i32")));
        }
        self.zigzag()
    }
}

fn parse_page_header(b: &[u8]) -> Result<PageInfo, ParseError> {
    let mut c = Compact { b, pos: 0 };
    let (mut page_type, mut uncompressed, mut compressed) = (None, None, None);
    let mut dictionary_values = None;
    let mut last = 0;
    while let Some((id, ty)) = c.field(&mut last)? {
        match id {
            1 => page_type = Some(c.i32_field(ty, "the page type")?),
            2 => uncompressed = Some(c.i32_field(ty, "uncompressed_page_size")?),
            3 => compressed = Some(c.i32_field(ty, "compressed_page_size")?),
            7 if ty == 12 => {
                let mut last = 0;
                while let Some((id, ty)) = c.field(&mut last)? {
                    if id == 1 {
                        dictionary_values = Some(c.i32_field(ty, "the dictionary's num_values")?);
                    } else {
                        c.skip(ty, true, 1)?;
                    }
                }
            }
            _ => c.skip(ty, true, 0)?,
        }
    }
    let missing = |what: &str| ParseError::Bad(format!("a page header without {what}"));
    Ok(PageInfo {
        page_type: page_type.ok_or_else(|| missing("its type"))?,
        uncompressed: uncompressed.ok_or_else(|| missing("uncompressed_page_size"))?,
        compressed: compressed.ok_or_else(|| missing("compressed_page_size"))?,
        dictionary_values,
        header_len: c.pos,
    })
}

/// Bits a value of a physical type takes at least in a PLAIN-encoded page (a dictionary page
/// is PLAIN-encoded; a byte array has its 4-byte length).
fn plain_bits(physical: Physical) -> u64 {
    match physical {
        Physical::BOOLEAN => 1,
        Physical::INT32 | Physical::FLOAT | Physical::BYTE_ARRAY => 32,
        Physical::INT64 | Physical::DOUBLE => 64,
        Physical::INT96 => 96,
        Physical::FIXED_LEN_BYTE_ARRAY => 8,
    }
}

/// Checks every page header of the column chunk at `start .. start + len` of `file` (of
/// `file_len` bytes) holding values of `physical` type: sizes not negative, a page inside the
/// chunk, an uncompressed size within [`MAX_EXPANSION`] of the compressed one beyond
/// [`LARGE_PAGE_BYTES`], a dictionary no larger than its page holds.
///
/// # Errors
/// What is wrong, for the caller to name the file and column.
pub fn check_column_chunk(
    file: &File,
    file_len: u64,
    start: i64,
    len: i64,
    physical: Physical,
) -> Result<(), String> {
    let value_bits = plain_bits(physical);
    if start < 0 || len < 0 || (start as u64).saturating_add(len as u64) > file_len {
        return Err(format!(
            "a column chunk at bytes {start} + {len} of a {file_len}-byte file"
        ));
    }
    let end = start as u64 + len as u64;
    let mut pos = start as u64;
    let mut buf = vec![0u8; 256];
    let mut pages = 0;
    while pos < end {
        pages += 1;
        if pages > MAX_PAGES {
            return Err(format!("more than {MAX_PAGES} pages in one column chunk"));
        }
        let info = loop {
            let want = buf.len().min((end - pos) as usize);
            let got = read_at(file, &mut buf[..want], pos)?;
            match parse_page_header(&buf[..got]) {
                Ok(i) => break i,
                Err(ParseError::Short) if got == buf.len() && buf.len() < (1 << 20) => {
                    let n = buf.len() * 4;
                    buf.resize(n, 0);
                }
                Err(ParseError::Short) => {
                    return Err(format!(
                        "a page header at byte {pos} runs past its column chunk"
                    ))
                }
                Err(ParseError::Bad(m)) => return Err(format!("page header at byte {pos}: {m}")),
            }
        };
        if info.compressed < 0 || info.uncompressed < 0 {
            return Err(format!(
                "the page at byte {pos} declares a negative size ({} compressed, {} uncompressed)",
                info.compressed, info.uncompressed
            ));
        }
        if info.uncompressed > LARGE_PAGE_BYTES
            && info.uncompressed / MAX_EXPANSION > info.compressed
        {
            return Err(format!(
                "the page at byte {pos} declares {} bytes uncompressed from {} (corrupt file)",
                info.uncompressed, info.compressed
            ));
        }
        if let Some(n) = info.dictionary_values {
            let bits = (n.max(0) as u128) * u128::from(value_bits.max(1));
            if n < 0 || bits > 8 * info.uncompressed as u128 {
                return Err(format!(
                    "the dictionary page at byte {pos} declares {n} values in {} bytes (corrupt \
                     file)",
                    info.uncompressed
                ));
            }
        }
        let next = pos + info.header_len as u64 + info.compressed as u64;
        if next > end {
            return Err(format!("the page at byte {pos} runs past its column chunk"));
        }
        pos = next;
    }
    Ok(())
}

fn read_at(file: &File, buf: &mut [u8], pos: u64) -> Result<usize, String> {
    let mut got = 0;
    while got < buf.len() {
        match file.read_at(&mut buf[got..], pos + got as u64) {
            Ok(0) => break,
            Ok(n) => got += n,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => {}
            Err(e) => return Err(e.to_string()),
        }
    }
    Ok(got)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A compact-protocol `PageHeader` of a dictionary page with a statistics-like struct and a
    /// list before it, to be skipped.
    fn header(page_type: i32, uncompressed: i32, compressed: i32, dict: Option<i32>) -> Vec<u8> {
        fn zz(v: i64) -> Vec<u8> {
            let mut u = ((v << 1) ^ (v >> 63)) as u64;
            let mut out = vec![];
            loop {
                let b = (u & 0x7f) as u8;
                u >>= 7;
                if u == 0 {
                    out.push(b);
                    return out;
                }
                out.push(b | 0x80);
            }
        }
        let mut h = vec![0x15];
        h.extend(zz(page_type.into()));
        h.push(0x15);
        h.extend(zz(uncompressed.into()));
        h.push(0x15);
        h.extend(zz(compressed.into()));
        // Field 5, a struct holding a binary and a bool, then a list of three i32: skipped.
        h.extend([0x2c, 0x18, 3, b'a', b'b', b'c', 0x11, 0x00]);
        h.extend([0x19, 0x35]);
        h.extend(zz(1));
        h.extend(zz(2));
        h.extend(zz(3));
        if let Some(n) = dict {
            h.push(0x1c);
            h.push(0x15);
            h.extend(zz(n.into()));
            h.push(0x00);
        }
        h.push(0x00);
        h
    }

    #[test]
    fn page_headers_are_read_and_their_other_fields_skipped() {
        let h = header(2, 800, 120, Some(100));
        let i = parse_page_header(&h).unwrap();
        assert_eq!(
            i,
            PageInfo {
                page_type: 2,
                uncompressed: 800,
                compressed: 120,
                dictionary_values: Some(100),
                header_len: h.len(),
            }
        );
        assert!(matches!(
            parse_page_header(&h[..h.len() - 3]),
            Err(ParseError::Short)
        ));
    }

    #[test]
    fn chunks_with_impossible_sizes_are_refused() {
        let dir = std::env::temp_dir().join(format!("gft-pages-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let check = |pages: &[(Vec<u8>, usize)], physical: Physical| {
            let mut bytes = vec![];
            for (h, body) in pages {
                bytes.extend(h);
                bytes.extend(std::iter::repeat_n(0u8, *body));
            }
            let f = dir.join("chunk");
            std::fs::write(&f, &bytes).unwrap();
            let file = File::open(&f).unwrap();
            check_column_chunk(&file, bytes.len() as u64, 0, bytes.len() as i64, physical)
        };
        // A dictionary of 100 doubles in 800 bytes, then a data page: fine.
        let ok = [
            (header(2, 800, 120, Some(100)), 120),
            (header(0, 5000, 300, None), 300),
        ];
        assert_eq!(check(&ok, Physical::DOUBLE), Ok(()));
        // 101 doubles do not fit in 800 bytes.
        let e = check(&[(header(2, 800, 120, Some(101)), 120)], Physical::DOUBLE).unwrap_err();
        assert!(e.contains("dictionary") && e.contains("101"), "{e}");
        // Four bytes per 32-bit value (and per byte array's length).
        assert_eq!(
            check(&[(header(2, 400, 120, Some(100)), 120)], Physical::INT32),
            Ok(())
        );
        assert!(check(
            &[(header(2, 400, 120, Some(101)), 120)],
            Physical::BYTE_ARRAY
        )
        .is_err());
        // 1.36 GB from 300 bytes.
        let e = check(
            &[(header(0, 1_360_000_000, 300, None), 300)],
            Physical::DOUBLE,
        )
        .unwrap_err();
        assert!(e.contains("1360000000"), "{e}");
        // 100 MB from 20 kB (an expansion of 5000) is believed.
        assert_eq!(
            check(
                &[(header(0, 100_000_000, 20_000, None), 20_000)],
                Physical::DOUBLE
            ),
            Ok(())
        );
        // A page running past the chunk's end.
        let e = check(&[(header(0, 10, 10, None), 5)], Physical::DOUBLE).unwrap_err();
        assert!(e.contains("runs past") || e.contains("page header"), "{e}");
        // Negative sizes.
        assert!(check(&[(header(0, -1, 0, None), 0)], Physical::DOUBLE).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
