"""Sweeps: every combination of some preset values, each its own simulate-and-render job.

    ferro-art sweep PRESET --set magnets[0].strength=50,100,200 --set material.viscosity=1e-5,1e-4

A key is a path into the preset as written in TOML (``section.key``, ``list[i].key``); its values
are TOML literals (numbers, true/false, [x, y, z] vectors, "strings"), split at the commas outside
brackets and quotes. Every variant is validated before any job runs (a bad key or value is exit
code 2, with the key path). The jobs run one after another here, or as Ray tasks
(run/cluster.map_jobs: one fresh process, so one Taichi runtime, per job). Each video is named by
its values (``strength=50_viscosity=1e-05.mp4``) and ``summary.csv`` / ``summary.md`` list per job
the values, frames, wall seconds, health and output path, rewritten as jobs finish.
"""
import csv
import io
import itertools
import re
import sys
import time
from pathlib import Path

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    import tomli as tomllib

from ..scene import PresetError, load_preset, section_defaults
from .cache import _atomic_write

_TOKEN = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)(?:\[(\d+)\])?")


def parse_key(key: str, src="--set"):
    """``magnets[0].strength`` -> ["magnets", 0, "strength"]."""
    path = []
    for part in key.split("."):
        m = _TOKEN.fullmatch(part.strip())
        if not m:
            raise PresetError(f"bad key {key!r}: expected dotted names with optional [index], e.g. magnets[0].strength", "", src)
        path.append(m.group(1))
        if m.group(2) is not None:
            path.append(int(m.group(2)))
    return path


def split_values(text: str) -> list[str]:
    """Split at the commas that are not inside [...] or quotes."""
    out, depth, quote, cur = [], 0, None, ""
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch == "[":
            depth += 1
        elif ch == "]":
            depth -= 1
        elif ch == "," and depth == 0:
            out.append(cur.strip())
            cur = ""
            continue
        cur += ch
    out.append(cur.strip())
    return out


def parse_value(text: str):
    """A TOML literal (number, boolean, array, quoted string); anything else is a bare string."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        return text


def parse_sets(sets) -> list[tuple[str, list, list[str]]]:
    """--set arguments -> [(key, path, [value texts])]."""
    axes = []
    for s in sets:
        if "=" not in s:
            raise PresetError(f"--set {s!r}: expected KEY=V1,V2,... (e.g. magnets[0].strength=50,100)", "", "--set")
        key, vals = s.split("=", 1)
        key = key.strip()
        texts = [v for v in split_values(vals) if v != ""]
        if not texts:
            raise PresetError(f"--set {s!r}: no values after '='", key, "--set")
        if any(a[0] == key for a in axes):
            raise PresetError(f"--set {key} given twice: put all its values in one --set", key, "--set")
        axes.append((key, parse_key(key), texts))
    return axes


def _assign(d, path, value, key):
    cur = d
    for i, p in enumerate(path[:-1]):
        nxt = path[i + 1]
        if isinstance(p, int):
            if not isinstance(cur, list) or p >= len(cur):
                raise PresetError(f"index {p} is out of range (the preset has {len(cur) if isinstance(cur, list) else 0})", key, "--set")
            cur = cur[p]
        else:
            if p not in cur:
                cur[p] = [] if isinstance(nxt, int) else {}
            cur = cur[p]
    last = path[-1]
    if isinstance(last, int):
        if not isinstance(cur, list) or last >= len(cur):
            raise PresetError(f"index {last} is out of range", key, "--set")
        cur[last] = value
    else:
        if not isinstance(cur, dict):
            raise PresetError("not a table", key, "--set")
        cur[last] = value


def labels(axes) -> list[str]:
    """Short names for the output files: the key's last name, the whole key where two would clash."""
    last = [str([p for p in path if isinstance(p, str)][-1]) for _, path, _ in axes]
    return [lab if last.count(lab) == 1 else re.sub(r"[^A-Za-z0-9]+", "-", key).strip("-")
            for lab, (key, _, _) in zip(last, axes)]


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.+=-]+", "-", text).strip("-") or "_"


def variants(scene, axes):
    """[(name, {key: value text}, scene dict)] for every combination, each validated (PresetError)."""
    base = scene.to_dict()  # paths already resolved, so a variant loads from a dict
    labs = labels(axes)
    out = []
    for combo in itertools.product(*[texts for _, _, texts in axes]):
        d = _deepcopy(base)
        for (key, path, _), text in zip(axes, combo):
            _assign(d, path, parse_value(text), key)
        try:
            load_preset(d)
        except PresetError as e:
            values = ", ".join(f"{k}={t}" for (k, _, _), t in zip(axes, combo))
            raise PresetError(f"the variant {values}: {e.detail}", e.key_path, "--set") from None
        name = "_".join(f"{lab}={_safe(t)}" for lab, t in zip(labs, combo))
        out.append((name, {k: t for (k, _, _), t in zip(axes, combo)}, d))
    return out


def _deepcopy(d):
    if isinstance(d, dict):
        return {k: _deepcopy(v) for k, v in d.items()}
    if isinstance(d, list):
        return [_deepcopy(v) for v in d]
    return d


def run_job(job: dict) -> dict:
    """One variant: simulate and render it to job["out"]. Runs here or in a Ray worker; never
    raises for the run itself: a stopped simulation is reported in the result."""
    from ..engine.health import HealthError, HealthMonitor
    from ..engine.simulation import SimulationError
    from .offline import render_to_video
    from .pipeline import render_settings

    scene = load_preset(job["scene"])
    fps = job["fps"] or render_settings(scene).fps
    if job["frames"] is not None:
        frames = job["frames"]
    else:
        seconds = job["seconds"] if job["seconds"] is not None else (scene.output or section_defaults("output")).seconds
        frames = max(1, int(round(seconds * fps)))
    w, h = job["size"] or (None, None)
    health = HealthMonitor(scene)
    t0 = time.perf_counter()
    status, written = "ok", 0
    try:
        written = render_to_video(scene, job["out"], frames, fps, width=w, height=h, arch=job["arch"], progress=False,
                                  health=health, strict=job["strict"])
    except (SimulationError, HealthError) as e:
        status = f"stopped: {e}"
    wall = time.perf_counter() - t0
    if health.warnings:
        hs = f"{len(health.warnings)} warning(s): {health.warnings[0]}"
    else:
        hs = "ok"
    return dict(frames=written, planned=frames, wall_s=wall, health=hs, status=status, out=str(job["out"]))


def write_summary(out: Path, axes, rows) -> None:
    """summary.csv and summary.md in ``out`` (atomically), one row per job in sweep order."""
    keys = [k for k, _, _ in axes]
    cols = keys + ["frames", "wall_s", "health", "status", "output"]
    table = []
    for values, res in rows:
        if res is None:
            table.append([values[k] for k in keys] + ["", "", "", "pending", ""])
        else:
            table.append([values[k] for k in keys] + [str(res["frames"]), f"{res['wall_s']:.1f}", res["health"],
                                                      res["status"], res["out"]])
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    w.writerows(table)
    _atomic_write(out / "summary.csv", buf.getvalue().encode("utf-8"))
    md = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    md += ["| " + " | ".join(c.replace("|", "\\|") for c in row) + " |" for row in table]
    _atomic_write(out / "summary.md", ("\n".join(md) + "\n").encode("utf-8"))


def run_sweep(preset, scene, axes, out="out/sweep", frames=None, seconds=None, size=None, fps=None, arch="auto",
              workers=None, address=None, strict=False) -> int:
    """Every variant of ``axes`` rendered into ``out``; returns the exit code (0 ok, 3 a job stopped)."""
    from .cluster import map_jobs

    out = Path(out)
    vs = variants(scene, axes)
    out.mkdir(parents=True, exist_ok=True)
    ext = ".mp4"
    jobs = [dict(scene=d, out=str(out / (name + ext)), frames=frames, seconds=seconds, size=size, fps=fps, arch=arch,
                 strict=strict) for name, _, d in vs]
    rows = [[values, None] for _, values, _ in vs]
    write_summary(out, axes, rows)
    print(f"sweep: {len(jobs)} jobs from {preset}" + (f" on {workers} Ray workers" if workers else " here, in turn"),
          file=sys.stderr, flush=True)
    failed = 0
    for i, res in map_jobs(run_job, jobs, workers=workers, address=address, num_gpus=1 if arch == "cuda" and workers else 0):
        if isinstance(res, BaseException):
            res = dict(frames=0, planned=0, wall_s=0.0, health="", status=f"error: {type(res).__name__}: {res}",
                       out=jobs[i]["out"])
        rows[i][1] = res
        if res["status"] != "ok":
            failed += 1
        write_summary(out, axes, rows)
        print(f"sweep: {vs[i][0]}: {res['status']}, {res['frames']} frames in {res['wall_s']:.1f} s, health {res['health']}",
              file=sys.stderr, flush=True)
    print((out / "summary.md").read_text(encoding="utf-8"), end="")
    return 3 if failed else 0
