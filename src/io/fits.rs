//! ESO-layout FITS exposures (read and write) and generic FITS binary tables (DESIGN.md §7, §10).
//!
//! A recording is one exposure in the layout of the ESO GRAVITY raw files (DESIGN.md §7):
//!
//! - primary HDU: header only; ESO hierarchical keywords (`HIERARCH ESO DPR TYPE = 'DARK'`) are
//!   named here without the `HIERARCH ` prefix (`ESO DPR TYPE`), with typed values;
//! - `IMAGING_DETECTOR_FT`: `REGION` (1J), `DETECTOR` (1J), `PORTS` (2J), `CORRELATION` (1J),
//!   `REGNAME` (6A), `CENTER` (2 numbers); 24 rows, or 48 interleaved in split polarization;
//! - `OI_WAVELENGTH` (`EFF_WAVE`, `EFF_BAND`, m) of the FT: EXTVER 20 when the file has several
//!   (the ESO products also carry the science channels, EXTVER 10), or 21/22 in split
//!   polarization, which share their channels; a file with one `OI_WAVELENGTH` is read whatever
//!   its EXTVER;
//! - `IMAGING_DATA_FT`: one row per DIT, `TIME` (1J µs since `ESO PCR ACQ START`, or 1K) and
//!   `PIX`, one image per row with `TDIM = (sizex, sizey)`, `sizex = 24·nx`, `sizey = nwave·npol`;
//!   the pixel of output `region`, channel `j`, polarization `pol` is at
//!   `sizex·(j + nwave·pol) + region·nx`; integer (B/I/J/K) or float (E/D) pixels, read as `f32`;
//! - `OPDC` (optional): `TIME` and the optional columns of [`Opdc`];
//! - `ARRAY_GEOMETRY`, written when the header has `ESO ISS CONF STATION1..4`.
//!
//! ESO calibration products are read too: a dark map (`gravi_dark_map.fits`) has
//! `IMAGING_DATA_FT` with one row (the mean dark) and `IMAGING_ERR_FT` (its σ), no `OPDC` and —
//! like the ESO raw files — no `OI_WAVELENGTH`: its channels are then counted from `TDIM` and
//! their wavelengths are unknown (`NaN`, see [`FitsRecording::wavelengths_known`]).
//!
//! Products are written atomically (DESIGN.md §7): to a temporary file next to the target,
//! renamed when complete; an existing file is not overwritten without `force`.
//!
//! Everything goes through cfitsio (`fitsio::sys`, bundled by the `fitsio-src` feature); errors
//! become [`IoError`]s naming the file, the extension and the column.

use crate::instrument::{Polarization, N_OUT};
use crate::io::recording::{
    DetectorRegion, FrameBlock, Header, IoError, KeyValue, Keyword, Layout, Opdc, Recording,
    TimeUnwrap,
};
use fitsio::sys;
use std::ffi::CString;
use std::os::raw::{c_char, c_int, c_long};
use std::path::{Path, PathBuf};
use std::ptr;

mod mapped;
use mapped::MappedColumn;

// cfitsio constants (fitsio.h).
const READONLY: c_int = 0;
const BINARY_TBL: c_int = 2;
const END_OF_FILE: c_int = 107;
const KEY_NO_EXIST: c_int = 202;
const BAD_HDU_NUM: c_int = 301;

const TBIT: c_int = 1;
const TBYTE: c_int = 11;
const TSBYTE: c_int = 12;
const TLOGICAL: c_int = 14;
const TSTRING: c_int = 16;
const TUSHORT: c_int = 20;
const TSHORT: c_int = 21;
const TUINT: c_int = 30;
const TINT: c_int = 31;
const TULONG: c_int = 40;
const TLONG: c_int = 41;
const TFLOAT: c_int = 42;
const TULONGLONG: c_int = 80;
const TLONGLONG: c_int = 81;
const TDOUBLE: c_int = 82;
const TCOMPLEX: c_int = 83;
const TDBLCOMPLEX: c_int = 163;

const FLEN_CARD: usize = 81;
const FLEN_VALUE: usize = 71;

/// Extension names of the ESO layout.
const EXT_DETECTOR: &str = "IMAGING_DETECTOR_FT";
const EXT_DATA: &str = "IMAGING_DATA_FT";
const EXT_ERR: &str = "IMAGING_ERR_FT";
const EXT_WAVE: &str = "OI_WAVELENGTH";
const EXT_OPDC: &str = "OPDC";
const EXT_ARRAY: &str = "ARRAY_GEOMETRY";
const PRIMARY: &str = "primary header";

// ---------------------------------------------------------------------------------------------
// Thin safe layer over cfitsio
// ---------------------------------------------------------------------------------------------

/// A cfitsio status with its text.
fn status_text(status: c_int) -> String {
    let mut buf = [0 as c_char; 81];
    // SAFETY: ffgerr writes at most 30 characters and a NUL into a 31-byte (here 81) buffer.
    unsafe { sys::ffgerr(status, buf.as_mut_ptr()) };
    format!("{} (cfitsio status {status})", buf_to_string(&buf))
}

/// The NUL-terminated content of a C buffer (lossy, never reading past the buffer).
fn buf_to_string(buf: &[c_char]) -> String {
    let bytes: Vec<u8> = buf
        .iter()
        .take_while(|&&c| c != 0)
        .map(|&c| c as u8)
        .collect();
    String::from_utf8_lossy(&bytes).into_owned()
}

/// A C string; interior NULs (impossible in FITS text) are replaced.
fn cstring(s: &str) -> CString {
    CString::new(s.replace('\0', " ")).unwrap_or_default()
}

/// Description of one binary-table column.
#[derive(Debug, Clone)]
struct ColInfo {
    /// 1-based column number.
    num: c_int,
    name: String,
    unit: String,
    /// Type of the stored values (`TFORM`), negative for variable-length arrays.
    typecode: c_int,
    /// Type after `TSCAL`/`TZERO` (e.g. unsigned integers).
    eqtype: c_int,
    repeat: usize,
}

impl ColInfo {
    fn tform_letter(&self) -> &'static str {
        match self.typecode.abs() {
            TBIT => "X",
            TBYTE => "B",
            TLOGICAL => "L",
            TSTRING => "A",
            TSHORT => "I",
            TLONG => "J",
            TLONGLONG => "K",
            TFLOAT => "E",
            TDOUBLE => "D",
            TCOMPLEX => "C",
            TDBLCOMPLEX => "M",
            _ => "?",
        }
    }

    fn is_numeric(&self) -> bool {
        self.typecode > 0
            && matches!(
                self.typecode,
                TBYTE | TSHORT | TLONG | TLONGLONG | TFLOAT | TDOUBLE
            )
    }
}

/// An open cfitsio file, closed on drop.
struct Fits {
    ptr: *mut sys::fitsfile,
}

// SAFETY: the handle is owned exclusively by this value (no aliasing), and cfitsio is built
// reentrant (`--enable-reentrant` in fitsio-sys), so it may be used from another thread as long
// as it is not used from two threads at once, which `&mut`/ownership rules guarantee (not Sync).
unsafe impl Send for Fits {}

/// Rust types cfitsio converts column values to and from, with their datatype codes.
trait FitsNum: Copy {
    const CODE: c_int;
}

impl FitsNum for f32 {
    const CODE: c_int = sys::TFLOAT as c_int;
}
impl FitsNum for f64 {
    const CODE: c_int = sys::TDOUBLE as c_int;
}
impl FitsNum for i16 {
    const CODE: c_int = sys::TSHORT as c_int;
}
impl FitsNum for i32 {
    const CODE: c_int = sys::TINT as c_int;
}
impl FitsNum for i64 {
    const CODE: c_int = sys::TLONGLONG as c_int;
}
// `num_complex::Complex` is `#[repr(C)]` (re, im): cfitsio's `ffpclc`/`ffpclm` layout, with
// `nelem` counting complex values.
impl FitsNum for num_complex::Complex<f32> {
    const CODE: c_int = TCOMPLEX;
}
impl FitsNum for num_complex::Complex<f64> {
    const CODE: c_int = TDBLCOMPLEX;
}

impl Drop for Fits {
    fn drop(&mut self) {
        if !self.ptr.is_null() {
            let mut status = 0;
            // SAFETY: ptr is a valid handle from ffdkopn/ffdkinit, closed once.
            unsafe { sys::ffclos(self.ptr, &mut status) };
            self.ptr = ptr::null_mut();
        }
    }
}

type St<T> = Result<T, c_int>;

fn check(status: c_int) -> St<()> {
    if status == 0 {
        Ok(())
    } else {
        Err(status)
    }
}

impl Fits {
    fn open(path: &Path) -> St<Fits> {
        let c = cstring(&path.to_string_lossy());
        let mut p = ptr::null_mut();
        let mut status = 0;
        // SAFETY: valid C string and out-pointers; ffdkopn takes the name literally (no
        // extended-filename syntax).
        unsafe { sys::ffdkopn(&mut p, c.as_ptr(), READONLY, &mut status) };
        if status != 0 {
            if !p.is_null() {
                let mut s2 = 0;
                // SAFETY: close what cfitsio may have opened.
                unsafe { sys::ffclos(p, &mut s2) };
            }
            return Err(status);
        }
        Ok(Fits { ptr: p })
    }

    fn create(path: &Path) -> St<Fits> {
        let c = cstring(&path.to_string_lossy());
        let mut p = ptr::null_mut();
        let mut status = 0;
        // SAFETY: as in open.
        unsafe { sys::ffdkinit(&mut p, c.as_ptr(), &mut status) };
        if status != 0 {
            if !p.is_null() {
                let mut s2 = 0;
                // SAFETY: close what cfitsio may have opened.
                unsafe { sys::ffclos(p, &mut s2) };
            }
            return Err(status);
        }
        Ok(Fits { ptr: p })
    }

    /// Close, reporting the status (a failed flush is an error).
    fn close(mut self) -> St<()> {
        let p = std::mem::replace(&mut self.ptr, ptr::null_mut());
        let mut status = 0;
        // SAFETY: valid handle, closed once (Drop sees null afterwards).
        unsafe { sys::ffclos(p, &mut status) };
        check(status)
    }

    /// Move to the 1-based HDU `n`; returns its type.
    fn move_to(&self, n: c_int) -> St<c_int> {
        let mut t = 0;
        let mut status = 0;
        // SAFETY: valid handle and out-pointers.
        unsafe { sys::ffmahd(self.ptr, n, &mut t, &mut status) };
        check(status).map(|_| t)
    }

    fn current_hdu(&self) -> c_int {
        let mut n = 0;
        // SAFETY: valid handle.
        unsafe { sys::ffghdn(self.ptr, &mut n) };
        n
    }

    /// (header start, data start, data end including padding) of the current HDU.
    fn addresses(&self) -> St<(i64, i64, i64)> {
        let (mut h, mut d, mut e) = (0, 0, 0);
        let mut status = 0;
        // SAFETY: valid handle and out-pointers.
        unsafe { sys::ffghadll(self.ptr, &mut h, &mut d, &mut e, &mut status) };
        check(status).map(|_| (h, d, e))
    }

    fn key_str(&self, name: &str) -> St<Option<String>> {
        let c = cstring(name);
        let mut val = [0 as c_char; FLEN_VALUE + 1];
        let mut status = 0;
        // SAFETY: value buffer of FLEN_VALUE, comment not requested.
        unsafe {
            sys::ffgkys(
                self.ptr,
                c.as_ptr(),
                val.as_mut_ptr(),
                ptr::null_mut(),
                &mut status,
            )
        };
        match status {
            0 => Ok(Some(buf_to_string(&val).trim_end().to_string())),
            KEY_NO_EXIST => Ok(None),
            s => Err(s),
        }
    }

    fn key_long(&self, name: &str) -> St<Option<i64>> {
        let c = cstring(name);
        let mut v: c_long = 0;
        let mut status = 0;
        // SAFETY: valid out-pointer; comment not requested.
        unsafe { sys::ffgkyj(self.ptr, c.as_ptr(), &mut v, ptr::null_mut(), &mut status) };
        match status {
            0 => Ok(Some(v as i64)),
            KEY_NO_EXIST => Ok(None),
            s => Err(s),
        }
    }

    fn key_f64(&self, name: &str) -> St<Option<f64>> {
        let c = cstring(name);
        let mut v = 0.0;
        let mut status = 0;
        // SAFETY: valid out-pointer; comment not requested.
        unsafe { sys::ffgkyd(self.ptr, c.as_ptr(), &mut v, ptr::null_mut(), &mut status) };
        match status {
            0 => Ok(Some(v)),
            KEY_NO_EXIST => Ok(None),
            s => Err(s),
        }
    }

    /// The current HDU (a binary table) in the memory map of its file, when its layout allows
    /// (see `src/io/fits/mapped.rs`); None keeps the cfitsio path.
    fn mapped_table(
        &self,
        map: Option<&std::sync::Arc<memmap2::Mmap>>,
    ) -> Option<mapped::MappedTable> {
        let map = map?;
        let (_, data_start, _) = self.addresses().ok()?;
        let row_bytes = self.key_long("NAXIS1").ok()??;
        let rows = self.key_long("NAXIS2").ok()??;
        let fields = self.key_long("TFIELDS").ok()??;
        let tforms = (1..=fields)
            .map(|n| self.key_str(&format!("TFORM{n}")).ok().flatten())
            .collect::<Option<Vec<String>>>()?;
        mapped::MappedTable::new(
            map,
            mapped::TableRows {
                data_start: usize::try_from(data_start).ok()?,
                row_bytes: usize::try_from(row_bytes).ok()?,
                rows: usize::try_from(rows).ok()?,
            },
            &tforms,
        )
    }

    /// Column `num` (1-based) of `table`, the current HDU mapped, with its `TSCAL`/`TZERO`.
    fn mapped_column(
        &self,
        table: Option<&mapped::MappedTable>,
        num: c_int,
    ) -> Option<MappedColumn> {
        let table = table?;
        let scale = self.key_f64(&format!("TSCAL{num}")).ok()?.unwrap_or(1.0);
        let zero = self.key_f64(&format!("TZERO{num}")).ok()?.unwrap_or(0.0);
        table.column(usize::try_from(num - 1).ok()?, scale, zero)
    }

    fn n_cards(&self) -> St<c_int> {
        let (mut n, mut more) = (0, 0);
        let mut status = 0;
        // SAFETY: valid handle and out-pointers.
        unsafe { sys::ffghsp(self.ptr, &mut n, &mut more, &mut status) };
        check(status).map(|_| n)
    }

    fn card(&self, n: c_int) -> St<Vec<c_char>> {
        let mut card = vec![0 as c_char; FLEN_CARD + 1];
        let mut status = 0;
        // SAFETY: FLEN_CARD buffer.
        unsafe { sys::ffgrec(self.ptr, n, card.as_mut_ptr(), &mut status) };
        check(status).map(|_| card)
    }

    fn nrows(&self) -> St<usize> {
        let mut n = 0;
        let mut status = 0;
        // SAFETY: valid handle and out-pointer.
        unsafe { sys::ffgnrwll(self.ptr, &mut n, &mut status) };
        check(status).map(|_| n.max(0) as usize)
    }

    fn columns(&self) -> St<Vec<ColInfo>> {
        let mut n = 0;
        let mut status = 0;
        // SAFETY: valid handle and out-pointer.
        unsafe { sys::ffgncl(self.ptr, &mut n, &mut status) };
        check(status)?;
        let mut out = Vec::with_capacity(n.max(0) as usize);
        for num in 1..=n {
            let name = self.key_str(&format!("TTYPE{num}"))?.unwrap_or_default();
            let unit = self.key_str(&format!("TUNIT{num}"))?.unwrap_or_default();
            let (mut t, mut r, mut w) = (0, 0, 0);
            // SAFETY: valid handle and out-pointers.
            unsafe { sys::ffgtclll(self.ptr, num, &mut t, &mut r, &mut w, &mut status) };
            check(status)?;
            let (mut et, mut er, mut ew) = (0, 0, 0);
            // SAFETY: as above.
            unsafe { sys::ffeqtyll(self.ptr, num, &mut et, &mut er, &mut ew, &mut status) };
            check(status)?;
            out.push(ColInfo {
                num,
                name: name.trim().to_string(),
                unit: unit.trim().to_string(),
                typecode: t,
                eqtype: et,
                repeat: r.max(0) as usize,
            });
        }
        Ok(out)
    }

    /// Dimensions of a cell (`TDIMn`, fastest axis first; `[repeat]` without TDIM).
    fn tdim(&self, col: c_int) -> St<Vec<usize>> {
        let mut naxis = 0;
        let mut naxes = [0i64; 9];
        let mut status = 0;
        // SAFETY: naxes holds maxdim = 9 values.
        unsafe {
            sys::ffgtdmll(
                self.ptr,
                col,
                9,
                &mut naxis,
                naxes.as_mut_ptr(),
                &mut status,
            )
        };
        check(status)?;
        Ok(naxes[..(naxis.clamp(0, 9) as usize)]
            .iter()
            .map(|&d| d.max(0) as usize)
            .collect())
    }

    /// Read `out.len()` values of column `col` from row `row0` (0-based) into `out`, converted
    /// by cfitsio to the type `T` names; undefined values are not substituted.
    fn read_num<T: FitsNum>(&self, col: c_int, row0: usize, out: &mut [T]) -> St<()> {
        if out.is_empty() {
            return Ok(());
        }
        let mut anynul = 0;
        let mut status = 0;
        // SAFETY: out holds nelem values of the type T::CODE names; a null nulval disables the
        // substitution of undefined values, as the typed readers' 0 does.
        unsafe {
            sys::ffgcv(
                self.ptr,
                T::CODE,
                col,
                row0 as i64 + 1,
                1,
                out.len() as i64,
                std::ptr::null_mut(),
                out.as_mut_ptr() as *mut std::ffi::c_void,
                &mut anynul,
                &mut status,
            )
        };
        check(status)
    }

    fn read_logical(&self, col: c_int, nelem: usize) -> St<Vec<i32>> {
        let mut buf = vec![0 as c_char; nelem];
        if nelem > 0 {
            let mut anynul = 0;
            let mut status = 0;
            // SAFETY: buf holds nelem values.
            unsafe {
                sys::ffgcvl(
                    self.ptr,
                    col,
                    1,
                    1,
                    nelem as i64,
                    0,
                    buf.as_mut_ptr(),
                    &mut anynul,
                    &mut status,
                )
            };
            check(status)?;
        }
        Ok(buf.iter().map(|&c| i32::from(c != 0)).collect())
    }

    fn read_bits(&self, col: c_int, nrows: usize, nbits: usize) -> St<Vec<i32>> {
        let mut out = Vec::with_capacity(nrows * nbits);
        let mut buf = vec![0 as c_char; nbits];
        for row in 0..nrows {
            if nbits == 0 {
                break;
            }
            let mut status = 0;
            // SAFETY: buf holds nbits values.
            unsafe {
                sys::ffgcx(
                    self.ptr,
                    col,
                    row as i64 + 1,
                    1,
                    nbits as i64,
                    buf.as_mut_ptr(),
                    &mut status,
                )
            };
            check(status)?;
            out.extend(buf.iter().map(|&c| i32::from(c != 0)));
        }
        Ok(out)
    }

    fn read_complex_f32(&self, col: c_int, nelem: usize) -> St<Vec<f32>> {
        let mut out = vec![0f32; 2 * nelem];
        if nelem > 0 {
            let mut anynul = 0;
            let mut status = 0;
            // SAFETY: out holds 2·nelem floats (nelem complex values).
            unsafe {
                sys::ffgcvc(
                    self.ptr,
                    col,
                    1,
                    1,
                    nelem as i64,
                    0.0,
                    out.as_mut_ptr(),
                    &mut anynul,
                    &mut status,
                )
            };
            check(status)?;
        }
        Ok(out)
    }

    fn read_complex_f64(&self, col: c_int, nelem: usize) -> St<Vec<f64>> {
        let mut out = vec![0f64; 2 * nelem];
        if nelem > 0 {
            let mut anynul = 0;
            let mut status = 0;
            // SAFETY: out holds 2·nelem doubles.
            unsafe {
                sys::ffgcvm(
                    self.ptr,
                    col,
                    1,
                    1,
                    nelem as i64,
                    0.0,
                    out.as_mut_ptr(),
                    &mut anynul,
                    &mut status,
                )
            };
            check(status)?;
        }
        Ok(out)
    }

    fn read_strings(&self, col: c_int, nrows: usize, width: usize) -> St<Vec<String>> {
        let w = width.max(1) + 1;
        let mut store = vec![0 as c_char; nrows * w];
        // One base pointer for all cells (no reborrow of `store` while the pointers live).
        let base = store.as_mut_ptr();
        // SAFETY: i·w < nrows·w = store.len() for every i < nrows.
        let mut ptrs: Vec<*mut c_char> = (0..nrows).map(|i| unsafe { base.add(i * w) }).collect();
        if nrows > 0 {
            let mut nul = [0 as c_char; 2];
            let mut anynul = 0;
            let mut status = 0;
            // SAFETY: nrows buffers of width + 1 bytes each.
            unsafe {
                sys::ffgcvs(
                    self.ptr,
                    col,
                    1,
                    1,
                    nrows as i64,
                    nul.as_mut_ptr(),
                    ptrs.as_mut_ptr(),
                    &mut anynul,
                    &mut status,
                )
            };
            check(status)?;
        }
        Ok((0..nrows)
            .map(|i| {
                buf_to_string(&store[i * w..(i + 1) * w])
                    .trim_end()
                    .to_string()
            })
            .collect())
    }

    // Writers. cfitsio converts the values into its own buffer on this (little-endian) machine
    // and on big-endian ones writes them as they are: the input arrays are only read, so the
    // `*mut` casts of shared slices are sound.

    /// Write `data` into column `col` from row `row0` (0-based), converted by cfitsio from the
    /// type `T` names to the column's type.
    fn write_num<T: FitsNum>(&self, col: c_int, row0: usize, data: &[T]) -> St<()> {
        if data.is_empty() {
            return Ok(());
        }
        let mut status = 0;
        // SAFETY: data holds nelem values of the type T::CODE names, read only (see above).
        unsafe {
            sys::ffpcl(
                self.ptr,
                T::CODE,
                col,
                row0 as i64 + 1,
                1,
                data.len() as i64,
                data.as_ptr() as *mut std::ffi::c_void,
                &mut status,
            )
        };
        check(status)
    }

    /// Write logical values (`L` column) from row `row0` (0-based) on.
    fn write_logical(&self, col: c_int, row0: usize, data: &[bool]) -> St<()> {
        if data.is_empty() {
            return Ok(());
        }
        let mut buf: Vec<c_char> = data.iter().map(|&b| c_char::from(b)).collect();
        let mut status = 0;
        // SAFETY: buf holds nelem logical values (0/1), only read by cfitsio.
        unsafe {
            sys::ffpcll(
                self.ptr,
                col,
                row0 as i64 + 1,
                1,
                buf.len() as i64,
                buf.as_mut_ptr(),
                &mut status,
            )
        };
        check(status)
    }

    fn write_strings(&self, col: c_int, row0: usize, data: &[String]) -> St<()> {
        if data.is_empty() {
            return Ok(());
        }
        let cs: Vec<CString> = data.iter().map(|s| cstring(s)).collect();
        let mut ptrs: Vec<*mut c_char> = cs.iter().map(|c| c.as_ptr() as *mut c_char).collect();
        let mut status = 0;
        // SAFETY: nelem valid C strings, only read by cfitsio.
        unsafe {
            sys::ffpcls(
                self.ptr,
                col,
                row0 as i64 + 1,
                1,
                data.len() as i64,
                ptrs.as_mut_ptr(),
                &mut status,
            )
        };
        check(status)
    }

    /// Append a primary HDU without data.
    fn create_primary(&self) -> St<()> {
        let mut status = 0;
        // SAFETY: naxis = 0, no axes read.
        unsafe { sys::ffcrim(self.ptr, 8, 0, ptr::null_mut(), &mut status) };
        check(status)
    }

    /// Append a binary table with no row; columns (name, tform, unit).
    fn create_table(&self, extname: &str, cols: &[(String, String, String)]) -> St<()> {
        let names: Vec<CString> = cols.iter().map(|c| cstring(&c.0)).collect();
        let forms: Vec<CString> = cols.iter().map(|c| cstring(&c.1)).collect();
        let units: Vec<CString> = cols.iter().map(|c| cstring(&c.2)).collect();
        let mut pn: Vec<*mut c_char> = names.iter().map(|c| c.as_ptr() as *mut c_char).collect();
        let mut pf: Vec<*mut c_char> = forms.iter().map(|c| c.as_ptr() as *mut c_char).collect();
        let mut pu: Vec<*mut c_char> = units.iter().map(|c| c.as_ptr() as *mut c_char).collect();
        let ext = cstring(extname);
        let mut status = 0;
        // SAFETY: tfields arrays of valid C strings, only read.
        unsafe {
            sys::ffcrtb(
                self.ptr,
                BINARY_TBL,
                0,
                cols.len() as c_int,
                pn.as_mut_ptr(),
                pf.as_mut_ptr(),
                pu.as_mut_ptr(),
                ext.as_ptr(),
                &mut status,
            )
        };
        check(status)
    }

    fn set_tdim(&self, col: c_int, dims: &[usize]) -> St<()> {
        let mut d: Vec<i64> = dims.iter().map(|&x| x as i64).collect();
        let mut status = 0;
        // SAFETY: naxis values.
        unsafe { sys::ffptdmll(self.ptr, col, d.len() as c_int, d.as_mut_ptr(), &mut status) };
        check(status)
    }

    fn write_key_str(&self, name: &str, value: &str, comment: &str) -> St<()> {
        let (n, v, c) = (cstring(name), cstring(value), cstring(comment));
        let mut status = 0;
        // SAFETY: valid C strings.
        unsafe { sys::ffpkls(self.ptr, n.as_ptr(), v.as_ptr(), c.as_ptr(), &mut status) };
        check(status)
    }

    /// The `LONGSTRN` keyword of the long-string convention (once per HDU).
    fn write_longstrn(&self) -> St<()> {
        let mut status = 0;
        // SAFETY: valid handle.
        unsafe { sys::ffplsw(self.ptr, &mut status) };
        check(status)
    }

    fn write_key_bool(&self, name: &str, value: bool, comment: &str) -> St<()> {
        let (n, c) = (cstring(name), cstring(comment));
        let mut status = 0;
        // SAFETY: valid C strings.
        unsafe {
            sys::ffpkyl(
                self.ptr,
                n.as_ptr(),
                c_int::from(value),
                c.as_ptr(),
                &mut status,
            )
        };
        check(status)
    }

    fn write_key_int(&self, name: &str, value: i64, comment: &str) -> St<()> {
        let (n, c) = (cstring(name), cstring(comment));
        let mut status = 0;
        // SAFETY: valid C strings.
        unsafe { sys::ffpkyj(self.ptr, n.as_ptr(), value, c.as_ptr(), &mut status) };
        check(status)
    }

    /// Write a keyword whose value is already formatted (used for reals, written with the
    /// shortest representation that reads back to the same f64).
    fn write_key_raw(&self, name: &str, value: &str, comment: &str) -> St<()> {
        let (n, c) = (cstring(name), cstring(comment));
        let mut v: Vec<c_char> = value.bytes().map(|b| b as c_char).chain([0]).collect();
        let mut card = [0 as c_char; FLEN_CARD + 1];
        let mut status = 0;
        // SAFETY: valid C strings and an FLEN_CARD buffer.
        unsafe {
            sys::ffmkky(
                n.as_ptr(),
                v.as_mut_ptr(),
                c.as_ptr(),
                card.as_mut_ptr(),
                &mut status,
            );
            sys::ffprec(self.ptr, card.as_ptr(), &mut status);
        }
        check(status)
    }

    fn write_commentary(&self, history: bool, text: &str) -> St<()> {
        let t = cstring(text);
        let mut status = 0;
        // SAFETY: valid C string.
        unsafe {
            if history {
                sys::ffphis(self.ptr, t.as_ptr(), &mut status);
            } else {
                sys::ffpcom(self.ptr, t.as_ptr(), &mut status);
            }
        }
        check(status)
    }
}

/// Name of a keyword card (ESO HIERARCH names without the prefix).
fn card_name(card: &mut [c_char]) -> String {
    let mut name = [0 as c_char; FLEN_CARD + 1];
    let mut len = 0;
    let mut status = 0;
    // SAFETY: NUL-terminated card, FLEN_CARD name buffer (HIERARCH names fit on the card).
    unsafe { sys::ffgknm(card.as_mut_ptr(), name.as_mut_ptr(), &mut len, &mut status) };
    buf_to_string(&name).trim().to_string()
}

/// Value and comment strings of a card.
fn card_value(card: &mut [c_char]) -> St<(String, String)> {
    let mut value = [0 as c_char; FLEN_CARD + 1];
    let mut comm = [0 as c_char; FLEN_CARD + 1];
    let mut status = 0;
    // cfitsio copies up to the card's NUL into buffers of a card's length: never hand it more
    // than one card (fuzz/regressions/p2vm/continue_card_overflow.fits overflowed them).
    let Some(last) = card.len().checked_sub(1) else {
        return Ok((String::new(), String::new()));
    };
    let len = card.iter().position(|&c| c == 0).unwrap_or(card.len());
    if len > FLEN_CARD - 1 || len == card.len() {
        card[len.min(FLEN_CARD - 1).min(last)] = 0;
    }
    // SAFETY: NUL-terminated card of at most FLEN_CARD − 1 bytes; value and comment buffers of
    // a card's length.
    unsafe {
        sys::ffpsvc(
            card.as_mut_ptr(),
            value.as_mut_ptr(),
            comm.as_mut_ptr(),
            &mut status,
        )
    };
    check(status)?;
    Ok((buf_to_string(&value), buf_to_string(&comm)))
}

// ---------------------------------------------------------------------------------------------
// Keywords
// ---------------------------------------------------------------------------------------------

/// `PREFIXn` with n a number.
fn indexed(name: &str, prefix: &str) -> bool {
    name.len() > prefix.len()
        && name.starts_with(prefix)
        && name[prefix.len()..].bytes().all(|b| b.is_ascii_digit())
}

/// Keywords that describe the HDU's structure: not part of a `Header` or a `Table`'s keywords,
/// written by cfitsio itself.
fn is_structural(name: &str, primary: bool) -> bool {
    if matches!(name, "SIMPLE" | "BITPIX" | "NAXIS" | "EXTEND" | "END") || indexed(name, "NAXIS") {
        return true;
    }
    !primary
        && (matches!(
            name,
            "XTENSION" | "PCOUNT" | "GCOUNT" | "TFIELDS" | "THEAP" | "EXTNAME"
        ) || [
            "TTYPE", "TFORM", "TUNIT", "TSCAL", "TZERO", "TNULL", "TBCOL",
        ]
        .iter()
        .any(|p| indexed(name, p)))
}

/// The comment lines cfitsio writes into every primary header it creates, and with the
/// `LONGSTRN` keyword of the long-string convention: not part of a `Header`.
fn is_cfitsio_boilerplate(text: &str) -> bool {
    const LINES: [&str; 6] = [
        "FITS (Flexible Image Transport System) format is defined in",
        "and Astrophysics', volume 376, page 359",
        "This FITS file may contain long string keyword values that are",
        "continued over multiple keywords.  The HEASARC convention uses the &",
        "character at the end of each substring which is then continued",
        "on the next keyword which has the name CONTINUE.",
    ];
    let t = text.trim();
    LINES.iter().any(|l| t.starts_with(l))
}

/// Parse a FITS value string into a typed value.
fn parse_value(v: &str) -> KeyValue {
    let t = v.trim();
    if let Some(inner) = t.strip_prefix('\'') {
        let inner = inner.strip_suffix('\'').unwrap_or(inner);
        return KeyValue::Str(inner.replace("''", "'").trim_end().to_string());
    }
    match t {
        "T" => return KeyValue::Bool(true),
        "F" => return KeyValue::Bool(false),
        _ => {}
    }
    let numeric_start = t
        .bytes()
        .next()
        .is_some_and(|b| b.is_ascii_digit() || b"+-.".contains(&b));
    if numeric_start {
        if let Ok(i) = t.parse::<i64>() {
            return KeyValue::Int(i);
        }
        if let Ok(x) = t.replace(['D', 'd'], "E").parse::<f64>() {
            return KeyValue::Float(x);
        }
    }
    KeyValue::Str(t.to_string())
}

/// The shortest FITS representation of a finite real that reads back to the same f64.
fn format_real(x: f64) -> String {
    let s = format!("{x:?}").replace('e', "E");
    match s.find('E') {
        Some(p) if !s[..p].contains('.') => format!("{}.0{}", &s[..p], &s[p..]),
        Some(_) => s,
        None if s.contains('.') => s,
        None => format!("{s}.0"),
    }
}

/// A `CONTINUE` card as a standard keyword's card, `CONTVAL = ` and the card's own bytes after
/// column 10, NUL-terminated, at most a card long: built from the bytes, not the text, whose
/// invalid UTF-8 grows into 3-byte replacement characters (a fuzzed card of them made a
/// 220-byte card that overflowed cfitsio's buffers: fuzz/regressions/p2vm).
fn continuation_card(card: &[c_char]) -> Vec<c_char> {
    let tail = card.iter().take_while(|&&c| c != 0).skip(10);
    b"CONTVAL = "
        .iter()
        .map(|&b| b as c_char)
        .chain(tail.copied())
        .take(FLEN_CARD - 1)
        .chain([0])
        .collect()
}

/// Read the keywords of the current HDU (commentary cards as `COMMENT`/`HISTORY` strings,
/// long strings joined across `CONTINUE` cards).
fn read_keywords(fits: &Fits, primary: bool) -> St<Vec<Keyword>> {
    let n = fits.n_cards()?;
    let mut out: Vec<Keyword> = Vec::with_capacity(n.max(0) as usize);
    let mut continued = false;
    for i in 1..=n {
        let mut card = fits.card(i)?;
        let raw = buf_to_string(&card);
        let name = card_name(&mut card);
        if raw.starts_with("CONTINUE") {
            if continued {
                let mut fake = continuation_card(&card);
                let (v, _) = card_value(&mut fake)?;
                if let (Some(last), KeyValue::Str(more)) = (out.last_mut(), parse_value(&v)) {
                    if let KeyValue::Str(s) = &mut last.value {
                        s.pop(); // the '&'
                        s.push_str(&more);
                        continued = s.ends_with('&');
                    }
                }
            }
            continue;
        }
        continued = false;
        if name.is_empty() || name == "LONGSTRN" || is_structural(&name, primary) {
            continue;
        }
        if name == "COMMENT" || name == "HISTORY" {
            let text = raw.get(8..).unwrap_or("").trim_end().to_string();
            if name == "COMMENT" && is_cfitsio_boilerplate(&text) {
                continue;
            }
            out.push(Keyword {
                name,
                value: KeyValue::Str(text),
                comment: String::new(),
            });
            continue;
        }
        let (v, comment) = card_value(&mut card)?;
        let value = parse_value(&v);
        if let KeyValue::Str(s) = &value {
            continued = s.ends_with('&');
        }
        out.push(Keyword {
            name,
            value,
            comment: comment.trim().to_string(),
        });
    }
    Ok(out)
}

/// Comments are free text: characters outside printable ASCII are transliterated.
fn ascii_comment(s: &str) -> String {
    s.chars()
        .map(|c| match c {
            ' '..='~' => c,
            'µ' | 'μ' => 'u',
            '·' => '.',
            '−' | '–' | '—' => '-',
            _ => '?',
        })
        .collect()
}

fn printable_ascii(s: &str) -> bool {
    s.bytes().all(|b| (32..=126).contains(&b))
}

/// The card name cfitsio should be given: standard names as they are, the others with an
/// explicit `HIERARCH ` (cfitsio then leaves room for the value correctly).
fn fits_key_name(name: &str) -> String {
    let standard = name.len() <= 8
        && name
            .bytes()
            .all(|b| b.is_ascii_uppercase() || b.is_ascii_digit() || b == b'-' || b == b'_');
    if standard || name.starts_with("HIERARCH ") {
        name.to_string()
    } else {
        format!("HIERARCH {name}")
    }
}

/// Write keywords into the current HDU. Structural keywords and checksums (which would be
/// stale) are skipped; `TDIMn` of tables are handled by the table writer.
fn write_keywords(
    fits: &Fits,
    file: &Path,
    ext: &str,
    keywords: &[Keyword],
    primary: bool,
) -> Result<(), IoError> {
    for k in keywords {
        let name = k.name.trim();
        if name.is_empty()
            || is_structural(name, primary)
            || matches!(name, "CHECKSUM" | "DATASUM" | "LONGSTRN")
            || (!primary && indexed(name, "TDIM"))
        {
            continue;
        }
        let bad = |m: String| IoError::content(file, ext, None, format!("keyword {name:?}: {m}"));
        if !printable_ascii(name) || name.contains('=') {
            return Err(bad("the name must be printable ASCII without '='".into()));
        }
        let comment = ascii_comment(&k.comment);
        if name == "COMMENT" || name == "HISTORY" {
            let text = match &k.value {
                KeyValue::Str(s) => ascii_comment(s),
                KeyValue::Int(i) => i.to_string(),
                KeyValue::Float(x) => format_real(*x),
                KeyValue::Bool(b) => if *b { "T" } else { "F" }.to_string(),
            };
            fits.write_commentary(name == "HISTORY", &text)
                .map_err(|s| bad(status_text(s)))?;
            continue;
        }
        let key = fits_key_name(name);
        if key.len() + 3 > 80 - 10 {
            return Err(bad(format!(
                "a {}-character name leaves no room for the value on a card",
                key.len()
            )));
        }
        let fit = |len: usize| -> Result<(), IoError> {
            if key.len() + 3 + len > 80 {
                Err(bad(format!(
                    "name and value ({len} characters) do not fit on an 80-character card"
                )))
            } else {
                Ok(())
            }
        };
        let r = match &k.value {
            KeyValue::Str(s) => {
                if !printable_ascii(s) {
                    return Err(bad("a string value must be printable ASCII".into()));
                }
                // Room on one card (quotes are doubled), as cfitsio's ffpkls counts it;
                // beyond, the value continues on CONTINUE cards: declare the convention.
                let room = if key.starts_with("HIERARCH ") {
                    80 - key.len() - 5
                } else {
                    68
                };
                if s.len() + s.matches('\'').count() > room {
                    fits.write_longstrn().map_err(|s| bad(status_text(s)))?;
                }
                fits.write_key_str(&key, s, &comment)
            }
            KeyValue::Bool(b) => fits.write_key_bool(&key, *b, &comment),
            KeyValue::Int(i) => {
                fit(i.to_string().len())?;
                fits.write_key_int(&key, *i, &comment)
            }
            KeyValue::Float(x) => {
                if !x.is_finite() {
                    return Err(bad(format!("{x} cannot be written in a FITS header")));
                }
                let v = format_real(*x);
                fit(v.len())?;
                fits.write_key_raw(&key, &v, &comment)
            }
        };
        r.map_err(|s| bad(status_text(s)))?;
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Generic binary tables
// ---------------------------------------------------------------------------------------------

/// The values of a binary-table column, flat (`rows × repeat`).
#[derive(Debug, Clone, PartialEq)]
pub enum ColumnData {
    /// `rD`.
    F64 {
        /// Values, row after row.
        values: Vec<f64>,
        /// Values per row.
        repeat: usize,
    },
    /// `rE`.
    F32 {
        /// Values, row after row.
        values: Vec<f32>,
        /// Values per row.
        repeat: usize,
    },
    /// `rJ` (also what B, I, L and X columns are read as).
    I32 {
        /// Values, row after row.
        values: Vec<i32>,
        /// Values per row.
        repeat: usize,
    },
    /// `rK` (also unsigned 32-bit columns).
    I64 {
        /// Values, row after row.
        values: Vec<i64>,
        /// Values per row.
        repeat: usize,
    },
    /// `rI`: 16-bit integers (what OIFITS requires of `TARGET_ID` and `STA_INDEX`; read back as
    /// `I32`).
    I16 {
        /// Values, row after row.
        values: Vec<i16>,
        /// Values per row.
        repeat: usize,
    },
    /// `rC`: single-precision complex, written as such (the reader returns C columns as
    /// interleaved `F32` with twice the repeat, see [`read_table`]).
    C32 {
        /// Values, row after row.
        values: Vec<num_complex::Complex<f32>>,
        /// Complex values per row.
        repeat: usize,
    },
    /// `rM`: double-precision complex (read back as interleaved `F64`).
    C64 {
        /// Values, row after row.
        values: Vec<num_complex::Complex<f64>>,
        /// Complex values per row.
        repeat: usize,
    },
    /// `rL`: logical (read back as `I32` 0/1).
    Bool {
        /// Values, row after row.
        values: Vec<bool>,
        /// Values per row.
        repeat: usize,
    },
    /// `wA`: one string of at most `width` characters per row.
    Str {
        /// One string per row (trailing blanks are not significant in FITS).
        values: Vec<String>,
        /// Characters per cell.
        width: usize,
    },
}

impl ColumnData {
    /// Values per row (1 for strings).
    pub fn repeat(&self) -> usize {
        match self {
            ColumnData::F64 { repeat, .. }
            | ColumnData::F32 { repeat, .. }
            | ColumnData::I32 { repeat, .. }
            | ColumnData::I64 { repeat, .. }
            | ColumnData::I16 { repeat, .. }
            | ColumnData::C32 { repeat, .. }
            | ColumnData::C64 { repeat, .. }
            | ColumnData::Bool { repeat, .. } => *repeat,
            ColumnData::Str { .. } => 1,
        }
    }

    /// Bytes of one row of this column in a binary table.
    fn row_bytes(&self) -> usize {
        let (r, each) = match self {
            ColumnData::F64 { repeat, .. } | ColumnData::I64 { repeat, .. } => (*repeat, 8),
            ColumnData::F32 { repeat, .. } | ColumnData::I32 { repeat, .. } => (*repeat, 4),
            ColumnData::I16 { repeat, .. } => (*repeat, 2),
            ColumnData::C32 { repeat, .. } => (*repeat, 8),
            ColumnData::C64 { repeat, .. } => (*repeat, 16),
            ColumnData::Bool { repeat, .. } => (*repeat, 1),
            ColumnData::Str { width, .. } => (*width, 1),
        };
        r * each
    }

    /// Number of values (or strings).
    pub fn len(&self) -> usize {
        match self {
            ColumnData::F64 { values, .. } => values.len(),
            ColumnData::F32 { values, .. } => values.len(),
            ColumnData::I32 { values, .. } => values.len(),
            ColumnData::I64 { values, .. } => values.len(),
            ColumnData::I16 { values, .. } => values.len(),
            ColumnData::C32 { values, .. } => values.len(),
            ColumnData::C64 { values, .. } => values.len(),
            ColumnData::Bool { values, .. } => values.len(),
            ColumnData::Str { values, .. } => values.len(),
        }
    }

    /// True when the column holds no value.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Number of rows (`len / repeat`; 0 for a zero-width column).
    pub fn nrows(&self) -> usize {
        match self.repeat() {
            0 => 0,
            r => self.len() / r,
        }
    }

    /// Real values as f64 (logical as 0/1; None for strings and complex values).
    pub fn to_f64(&self) -> Option<Vec<f64>> {
        match self {
            ColumnData::F64 { values, .. } => Some(values.clone()),
            ColumnData::F32 { values, .. } => Some(values.iter().map(|&x| x as f64).collect()),
            ColumnData::I32 { values, .. } => Some(values.iter().map(|&x| x as f64).collect()),
            ColumnData::I64 { values, .. } => Some(values.iter().map(|&x| x as f64).collect()),
            ColumnData::I16 { values, .. } => Some(values.iter().map(|&x| x as f64).collect()),
            ColumnData::Bool { values, .. } => {
                Some(values.iter().map(|&x| f64::from(u8::from(x))).collect())
            }
            ColumnData::C32 { .. } | ColumnData::C64 { .. } | ColumnData::Str { .. } => None,
        }
    }

    /// `TFORM` of the column as written.
    fn tform(&self) -> String {
        match self {
            ColumnData::F64 { repeat, .. } => format!("{repeat}D"),
            ColumnData::F32 { repeat, .. } => format!("{repeat}E"),
            ColumnData::I32 { repeat, .. } => format!("{repeat}J"),
            ColumnData::I64 { repeat, .. } => format!("{repeat}K"),
            ColumnData::I16 { repeat, .. } => format!("{repeat}I"),
            ColumnData::C32 { repeat, .. } => format!("{repeat}C"),
            ColumnData::C64 { repeat, .. } => format!("{repeat}M"),
            ColumnData::Bool { repeat, .. } => format!("{repeat}L"),
            ColumnData::Str { width, .. } => format!("{width}A"),
        }
    }
}

/// One binary-table column.
#[derive(Debug, Clone, PartialEq)]
pub struct Column {
    /// `TTYPEn`.
    pub name: String,
    /// `TUNITn` (may be empty).
    pub unit: String,
    /// Values.
    pub data: ColumnData,
}

impl Column {
    /// A column.
    pub fn new(name: &str, unit: &str, data: ColumnData) -> Column {
        Column {
            name: name.to_string(),
            unit: unit.to_string(),
            data,
        }
    }

    /// Values per row.
    pub fn repeat(&self) -> usize {
        self.data.repeat()
    }

    /// Numeric values as f64 with the values per row (None for strings and complex columns).
    pub fn f64_values(&self) -> Option<(Vec<f64>, usize)> {
        self.data.to_f64().map(|v| (v, self.data.repeat()))
    }

    /// Strings of a string column.
    pub fn strings(&self) -> Option<&[String]> {
        match &self.data {
            ColumnData::Str { values, .. } => Some(values),
            _ => None,
        }
    }
}

/// A FITS binary table: extension name, keywords (besides the structural ones, which the
/// writer derives; `TDIMn` keywords give the cell shape of column n, see [`Table::dims`]) and
/// columns.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Table {
    /// `EXTNAME`.
    pub extname: String,
    /// Other keywords (e.g. `EXTVER`, `INSNAME`, `TDIMn`).
    pub keywords: Vec<Keyword>,
    /// Columns.
    pub columns: Vec<Column>,
}

impl Table {
    /// An empty table.
    pub fn new(extname: &str) -> Table {
        Table {
            extname: extname.to_string(),
            keywords: vec![],
            columns: vec![],
        }
    }

    /// Add a column (builder style).
    pub fn with_column(mut self, column: Column) -> Table {
        self.columns.push(column);
        self
    }

    /// Set (replace or append) a keyword.
    pub fn set_keyword(&mut self, name: &str, value: KeyValue, comment: &str) {
        crate::io::recording::set_keyword(&mut self.keywords, name, value, comment);
    }

    /// A keyword's value.
    pub fn keyword(&self, name: &str) -> Option<&KeyValue> {
        crate::io::recording::find_keyword(&self.keywords, name)
    }

    /// The column `name` (exact name first, then ignoring case and surrounding blanks).
    pub fn column(&self, name: &str) -> Option<&Column> {
        self.columns.iter().find(|c| c.name == name).or_else(|| {
            self.columns
                .iter()
                .find(|c| c.name.trim().eq_ignore_ascii_case(name.trim()))
        })
    }

    fn column_index(&self, name: &str) -> Option<usize> {
        let c = self.column(name)?;
        self.columns.iter().position(|x| std::ptr::eq(x, c))
    }

    /// Numeric values of column `name` as f64, with the values per row.
    pub fn f64_values(&self, name: &str) -> Option<(Vec<f64>, usize)> {
        self.column(name)?.f64_values()
    }

    /// Row `row` of numeric column `name` as f64.
    pub fn row_f64(&self, name: &str, row: usize) -> Option<Vec<f64>> {
        let c = self.column(name)?;
        let r = c.repeat();
        let v = c.data.to_f64()?;
        v.get(row * r..(row + 1) * r).map(<[f64]>::to_vec)
    }

    /// Number of rows (of the first column; 0 without columns).
    pub fn nrows(&self) -> usize {
        self.columns.first().map_or(0, |c| c.data.nrows())
    }

    /// Cell shape of column `name` from its `TDIMn` keyword (fastest axis first), if any.
    pub fn dims(&self, name: &str) -> Option<Vec<usize>> {
        let i = self.column_index(name)?;
        match self.keyword(&format!("TDIM{}", i + 1))? {
            KeyValue::Str(s) => parse_tdim(s),
            _ => None,
        }
    }

    /// Set the cell shape of column `name` (`TDIMn`, fastest axis first); false if there is no
    /// such column.
    pub fn set_dims(&mut self, name: &str, dims: &[usize]) -> bool {
        let Some(i) = self.column_index(name) else {
            return false;
        };
        let s = format!(
            "({})",
            dims.iter()
                .map(|d| d.to_string())
                .collect::<Vec<_>>()
                .join(",")
        );
        self.set_keyword(&format!("TDIM{}", i + 1), KeyValue::Str(s), "");
        true
    }
}

/// Parse `(a,b,...)`.
fn parse_tdim(s: &str) -> Option<Vec<usize>> {
    let inner = s.trim().strip_prefix('(')?.strip_suffix(')')?;
    inner.split(',').map(|x| x.trim().parse().ok()).collect()
}

/// Bytes of table rows written per block: half of cfitsio's record buffers (40 of 2880 bytes).
const WRITE_BLOCK_BYTES: usize = 20 * 2880;

/// Write one table as a new HDU; its rows.
fn write_table_hdu(fits: &Fits, file: &Path, t: &Table) -> Result<usize, IoError> {
    let nrows = table_rows(file, t)?;
    write_table_header(fits, file, t)?;
    write_table_rows(fits, file, t, 0, nrows)?;
    Ok(nrows)
}

/// The rows of `t`, after checking its names and that every column has as many.
fn table_rows(file: &Path, t: &Table) -> Result<usize, IoError> {
    let ext = t.extname.as_str();
    if ext.trim().is_empty() || !printable_ascii(ext) {
        return Err(IoError::content(
            file,
            ext,
            None,
            "an extension needs a printable ASCII EXTNAME",
        ));
    }
    let mut nrows: Option<usize> = None;
    for c in &t.columns {
        let bad = |m: String| IoError::content(file, ext, Some(&c.name), m);
        if c.name.trim().is_empty() || !printable_ascii(&c.name) || !printable_ascii(&c.unit) {
            return Err(bad(
                "column name and unit must be printable ASCII, name not empty".into(),
            ));
        }
        let rows = match &c.data {
            ColumnData::Str { values, width } => {
                if *width == 0 {
                    return Err(bad("string width must be at least 1".into()));
                }
                if let Some(s) = values
                    .iter()
                    .find(|s| s.len() > *width || !printable_ascii(s))
                {
                    return Err(bad(format!(
                        "value {s:?} is not printable ASCII of at most {width} characters"
                    )));
                }
                values.len()
            }
            d => {
                let r = d.repeat();
                if r == 0 {
                    return Err(bad("repeat must be at least 1".into()));
                }
                if d.len() % r != 0 {
                    return Err(bad(format!(
                        "{} values are not a whole number of rows of {r}",
                        d.len()
                    )));
                }
                d.len() / r
            }
        };
        match nrows {
            Some(n) if n != rows => {
                return Err(bad(format!(
                    "{rows} rows where the previous columns have {n}"
                )));
            }
            _ => nrows = Some(rows),
        }
    }
    Ok(nrows.unwrap_or(0))
}

/// What `ffcrtb` makes a column from: name, `TFORM`, unit.
fn table_defs(t: &Table) -> Vec<(String, String, String)> {
    t.columns
        .iter()
        .map(|c| (c.name.clone(), c.data.tform(), c.unit.clone()))
        .collect()
}

/// A new table HDU with `t`'s columns and keywords, and no rows yet.
fn write_table_header(fits: &Fits, file: &Path, t: &Table) -> Result<(), IoError> {
    let ext = t.extname.as_str();
    let ctx = |col: Option<&str>, s: c_int| IoError::content(file, ext, col, status_text(s));
    fits.create_table(ext, &table_defs(t))
        .map_err(|s| ctx(None, s))?;
    // Cell shapes.
    for k in &t.keywords {
        if !indexed(&k.name, "TDIM") {
            continue;
        }
        let n: usize = k.name[4..].parse().unwrap_or(0);
        let col = n.checked_sub(1).and_then(|i| t.columns.get(i));
        let Some(col) = col else {
            return Err(IoError::content(
                file,
                ext,
                None,
                format!("{} names no column", k.name),
            ));
        };
        let dims = match &k.value {
            KeyValue::Str(s) => parse_tdim(s),
            _ => None,
        };
        let cells = match &col.data {
            ColumnData::Str { width, .. } => *width,
            d => d.repeat(),
        };
        match dims {
            Some(d) if !d.is_empty() && d.iter().product::<usize>() == cells => {
                fits.set_tdim(n as c_int, &d)
                    .map_err(|s| ctx(Some(&col.name), s))?;
            }
            _ => {
                return Err(IoError::content(
                    file,
                    ext,
                    Some(&col.name),
                    format!(
                        "{} = {:?} does not describe its {cells} values per row",
                        k.name, k.value
                    ),
                ))
            }
        }
    }
    write_keywords(fits, file, ext, &t.keywords, false)
}

/// The `nrows` rows of `t` as the current table's rows from `first_row` on (0-based); cfitsio
/// extends the table as they are written.
fn write_table_rows(
    fits: &Fits,
    file: &Path,
    t: &Table,
    first_row: usize,
    nrows: usize,
) -> Result<(), IoError> {
    let ext = t.extname.as_str();
    let ctx = |col: Option<&str>, s: c_int| IoError::content(file, ext, col, status_text(s));
    // The table is row after row in the file, and cfitsio keeps only a few of its 2880-byte
    // records in memory: writing it column after column would read and write every record
    // again for each column (for a table of a few MB, hundreds of MB through the kernel).
    // Blocks of rows that fit in its buffers are written column after column instead.
    let row_bytes: usize = t.columns.iter().map(|c| c.data.row_bytes()).sum();
    let block = (WRITE_BLOCK_BYTES / row_bytes.max(1)).max(1);
    for row0 in (0..nrows).step_by(block) {
        let rows = block.min(nrows - row0);
        for (i, c) in t.columns.iter().enumerate() {
            let num = i as c_int + 1;
            let (a, b) = (row0 * c.data.repeat(), (row0 + rows) * c.data.repeat());
            let at = first_row + row0;
            let r = match &c.data {
                ColumnData::F64 { values, .. } => fits.write_num::<f64>(num, at, &values[a..b]),
                ColumnData::F32 { values, .. } => fits.write_num::<f32>(num, at, &values[a..b]),
                ColumnData::I32 { values, .. } => fits.write_num::<i32>(num, at, &values[a..b]),
                ColumnData::I64 { values, .. } => fits.write_num::<i64>(num, at, &values[a..b]),
                ColumnData::I16 { values, .. } => fits.write_num::<i16>(num, at, &values[a..b]),
                ColumnData::C32 { values, .. } => fits.write_num(num, at, &values[a..b]),
                ColumnData::C64 { values, .. } => fits.write_num(num, at, &values[a..b]),
                ColumnData::Bool { values, .. } => fits.write_logical(num, at, &values[a..b]),
                ColumnData::Str { values, .. } => fits.write_strings(num, at, &values[a..b]),
            };
            r.map_err(|s| ctx(Some(&c.name), s))?;
        }
    }
    Ok(())
}

/// Read the current HDU as a table.
fn read_table_hdu(fits: &Fits, file: &Path, ext: &str) -> Result<Table, IoError> {
    let ctx = |col: Option<&str>, s: c_int| IoError::content(file, ext, col, status_text(s));
    let extname = fits
        .key_str("EXTNAME")
        .map_err(|s| ctx(None, s))?
        .unwrap_or_default();
    let keywords = read_keywords(fits, false).map_err(|s| ctx(None, s))?;
    let nrows = fits.nrows().map_err(|s| ctx(None, s))?;
    let cols = fits.columns().map_err(|s| ctx(None, s))?;
    let mut columns = Vec::with_capacity(cols.len());
    for c in &cols {
        let e = |s: c_int| ctx(Some(&c.name), s);
        let n = nrows * c.repeat;
        if c.typecode < 0 {
            return Err(IoError::content(
                file,
                ext,
                Some(&c.name),
                "variable-length array columns are not supported",
            ));
        }
        let data = match c.eqtype {
            TDOUBLE => {
                let mut v = vec![0.0; n];
                fits.read_num::<f64>(c.num, 0, &mut v).map_err(e)?;
                ColumnData::F64 {
                    values: v,
                    repeat: c.repeat,
                }
            }
            TFLOAT => {
                let mut v = vec![0.0; n];
                fits.read_num::<f32>(c.num, 0, &mut v).map_err(e)?;
                ColumnData::F32 {
                    values: v,
                    repeat: c.repeat,
                }
            }
            TBYTE | TSBYTE | TSHORT | TUSHORT | TINT | TLONG => {
                let mut v = vec![0; n];
                fits.read_num::<i32>(c.num, 0, &mut v).map_err(e)?;
                ColumnData::I32 {
                    values: v,
                    repeat: c.repeat,
                }
            }
            TUINT | TULONG | TLONGLONG | TULONGLONG => {
                let mut v = vec![0; n];
                fits.read_num::<i64>(c.num, 0, &mut v).map_err(e)?;
                ColumnData::I64 {
                    values: v,
                    repeat: c.repeat,
                }
            }
            TLOGICAL => ColumnData::I32 {
                values: fits.read_logical(c.num, n).map_err(e)?,
                repeat: c.repeat,
            },
            TBIT => ColumnData::I32 {
                values: fits.read_bits(c.num, nrows, c.repeat).map_err(e)?,
                repeat: c.repeat,
            },
            TSTRING => ColumnData::Str {
                values: fits.read_strings(c.num, nrows, c.repeat).map_err(e)?,
                width: c.repeat,
            },
            TCOMPLEX => ColumnData::F32 {
                values: fits.read_complex_f32(c.num, n).map_err(e)?,
                repeat: 2 * c.repeat,
            },
            TDBLCOMPLEX => ColumnData::F64 {
                values: fits.read_complex_f64(c.num, n).map_err(e)?,
                repeat: 2 * c.repeat,
            },
            t => {
                return Err(IoError::content(
                    file,
                    ext,
                    Some(&c.name),
                    format!("unsupported column type code {t}"),
                ))
            }
        };
        columns.push(Column {
            name: c.name.clone(),
            unit: c.unit.clone(),
            data,
        });
    }
    Ok(Table {
        extname,
        keywords,
        columns,
    })
}

/// Write a primary header and binary tables to `path`, atomically (temporary file, then
/// rename); an existing `path` is not overwritten unless `force`.
pub fn write_tables(
    path: &Path,
    header: &Header,
    tables: &[Table],
    force: bool,
) -> Result<(), IoError> {
    let mut w = TablesWriter::create(path, header, force)?;
    for t in tables {
        w.write(t)?;
    }
    w.finish()
}

/// [`write_tables`] one table at a time, so that a table can be dropped once written: the
/// primary header at [`TablesWriter::create`], then each [`TablesWriter::write`], and the file
/// appears under its name at [`TablesWriter::finish`] (dropped unfinished, nothing appears).
///
/// A table too large to hold whole can be written in parts of rows ([`TablesWriter::begin`],
/// then [`TablesWriter::append`]): the file holds one HDU whatever the number of parts.
pub struct TablesWriter {
    fits: Fits,
    target: TempTarget,
    /// A write failed: the file may hold half a table, and `finish` refuses to complete it.
    failed: bool,
    /// The table being written in parts.
    open: Option<OpenTable>,
}

/// A table begun by [`TablesWriter::begin`]: what its parts must match, and its rows so far.
struct OpenTable {
    extname: String,
    defs: Vec<(String, String, String)>,
    rows: usize,
}

impl TablesWriter {
    /// A new file at `path` (refused if it exists, unless `force`) with the primary `header`.
    pub fn create(path: &Path, header: &Header, force: bool) -> Result<TablesWriter, IoError> {
        let target = TempTarget::new(path, force)?;
        let fits = Fits::create(target.tmp())
            .map_err(|s| file_err(path, format!("cannot create: {}", status_text(s))))?;
        fits.create_primary()
            .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?;
        write_keywords(&fits, path, PRIMARY, &header.keywords, true)?;
        Ok(TablesWriter {
            fits,
            target,
            failed: false,
            open: None,
        })
    }

    /// Append one binary table. After an error the writer only refuses: its file is never
    /// completed.
    pub fn write(&mut self, table: &Table) -> Result<(), IoError> {
        self.refuse_after_failure()?;
        self.open = None;
        let r = write_table_hdu(&self.fits, self.target.path(), table);
        self.failed = r.is_err();
        r.map(|_| ())
    }

    /// Begin a table written in parts: a new HDU with `first`'s name, keywords and columns, and
    /// `first`'s rows. Each [`TablesWriter::append`] adds rows to it, until the next table
    /// begins or the file is finished.
    pub fn begin(&mut self, first: &Table) -> Result<(), IoError> {
        self.refuse_after_failure()?;
        self.open = None;
        let r = write_table_hdu(&self.fits, self.target.path(), first);
        self.failed = r.is_err();
        self.open = Some(OpenTable {
            extname: first.extname.clone(),
            defs: table_defs(first),
            rows: r?,
        });
        Ok(())
    }

    /// Append `part`'s rows to the table begun last. `part` must have that table's name and
    /// columns (names, types, repeats, units); its keywords are not written again. As with
    /// [`TablesWriter::write`], rows refused leave the file never completed.
    pub fn append(&mut self, part: &Table) -> Result<(), IoError> {
        self.refuse_after_failure()?;
        let file = self.target.path();
        let r = match &mut self.open {
            None => Err(IoError::content(
                file,
                &part.extname,
                None,
                "rows appended where no table was begun",
            )),
            Some(open) if part.extname != open.extname || table_defs(part) != open.defs => {
                Err(IoError::content(
                    file,
                    open.extname.as_str(),
                    None,
                    format!(
                        "rows appended with other columns ({} {:?}) than the table's",
                        part.extname,
                        table_defs(part)
                    ),
                ))
            }
            Some(open) => table_rows(file, part).and_then(|n| {
                write_table_rows(&self.fits, file, part, open.rows, n)?;
                open.rows += n;
                Ok(())
            }),
        };
        self.failed = r.is_err();
        r
    }

    fn refuse_after_failure(&self) -> Result<(), IoError> {
        if self.failed {
            return Err(file_err(
                self.target.path(),
                "an earlier table could not be written",
            ));
        }
        Ok(())
    }

    /// Close the file and rename it into place.
    pub fn finish(self) -> Result<(), IoError> {
        let TablesWriter {
            fits,
            target,
            failed,
            open: _,
        } = self;
        if failed {
            return Err(file_err(
                target.path(),
                "an earlier table could not be written",
            ));
        }
        fits.close().map_err(|s| {
            file_err(
                target.path(),
                format!("cannot complete the file: {}", status_text(s)),
            )
        })?;
        target.commit()
    }
}

/// The binary table `extname` of a FITS file (the first one of that name; see
/// [`read_table_version`]), all columns with their types: B/I/J and L (0/1) and X (one value
/// per bit) read as `I32`, K and unsigned J as `I64`, C and M as interleaved (re, im) `F32`/`F64`
/// with twice the repeat.
pub fn read_table(path: &Path, extname: &str) -> Result<Table, IoError> {
    read_table_impl(path, extname, None)
}

/// The binary table `extname` with `EXTVER = extver`.
pub fn read_table_version(path: &Path, extname: &str, extver: i64) -> Result<Table, IoError> {
    read_table_impl(path, extname, Some(extver))
}

fn read_table_impl(path: &Path, extname: &str, extver: Option<i64>) -> Result<Table, IoError> {
    let (fits, hdus) = open_scanned(path)?;
    let h = hdus.iter().find(|h| {
        h.is_table
            && h.extname.eq_ignore_ascii_case(extname)
            && extver.is_none_or(|v| h.extver == Some(v))
    });
    let Some(h) = h else {
        let what = match extver {
            Some(v) => format!("{extname} (EXTVER {v})"),
            None => extname.to_string(),
        };
        return Err(IoError::content(
            path,
            what,
            None,
            format!("no such binary table; the file has {}", hdu_list(&hdus)),
        ));
    };
    fits.move_to(h.num)
        .map_err(|s| IoError::content(path, extname, None, status_text(s)))?;
    read_table_hdu(&fits, path, extname)
}

/// The primary header of any FITS file.
pub fn read_primary_header(path: &Path) -> Result<Header, IoError> {
    let (fits, _) = open_scanned(path)?;
    fits.move_to(1)
        .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?;
    let keywords = read_keywords(&fits, true)
        .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?;
    Ok(Header { keywords })
}

/// The names of a FITS file's extensions, in order (the primary HDU left out).
///
/// # Errors
/// The file cannot be opened or is truncated.
pub fn extension_names(path: &Path) -> Result<Vec<String>, IoError> {
    let (_fits, hdus) = open_scanned(path)?;
    Ok(hdus.into_iter().skip(1).map(|h| h.extname).collect())
}

/// True for a simulator truth file (`simulate`'s `FILE.truth.fits`): its primary header is the
/// exposure's, DPR TYPE included, so only its extensions tell it from a recording — it has
/// `TRUTH_*` tables and no `IMAGING_DATA_FT`. A file that cannot be read is not one.
pub fn is_truth_file(path: &Path) -> bool {
    extension_names(path).is_ok_and(|names| {
        names.iter().any(|n| n.starts_with("TRUTH_"))
            && !names.iter().any(|n| n == "IMAGING_DATA_FT")
    })
}

// ---------------------------------------------------------------------------------------------
// Files: opening with integrity checks, atomic creation
// ---------------------------------------------------------------------------------------------

fn file_err(path: &Path, message: impl Into<String>) -> IoError {
    IoError::File {
        file: path.to_path_buf(),
        message: message.into(),
    }
}

/// One HDU of a file.
#[derive(Debug, Clone)]
struct HduEntry {
    num: c_int,
    extname: String,
    extver: Option<i64>,
    is_table: bool,
}

fn hdu_list(hdus: &[HduEntry]) -> String {
    let names: Vec<String> = hdus
        .iter()
        .skip(1)
        .map(|h| match h.extver {
            Some(v) => format!("{} ({v})", h.extname),
            None => h.extname.clone(),
        })
        .collect();
    if names.is_empty() {
        "no extension".into()
    } else {
        format!("extensions {}", names.join(", "))
    }
}

/// Open a FITS file and list its HDUs, checking that each is complete (a truncated file is an
/// error naming the extension that was cut).
fn open_scanned(path: &Path) -> Result<(Fits, Vec<HduEntry>), IoError> {
    let meta = std::fs::metadata(path).map_err(|e| file_err(path, format!("cannot open: {e}")))?;
    if !meta.is_file() {
        return Err(file_err(path, "not a regular file"));
    }
    let len = meta.len() as i64;
    // cfitsio would open a gzip-compressed file in memory, but every size check here is against
    // the file on disk: say what it is rather than call it truncated.
    let mut magic = [0u8; 2];
    if std::fs::File::open(path)
        .and_then(|mut f| std::io::Read::read_exact(&mut f, &mut magic))
        .is_ok()
        && magic == [0x1f, 0x8b]
    {
        return Err(file_err(
            path,
            "a gzip-compressed file: decompress it first (gunzip)",
        ));
    }
    let fits = Fits::open(path).map_err(|s| {
        file_err(
            path,
            format!(
                "not a readable FITS file (corrupt or truncated?): {}",
                status_text(s)
            ),
        )
    })?;
    let mut hdus = Vec::new();
    let mut prev_end = 0i64;
    let mut prev_name = String::from("primary HDU");
    for num in 1.. {
        let t = match fits.move_to(num) {
            Ok(t) => t,
            Err(s) if num > 1 && (s == END_OF_FILE || s == BAD_HDU_NUM) && len <= prev_end => break,
            Err(s) => {
                return Err(IoError::content(
                    path,
                    format!("HDU {num} (after {prev_name})"),
                    None,
                    format!(
                        "corrupt or truncated file: {} bytes remain after {prev_name} but do not form a complete HDU: {}",
                        len - prev_end,
                        status_text(s)
                    ),
                ))
            }
        };
        let io = |s: c_int| IoError::content(path, format!("HDU {num}"), None, status_text(s));
        let extname = if num == 1 {
            "PRIMARY".to_string()
        } else {
            fits.key_str("EXTNAME")
                .map_err(io)?
                .unwrap_or_else(|| format!("HDU {num}"))
        };
        let extver = fits.key_long("EXTVER").map_err(io)?;
        let (_, data_start, data_end) = fits.addresses().map_err(io)?;
        // Unpadded data size: |BITPIX|/8 · GCOUNT · (PCOUNT + NAXIS1·…·NAXISn).
        let bitpix = fits.key_long("BITPIX").map_err(io)?.unwrap_or(8);
        let naxis = fits.key_long("NAXIS").map_err(io)?.unwrap_or(0);
        let mut prod: i64 = if naxis > 0 { 1 } else { 0 };
        for i in 1..=naxis {
            prod = prod.saturating_mul(
                fits.key_long(&format!("NAXIS{i}"))
                    .map_err(io)?
                    .unwrap_or(0),
            );
        }
        let pcount = fits.key_long("PCOUNT").map_err(io)?.unwrap_or(0);
        let gcount = fits.key_long("GCOUNT").map_err(io)?.unwrap_or(1);
        let size = (bitpix.abs() / 8)
            .saturating_mul(gcount)
            .saturating_mul(prod.saturating_add(pcount));
        let needed = data_start.saturating_add(size);
        if len < needed {
            return Err(IoError::content(
                path,
                extname,
                None,
                format!("truncated file: this HDU needs {needed} bytes, the file has {len}"),
            ));
        }
        prev_end = data_end;
        prev_name = if num == 1 {
            "the primary HDU".into()
        } else {
            extname.clone()
        };
        hdus.push(HduEntry {
            num,
            extname,
            extver,
            is_table: t == BINARY_TBL,
        });
    }
    Ok((fits, hdus))
}

/// The product file being written: [`super::atomic::AtomicFile`] (a temporary sibling renamed
/// into place, removed unless committed, swept after a crash), with the errors of this module.
struct TempTarget {
    file: super::atomic::AtomicFile,
}

impl TempTarget {
    fn new(path: &Path, force: bool) -> Result<TempTarget, IoError> {
        let file =
            super::atomic::AtomicFile::new(path, force).map_err(|e| file_err(path, e.message))?;
        Ok(TempTarget { file })
    }

    /// Where cfitsio writes until [`TempTarget::commit`].
    fn tmp(&self) -> &Path {
        self.file.tmp()
    }

    /// The product.
    fn path(&self) -> &Path {
        self.file.path()
    }

    fn commit(self) -> Result<(), IoError> {
        self.file.commit().map_err(|e| file_err(&e.path, e.message))
    }
}

// ---------------------------------------------------------------------------------------------
// Reading recordings
// ---------------------------------------------------------------------------------------------

/// Find a column by name (case-insensitive).
fn find_col<'a>(cols: &'a [ColInfo], name: &str) -> Option<&'a ColInfo> {
    cols.iter().find(|c| c.name.eq_ignore_ascii_case(name))
}

/// A required column with a given repeat, numeric.
fn numeric_col<'a>(
    file: &Path,
    ext: &str,
    cols: &'a [ColInfo],
    name: &str,
    repeat: Option<usize>,
    required: bool,
) -> Result<Option<&'a ColInfo>, IoError> {
    let Some(c) = find_col(cols, name) else {
        if required {
            return Err(IoError::content(file, ext, Some(name), "missing column"));
        }
        return Ok(None);
    };
    if !c.is_numeric() {
        return Err(IoError::content(
            file,
            ext,
            Some(name),
            format!("type {}{} is not numeric", c.repeat, c.tform_letter()),
        ));
    }
    if let Some(r) = repeat {
        if c.repeat != r {
            return Err(IoError::content(
                file,
                ext,
                Some(name),
                format!(
                    "{} values per row ({}{}), expected {r}",
                    c.repeat,
                    c.repeat,
                    c.tform_letter()
                ),
            ));
        }
    }
    Ok(Some(c))
}

/// A `TIME` column (1J or 1K, µs) read block by block instead of kept in memory: a 1J value
/// wraps after 2³¹ µs (35.8 min), so only the rows where the unwrapping adds 2³² are kept — a few
/// per night — and any range of rows can be read and unwrapped on its own.
///
/// The column is checked (increasing, for the frames) and its wraps are found as it is read,
/// from the first row on: reading the rows in order costs nothing more, and a read further on
/// first goes through the rows before it. Opening a recording therefore does not read the whole
/// column, which on a memory-mapped file would touch every page of the table.
#[derive(Debug, Clone)]
struct TimeColumn {
    hdu: c_int,
    col: c_int,
    /// 1K: no unwrapping.
    wide: bool,
    rows: usize,
    /// A TIME that does not increase is an error (the frames; OPDC rows are only unwrapped).
    increasing: bool,
    /// Rows from which one more 2³² is added (increasing), among the rows checked.
    wraps: Vec<usize>,
    /// Rows `0..checked` have been checked and unwrapped.
    checked: usize,
    unwrap: TimeUnwrap,
    /// The last checked time (µs, unwrapped).
    last: Option<i64>,
    /// The column in the file's memory map, when it can be read so.
    mapped: Option<MappedColumn>,
}

/// Rows of TIME read at a time while checking rows ahead of a read.
const TIME_SCAN_ROWS: usize = 65536;

impl TimeColumn {
    /// The `TIME` column `c` of HDU `hdu` (1J or 1K); with `increasing`, a TIME that does not
    /// increase is an error when its row is read.
    fn new(
        file: &Path,
        ext: &str,
        hdu: c_int,
        c: &ColInfo,
        rows: usize,
        increasing: bool,
        mapped: Option<MappedColumn>,
    ) -> Result<TimeColumn, IoError> {
        let wide = match c.typecode {
            TLONG => false,
            TLONGLONG => true,
            _ => {
                return Err(IoError::content(
                    file,
                    ext,
                    Some("TIME"),
                    format!(
                        "type {}{}, expected 1J or 1K (µs)",
                        c.repeat,
                        c.tform_letter()
                    ),
                ))
            }
        };
        Ok(TimeColumn {
            hdu,
            col: c.num,
            wide,
            rows,
            increasing,
            wraps: vec![],
            checked: 0,
            unwrap: TimeUnwrap::default(),
            last: None,
            mapped,
        })
    }

    /// Checks and unwraps the stored values `raw` of rows `first ..`, from the first row not
    /// checked yet (rows before it were checked by an earlier read).
    fn check(&mut self, file: &Path, ext: &str, first: usize, raw: &[i64]) -> Result<(), IoError> {
        let skip = self.checked.saturating_sub(first);
        for (i, &r) in raw.iter().enumerate().skip(skip) {
            let row = first + i;
            let t = if self.wide {
                r
            } else {
                let (t, wrapped) = self.unwrap.push(r);
                if wrapped {
                    self.wraps.push(row);
                }
                t
            };
            if let Some(p) = self.last {
                if self.increasing && t <= p {
                    return Err(IoError::content(
                        file,
                        ext,
                        Some("TIME"),
                        format!(
                            "not increasing at row {} (1-based): {t} µs after {p} µs",
                            row + 1
                        ),
                    ));
                }
            }
            self.last = Some(t);
            self.checked = row + 1;
        }
        Ok(())
    }

    /// The stored values of rows `start .. start + n`, as i64.
    fn read_raw(
        &self,
        fits: &Fits,
        file: &Path,
        ext: &str,
        start: usize,
        n: usize,
        out: &mut Vec<i64>,
    ) -> Result<(), IoError> {
        let e = |s: c_int| IoError::content(file, ext, Some("TIME"), status_text(s));
        out.clear();
        out.resize(n, 0);
        if let Some(m) = &self.mapped {
            if start + n <= self.rows && m.read_i64(start, out).is_some() {
                m.release(start, n);
                return Ok(());
            }
        }
        fits.move_to(self.hdu).map_err(e)?;
        if self.wide {
            fits.read_num::<i64>(self.col, start, out).map_err(e)
        } else {
            let mut raw = vec![0i32; n];
            fits.read_num::<i32>(self.col, start, &mut raw).map_err(e)?;
            for (o, r) in out.iter_mut().zip(raw) {
                *o = r as i64;
            }
            Ok(())
        }
    }

    /// Rows `start .. start + n`, checked and unwrapped (µs), appended to `out`.
    fn read(
        &mut self,
        fits: &Fits,
        file: &Path,
        ext: &str,
        start: usize,
        n: usize,
        out: &mut Vec<i64>,
    ) -> Result<(), IoError> {
        let mut raw = vec![];
        // The rows between the last one checked and this read.
        while self.checked < start {
            let first = self.checked;
            let m = TIME_SCAN_ROWS.min(start - first);
            self.read_raw(fits, file, ext, first, m, &mut raw)?;
            self.check(file, ext, first, &raw)?;
        }
        self.read_raw(fits, file, ext, start, n, &mut raw)?;
        self.check(file, ext, start, &raw)?;
        let mut w = self.wraps.partition_point(|&k| k <= start);
        out.reserve(n);
        for (i, r) in raw.into_iter().enumerate() {
            while w < self.wraps.len() && self.wraps[w] <= start + i {
                w += 1;
            }
            out.push(r + ((w as i64) << 32));
        }
        Ok(())
    }
}

/// Layout of the FT part of an ESO-layout file and where its pixels are.
struct FtLayout {
    layout: Layout,
    wavelengths_known: bool,
}

fn read_detector(fits: &Fits, file: &Path, h: &HduEntry) -> Result<Vec<DetectorRegion>, IoError> {
    let ext = EXT_DETECTOR;
    let e = |col: Option<&str>, s: c_int| IoError::content(file, ext, col, status_text(s));
    fits.move_to(h.num).map_err(|s| e(None, s))?;
    let n = fits.nrows().map_err(|s| e(None, s))?;
    let cols = fits.columns().map_err(|s| e(None, s))?;
    let region = numeric_col(file, ext, &cols, "REGION", Some(1), true)?.cloned();
    let detector = numeric_col(file, ext, &cols, "DETECTOR", Some(1), false)?.cloned();
    let ports = numeric_col(file, ext, &cols, "PORTS", Some(2), true)?.cloned();
    let corr = numeric_col(file, ext, &cols, "CORRELATION", Some(1), false)?.cloned();
    let center = numeric_col(file, ext, &cols, "CENTER", Some(2), false)?.cloned();
    let Some(regname) = find_col(&cols, "REGNAME").cloned() else {
        return Err(IoError::content(
            file,
            ext,
            Some("REGNAME"),
            "missing column",
        ));
    };
    if regname.typecode != TSTRING {
        return Err(IoError::content(
            file,
            ext,
            Some("REGNAME"),
            "not a character column",
        ));
    }
    let ints = |c: &Option<ColInfo>, r: usize| -> Result<Vec<i32>, IoError> {
        match c {
            Some(c) => {
                let mut v = vec![0; n * r];
                fits.read_num::<i32>(c.num, 0, &mut v)
                    .map_err(|s| e(Some(&c.name), s))?;
                Ok(v)
            }
            None => Ok(vec![0; n * r]),
        }
    };
    let region_v = ints(&region, 1)?;
    let detector_v = ints(&detector, 1)?;
    let ports_v = ints(&ports, 2)?;
    let corr_v = ints(&corr, 1)?;
    let mut center_v = vec![0.0; 2 * n];
    if let Some(c) = &center {
        fits.read_num::<f64>(c.num, 0, &mut center_v)
            .map_err(|s| e(Some("CENTER"), s))?;
    }
    let names = fits
        .read_strings(regname.num, n, regname.repeat)
        .map_err(|s| e(Some("REGNAME"), s))?;
    Ok((0..n)
        .map(|i| DetectorRegion {
            region: region_v[i],
            detector: detector_v[i],
            ports: [ports_v[2 * i], ports_v[2 * i + 1]],
            correlation: corr_v[i],
            regname: names[i].trim().to_string(),
            center: [center_v[2 * i], center_v[2 * i + 1]],
        })
        .collect())
}

/// EFF_WAVE and EFF_BAND of one OI_WAVELENGTH.
fn read_wavelengths(
    fits: &Fits,
    file: &Path,
    h: &HduEntry,
) -> Result<(Vec<f64>, Vec<f64>), IoError> {
    let ext = match h.extver {
        Some(v) => format!("{EXT_WAVE} (EXTVER {v})"),
        None => EXT_WAVE.to_string(),
    };
    let e = |col: Option<&str>, s: c_int| IoError::content(file, ext.as_str(), col, status_text(s));
    fits.move_to(h.num).map_err(|s| e(None, s))?;
    let n = fits.nrows().map_err(|s| e(None, s))?;
    let cols = fits.columns().map_err(|s| e(None, s))?;
    let mut out = [vec![0.0f64; n], vec![0.0f64; n]];
    for (k, name) in ["EFF_WAVE", "EFF_BAND"].iter().enumerate() {
        let c = numeric_col(file, &ext, &cols, name, Some(1), true)?.expect("required");
        fits.read_num::<f64>(c.num, 0, &mut out[k])
            .map_err(|s| e(Some(name), s))?;
    }
    let [w, b] = out;
    if let Some(x) = w
        .iter()
        .find(|w| !(w.is_finite() && **w > 0.0 && **w < 1e-4))
    {
        return Err(IoError::content(
            file,
            ext,
            Some("EFF_WAVE"),
            format!("{x} is not a wavelength in metres"),
        ));
    }
    Ok((w, b))
}

/// Choose the FT's OI_WAVELENGTH: the only one, else EXTVER 20, else 21 (with 22 sharing its
/// channels), else the one whose INSNAME names the FT.
fn choose_wavelength_hdus(
    fits: &Fits,
    file: &Path,
    hdus: &[HduEntry],
) -> Result<Vec<HduEntry>, IoError> {
    let waves: Vec<&HduEntry> = hdus
        .iter()
        .filter(|h| h.is_table && h.extname.eq_ignore_ascii_case(EXT_WAVE))
        .collect();
    if waves.len() <= 1 {
        return Ok(waves.into_iter().cloned().collect());
    }
    let ver = |v: i64| {
        waves
            .iter()
            .find(|h| h.extver == Some(v))
            .map(|h| (*h).clone())
    };
    if let Some(h) = ver(20) {
        return Ok(vec![h]);
    }
    if let Some(h) = ver(21) {
        return Ok(std::iter::once(h).chain(ver(22)).collect());
    }
    for h in &waves {
        fits.move_to(h.num)
            .map_err(|s| IoError::content(file, EXT_WAVE, None, status_text(s)))?;
        let ins = fits
            .key_str("INSNAME")
            .map_err(|s| IoError::content(file, EXT_WAVE, None, status_text(s)))?;
        if ins.is_some_and(|s| s.to_ascii_uppercase().contains("FT")) {
            return Ok(vec![(*h).clone()]);
        }
    }
    Err(IoError::content(
        file,
        EXT_WAVE,
        None,
        format!(
            "{} OI_WAVELENGTH tables and none is the FT's (EXTVER 20, 21/22, or INSNAME with FT)",
            waves.len()
        ),
    ))
}

/// Where the frames are.
struct DataHdu {
    num: c_int,
    pix_col: c_int,
    nrows: usize,
    /// The largest value `PIX` can hold, when it is stored as integers (see [`integer_ceiling`]).
    pix_ceiling: Option<f64>,
}

/// The largest value an integer column can hold after its `TSCAL`/`TZERO` (the current HDU):
/// a detector pixel stored there is clipped, i.e. saturated. `None` for floating-point storage,
/// which clips nothing.
fn integer_ceiling(fits: &Fits, c: &ColInfo) -> St<Option<f64>> {
    let (lo, hi) = match c.typecode.abs() {
        TBYTE => (0.0, f64::from(u8::MAX)),
        TSHORT => (f64::from(i16::MIN), f64::from(i16::MAX)),
        TLONG => (f64::from(i32::MIN), f64::from(i32::MAX)),
        TLONGLONG => (i64::MIN as f64, i64::MAX as f64),
        _ => return Ok(None),
    };
    let scale = fits.key_f64(&format!("TSCAL{}", c.num))?.unwrap_or(1.0);
    let zero = fits.key_f64(&format!("TZERO{}", c.num))?.unwrap_or(0.0);
    // Rounded as a clipped pixel is when it is read (f32): with a fractional TSCAL the f64
    // ceiling can lie above the f32 value of the clipped pixel, which would then pass.
    Ok(Some(f64::from(
        (lo * scale + zero).max(hi * scale + zero) as f32
    )))
}

/// Read the layout and check `PIX` of `data_ext` (IMAGING_DATA_FT or IMAGING_ERR_FT) against
/// it. Returns the layout and the data HDU.
fn read_ft_layout(
    fits: &Fits,
    file: &Path,
    hdus: &[HduEntry],
    header: &Header,
    data_ext: &str,
) -> Result<(FtLayout, DataHdu, ColInfo), IoError> {
    let find = |name: &str| {
        hdus.iter()
            .find(|h| h.is_table && h.extname.eq_ignore_ascii_case(name))
    };
    let Some(det) = find(EXT_DETECTOR) else {
        return Err(IoError::content(
            file,
            EXT_DETECTOR,
            None,
            format!("missing extension; the file has {}", hdu_list(hdus)),
        ));
    };
    let regions = read_detector(fits, file, det)?;

    // Polarization: ESO FT POLA MODE and/or the number of regions.
    let mode = header
        .string("ESO FT POLA MODE")
        .map(|s| s.trim().to_ascii_uppercase());
    let polarization = match (regions.len(), mode.as_deref()) {
        (48, Some("COMBINED")) | (24, Some("SPLIT")) => {
            return Err(IoError::content(
                file,
                EXT_DETECTOR,
                Some("REGION"),
                format!(
                    "{} regions contradict ESO FT POLA MODE = {}",
                    regions.len(),
                    mode.unwrap_or_default()
                ),
            ))
        }
        (48, _) => Polarization::Split,
        (24, _) => Polarization::Combined,
        (n, _) => {
            return Err(IoError::content(
                file,
                EXT_DETECTOR,
                Some("REGION"),
                format!("{n} regions, expected 24 (combined) or 48 (split polarization)"),
            ))
        }
    };
    let npol = polarization.count();

    // Wavelengths.
    let wave_hdus = choose_wavelength_hdus(fits, file, hdus)?;
    let (mut wavelengths, mut bands, known) = match wave_hdus.first() {
        Some(h) => {
            let (w, b) = read_wavelengths(fits, file, h)?;
            if let Some(h2) = wave_hdus.get(1) {
                let (w2, _) = read_wavelengths(fits, file, h2)?;
                if w2.len() != w.len() {
                    return Err(IoError::content(
                        file,
                        format!("{EXT_WAVE} (EXTVER 22)"),
                        Some("EFF_WAVE"),
                        format!(
                            "{} channels, EXTVER 21 has {}: the polarizations must share channels",
                            w2.len(),
                            w.len()
                        ),
                    ));
                }
            }
            (w, b, true)
        }
        None => (vec![], vec![], false),
    };

    // PIX and TDIM.
    let Some(data) = find(data_ext) else {
        return Err(IoError::content(
            file,
            data_ext,
            None,
            format!("missing extension; the file has {}", hdu_list(hdus)),
        ));
    };
    let e = |col: Option<&str>, s: c_int| IoError::content(file, data_ext, col, status_text(s));
    fits.move_to(data.num).map_err(|s| e(None, s))?;
    let nrows = fits.nrows().map_err(|s| e(None, s))?;
    let cols = fits.columns().map_err(|s| e(None, s))?;
    let time = numeric_col(file, data_ext, &cols, "TIME", Some(1), true)?
        .expect("required")
        .clone();
    let pix = numeric_col(file, data_ext, &cols, "PIX", None, true)?
        .expect("required")
        .clone();
    let has_tdim = fits
        .key_str(&format!("TDIM{}", pix.num))
        .map_err(|s| e(Some("PIX"), s))?
        .is_some();
    let dims = fits.tdim(pix.num).map_err(|s| e(Some("PIX"), s))?;
    let pix_ceiling = integer_ceiling(fits, &pix).map_err(|s| e(Some("PIX"), s))?;
    let pix_err = |m: String| IoError::content(file, data_ext, Some("PIX"), m);
    let (sizex, sizey) = if has_tdim {
        if dims.len() != 2 {
            return Err(pix_err(format!(
                "TDIM {dims:?} is not a 2-D image (sizex, sizey)"
            )));
        }
        (dims[0], dims[1])
    } else if known && !wavelengths.is_empty() && pix.repeat % (wavelengths.len() * npol) == 0 {
        let sy = wavelengths.len() * npol;
        (pix.repeat / sy, sy)
    } else {
        return Err(pix_err(format!(
            "{} values per row without TDIM{}{}: the image shape is unknown",
            pix.repeat,
            pix.num,
            if known { "" } else { " and no OI_WAVELENGTH" }
        )));
    };
    if sizex * sizey != pix.repeat {
        return Err(pix_err(format!(
            "TDIM ({sizex},{sizey}) does not match its {} values per row",
            pix.repeat
        )));
    }
    let nout = N_OUT;
    if sizex % nout != 0 || !(1..=2).contains(&(sizex / nout)) {
        return Err(pix_err(format!(
            "TDIM ({sizex},{sizey}): sizex = {sizex} is not 24·nx (nx = 1 or 2) for the {} regions of {EXT_DETECTOR}",
            regions.len()
        )));
    }
    let nx = sizex / nout;
    if sizey % npol != 0 || sizey == 0 {
        return Err(pix_err(format!(
            "TDIM ({sizex},{sizey}): sizey = {sizey} is not nwave·{npol} for {polarization:?} polarization"
        )));
    }
    let nwave = sizey / npol;
    if known {
        if wavelengths.len() != nwave {
            return Err(pix_err(format!(
                "TDIM ({sizex},{sizey}) has {nwave} channels ({polarization:?} polarization), {EXT_WAVE} has {}",
                wavelengths.len()
            )));
        }
    } else {
        wavelengths = vec![f64::NAN; nwave];
        bands = vec![f64::NAN; nwave];
    }
    let layout = Layout {
        regions,
        wavelengths_m: wavelengths,
        bandwidths_m: bands,
        nx,
        polarization,
    };
    layout
        .outputs()
        .map_err(|m| IoError::content(file, EXT_DETECTOR, Some("REGNAME"), m))?;
    if known {
        layout
            .validate()
            .map_err(|m| IoError::content(file, EXT_WAVE, None, m))?;
    }
    Ok((
        FtLayout {
            layout,
            wavelengths_known: known,
        },
        DataHdu {
            num: data.num,
            pix_col: pix.num,
            nrows,
            pix_ceiling,
        },
        time,
    ))
}

/// An exposure in a FITS file of the ESO layout, read in blocks of frames.
pub struct FitsRecording {
    fits: Fits,
    path: PathBuf,
    header: Header,
    layout: Layout,
    wavelengths_known: bool,
    times: TimeColumn,
    data: DataHdu,
    opdc_hdu: Option<c_int>,
    /// `OPDC` TIME (checked and unwrapped as it is read) and the table's columns, listed at the
    /// first OPDC access.
    opdc_times: Option<(TimeColumn, OpdcColumns)>,
    /// The file's memory map, when it is an uncompressed FITS file (see `src/io/fits/mapped.rs`).
    map: Option<std::sync::Arc<memmap2::Mmap>>,
    /// `PIX` in the map, when its layout allows.
    pix_mapped: Option<MappedColumn>,
}

impl std::fmt::Debug for FitsRecording {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FitsRecording")
            .field("path", &self.path)
            .field("frames", &self.times.rows)
            .field("nx", &self.layout.nx)
            .field("channels", &self.layout.wavelengths_m.len())
            .field("polarization", &self.layout.polarization)
            .finish()
    }
}

impl FitsRecording {
    /// Open an exposure: read the primary header and the layout, and check them (TDIM against
    /// the regions and the wavelengths, no truncation). `TIME` is checked (increasing) and
    /// unwrapped as it is read: a `TIME` that does not increase is an error of the read that
    /// reaches its row, naming it. `ESO DPR TYPE` may be missing or unknown (see
    /// [`Header::dpr_type`]).
    ///
    /// `TIME` and `PIX` are read from a memory map of the file where its layout allows (see
    /// `src/io/fits/mapped.rs`), otherwise through cfitsio; both give the same values.
    pub fn open(path: &Path) -> Result<FitsRecording, IoError> {
        Self::open_with(path, true)
    }

    /// As [`open`](Self::open), but every value is read through cfitsio (no memory map): for a
    /// file that may be truncated while it is read, and to compare the two readers.
    pub fn open_unmapped(path: &Path) -> Result<FitsRecording, IoError> {
        Self::open_with(path, false)
    }

    fn open_with(path: &Path, map: bool) -> Result<FitsRecording, IoError> {
        let (fits, hdus) = open_scanned(path)?;
        fits.move_to(1)
            .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?;
        let header = Header {
            keywords: read_keywords(&fits, true)
                .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?,
        };
        header
            .check_dpr_type()
            .map_err(|m| IoError::content(path, PRIMARY, None, m))?;
        let (ft, data, time_col) = read_ft_layout(&fits, path, &hdus, &header, EXT_DATA)?;
        fits.move_to(data.num)
            .map_err(|s| IoError::content(path, EXT_DATA, None, status_text(s)))?;
        let map = if map { mapped::map_file(path) } else { None };
        let table = fits.mapped_table(map.as_ref());
        let time_mapped = fits.mapped_column(table.as_ref(), time_col.num);
        let pix_mapped = fits
            .mapped_column(table.as_ref(), data.pix_col)
            .filter(|m| m.repeat() == ft.layout.npix());
        let times = TimeColumn::new(
            path,
            EXT_DATA,
            data.num,
            &time_col,
            data.nrows,
            true,
            time_mapped,
        )?;
        let opdc_hdu = hdus
            .iter()
            .find(|h| h.is_table && h.extname.eq_ignore_ascii_case(EXT_OPDC))
            .map(|h| h.num);
        Ok(FitsRecording {
            fits,
            path: path.to_path_buf(),
            header,
            layout: ft.layout,
            wavelengths_known: ft.wavelengths_known,
            times,
            data,
            opdc_hdu,
            opdc_times: None,
            map,
            pix_mapped,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// False when the file has no `OI_WAVELENGTH` (ESO raw files and dark maps): the channels
    /// are then counted from `TDIM` and their wavelengths are `NaN`, so that
    /// [`Layout::validate`] fails until they are taken from a calibration.
    pub fn wavelengths_known(&self) -> bool {
        self.wavelengths_known
    }

    /// True when the frames' `PIX` (and `TIME`) are read from the file's memory map rather
    /// than through cfitsio (see [`open`](Self::open)).
    pub fn reads_mapped(&self) -> bool {
        self.pix_mapped.is_some() && self.times.mapped.is_some()
    }

    /// True when the file has an `OPDC` table.
    pub fn has_opdc(&self) -> bool {
        self.opdc_hdu.is_some()
    }
}

impl Recording for FitsRecording {
    fn source(&self) -> String {
        self.path.display().to_string()
    }

    fn header(&self) -> &Header {
        &self.header
    }

    fn layout(&self) -> &Layout {
        &self.layout
    }

    fn n_frames(&self) -> usize {
        self.times.rows
    }

    fn pixel_ceiling(&self) -> Option<f64> {
        self.data.pix_ceiling
    }

    fn read_frames(
        &mut self,
        start: usize,
        max: usize,
        block: &mut FrameBlock,
    ) -> Result<usize, IoError> {
        block.clear();
        let total = self.times.rows;
        if start >= total || max == 0 {
            return Ok(0);
        }
        let n = max.min(total - start);
        let npix = self.layout.npix();
        let e = |s: c_int| {
            IoError::content(
                &self.path,
                EXT_DATA,
                Some("PIX"),
                format!("rows {}..{}: {}", start + 1, start + n, status_text(s)),
            )
        };
        self.times.read(
            &self.fits,
            &self.path,
            EXT_DATA,
            start,
            n,
            &mut block.time_us,
        )?;
        if let Some(m) = &self.pix_mapped {
            m.read_floats(start, n, &mut block.pix);
            m.release(start, n);
            return Ok(n);
        }
        block.pix.resize(n * npix, 0.0);
        self.fits.move_to(self.data.num).map_err(e)?;
        self.fits
            .read_num::<f32>(self.data.pix_col, start, &mut block.pix)
            .map_err(|s| {
                block.clear();
                e(s)
            })?;
        Ok(n)
    }

    fn frame_times(&mut self) -> Result<Vec<i64>, IoError> {
        let mut t = vec![];
        self.times
            .read(&self.fits, &self.path, EXT_DATA, 0, self.times.rows, &mut t)?;
        Ok(t)
    }

    fn opdc_len(&mut self) -> Result<usize, IoError> {
        let Some(num) = self.opdc_hdu else {
            return Ok(0);
        };
        let e = |s: c_int| IoError::content(&self.path, EXT_OPDC, None, status_text(s));
        self.fits.move_to(num).map_err(e)?;
        self.fits.nrows().map_err(e)
    }

    fn read_opdc(&mut self, start: usize, max: usize) -> Result<Option<Opdc>, IoError> {
        let Some(num) = self.opdc_hdu else {
            return Ok(None);
        };
        if self.opdc_times.is_none() {
            let e = |col: Option<&str>, s: c_int| {
                IoError::content(&self.path, EXT_OPDC, col, status_text(s))
            };
            self.fits.move_to(num).map_err(|s| e(None, s))?;
            let n = self.fits.nrows().map_err(|s| e(None, s))?;
            let cols = self.fits.columns().map_err(|s| e(None, s))?;
            let time =
                numeric_col(&self.path, EXT_OPDC, &cols, "TIME", Some(1), true)?.expect("required");
            let table = self.fits.mapped_table(self.map.as_ref());
            let mapped = self.fits.mapped_column(table.as_ref(), time.num);
            let times = TimeColumn::new(&self.path, EXT_OPDC, num, time, n, false, mapped)?;
            self.fits.move_to(num).map_err(|s| e(None, s))?;
            let columns = OpdcColumns {
                mapped: cols
                    .iter()
                    .map(|c| self.fits.mapped_column(table.as_ref(), c.num))
                    .collect(),
                cols,
                rows: n,
            };
            self.opdc_times = Some((times, columns));
        }
        let Some((times, columns)) = &mut self.opdc_times else {
            return Ok(None);
        };
        read_opdc(&self.fits, &self.path, num, times, columns, start, max).map(Some)
    }
}

/// The columns of an `OPDC` table, listed once, with those that can be read from the file's
/// memory map (see `src/io/fits/mapped.rs`).
struct OpdcColumns {
    cols: Vec<ColInfo>,
    mapped: Vec<Option<MappedColumn>>,
    rows: usize,
}

impl OpdcColumns {
    fn mapped(&self, c: &ColInfo) -> Option<&MappedColumn> {
        let i = self.cols.iter().position(|x| x.num == c.num)?;
        self.mapped[i].as_ref()
    }
}

/// Rows `start .. start + n` of an `OPDC` table, for reading its columns.
struct OpdcRows<'a> {
    fits: &'a Fits,
    file: &'a Path,
    num: c_int,
    columns: &'a OpdcColumns,
    start: usize,
    n: usize,
}

impl OpdcRows<'_> {
    /// Column `name` of `r` floats per row, from the memory map or through cfitsio; None when
    /// the table has no such column.
    fn floats<T: mapped::Sample + FitsNum + Default + Clone>(
        &self,
        name: &str,
        r: usize,
    ) -> Result<Option<Vec<T>>, IoError> {
        let (file, ext) = (self.file, EXT_OPDC);
        let Some(c) = numeric_col(file, ext, &self.columns.cols, name, Some(r), false)? else {
            return Ok(None);
        };
        let mut v = vec![];
        if let Some(m) = self.columns.mapped(c) {
            m.read_floats(self.start, self.n, &mut v);
            m.release(self.start, self.n);
            return Ok(Some(v));
        }
        v.resize(self.n * r, T::default());
        let e = |col: Option<&str>, s: c_int| IoError::content(file, ext, col, status_text(s));
        self.fits.move_to(self.num).map_err(|s| e(None, s))?;
        self.fits
            .read_num::<T>(c.num, self.start, &mut v)
            .map_err(|s| e(Some(name), s))?;
        Ok(Some(v))
    }
}

/// Rows `start .. start + max` (clamped to the table) of an `OPDC` table.
fn read_opdc(
    fits: &Fits,
    file: &Path,
    num: c_int,
    times: &mut TimeColumn,
    columns: &OpdcColumns,
    start: usize,
    max: usize,
) -> Result<Opdc, IoError> {
    let ext = EXT_OPDC;
    let e = |col: Option<&str>, s: c_int| IoError::content(file, ext, col, status_text(s));
    let nrows = columns.rows;
    let start = start.min(nrows);
    let n = max.min(nrows - start);
    let mut time_us = Vec::with_capacity(n);
    times.read(fits, file, ext, start, n, &mut time_us)?;
    let cols = &columns.cols;
    // cfitsio reads the columns that are not mapped (moving to the table costs nothing once there).
    let at_table = || fits.move_to(num).map_err(|s| e(None, s));

    let ints = |name: &str| -> Result<Option<Vec<i32>>, IoError> {
        let Some(c) = numeric_col(file, ext, cols, name, Some(1), false)? else {
            return Ok(None);
        };
        let mut v = vec![0; n];
        if let Some(m) = columns.mapped(c) {
            let mut wide = vec![0i64; n];
            if m.read_i64(start, &mut wide).is_some() {
                if let Ok(v) = wide.iter().map(|&x| i32::try_from(x)).collect() {
                    m.release(start, n);
                    return Ok(Some(v));
                }
            }
        }
        at_table()?;
        fits.read_num::<i32>(c.num, start, &mut v)
            .map_err(|s| e(Some(name), s))?;
        Ok(Some(v))
    };
    fn arrays<T: Copy + Default, const N: usize>(flat: Vec<T>) -> Vec<[T; N]> {
        flat.chunks_exact(N)
            .map(|c| {
                let mut a = [T::default(); N];
                a.copy_from_slice(c);
                a
            })
            .collect()
    }
    let rows = OpdcRows {
        fits,
        file,
        num,
        columns,
        start,
        n,
    };
    let f32s = |name: &str, r: usize| rows.floats::<f32>(name, r);
    let f64s = |name: &str, r: usize| rows.floats::<f64>(name, r);
    Ok(Opdc {
        time_us,
        state: ints("STATE")?,
        opd: f32s("OPD", 6)?.map(arrays::<f32, 6>),
        piezo_dl_offset: f32s("PIEZO_DL_OFFSET", 4)?.map(arrays::<f32, 4>),
        vlti_dl_offset: f32s("VLTI_DL_OFFSET", 4)?.map(arrays::<f32, 4>),
        kalman_opd: f32s("KALMAN_OPD", 6)?.map(arrays::<f32, 6>),
        kalman_piezo: f32s("KALMAN_PIEZO", 4)?.map(arrays::<f32, 4>),
        steps: ints("STEPS")?,
        baseline_state: ints("BASELINE_STATE")?,
        sim_u_piezo: f64s("SIM_U_PIEZO", 4)?.map(arrays::<f64, 4>),
        sim_dl: f64s("SIM_DL", 4)?.map(arrays::<f64, 4>),
    })
}

/// An ESO dark map (DESIGN.md §10): the mean dark (`IMAGING_DATA_FT`, one row), its σ
/// (`IMAGING_ERR_FT`, one row), in ADU, and the layout. ESO dark maps have no
/// `OI_WAVELENGTH`: the layout's wavelengths are then `NaN` (channels counted from `TDIM`).
pub fn read_dark_map(path: &Path) -> Result<(Vec<f64>, Vec<f64>, Layout), IoError> {
    let (fits, hdus) = open_scanned(path)?;
    fits.move_to(1)
        .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?;
    let header = Header {
        keywords: read_keywords(&fits, true)
            .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?,
    };
    let (ft, data, _) = read_ft_layout(&fits, path, &hdus, &header, EXT_DATA)?;
    let (ft_err, err, _) = read_ft_layout(&fits, path, &hdus, &header, EXT_ERR)?;
    if ft_err.layout.npix() != ft.layout.npix() || ft_err.layout.nx != ft.layout.nx {
        return Err(IoError::content(
            path,
            EXT_ERR,
            Some("PIX"),
            format!("TDIM differs from {EXT_DATA}'s"),
        ));
    }
    let mut out = Vec::with_capacity(2);
    for (ext, d) in [(EXT_DATA, &data), (EXT_ERR, &err)] {
        if d.nrows != 1 {
            return Err(IoError::content(
                path,
                ext,
                Some("PIX"),
                format!("{} rows: a dark map has one (the mean, or its σ); is this a raw DARK exposure?", d.nrows),
            ));
        }
        fits.move_to(d.num)
            .map_err(|s| IoError::content(path, ext, None, status_text(s)))?;
        let mut v = vec![0.0; ft.layout.npix()];
        fits.read_num::<f64>(d.pix_col, 0, &mut v)
            .map_err(|s| IoError::content(path, ext, Some("PIX"), status_text(s)))?;
        out.push(v);
    }
    let sigma = out.pop().unwrap_or_default();
    let mean = out.pop().unwrap_or_default();
    Ok((mean, sigma, ft.layout))
}

// ---------------------------------------------------------------------------------------------
// Writing recordings
// ---------------------------------------------------------------------------------------------

/// Storage type of `PIX`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PixelType {
    /// `E` (float ADU).
    F32,
    /// `I` (16-bit integer ADU, values rounded).
    I16,
    /// `J` (32-bit integer ADU, values rounded).
    I32,
}

/// Writes an exposure in the ESO layout: frames are appended block by block to
/// `IMAGING_DATA_FT`; [`FitsWriter::finish`] adds `OPDC`, `ARRAY_GEOMETRY` and extra tables and
/// moves the completed file into place. Dropped without `finish`, it leaves nothing behind.
pub struct FitsWriter {
    fits: Option<Fits>,
    target: Option<TempTarget>,
    path: PathBuf,
    header: Header,
    npix: usize,
    pixels: PixelType,
    data_hdu: c_int,
    rows: usize,
    last_time: Option<i64>,
    buf_i16: Vec<i16>,
    buf_i32: Vec<i32>,
    time_buf: Vec<i32>,
}

impl std::fmt::Debug for FitsWriter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("FitsWriter")
            .field("path", &self.path)
            .field("rows", &self.rows)
            .finish()
    }
}

impl Drop for FitsWriter {
    fn drop(&mut self) {
        // Close first, then the temporary file goes (TempTarget's drop).
        drop(self.fits.take());
        drop(self.target.take());
    }
}

/// `TIME` values as 1J.
fn times_to_i32(file: &Path, ext: &str, t: &[i64], out: &mut Vec<i32>) -> Result<(), IoError> {
    out.clear();
    for (i, &x) in t.iter().enumerate() {
        let v = i32::try_from(x).map_err(|_| {
            IoError::content(
                file,
                ext,
                Some("TIME"),
                format!("row {}: {x} µs does not fit in a 1J column", i + 1),
            )
        })?;
        out.push(v);
    }
    Ok(())
}

impl FitsWriter {
    /// Start writing an exposure to `path` (through a temporary file next to it). The primary
    /// header gets every keyword of `header` (HIERARCH for long names; `ESO FT POLA MODE` is
    /// added from the layout when missing), then `IMAGING_DETECTOR_FT`, `OI_WAVELENGTH`
    /// (EXTVER 20; 21 and 22 with the same channels in split polarization) and an empty
    /// `IMAGING_DATA_FT` are written. An existing `path` is an error unless `force`.
    pub fn create(
        path: &Path,
        header: &Header,
        layout: &Layout,
        pixels: PixelType,
        force: bool,
    ) -> Result<FitsWriter, IoError> {
        layout.validate().map_err(|m| {
            IoError::content(path, EXT_DETECTOR, None, format!("invalid layout: {m}"))
        })?;
        let mut header = header.clone();
        let mode = match layout.polarization {
            Polarization::Combined => "COMBINED",
            Polarization::Split => "SPLIT",
        };
        match header
            .string("ESO FT POLA MODE")
            .map(|s| s.trim().to_ascii_uppercase())
        {
            Some(m) if m != mode => {
                return Err(IoError::content(
                    path,
                    PRIMARY,
                    None,
                    format!("ESO FT POLA MODE = {m} contradicts the layout's {mode} polarization"),
                ))
            }
            Some(_) => {}
            None => header.set(
                "ESO FT POLA MODE",
                KeyValue::Str(mode.into()),
                "Fringe tracker polarization mode",
            ),
        }
        let target = TempTarget::new(path, force)?;
        let fits = Fits::create(target.tmp())
            .map_err(|s| file_err(path, format!("cannot create: {}", status_text(s))))?;
        let mut w = FitsWriter {
            fits: Some(fits),
            target: Some(target),
            path: path.to_path_buf(),
            header,
            npix: layout.npix(),
            pixels,
            data_hdu: 0,
            rows: 0,
            last_time: None,
            buf_i16: vec![],
            buf_i32: vec![],
            time_buf: vec![],
        };
        let fits = w.fits.as_ref().expect("open");
        fits.create_primary()
            .map_err(|s| IoError::content(path, PRIMARY, None, status_text(s)))?;
        write_keywords(fits, path, PRIMARY, &w.header.keywords, true)?;
        write_table_hdu(fits, path, &detector_table(layout))?;
        for t in wavelength_tables(layout) {
            write_table_hdu(fits, path, &t)?;
        }
        let tform = match pixels {
            PixelType::F32 => "E",
            PixelType::I16 => "I",
            PixelType::I32 => "J",
        };
        let cols = [
            ("TIME".to_string(), "1J".to_string(), "usec".to_string()),
            (
                "PIX".to_string(),
                format!("{}{tform}", layout.npix()),
                "ADU".to_string(),
            ),
        ];
        let e = |col: Option<&str>, s: c_int| IoError::content(path, EXT_DATA, col, status_text(s));
        fits.create_table(EXT_DATA, &cols).map_err(|s| e(None, s))?;
        fits.set_tdim(2, &[layout.sizex(), layout.sizey()])
            .map_err(|s| e(Some("PIX"), s))?;
        w.data_hdu = fits.current_hdu();
        Ok(w)
    }

    /// Number of frames written so far.
    pub fn frames_written(&self) -> usize {
        self.rows
    }

    /// Append frames to `IMAGING_DATA_FT`. TIME must increase and fit in 1J (µs); integer
    /// pixel types need finite values within their range.
    pub fn write_frames(&mut self, block: &FrameBlock) -> Result<(), IoError> {
        let path = self.path.clone();
        let n = block.len();
        if block.pix.len() != n * self.npix {
            return Err(IoError::content(
                &path,
                EXT_DATA,
                Some("PIX"),
                format!("{} pixels for {n} frames of {}", block.pix.len(), self.npix),
            ));
        }
        let mut prev = self.last_time;
        for (i, &t) in block.time_us.iter().enumerate() {
            if prev.is_some_and(|p| t <= p) {
                return Err(IoError::content(
                    &path,
                    EXT_DATA,
                    Some("TIME"),
                    format!(
                        "row {}: {t} µs is not after {} µs",
                        self.rows + i + 1,
                        prev.unwrap_or_default()
                    ),
                ));
            }
            prev = Some(t);
        }
        let mut time_buf = std::mem::take(&mut self.time_buf);
        times_to_i32(&path, EXT_DATA, &block.time_us, &mut time_buf)?;
        let Some(fits) = self.fits.as_ref() else {
            return Err(file_err(&path, "writer already closed"));
        };
        let bad_pix = |k: usize, x: f32, what: &str| {
            IoError::content(
                &path,
                EXT_DATA,
                Some("PIX"),
                format!(
                    "frame {}, pixel {}: {x} does not fit in {what}",
                    self.rows + k / self.npix + 1,
                    k % self.npix
                ),
            )
        };
        let e = |col: &str, s: c_int| IoError::content(&path, EXT_DATA, Some(col), status_text(s));
        fits.move_to(self.data_hdu).map_err(|s| e("TIME", s))?;
        fits.write_num::<i32>(1, self.rows, &time_buf)
            .map_err(|s| e("TIME", s))?;
        match self.pixels {
            PixelType::F32 => fits
                .write_num::<f32>(2, self.rows, &block.pix)
                .map_err(|s| e("PIX", s))?,
            PixelType::I16 => {
                self.buf_i16.clear();
                for (k, &x) in block.pix.iter().enumerate() {
                    let r = x.round();
                    if !(r.is_finite() && r >= i16::MIN as f32 && r <= i16::MAX as f32) {
                        return Err(bad_pix(k, x, "16-bit integer pixels (1I)"));
                    }
                    self.buf_i16.push(r as i16);
                }
                fits.write_num::<i16>(2, self.rows, &self.buf_i16)
                    .map_err(|s| e("PIX", s))?;
            }
            PixelType::I32 => {
                self.buf_i32.clear();
                for (k, &x) in block.pix.iter().enumerate() {
                    let r = (x as f64).round();
                    if !(r.is_finite() && r >= i32::MIN as f64 && r <= i32::MAX as f64) {
                        return Err(bad_pix(k, x, "32-bit integer pixels (1J)"));
                    }
                    self.buf_i32.push(r as i32);
                }
                fits.write_num::<i32>(2, self.rows, &self.buf_i32)
                    .map_err(|s| e("PIX", s))?;
            }
        }
        self.time_buf = time_buf;
        self.rows += n;
        self.last_time = prev;
        Ok(())
    }

    /// Write `OPDC` (the columns present), `ARRAY_GEOMETRY` (when the header has
    /// `ESO ISS CONF STATION1..4`) and `extra` tables, then move the file into place.
    pub fn finish(mut self, opdc: Option<&Opdc>, extra: &[Table]) -> Result<(), IoError> {
        let path = self.path.clone();
        let fits = self
            .fits
            .take()
            .ok_or_else(|| file_err(&path, "writer already closed"))?;
        if let Some(o) = opdc {
            write_table_hdu(&fits, &path, &opdc_table(&path, o)?)?;
        }
        if let Some(t) = array_geometry_table(&self.header) {
            write_table_hdu(&fits, &path, &t)?;
        }
        for t in extra {
            write_table_hdu(&fits, &path, t)?;
        }
        fits.close().map_err(|s| {
            file_err(
                &path,
                format!("cannot complete the file: {}", status_text(s)),
            )
        })?;
        let target = self
            .target
            .take()
            .ok_or_else(|| file_err(&path, "writer already closed"))?;
        target.commit()
    }
}

/// Write any recording (a night log's exposure, another FITS file) as an ESO-layout FITS
/// recording at `path`: its header, layout, frames streamed in blocks (memory does not grow
/// with the exposure) and OPDC table. Pixels are stored as `E` (the values of a night log are
/// float ADU: nothing is rounded). Returns the frames written; the file appears only complete.
///
/// # Errors
/// Reading the recording or writing the file; `path` exists and not `force`.
pub fn write_recording(
    rec: &mut dyn Recording,
    path: &Path,
    force: bool,
) -> Result<usize, IoError> {
    const BLOCK: usize = 1024;
    let header = rec.header().clone();
    let layout = rec.layout().clone();
    let mut w = FitsWriter::create(path, &header, &layout, PixelType::F32, force)?;
    let mut block = FrameBlock::default();
    let mut start = 0;
    loop {
        let n = rec.read_frames(start, BLOCK, &mut block)?;
        if n == 0 {
            break;
        }
        w.write_frames(&block)?;
        start += n;
    }
    let opdc = rec.opdc()?;
    w.finish(opdc.as_ref(), &[])?;
    Ok(start)
}

fn kw(name: &str, value: KeyValue, comment: &str) -> Keyword {
    Keyword {
        name: name.into(),
        value,
        comment: comment.into(),
    }
}

/// `IMAGING_DETECTOR_FT` of a layout (recordings and products share it).
pub fn detector_table(layout: &Layout) -> Table {
    let r = &layout.regions;
    let width = r.iter().map(|x| x.regname.len()).max().unwrap_or(0).max(6);
    let mut t = Table::new(EXT_DETECTOR)
        .with_column(Column::new(
            "REGION",
            "",
            ColumnData::I32 {
                values: r.iter().map(|x| x.region).collect(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "DETECTOR",
            "",
            ColumnData::I32 {
                values: r.iter().map(|x| x.detector).collect(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "PORTS",
            "",
            ColumnData::I32 {
                values: r.iter().flat_map(|x| x.ports).collect(),
                repeat: 2,
            },
        ))
        .with_column(Column::new(
            "CORRELATION",
            "",
            ColumnData::I32 {
                values: r.iter().map(|x| x.correlation).collect(),
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "REGNAME",
            "",
            ColumnData::Str {
                values: r.iter().map(|x| x.regname.clone()).collect(),
                width,
            },
        ))
        .with_column(Column::new(
            "CENTER",
            "",
            ColumnData::F64 {
                values: r.iter().flat_map(|x| x.center).collect(),
                repeat: 2,
            },
        ));
    t.keywords = vec![
        kw("MAXTEL", KeyValue::Int(4), "Number of telescopes"),
        kw(
            "NREGION",
            KeyValue::Int(r.len() as i64),
            "Number of regions",
        ),
        kw("NUM_DIM", KeyValue::Int(2), ""),
    ];
    t
}

/// The FT's `OI_WAVELENGTH` tables of a layout: EXTVER 20, or 21 and 22 in split polarization.
pub fn wavelength_tables(layout: &Layout) -> Vec<Table> {
    let versions: &[(i64, &str)] = match layout.polarization {
        Polarization::Combined => &[(20, "GRAVITY_FT")],
        Polarization::Split => &[(21, "GRAVITY_FT_P1"), (22, "GRAVITY_FT_P2")],
    };
    versions
        .iter()
        .map(|&(ver, ins)| {
            let mut t = Table::new(EXT_WAVE)
                .with_column(Column::new(
                    "EFF_WAVE",
                    "m",
                    ColumnData::F32 {
                        values: layout.wavelengths_m.iter().map(|&x| x as f32).collect(),
                        repeat: 1,
                    },
                ))
                .with_column(Column::new(
                    "EFF_BAND",
                    "m",
                    ColumnData::F32 {
                        values: layout.bandwidths_m.iter().map(|&x| x as f32).collect(),
                        repeat: 1,
                    },
                ));
            t.keywords = vec![
                kw("EXTVER", KeyValue::Int(ver), "FT channels"),
                kw("OI_REVN", KeyValue::Int(1), ""),
                kw("INSNAME", KeyValue::Str(ins.into()), ""),
                kw(
                    "NWAVE",
                    KeyValue::Int(layout.wavelengths_m.len() as i64),
                    "",
                ),
            ];
            t
        })
        .collect()
}

fn opdc_table(file: &Path, o: &Opdc) -> Result<Table, IoError> {
    let n = o.len();
    let mut time = Vec::new();
    times_to_i32(file, EXT_OPDC, &o.time_us, &mut time)?;
    let mut t = Table::new(EXT_OPDC).with_column(Column::new(
        "TIME",
        "usec",
        ColumnData::I32 {
            values: time,
            repeat: 1,
        },
    ));
    let check = |name: &str, len: usize| -> Result<(), IoError> {
        if len != n {
            return Err(IoError::content(
                file,
                EXT_OPDC,
                Some(name),
                format!("{len} rows, TIME has {n}"),
            ));
        }
        Ok(())
    };
    fn f32s<const N: usize>(v: &[[f32; N]]) -> ColumnData {
        ColumnData::F32 {
            values: v.iter().flatten().copied().collect(),
            repeat: N,
        }
    }
    fn f64s<const N: usize>(v: &[[f64; N]]) -> ColumnData {
        ColumnData::F64 {
            values: v.iter().flatten().copied().collect(),
            repeat: N,
        }
    }
    let ints = |v: &[i32]| ColumnData::I32 {
        values: v.to_vec(),
        repeat: 1,
    };
    // Column order of DESIGN.md §7, then the simulator's double-precision columns.
    let cols = [
        ("STATE", "", o.state.as_ref().map(|v| (v.len(), ints(v)))),
        ("OPD", "rad", o.opd.as_ref().map(|v| (v.len(), f32s(v)))),
        (
            "PIEZO_DL_OFFSET",
            "V",
            o.piezo_dl_offset.as_ref().map(|v| (v.len(), f32s(v))),
        ),
        (
            "VLTI_DL_OFFSET",
            "m",
            o.vlti_dl_offset.as_ref().map(|v| (v.len(), f32s(v))),
        ),
        (
            "KALMAN_OPD",
            "rad",
            o.kalman_opd.as_ref().map(|v| (v.len(), f32s(v))),
        ),
        (
            "KALMAN_PIEZO",
            "rad",
            o.kalman_piezo.as_ref().map(|v| (v.len(), f32s(v))),
        ),
        ("STEPS", "", o.steps.as_ref().map(|v| (v.len(), ints(v)))),
        (
            "BASELINE_STATE",
            "",
            o.baseline_state.as_ref().map(|v| (v.len(), ints(v))),
        ),
        (
            "SIM_U_PIEZO",
            "rad",
            o.sim_u_piezo.as_ref().map(|v| (v.len(), f64s(v))),
        ),
        ("SIM_DL", "m", o.sim_dl.as_ref().map(|v| (v.len(), f64s(v)))),
    ];
    for (name, unit, col) in cols {
        if let Some((len, data)) = col {
            check(name, len)?;
            t.columns.push(Column::new(name, unit, data));
        }
    }
    Ok(t)
}

/// `ARRAY_GEOMETRY` from `ESO ISS CONF STATION1..4` (and `T{n}NAME` when present): one row per
/// telescope, `TEL_NAME`, `STA_NAME`, `STA_INDEX`, `DIAMETER` (8 m for UTs, 1.8 m for ATs as in
/// DESIGN.md §10, NaN when the telescope is not named), and `STAXYZ` ([W, S, U], m) when the
/// header has every `ESO ISS CONF T{n}X/Y/Z`.
fn array_geometry_table(h: &Header) -> Option<Table> {
    let stations: Vec<String> = (1..=4)
        .map(|n| {
            h.string(&format!("ESO ISS CONF STATION{n}"))
                .map(|s| s.trim().to_string())
        })
        .collect::<Option<_>>()?;
    let tels: Vec<String> = (1..=4)
        .map(|n| {
            h.string(&format!("ESO ISS CONF T{n}NAME"))
                .map(|s| s.trim().to_string())
                .unwrap_or_else(|| format!("T{n}"))
        })
        .collect();
    let diam: Vec<f32> = tels
        .iter()
        .map(|t| {
            let u = t.to_ascii_uppercase();
            if u.starts_with("UT") {
                8.0
            } else if u.starts_with("AT") {
                1.8
            } else {
                f32::NAN
            }
        })
        .collect();
    let width = stations
        .iter()
        .chain(&tels)
        .map(String::len)
        .max()
        .unwrap_or(0)
        .max(16);
    if stations.iter().chain(&tels).any(|s| !printable_ascii(s)) {
        return None;
    }
    let mut t = Table::new(EXT_ARRAY)
        .with_column(Column::new(
            "TEL_NAME",
            "",
            ColumnData::Str {
                values: tels,
                width,
            },
        ))
        .with_column(Column::new(
            "STA_NAME",
            "",
            ColumnData::Str {
                values: stations,
                width,
            },
        ))
        .with_column(Column::new(
            "STA_INDEX",
            "",
            ColumnData::I32 {
                values: vec![1, 2, 3, 4],
                repeat: 1,
            },
        ))
        .with_column(Column::new(
            "DIAMETER",
            "m",
            ColumnData::F32 {
                values: diam,
                repeat: 1,
            },
        ));
    // STAXYZ in ESO's [West, South, Up] frame, as `ESO ISS CONF T{n}X/Y/Z` give it; absent
    // (not zero) when a coordinate is unknown, so that no reader takes 0 for a position.
    let staxyz: Option<Vec<f64>> = (1..=4)
        .flat_map(|n| ["X", "Y", "Z"].map(move |a| format!("ESO ISS CONF T{n}{a}")))
        .map(|k| h.float(&k).filter(|v| v.is_finite()))
        .collect();
    if let Some(values) = staxyz {
        t = t.with_column(Column::new(
            "STAXYZ",
            "m",
            ColumnData::F64 { values, repeat: 3 },
        ));
    }
    t.keywords = vec![kw("ARRNAME", KeyValue::Str("VLTI".into()), "Array name")];
    Some(t)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn continuation_cards_stay_a_card_long() {
        // A CONTINUE card of bytes that are not UTF-8 (found by fuzzing): the text would be
        // 10 + 70·3 bytes long; cfitsio's buffers hold a card.
        let mut card: Vec<c_char> = b"CONTINUE  '".iter().map(|&b| b as c_char).collect();
        card.extend(std::iter::repeat_n(0xFFu8 as c_char, 69));
        card.push(0);
        let fake = continuation_card(&card);
        assert!(fake.len() <= FLEN_CARD, "{}", fake.len());
        assert_eq!(fake.last(), Some(&0));
        assert_eq!(&fake[..11], b"CONTVAL = '".map(|b| b as c_char).as_slice());
        // A valid continuation is kept whole.
        let ok: Vec<c_char> = b"CONTINUE  'more text&' / comment\0"
            .iter()
            .map(|&b| b as c_char)
            .collect();
        let text: Vec<u8> = continuation_card(&ok).iter().map(|&c| c as u8).collect();
        assert_eq!(text, b"CONTVAL = 'more text&' / comment\0");
        // And a card longer than a card (no NUL within 80 bytes) is cut for card_value.
        let mut long: Vec<c_char> = b"KEY     = 'x' / ".iter().map(|&b| b as c_char).collect();
        long.extend(std::iter::repeat_n(b'a' as c_char, 150));
        long.push(0);
        let (v, c) = card_value(&mut long).unwrap();
        assert_eq!(v, "'x'");
        assert!(c.len() < FLEN_CARD && c.starts_with('a'), "{c}");
    }

    #[test]
    fn reals_are_written_exactly_and_read_back() {
        for x in [
            0.0011,
            1e-5,
            6.02e23,
            -0.5,
            100.0,
            0.00085,
            f64::MIN_POSITIVE,
            1.0 / 3.0,
        ] {
            let s = format_real(x);
            assert!(s.contains('.') && !s.contains('e'), "{s}");
            assert_eq!(parse_value(&s), KeyValue::Float(x), "{s}");
        }
        assert_eq!(parse_value("1.5D-3"), KeyValue::Float(1.5e-3));
        assert_eq!(parse_value("'it''s  '"), KeyValue::Str("it's".into()));
        assert_eq!(parse_value("T"), KeyValue::Bool(true));
        assert_eq!(parse_value("-42"), KeyValue::Int(-42));
    }

    #[test]
    fn structural_names_and_hierarch() {
        assert!(is_structural("NAXIS2", true));
        assert!(is_structural("TFORM12", false));
        assert!(!is_structural("TDIM2", false));
        assert!(!is_structural("TFORMAT", false));
        assert_eq!(fits_key_name("DATE-OBS"), "DATE-OBS");
        assert_eq!(fits_key_name("ESO DPR TYPE"), "HIERARCH ESO DPR TYPE");
        assert_eq!(fits_key_name("LONGNAME9"), "HIERARCH LONGNAME9");
        assert_eq!(parse_tdim("(24, 5)"), Some(vec![24, 5]));
    }
}
