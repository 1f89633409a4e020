#!/usr/bin/env python3
"""Check a gravity-ft night log (MCAP, DESIGN.md section 7) with generic readers only.

Usage:
    check_mcap.py NIGHT.mcap [--expect EXPECT.tsv] [--quiet]

Only the PyPI packages `mcap`, `mcap-protobuf-support` and `protobuf` are used: every message is
decoded through the schema embedded in the file (a serialized FileDescriptorSet), nothing from
gravity-ft. Checks:

- the four channels /ft/frames, /ft/opdc, /ft/exposure, /ft/events exist, protobuf-encoded,
  with protobuf schemas named gravity_ft.nightlog.*; the file has chunk indexes and statistics;
- every message decodes, with no unknown field at any depth (the embedded descriptor matches
  what the writer encoded), publish time = log time;
- frames: the exposure exists, len(PIX) = sizex * sizey of the exposure, log time =
  start_ns + 1000 * TIME; OPDC rows: the same columns in every row of an exposure, vector
  columns of width 6 or 4; exposure messages: sizes consistent with nx, wavelengths, regions;
- the per-channel counts equal the summary statistics, one EXPOSURE_START/END per exposure;
- seeking: a time window in the middle of each exposure read through the index gives the frames
  the full pass counted in that window.

With --expect, the file holds `key<TAB>value` lines (as printed by this script) that must match
what was decoded (numbers to a relative 1e-9). Prints the decoded values, then `OK` or the list
of problems; exit status 0 when everything holds, 1 on a mismatch, 2 when the packages or the
file cannot be used.
"""

import argparse
import json
import math
import sys
from collections import Counter, defaultdict

try:
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory
except ImportError as e:  # pragma: no cover
    print(f"check_mcap.py: {e}; pip install mcap mcap-protobuf-support protobuf", file=sys.stderr)
    sys.exit(2)

PACKAGE = "gravity_ft.nightlog"
TOPICS = {
    "/ft/frames": f"{PACKAGE}.Frame",
    "/ft/opdc": f"{PACKAGE}.OpdcRow",
    "/ft/exposure": f"{PACKAGE}.Exposure",
    "/ft/events": f"{PACKAGE}.Event",
}
# OPDC columns in the order of gravity-ft's Opdc::columns_present: (field, column, width or None
# for an optional scalar).
OPDC_COLUMNS = [
    ("state", "STATE", None),
    ("opd", "OPD", 6),
    ("piezo_dl_offset", "PIEZO_DL_OFFSET", 4),
    ("vlti_dl_offset", "VLTI_DL_OFFSET", 4),
    ("kalman_opd", "KALMAN_OPD", 6),
    ("kalman_piezo", "KALMAN_PIEZO", 4),
    ("steps", "STEPS", None),
    ("baseline_state", "BASELINE_STATE", None),
    ("sim_u_piezo", "SIM_U_PIEZO", 4),
    ("sim_dl", "SIM_DL", 4),
]
POLARIZATIONS = {1: 1, 2: 2}  # POLARIZATION_COMBINED, POLARIZATION_SPLIT -> npol


def unknown_fields(msg):
    """Number of unknown fields in msg and its sub-messages."""
    try:
        from google.protobuf.unknown_fields import UnknownFieldSet

        n = len(UnknownFieldSet(msg))
    except ImportError:  # protobuf < 4.22
        n = len(msg.UnknownFields())
    for field, value in msg.ListFields():
        if field.message_type is None:
            continue
        repeated = getattr(field, "is_repeated", None)
        if repeated is None:
            repeated = field.label == field.LABEL_REPEATED
        for v in value if repeated else [value]:
            n += unknown_fields(v)
    return n


def keyword_value(k):
    which = k.WhichOneof("value")
    if which is None:
        return None
    v = getattr(k, which)
    if which == "bool_value":
        return "true" if v else "false"
    if which == "int_value":
        return str(v)
    if which == "float_value":
        return repr(v)
    return json.dumps(v)


def iter_window(reader, topic, lo, hi):
    try:
        return reader.iter_messages(topics=[topic], starting_at=lo, ending_before=hi)
    except TypeError:  # older mcap
        return reader.iter_messages(topics=[topic], start_time=lo, end_time=hi)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("night", help="night log (.mcap)")
    ap.add_argument("--expect", help="key<TAB>value lines to compare with")
    ap.add_argument("--quiet", action="store_true", help="print only the verdict")
    args = ap.parse_args()

    problems = []

    def fail(msg):
        if len(problems) < 50:
            problems.append(msg)
        elif len(problems) == 50:
            problems.append("... (more problems not shown)")

    try:
        stream = open(args.night, "rb")
    except OSError as e:
        print(f"check_mcap.py: {e}", file=sys.stderr)
        return 2
    with stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        try:
            summary = reader.get_summary()
        except Exception as e:  # a truncated file
            print(f"check_mcap.py: {args.night}: no readable summary: {e}", file=sys.stderr)
            return 2
        if summary is None:
            print(f"check_mcap.py: {args.night}: no summary section", file=sys.stderr)
            return 2

        # Channels and schemas.
        by_topic = {}
        for ch in summary.channels.values():
            by_topic[ch.topic] = ch
        for topic, schema_name in TOPICS.items():
            ch = by_topic.get(topic)
            if ch is None:
                fail(f"{topic}: channel missing")
                continue
            schema = summary.schemas.get(ch.schema_id)
            if ch.message_encoding != "protobuf":
                fail(f"{topic}: message encoding {ch.message_encoding!r}")
            if schema is None or schema.encoding != "protobuf" or schema.name != schema_name:
                fail(f"{topic}: schema {schema and (schema.name, schema.encoding)!r}, expected {schema_name}")
        if not summary.chunk_indexes:
            fail("no chunk index (readers cannot seek)")
        compressions = sorted({c.compression for c in summary.chunk_indexes})
        stats = summary.statistics
        if stats is None:
            fail("no statistics record")
        if problems:
            return report(args, {}, problems)

        # Pass 1, through the index: exposures and events only.
        bounds = {}
        for _, channel, message, ev in reader.iter_decoded_messages(topics=["/ft/events"]):
            if ev.HasField("exposure"):
                lo, hi = bounds.get(ev.exposure, (None, None))
                if ev.kind == "EXPOSURE_START":
                    lo = message.log_time
                if ev.kind == "EXPOSURE_END":
                    hi = message.log_time
                bounds[ev.exposure] = (lo, hi)
        windows = {}
        for i, (lo, hi) in bounds.items():
            if lo is not None and hi is not None and hi > lo:
                windows[i] = (lo + (hi - lo) // 3, lo + 2 * (hi - lo) // 3)

        # Pass 2: every message, in file order.
        counts = Counter()
        exposures = {}
        acc = defaultdict(
            lambda: {
                "frames": 0,
                "opdc": 0,
                "pix_sum": 0.0,
                "pix_nan": 0,
                "opd_sum": 0.0,
                "first_time_us": None,
                "last_time_us": None,
                "opdc_columns": None,
                "in_window": 0,
            }
        )
        events = Counter()
        n_events = 0
        for _, channel, message, m in reader.iter_decoded_messages(log_time_order=False):
            topic = channel.topic
            counts[topic] += 1
            if message.publish_time != message.log_time:
                fail(f"{topic}: publish time {message.publish_time} != log time {message.log_time}")
            if unknown_fields(m):
                fail(f"{topic}: message with unknown fields: the embedded schema does not match")
            if topic == "/ft/exposure":
                if m.index in exposures:
                    fail(f"/ft/exposure: index {m.index} twice")
                npol = POLARIZATIONS.get(m.polarization)
                if npol is None:
                    fail(f"/ft/exposure {m.index}: polarization {m.polarization}")
                    npol = 1
                if m.sizex != 24 * m.nx or m.sizey != len(m.wavelengths_m) * npol:
                    fail(f"/ft/exposure {m.index}: size {m.sizex}x{m.sizey} vs nx {m.nx}, "
                         f"{len(m.wavelengths_m)} channels, {npol} polarizations")
                if len(m.regions) != 24 * npol or len(m.bandwidths_m) != len(m.wavelengths_m):
                    fail(f"/ft/exposure {m.index}: {len(m.regions)} regions, "
                         f"{len(m.bandwidths_m)} bandwidths")
                for r in m.regions:
                    if len(r.ports) != 2 or len(r.center) != 2:
                        fail(f"/ft/exposure {m.index}: region {r.region}: PORTS/CENTER sizes")
                for k in m.keywords:
                    if k.WhichOneof("value") is None:
                        fail(f"/ft/exposure {m.index}: keyword {k.name!r} without value")
                if message.log_time != m.start_ns:
                    fail(f"/ft/exposure {m.index}: log time {message.log_time} != start_ns {m.start_ns}")
                exposures[m.index] = m
                acc[m.index]
            elif topic in ("/ft/frames", "/ft/opdc"):
                e = exposures.get(m.exposure)
                if e is None:
                    fail(f"{topic}: message of exposure {m.exposure} before its exposure message")
                    continue
                a = acc[m.exposure]
                if message.log_time != e.start_ns + 1000 * m.time_us:
                    fail(f"{topic}: log time {message.log_time} != start_ns + 1000 TIME "
                         f"({e.start_ns} + 1000 * {m.time_us})")
                if topic == "/ft/frames":
                    a["frames"] += 1
                    if len(m.pix) != e.sizex * e.sizey:
                        fail(f"/ft/frames exposure {m.exposure}: {len(m.pix)} pixels, "
                             f"{e.sizex}x{e.sizey} expected")
                    s = 0.0
                    for x in m.pix:
                        if math.isfinite(x):
                            s += x
                        else:
                            a["pix_nan"] += 1
                    a["pix_sum"] += s
                    if a["first_time_us"] is None:
                        a["first_time_us"] = m.time_us
                    a["last_time_us"] = m.time_us
                    w = windows.get(m.exposure)
                    if w and w[0] <= message.log_time < w[1]:
                        a["in_window"] += 1
                else:
                    a["opdc"] += 1
                    cols = ["TIME"]
                    for field, name, width in OPDC_COLUMNS:
                        if width is None:
                            present = m.HasField(field)
                        else:
                            n = len(getattr(m, field))
                            present = n > 0
                            if present and n != width:
                                fail(f"/ft/opdc exposure {m.exposure}: {name} has {n} values")
                        if present:
                            cols.append(name)
                    cols = ",".join(cols)
                    if a["opdc_columns"] is None:
                        a["opdc_columns"] = cols
                    elif a["opdc_columns"] != cols:
                        fail(f"/ft/opdc exposure {m.exposure}: columns {cols} after {a['opdc_columns']}")
                    a["opd_sum"] += sum(m.opd)
            elif topic == "/ft/events":
                n_events += 1
                events[m.kind] += 1
                if m.HasField("exposure") and m.exposure not in exposures:
                    fail(f"/ft/events: event of unknown exposure {m.exposure}")
                if m.time_ns != message.log_time:
                    fail(f"/ft/events: time_ns {m.time_ns} != log time {message.log_time}")

        for topic in TOPICS:
            expected = stats.channel_message_counts.get(by_topic[topic].id, 0)
            if counts[topic] != expected:
                fail(f"{topic}: decoded {counts[topic]} messages, the statistics say {expected}")
        for kind in ("EXPOSURE_START", "EXPOSURE_END"):
            if events[kind] != len(exposures):
                fail(f"/ft/events: {events[kind]} {kind} for {len(exposures)} exposures")

        # Pass 3, through the index: the frames of a window in the middle of each exposure.
        for i, (lo, hi) in sorted(windows.items()):
            n = sum(1 for _ in iter_window(reader, "/ft/frames", lo, hi))
            # Frames of other exposures cannot be in the window: exposures do not overlap here.
            if n != acc[i]["in_window"]:
                fail(f"seek: {n} frames in [{lo}, {hi}) through the index, {acc[i]['in_window']} counted")

        observed = {"exposures": str(len(exposures)), "events": str(n_events)}
        for i in sorted(exposures):
            e, a = exposures[i], acc[i]
            pre = f"exposure.{i}."
            observed.update({
                pre + "dpr_type": e.dpr_type,
                pre + "start_ns": str(e.start_ns),
                pre + "frames": str(a["frames"]),
                pre + "opdc": str(a["opdc"]),
                pre + "npix": str(e.sizex * e.sizey),
                pre + "nx": str(e.nx),
                pre + "regions": str(len(e.regions)),
                pre + "keywords": str(len(e.keywords)),
                pre + "first_time_us": str(a["first_time_us"]),
                pre + "last_time_us": str(a["last_time_us"]),
                pre + "pix_sum": repr(a["pix_sum"]),
                pre + "pix_nan": str(a["pix_nan"]),
                pre + "opd_sum": repr(a["opd_sum"]),
                pre + "opdc_columns": a["opdc_columns"] or "",
                pre + "wavelength0": repr(e.wavelengths_m[0]) if e.wavelengths_m else "",
                pre + "regname0": e.regions[0].regname if e.regions else "",
            })
            for k in e.keywords:
                observed[pre + "keyword." + k.name] = keyword_value(k)
        if not args.quiet:
            print(f"# {args.night}: chunks {len(summary.chunk_indexes)} ({','.join(compressions)}), "
                  f"messages {dict(counts)}, events {dict(events)}, seek windows {len(windows)}")

    if args.expect:
        compare(args.expect, observed, fail)
    return report(args, observed, problems)


def same(expected, got):
    if expected == got:
        return True
    if got is None:
        return False
    try:
        a, b = int(expected), int(got)
        return a == b
    except ValueError:
        pass
    try:
        a, b = float(expected), float(got)
    except ValueError:
        return False
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return abs(a - b) <= 1e-9 * max(abs(a), abs(b)) + 1e-300


def compare(path, observed, fail):
    with open(path, encoding="utf-8") as f:
        for n, line in enumerate(f, 1):
            line = line.rstrip("\n")
            if not line or line.startswith("#"):
                continue
            key, sep, value = line.partition("\t")
            if not sep:
                fail(f"{path}:{n}: not key<TAB>value")
                continue
            got = observed.get(key)
            if not same(value, got):
                fail(f"{key}: expected {value}, decoded {got}")


def report(args, observed, problems):
    if not args.quiet:
        for k, v in observed.items():
            print(f"{k}\t{v}")
    if problems:
        print(f"FAILED: {args.night}: {len(problems)} problem(s)")
        for p in problems:
            print(f"  - {p}")
        return 1
    print(f"OK: {args.night}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
