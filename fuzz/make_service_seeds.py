#!/usr/bin/env python3
"""Seeds of the service_loop fuzz target (fuzz_targets/service_loop.rs documents the op
program): message payloads in postcard (tags and fields as in protocol/SPEC.md), framed by the
harness with a correct CRC (op 1), between polls and clock steps."""
import os
import struct

out = os.path.join(os.path.dirname(__file__), "corpus", "service_loop")
os.makedirs(out, exist_ok=True)


def msg(payload):
    return bytes([1]) + struct.pack("<H", len(payload)) + bytes(payload)


def polls(n, ms=10):
    return bytes([2, ms]) * n


def grasp(a):
    import math
    c, s = math.cos(a), math.sin(a)
    vals = [-0.03 * c, -0.03 * s, 0.0, 0.03 * c, 0.03 * s, 0.0, 0.17, 0.0, 0.0, -1.0]
    return b"".join(struct.pack("<f", v) for v in vals)


def batch(batch_id, first, total, grasps):
    return msg(bytes([2, batch_id, 1, first, total, len(grasps)]) + b"".join(grasps))


heartbeat = msg([9, 1])
execute = msg([4, 3, 0])
seeds = {
    "batch_execute": batch(3, 0, 4, [grasp(i * 0.5) for i in range(4)]) + polls(5)
    + heartbeat + execute + bytes([4, 100]) + polls(20) + heartbeat + polls(20),
    "batch_two_frames": batch(4, 0, 20, [grasp(i * 0.3) for i in range(16)])
    + batch(4, 16, 20, [grasp(i * 0.3) for i in range(16, 20)]) + polls(3) + msg([4, 4, 1]) + polls(10),
    "stop_reset_release": msg([6]) + polls(3) + msg([8]) + polls(10) + msg([7]) + polls(10),
    "watchdog": polls(40) + msg([7]) + polls(5),
    "dead_bus": bytes([5]) + msg([8]) + polls(30),
    "garbage": bytes([0, 8, 1, 2, 3, 0, 0xFF, 0, 5, 0]) + msg([11, 1, 2]) + msg([99]),
}
for name, data in seeds.items():
    with open(os.path.join(out, name), "wb") as f:
        f.write(data)
print(f"wrote {len(seeds)} seeds to {out}")
