#!/usr/bin/env python3
"""Writes the seed corpora fuzz/corpus/<target>/ from the golden blocks of protocol/SPEC.md.

Run from anywhere: python3 fuzz/make_seeds.py. Deterministic: the same SPEC.md gives the same
files. Seeds are small (a few hundred bytes each); libFuzzer grows its working corpus elsewhere
(fuzz/corpus-work/, not committed)."""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parent
SPEC = (ROOT.parent / "protocol" / "SPEC.md").read_text()
BLOCKS = dict(re.findall(r"```golden (\S+)\n(.*?)```", SPEC, re.S))


def hex_bytes(name):
    return bytes(int(t, 16) for t in BLOCKS[name].split())


def can_frames(name):
    """candump lines -> (id, data) pairs."""
    frames = []
    for line in BLOCKS[name].strip().splitlines():
        tokens = line.split()
        frames.append((int(tokens[0], 16), bytes(int(t, 16) for t in tokens[2:])))
    return frames


def can_input(frames, dt=1):
    """The can_reassembly target's input format: [id_lo, id_hi|flags, dt, len, data...]."""
    out = bytearray()
    for can_id, data in frames:
        out += bytes([can_id & 0xFF, (can_id >> 8) & 0x07, dt, len(data)]) + data
    return bytes(out)


def write(target, name, data):
    folder = ROOT / "corpus" / target
    folder.mkdir(parents=True, exist_ok=True)
    (folder / name).write_bytes(data)


def main():
    link = sorted(n for n in BLOCKS if n.startswith("link.") and not n.endswith(".payload"))
    for name in link:
        write("link_frame", name, hex_bytes(name))
    # A stream: garbage, a flush delimiter, then every frame back to back.
    write("link_frame", "stream", b"\x13\x37\x00" + b"".join(hex_bytes(n) for n in link))

    for name in sorted(n for n in BLOCKS if n.startswith("jaco.")):
        write("actuator_parse", name, hex_bytes(name))
    serial = sorted(n for n in BLOCKS if n.startswith("serial."))
    for name in serial:
        write("actuator_parse", name, hex_bytes(name))
    write("actuator_parse", "serial.stream", b"\x55\xaa\x00" + b"".join(hex_bytes(n) for n in serial))

    can = sorted(n for n in BLOCKS if n.startswith("can."))
    for name in can:
        write("can_reassembly", name, can_input(can_frames(name)))
    # Two actuators' messages interleaved, then a late consecutive frame.
    a, b = can_frames("can.position_reply"), can_frames("can.report_error")
    mixed = [a[0], b[0], a[1], b[1], b[2], a[2]]
    write("can_reassembly", "can.interleaved", can_input(mixed) + can_input([a[0]]) + can_input([a[1]], dt=255))


if __name__ == "__main__":
    main()
