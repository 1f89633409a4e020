//! Fixed-width binary-table columns read straight from a memory map of the file.
//!
//! cfitsio reads a column through its own buffers of 2880-byte records: every value of a
//! column crosses two copies (kernel → cfitsio → caller), and reading `TIME` and then `PIX` of
//! the same rows reads those rows from the kernel twice. For the columns replay streams
//! (`IMAGING_DATA_FT`'s `TIME` and `PIX`), the values are instead converted from the mapped
//! pages of the page cache, exactly as cfitsio converts them (big-endian, then `TSCAL`/`TZERO`
//! in double precision, then to the output type), so the two paths give the same bits.
//!
//! Only a column of a table whose layout is fully understood is mapped: every `TFORMn` of a
//! known width (a variable-length `P`/`Q` column takes its descriptor's 8 or 16 bytes in the
//! row), the widths adding up to `NAXIS1`, the whole table inside the file, and the column
//! itself of fixed-width numbers (`B`, `I`, `J`, `K` without scaling, `E`, `D`). Anything else
//! keeps the cfitsio path (a `K` column with `TZERO`, i.e. unsigned 64-bit, among them: cfitsio
//! converts it with a special case this module does not copy).
//!
//! The map assumes the file is not truncated while it is read: a recording is an input, but
//! if another process cuts it short during a replay, reading the lost pages ends the process
//! (`SIGBUS`) instead of giving an error.

use memmap2::Mmap;
use std::cell::Cell;
use std::fs::File;
use std::path::Path;
use std::sync::Arc;

/// The stored type of a mapped column.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(super) enum Stored {
    U8,
    I16,
    I32,
    I64,
    F32,
    F64,
}

impl Stored {
    fn from_letter(c: char) -> Option<Stored> {
        Some(match c {
            'B' => Stored::U8,
            'I' => Stored::I16,
            'J' => Stored::I32,
            'K' => Stored::I64,
            'E' => Stored::F32,
            'D' => Stored::F64,
            _ => return None,
        })
    }

    fn bytes(self) -> usize {
        match self {
            Stored::U8 => 1,
            Stored::I16 => 2,
            Stored::I32 | Stored::F32 => 4,
            Stored::I64 | Stored::F64 => 8,
        }
    }
}

/// Bytes one cell of a column takes in a row, from its `TFORMn` (FITS 4.0 §7.3.1); None for a
/// form this module does not know.
pub(super) fn tform_bytes(tform: &str) -> Option<(usize, char)> {
    let t = tform.trim();
    let digits = t.chars().take_while(|c| c.is_ascii_digit()).count();
    let repeat: usize = if digits == 0 {
        1
    } else {
        t[..digits].parse().ok()?
    };
    let letter = t[digits..].chars().next()?.to_ascii_uppercase();
    let bytes: usize = match letter {
        'L' | 'B' | 'A' => 1,
        'X' => return Some((repeat.div_ceil(8), letter)),
        'I' => 2,
        'J' | 'E' => 4,
        'K' | 'D' | 'C' | 'P' => 8,
        'M' | 'Q' => 16,
        _ => return None,
    };
    Some((repeat.checked_mul(bytes)?, letter))
}

/// The bytes `(from, len)` to unmap for rows `a .. b` of a table starting at `data_start`:
/// whole rows (so the range ends inside the table, and never past `map_len`: madvise rounds the
/// length up to a page, and past the map's last page it would reach whatever the process has
/// mapped next), and the 2 MiB before them (see [`MappedColumn::release`]). None when empty.
fn release_range(
    data_start: usize,
    row_bytes: usize,
    (a, b): (usize, usize),
    map_len: usize,
) -> Option<(usize, usize)> {
    const FOLIO_MAX: usize = 2 << 20;
    let end = data_start
        .checked_add(b.checked_mul(row_bytes)?)?
        .min(map_len);
    let from = (data_start + a * row_bytes).saturating_sub(FOLIO_MAX);
    (from < end).then(|| (from, end - from))
}

/// The output types of [`MappedColumn::read_floats`], converted from each stored type as C casts
/// them (`u8`, `i16`, `i32` are exact in `f64`, so going through it rounds once).
pub(super) trait Sample: Copy {
    fn from_f64(v: f64) -> Self;
    fn from_f32(v: f32) -> Self;
    fn from_i64(v: i64) -> Self;
}

impl Sample for f32 {
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    fn from_f32(v: f32) -> f32 {
        v
    }
    fn from_i64(v: i64) -> f32 {
        v as f32
    }
}

impl Sample for f64 {
    fn from_f64(v: f64) -> f64 {
        v
    }
    fn from_f32(v: f32) -> f64 {
        v as f64
    }
    fn from_i64(v: i64) -> f64 {
        v as f64
    }
}

/// The map of a whole file, shared by its columns.
pub(super) fn map_file(path: &Path) -> Option<Arc<Mmap>> {
    let file = File::open(path).ok()?;
    // SAFETY: the file is only read, and is not expected to change while it is read (see the
    // module documentation for what a truncation by another process does).
    let map = unsafe { Mmap::map(&file) }.ok()?;
    // A compressed file (cfitsio opens .gz transparently) does not start with the FITS card.
    if !map.starts_with(b"SIMPLE  =") {
        return None;
    }
    #[cfg(unix)]
    let _ = map.advise(memmap2::Advice::Sequential);
    Some(Arc::new(map))
}

/// A table's rows in the map: where they start and how long each is.
#[derive(Debug, Clone, Copy)]
pub(super) struct TableRows {
    pub data_start: usize,
    pub row_bytes: usize,
    pub rows: usize,
}

/// One column of a mapped table.
#[derive(Clone)]
pub(super) struct MappedColumn {
    map: Arc<Mmap>,
    /// Byte of the column's first value in the file.
    first: usize,
    /// Byte of the table's first row in the file.
    data_start: usize,
    row_bytes: usize,
    rows: usize,
    repeat: usize,
    stored: Stored,
    scale: f64,
    zero: f64,
    /// Rows read since the last release, still mapped (see [`MappedColumn::release`]).
    unreleased: Cell<Option<(usize, usize)>>,
}

impl std::fmt::Debug for MappedColumn {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MappedColumn")
            .field("first", &self.first)
            .field("row_bytes", &self.row_bytes)
            .field("stored", &self.stored)
            .finish()
    }
}

/// A table in the map whose layout this module reads: every column's place in the row, found
/// once from the `TFORMn`, for [`MappedTable::column`].
#[derive(Debug, Clone)]
pub(super) struct MappedTable {
    map: Arc<Mmap>,
    rows: TableRows,
    /// Per column: offset in the row, bytes, `TFORM` letter.
    columns: Vec<(usize, usize, char)>,
}

impl MappedTable {
    /// The table with these rows and `TFORMn`; None when the layout is not one this module
    /// reads (see the module documentation).
    pub(super) fn new(map: &Arc<Mmap>, rows: TableRows, tforms: &[String]) -> Option<MappedTable> {
        let mut offset: usize = 0;
        let mut columns = Vec::with_capacity(tforms.len());
        for t in tforms {
            let (width, letter) = tform_bytes(t)?;
            columns.push((offset, width, letter));
            offset = offset.checked_add(width)?;
        }
        let end = rows
            .rows
            .checked_mul(rows.row_bytes)?
            .checked_add(rows.data_start)?;
        if offset != rows.row_bytes || end > map.len() {
            return None;
        }
        Some(MappedTable {
            map: map.clone(),
            rows,
            columns,
        })
    }

    /// Column `index` (0-based) with its `TSCAL`/`TZERO`; None for a column this module does
    /// not read.
    pub(super) fn column(&self, index: usize, scale: f64, zero: f64) -> Option<MappedColumn> {
        let &(col_offset, width, letter) = self.columns.get(index)?;
        let stored = Stored::from_letter(letter)?;
        if stored == Stored::I64 && (scale != 1.0 || zero != 0.0) {
            return None;
        }
        if !scale.is_finite() || !zero.is_finite() {
            return None;
        }
        let table = self.rows;
        Some(MappedColumn {
            map: self.map.clone(),
            first: table.data_start + col_offset,
            data_start: table.data_start,
            row_bytes: table.row_bytes,
            rows: table.rows,
            repeat: width / stored.bytes(),
            stored,
            scale,
            zero,
            unreleased: Cell::new(None),
        })
    }
}

impl MappedColumn {
    /// Values per cell.
    pub(super) fn repeat(&self) -> usize {
        self.repeat
    }

    /// Says that rows `start .. start + n` have been read: their pages are taken out of this
    /// process's memory once 8 MiB of read rows have gathered (each release interrupts the
    /// other cores to flush their TLBs, so it is not done per block). The pages stay in the
    /// page cache and are mapped again if read again, but the resident size of a replay does
    /// not grow with the length of the recording.
    pub(super) fn release(&self, start: usize, n: usize) {
        const BATCH_BYTES: usize = 8 << 20;
        let start = start.min(self.rows);
        let end = start + n.min(self.rows - start);
        let (a, b) = match self.unreleased.get() {
            // Contiguous with (or inside) what is pending: one range.
            Some((a, b)) if start <= b && end >= a => (a.min(start), b.max(end)),
            Some(other) => {
                self.drop_pages(other);
                (start, end)
            }
            None => (start, end),
        };
        if (b - a) * self.row_bytes >= BATCH_BYTES {
            self.drop_pages((a, b));
            self.unreleased.set(None);
        } else {
            self.unreleased.set(Some((a, b)));
        }
    }

    /// Unmaps the pages of rows `a .. b` and of the 2 MiB before them: the page cache holds a
    /// file in folios of up to 2 MiB, and the first read of these rows maps the whole folio it
    /// falls in, the end of the rows before included (measured: without it, a few pages more
    /// stayed mapped at every block).
    fn drop_pages(&self, (a, b): (usize, usize)) {
        let Some((from, len)) =
            release_range(self.data_start, self.row_bytes, (a, b), self.map.len())
        else {
            return;
        };
        // SAFETY: the range lies inside the map (above), which is a read-only shared mapping of
        // a file: MADV_DONTNEED only removes the page-table entries, and a later read maps the
        // same bytes of the file again, so no value anyone reads changes.
        let _ = unsafe {
            self.map
                .unchecked_advise_range(memmap2::UncheckedAdvice::DontNeed, from, len)
        };
    }

    /// The cells of row `r`, as stored.
    fn cell(&self, r: usize) -> &[u8] {
        let at = self.first + r * self.row_bytes;
        &self.map[at..at + self.repeat * self.stored.bytes()]
    }

    /// Rows `start .. start + n` as `f32` or `f64` (cfitsio's conversion to TFLOAT or TDOUBLE),
    /// in place of what `out` held (appended to the cleared vector, nothing zeroed first).
    pub(super) fn read_floats<T: Sample>(&self, start: usize, n: usize, out: &mut Vec<T>) {
        assert!(start + n <= self.rows, "rows checked by the caller");
        out.clear();
        out.reserve(n * self.repeat);
        let identity = self.scale == 1.0 && self.zero == 0.0;
        let (s, z) = (self.scale, self.zero);
        // With a scale, cfitsio computes `v·TSCAL + TZERO` in double precision, then casts.
        let scaled = |v: f64| T::from_f64(v * s + z);
        if identity && self.stored == Stored::F32 {
            // The common case (float pixels, float OPDC columns) as its own loop, without the
            // per-value choice, so that the byte swaps vectorise.
            for r in start..start + n {
                out.extend(self.cell(r).chunks_exact(4).map(|b| {
                    T::from_f32(f32::from_bits(u32::from_be_bytes([b[0], b[1], b[2], b[3]])))
                }));
            }
            return;
        }
        for r in start..start + n {
            let cell = self.cell(r);
            macro_rules! convert {
                ($t:ty, $w:expr, $exact:expr) => {
                    out.extend(cell.chunks_exact($w).map(|b| {
                        let v = <$t>::from_be_bytes(b.try_into().expect("chunks of the width"));
                        if identity {
                            $exact(v)
                        } else {
                            scaled(v as f64)
                        }
                    }))
                };
            }
            match self.stored {
                Stored::U8 => convert!(u8, 1, |v: u8| T::from_f64(v as f64)),
                Stored::I16 => convert!(i16, 2, |v: i16| T::from_f64(v as f64)),
                Stored::I32 => convert!(i32, 4, |v: i32| T::from_f64(v as f64)),
                Stored::I64 => convert!(i64, 8, T::from_i64),
                // Copied bit for bit (a NaN's payload too) into f32, as cfitsio does.
                Stored::F32 => convert!(f32, 4, T::from_f32),
                Stored::F64 => convert!(f64, 8, T::from_f64),
            }
        }
    }

    /// Rows `start .. start + out.len()` of a one-value integer column without scaling, as
    /// `i64`; None for any other column.
    pub(super) fn read_i64(&self, start: usize, out: &mut [i64]) -> Option<()> {
        if self.repeat != 1 || self.scale != 1.0 || self.zero != 0.0 {
            return None;
        }
        assert!(start + out.len() <= self.rows, "rows checked by the caller");
        for (r, o) in out.iter_mut().enumerate() {
            let c = self.cell(start + r);
            *o = match self.stored {
                Stored::I32 => i32::from_be_bytes(c.try_into().unwrap()) as i64,
                Stored::I64 => i64::from_be_bytes(c.try_into().unwrap()),
                _ => return None,
            };
        }
        Some(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn released_pages_stay_inside_the_table_and_the_map() {
        // A table of 1000 rows of 580 B at 8640: the last rows end at 588_640.
        let (start, rb) = (8640, 580);
        assert_eq!(
            release_range(start, rb, (0, 1000), 600_000),
            Some((0, 588_640))
        );
        // Rows far into the table: from 2 MiB before them, to their end.
        let big = 10_000_000;
        assert_eq!(
            release_range(start, rb, (9000, 10_000), big),
            Some((start + 9000 * rb - (2 << 20), (2 << 20) + 1000 * rb))
        );
        // A map shorter than the rows (never made by `new`, but never past it).
        assert_eq!(
            release_range(start, rb, (0, 1000), 100_000),
            Some((0, 100_000))
        );
        assert_eq!(
            release_range(start, rb, (5, 5), big),
            Some((0, start + 5 * rb))
        );
        assert_eq!(release_range(start, rb, (0, 0), 0), None);
    }

    #[test]
    fn tform_widths_follow_the_standard() {
        assert_eq!(tform_bytes("1J"), Some((4, 'J')));
        assert_eq!(tform_bytes("J"), Some((4, 'J')));
        assert_eq!(tform_bytes("144E"), Some((576, 'E')));
        assert_eq!(tform_bytes("6A"), Some((6, 'A')));
        assert_eq!(tform_bytes("11X"), Some((2, 'X')));
        assert_eq!(tform_bytes("2M"), Some((32, 'M')));
        assert_eq!(tform_bytes("1PE(100)"), Some((8, 'P')));
        assert_eq!(tform_bytes("0D"), Some((0, 'D')));
        assert_eq!(tform_bytes("Z"), None);
        // A repeat count that does not fit in memory is not a layout to map.
        assert_eq!(tform_bytes("99999999999999999999E"), None);
        assert_eq!(tform_bytes(&format!("{}D", usize::MAX / 4)), None);
        assert_eq!(tform_bytes(""), None);
    }
}
