"""Decode an EVT 3.0 RAW file with the independent `evt3` decoder (PyPI evt3 0.4.1, pinned in
deploy/test-prereqs.sh) into two little-endian int64 tables for the Rust tests to read:
OUT/cd.i64 rows (t, x, y, p) and OUT/triggers.i64 rows (t, id, value).

Usage: decode_evt3.py RAW OUT_DIR
Prints one JSON object with the counts.
"""

import json
import os
import sys

import numpy as np


def main():
    raw, out = sys.argv[1:3]
    import evt3

    events, triggers = evt3.decode_file_with_triggers(raw)
    cd = np.stack(
        [np.asarray(events.timestamp, dtype=np.int64), np.asarray(events.x, dtype=np.int64),
         np.asarray(events.y, dtype=np.int64), np.asarray(events.polarity, dtype=np.int64)],
        axis=1,
    ) if len(events) else np.zeros((0, 4), dtype=np.int64)
    trig = np.stack(
        [np.asarray(triggers.timestamp, dtype=np.int64), np.asarray(triggers.id, dtype=np.int64),
         np.asarray(triggers.value, dtype=np.int64)],
        axis=1,
    ) if len(triggers.timestamp) else np.zeros((0, 3), dtype=np.int64)
    os.makedirs(out, exist_ok=True)
    cd.astype("<i8").tofile(os.path.join(out, "cd.i64"))
    trig.astype("<i8").tofile(os.path.join(out, "triggers.i64"))
    print(json.dumps({"cd": int(len(cd)), "triggers": int(len(trig))}))


if __name__ == "__main__":
    main()
