//! What the CLI's test crates share: walking an output tree, comparing two runs' products
//! without their provenance.

use std::path::{Path, PathBuf};

/// The same products' `ESO PRO CATG`, as `CALn CATG` names them in a product's header.
pub const PRODUCT_CATGS: [&str; 3] = ["P2VM", "PIEZO_FIT", "AR_FIT"];

/// A FITS file without the cards that differ from one run on the same inputs to the next
/// (DESIGN.md §11 "Products"): `DATE` (when it was written), `GRAVITY-FT CMDLINE` (the command
/// line) and `GRAVITY-FT CALn BLAKE3` of the inputs that are products of the run
/// ([`PRODUCT_CATGS`]), with their `CONTINUE` cards; they are removed, not blanked, since the
/// command line's length changes the number of cards. Everything else — every other card, in
/// order, and every data unit — is kept byte for byte.
// Each test crate compiles this module and uses one of the two comparisons.
#[allow(dead_code)]
pub fn fits_without_provenance(bytes: &[u8]) -> Vec<u8> {
    fits_without_provenance_and(bytes, &|_| false)
}

/// [`fits_without_provenance`], and without the cards for which `also(card)` holds (e.g. the
/// `ESO PRO REC1 PARAMn VALUE` of a parameter two runs were given differently on purpose).
#[allow(dead_code)]
pub fn fits_without_provenance_and(bytes: &[u8], also: &dyn Fn(&str) -> bool) -> Vec<u8> {
    const BLOCK: usize = 2880;
    let int = |card: &[u8]| -> usize {
        std::str::from_utf8(&card[10..30])
            .unwrap()
            .trim()
            .parse::<i64>()
            .unwrap()
            .unsigned_abs() as usize
    };
    let mut out = vec![];
    let mut pos = 0;
    while pos < bytes.len() {
        let (mut bitpix, mut naxis, mut pcount, mut gcount) = (8, vec![], 0, 1);
        let mut skipping = false;
        let mut product_cals: Vec<String> = vec![];
        loop {
            let card = &bytes[pos..pos + 80];
            pos += 80;
            if card.starts_with(b"END") && card[3..].iter().all(|&c| c == b' ') {
                out.extend_from_slice(card);
                break;
            }
            let text = String::from_utf8_lossy(card).into_owned();
            if skipping && text.starts_with("CONTINUE") {
                continue;
            }
            skipping = false;
            if let Some(rest) = text.strip_prefix("HIERARCH ESO PRO REC1 CAL") {
                let (n, tail) = rest.split_once(' ').unwrap();
                if tail.starts_with("CATG")
                    && PRODUCT_CATGS.iter().any(|c| {
                        tail.contains(&format!("'{c}'")) || tail.contains(&format!("'{c} "))
                    })
                {
                    product_cals.push(n.to_string());
                }
            }
            let product_digest = text
                .strip_prefix("HIERARCH GRAVITY-FT CAL")
                .and_then(|r| r.split_once(" BLAKE3"))
                .is_some_and(|(n, _)| product_cals.iter().any(|c| c == n));
            if text.starts_with("DATE    =")
                || text.starts_with("HIERARCH GRAVITY-FT CMDLINE")
                || product_digest
                || also(&text)
            {
                skipping = true;
                continue;
            }
            let key = std::str::from_utf8(&card[..8]).unwrap().trim_end();
            match key {
                "BITPIX" => bitpix = int(card),
                "NAXIS" => naxis = vec![0; int(card)],
                "PCOUNT" => pcount = int(card),
                "GCOUNT" => gcount = int(card),
                k if k.starts_with("NAXIS") => {
                    let n: usize = k[5..].parse().unwrap();
                    naxis[n - 1] = int(card);
                }
                _ => {}
            }
            out.extend_from_slice(card);
        }
        pos = pos.div_ceil(BLOCK) * BLOCK;
        let data = if naxis.is_empty() {
            0
        } else {
            bitpix / 8 * gcount * (pcount + naxis.iter().product::<usize>())
        };
        out.extend_from_slice(&bytes[pos..pos + data]);
        pos += data.div_ceil(BLOCK) * BLOCK;
    }
    out
}

/// Every file under `dir` (the locks left out), relative.
pub fn files(dir: &Path) -> Vec<PathBuf> {
    let mut out = vec![];
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.file_name().unwrap() == ".locks" {
                continue;
            }
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push(p.strip_prefix(dir).unwrap().to_path_buf());
            }
        }
    }
    out.sort();
    out
}
