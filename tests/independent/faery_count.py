"""Count the CD events of an event file with faery (PyPI faery 0.7.1, pinned in
deploy/test-prereqs.sh), decoding every event into faery's numpy chunks as its own tools do.
The peer of `evsbox events stats` in tests/benches/events_stats_vs_faery.rs.

Usage: faery_count.py FILE
Prints one JSON object: cd_events, cd_on, first_t_us, last_t_us.
"""

import json
import sys

import faery


def main():
    n = on = 0
    first = last = None
    for chunk in faery.events_stream_from_file(sys.argv[1]):
        if len(chunk) == 0:
            continue
        n += len(chunk)
        on += int(chunk["on"].sum())
        if first is None:
            first = int(chunk["t"][0])
        last = int(chunk["t"][-1])
    print(json.dumps({"cd_events": n, "cd_on": on, "first_t_us": first, "last_t_us": last}))


if __name__ == "__main__":
    main()
