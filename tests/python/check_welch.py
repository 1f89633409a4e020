#!/usr/bin/env python3
"""Independent check of gravity-ft's Welch PSD against scipy.signal.welch (DESIGN.md §5 "PSD").

    check_welch.py CASES.json

CASES.json (written by the Rust tests tests/it/ar_psd.rs and tests/it/psd_stream.rs) holds a
list of cases, each with the series "x", the sampling rate "fs", the segment length "nperseg" and
the Rust result ("frequency_hz", "density"). For every case scipy.signal.welch(x, fs,
window='hann', nperseg, noverlap=nperseg//2, detrend='constant', scaling='density',
return_onesided=True, average='mean') is computed and compared element by element to 1e-9
relative.

A case with "skip_nonfinite": true (the streaming estimator's rule; null samples in "x" stand for
NaN) is compared instead with the mean of scipy.signal.welch over each segment (one every
nperseg - nperseg//2 samples, as many as fit) that holds no non-finite sample: one segment is one
periodogram. Prints one line per case with the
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


def welch(x, fs, nperseg):
    """scipy.signal.welch with gravity-ft's conventions."""
    with warnings.catch_warnings():
        # scipy warns when nperseg > len(x) and shortens the segment: the case tests that.
        warnings.simplefilter("ignore", UserWarning)
        return signal.welch(
            x,
            fs=fs,
            window="hann",
            nperseg=nperseg,
            noverlap=min(nperseg, len(x)) // 2,
            detrend="constant",
            scaling="density",
            return_onesided=True,
            average="mean",
        )


def main():
    with open(sys.argv[1]) as fh:
        cases = json.load(fh)["cases"]
    failures = []
    for i, c in enumerate(cases):
        x = np.asarray([np.nan if v is None else v for v in c["x"]], dtype=float)
        nperseg = int(c["nperseg"])
        fs = float(c["fs"])
        if c.get("skip_nonfinite"):
            step = nperseg - nperseg // 2
            nseg = (len(x) - nperseg // 2) // step
            kept = [welch(x[s * step:s * step + nperseg], fs, nperseg) for s in range(nseg)
                    if np.all(np.isfinite(x[s * step:s * step + nperseg]))]
            if not kept:
                failures.append(f"case {i}: no segment free of non-finite samples")
                continue
            f = kept[0][0]
            p = np.mean([k[1] for k in kept], axis=0)
            print(f"case {i}: {nseg - len(kept)} of {nseg} segments skipped (non-finite samples)")
        else:
            f, p = welch(x, fs, nperseg)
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
