"""Medians and ratios of an ab_criterion.sh log as a Markdown table: python ab_summary.py LOG A,B[,C...]"""
import collections
import statistics
import sys

UNITS = {"ns": 1e-6, "µs": 1e-3, "us": 1e-3, "ms": 1.0, "s": 1e3}


def main() -> None:
    runs = collections.defaultdict(lambda: collections.defaultdict(list))
    for line in open(sys.argv[1]):
        fields = line.split()
        if len(fields) >= 5 and fields[4] in UNITS:
            runs[fields[1]][fields[2]].append(float(fields[3]) * UNITS[fields[4]])
    bins = sys.argv[2].split(",")
    print("| bench | " + " | ".join(f"{b}: median ms [min-max] (rounds)" for b in bins) + " | "
          + " | ".join(f"{b} / {bins[0]}" for b in bins[1:]) + " |")
    print("|---" * (2 * len(bins)) + "|")
    for bench, by_bin in runs.items():
        med = {b: statistics.median(by_bin[b]) for b in bins}
        cells = [f"{med[b]:.2f} [{min(by_bin[b]):.2f}-{max(by_bin[b]):.2f}] ({len(by_bin[b])})" for b in bins]
        ratios = [f"{med[b] / med[bins[0]]:.3f}" for b in bins[1:]]
        print(f"| {bench} | " + " | ".join(cells) + " | " + " | ".join(ratios) + " |")


if __name__ == "__main__":
    main()
