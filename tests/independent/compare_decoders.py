"""Decode a RAW file with independent decoders and compare with evsbox's CSV export.

Independent decoders (PyPI, pinned in deploy/test-prereqs.sh):
  - expelliarmus 1.1.12 (open-neuromorphic, C): EVT 2.0, EVT 2.1, EVT 3.0 CD events
  - evt3 0.4.1 (Rust): EVT 3.0 CD events and trigger events
  - evlib 0.13.2 (Rust): EVT 2.0, EVT 2.1 (little-endian word order only), EVT 3.0 CD events

Usage: compare_decoders.py RAW FORMAT CD_CSV TRIGGER_CSV DECODERS
(DECODERS: comma-separated, from expelliarmus,evt3; expelliarmus stops at EXT_TRIGGER
words, so it is given recordings without triggers.)
Prints one JSON object: per decoder, the event count and the index of the first mismatch
(null when every event agrees, in stream order). Exit code 0 when all agree.
"""

import json
import sys

import numpy as np


def load_csv(path, columns):
    data = np.loadtxt(path, delimiter=",", skiprows=1, dtype=np.int64, ndmin=2)
    if data.size == 0:
        return np.zeros((0, columns), dtype=np.int64)
    return data


def first_mismatch(a, b):
    if a.shape != b.shape:
        n = min(len(a), len(b))
        diff = np.nonzero(np.any(a[:n] != b[:n], axis=1))[0]
        return int(diff[0]) if diff.size else n
    diff = np.nonzero(np.any(a != b, axis=1))[0]
    return int(diff[0]) if diff.size else None


def main():
    raw, fmt, cd_csv, trig_csv, decoders = sys.argv[1:6]
    decoders = decoders.split(",")
    ours_cd = load_csv(cd_csv, 4)
    ours_trig = load_csv(trig_csv, 3)
    report = {"evsbox": {"cd": len(ours_cd), "triggers": len(ours_trig)}}
    ok = True

    if "expelliarmus" in decoders:
        ok = compare_expelliarmus(raw, fmt, ours_cd, report) and ok
    if "evt3" in decoders:
        ok = compare_evt3(raw, ours_cd, ours_trig, report) and ok
    if "evlib" in decoders:
        ok = compare_evlib(raw, ours_cd, report) and ok
    report["agree"] = ok
    print(json.dumps(report))
    sys.exit(0 if ok else 1)


def compare_expelliarmus(raw, fmt, ours_cd, report):
    from expelliarmus import Wizard

    ok = True
    encoding = {"evt2": "evt2", "evt21": "evt21", "evt3": "evt3"}[fmt]
    arr = Wizard(encoding=encoding).read(raw)
    theirs = np.stack(
        [arr["t"].astype(np.int64), arr["x"].astype(np.int64), arr["y"].astype(np.int64), arr["p"].astype(np.int64)],
        axis=1,
    ) if len(arr) else np.zeros((0, 4), dtype=np.int64)
    mismatch = first_mismatch(ours_cd, theirs)
    report["expelliarmus"] = {"cd": len(theirs), "first_mismatch": mismatch}
    if mismatch is not None:
        ok = False
        i = mismatch
        report["expelliarmus"]["ours"] = ours_cd[i].tolist() if i < len(ours_cd) else None
        report["expelliarmus"]["theirs"] = theirs[i].tolist() if i < len(theirs) else None
    return ok


def compare_evlib(raw, ours_cd, report):
    import evlib

    frame = evlib.load_events(raw).collect()
    t = frame["t"].dt.total_microseconds().to_numpy().astype(np.int64)
    theirs = np.stack(
        [t, frame["x"].to_numpy().astype(np.int64), frame["y"].to_numpy().astype(np.int64),
         (frame["polarity"].to_numpy() > 0).astype(np.int64)],
        axis=1,
    ) if len(frame) else np.zeros((0, 4), dtype=np.int64)
    mismatch = first_mismatch(ours_cd, theirs)
    report["evlib"] = {"cd": len(theirs), "first_mismatch": mismatch}
    if mismatch is not None:
        i = mismatch
        report["evlib"]["ours"] = ours_cd[i].tolist() if i < len(ours_cd) else None
        report["evlib"]["theirs"] = theirs[i].tolist() if i < len(theirs) else None
        return False
    return True


def compare_evt3(raw, ours_cd, ours_trig, report):
    ok = True
    if True:
        import evt3

        events, triggers = evt3.decode_file_with_triggers(raw)
        theirs = np.stack(
            [np.asarray(events.timestamp, dtype=np.int64), np.asarray(events.x, dtype=np.int64),
             np.asarray(events.y, dtype=np.int64), np.asarray(events.polarity, dtype=np.int64)],
            axis=1,
        ) if len(events) else np.zeros((0, 4), dtype=np.int64)
        mismatch = first_mismatch(ours_cd, theirs)
        trig = np.stack(
            [np.asarray(triggers.timestamp, dtype=np.int64), np.asarray(triggers.id, dtype=np.int64),
             np.asarray(triggers.value, dtype=np.int64)],
            axis=1,
        ) if len(triggers.timestamp) else np.zeros((0, 3), dtype=np.int64)
        trig_mismatch = first_mismatch(ours_trig, trig)
        report["evt3"] = {
            "cd": len(theirs), "first_mismatch": mismatch,
            "triggers": len(trig), "first_trigger_mismatch": trig_mismatch,
        }
        if mismatch is not None or trig_mismatch is not None:
            ok = False
            if mismatch is not None:
                i = mismatch
                report["evt3"]["ours"] = ours_cd[i].tolist() if i < len(ours_cd) else None
                report["evt3"]["theirs"] = theirs[i].tolist() if i < len(theirs) else None
            if trig_mismatch is not None:
                i = trig_mismatch
                report["evt3"]["ours_trigger"] = ours_trig[i].tolist() if i < len(ours_trig) else None
                report["evt3"]["theirs_trigger"] = trig[i].tolist() if i < len(trig) else None
    return ok


if __name__ == "__main__":
    main()
