"""Reads a mesopic clip with the official MCAP Python reader (PyPI `mcap`) and prints one JSON
object: messages per topic, and raw frame number N decoded by the layout documented in
platform/README.md (fixed CDR header, little-endian u16 samples, CFA string last).

Usage: python3 read_clip.py CLIP.mcap N OUT.u16
The decoded samples of frame N are written to OUT.u16 (little-endian u16) for comparison.
"""
import json
import struct
import sys

try:
    from mcap.reader import make_reader
except ImportError:
    print("MISSING_MCAP_MODULE: python3 cannot import the `mcap` module; "
          "install it with `pip install mcap` (PyPI)", file=sys.stderr)
    sys.exit(3)


def decode_raw(data):
    if data[:4] != b"\x00\x01\x00\x00":
        raise ValueError("not little-endian plain CDR")
    (seq, ts, exposure, gain, width, height, black, white, bit_depth, bracket_index,
     bracket_count, _flags, count) = struct.unpack_from("<QQddIIHHBBBBI", data, 4)
    assert count == width * height
    samples = data[56:56 + 2 * count]
    # The CFA string's u32 length is 4-aligned relative to the end of the CDR header.
    at = 4 + ((56 + 2 * count - 4 + 3) // 4) * 4
    (slen,) = struct.unpack_from("<I", data, at)
    cfa = data[at + 4:at + 4 + slen - 1].decode("ascii")
    return {
        "sequence": seq, "timestamp_ns": ts, "exposure_s": exposure, "analogue_gain": gain,
        "width": width, "height": height, "black_level": black, "white_level": white,
        "bit_depth": bit_depth, "bracket_index": bracket_index, "bracket_count": bracket_count,
        "cfa": cfa,
    }, samples


def main():
    path, want, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
    counts = {}
    frame = None
    raw_index = 0
    schemas = {}
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        for schema, channel, message in reader.iter_messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            schemas[channel.topic] = [schema.name if schema else None,
                                      schema.encoding if schema else None,
                                      channel.message_encoding]
            if channel.topic == "/mesopic/raw":
                if raw_index == want:
                    frame, samples = decode_raw(message.data)
                    frame["log_time"] = message.log_time
                    with open(out, "wb") as o:
                        o.write(samples)
                raw_index += 1
    stats = summary.statistics.message_count if summary and summary.statistics else None
    print(json.dumps({"counts": counts, "frame": frame, "schemas": schemas,
                      "statistics_message_count": stats}))


main()
