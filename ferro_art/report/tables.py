"""What every report writes: a CSV of its rows, one cell format for all of them."""
import csv
import math


def cell(v, digits=6):
    """A CSV cell: floats to ``digits`` significant digits (None: shortest text that reads back the
    same float, so a test can recompute a decision from the file), NaN and None empty."""
    if isinstance(v, float):
        if math.isnan(v):
            return ""
        return repr(v) if digits is None else f"{v:.{digits}g}"
    return "" if v is None else str(v)


def write_csv(path, rows, columns, digits=6):
    """``rows`` (dicts) under the header ``columns``; keys outside it are left out."""
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=columns, extrasaction="ignore")
        w.writeheader()
        for r in rows:
            w.writerow({k: cell(r.get(k), digits) for k in columns})
