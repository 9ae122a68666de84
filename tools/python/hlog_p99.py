#!/usr/bin/env python3
"""Read dynamo-rt interval logs with the independent HdrHistogram implementation (PyPI
`hdrhistogram`) and print each series' total count and percentiles in microseconds, as JSON.

    python3 tools/python/hlog_p99.py DIR

Note on ranks: this implementation rounds the percentile rank half-up (int(p*N/100 + 0.5)),
the Rust crate rounds it up (ceil); both give the same value whenever p*N/100 is an integer.
`p99_us_ceil_rank` is this implementation's value at the Rust crate's rank, for comparing
runs whose count is not a multiple of 100.
"""
import math
import glob
import json
import os
import sys

from hdrh.histogram import HdrHistogram
from hdrh.log import HistogramLogReader


# The range dynamo-rt records with (pipeline/src/latency.rs): 1 us .. 10 s in ns, 3 digits.
# Merging into a histogram of another range would re-bucket the values.
LOWEST_NS, HIGHEST_NS, DIGITS = 1_000, 10_000_000_000, 3


def series(path):
    total = HdrHistogram(LOWEST_NS, HIGHEST_NS, DIGITS)
    reader = HistogramLogReader(path, total)
    intervals = 0
    while True:
        h = reader.get_next_interval_histogram()
        if h is None:
            break
        total.add(h)
        intervals += 1
    n = total.get_total_count()
    # The percentile whose half-up rank equals ceil(0.99 * n).
    ceil_rank = max(1, math.ceil(0.99 * n))
    p_ceil = min(100.0, (ceil_rank - 0.25) * 100.0 / n) if n else 99.0
    return {
        "intervals": intervals,
        "count": n,
        "p99_us_ceil_rank": total.get_value_at_percentile(p_ceil) / 1000.0,
        "p50_us": total.get_value_at_percentile(50) / 1000.0,
        "p99_us": total.get_value_at_percentile(99) / 1000.0,
        "max_us": total.get_max_value() / 1000.0,
    }


def main():
    out = {}
    for path in sorted(glob.glob(os.path.join(sys.argv[1], "*.hlog"))):
        out[os.path.basename(path)[: -len(".hlog")]] = series(path)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
