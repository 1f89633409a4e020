#!/usr/bin/env python3
"""Independent check of gravity-ft's Welch PSD against scipy.signal.welch (DESIGN.md §5 "PSD").

    check_welch.py CASES.json

CASES.json (written by the Rust test tests/it/ar_psd.rs) holds a list of cases, each with the
series "x", the sampling rate "fs", the segment length "nperseg" and the Rust result
("frequency_hz", "density"). For every case scipy.signal.welch(x, fs, window='hann', nperseg,
noverlap=nperseg//2, detrend='constant', scaling='density', return_onesided=True, average='mean')
is computed and compared element by element to 1e-9 relative. Prints one line per case with the
largest relative difference, then "OK"; exit 1 on a mismatch, 2 if numpy/scipy cannot be used.
"""
import json
import sys
import warnings

try:
    import numpy as np
    from scipy import signal
except ImportError as e:  # pragma: no cover
    print(f"cannot import numpy/scipy: {e}", file=sys.stderr)
    sys.exit(2)

REL = 1e-9


def max_rel(a, b):
    a = np.asarray(a, dtype=float)
    b = np.asarray(b, dtype=float)
    den = np.maximum(np.abs(a), np.abs(b))
    diff = np.abs(a - b)
    rel = np.where(den > 0, diff / np.where(den > 0, den, 1.0), 0.0)
    return float(rel.max()) if rel.size else 0.0


def main():
    with open(sys.argv[1]) as fh:
        cases = json.load(fh)["cases"]
    failures = []
    for i, c in enumerate(cases):
        x = np.asarray(c["x"], dtype=float)
        nperseg = int(c["nperseg"])
        with warnings.catch_warnings():
            # scipy warns when nperseg > len(x) and shortens the segment: the case tests that.
            warnings.simplefilter("ignore", UserWarning)
            f, p = signal.welch(
                x,
                fs=float(c["fs"]),
                window="hann",
                nperseg=nperseg,
                noverlap=min(nperseg, len(x)) // 2,
                detrend="constant",
                scaling="density",
                return_onesided=True,
                average="mean",
            )
        rf = np.asarray(c["frequency_hz"], dtype=float)
        rp = np.asarray(c["density"], dtype=float)
        if f.shape != rf.shape or p.shape != rp.shape:
            failures.append(f"case {i}: shapes scipy {f.shape}/{p.shape} vs rust {rf.shape}/{rp.shape}")
            continue
        ef, ep = max_rel(f, rf), max_rel(p, rp)
        print(f"case {i}: n={len(x)} fs={c['fs']} nperseg={nperseg} bins={len(f)} "
              f"max rel diff frequency {ef:.3e} density {ep:.3e}")
        if ef > REL or ep > REL:
            failures.append(f"case {i}: relative difference {max(ef, ep):.3e} > {REL}")
    if failures:
        for m in failures:
            print("MISMATCH", m)
        sys.exit(1)
    print("OK")


if __name__ == "__main__":
    main()
