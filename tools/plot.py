"""`nctf plot FILE`: PNG of a recorded telemetry file (nctf record / nctf demo):
position and reference, error, and current against time."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("file", help=".npz telemetry file")
    parser.add_argument("--out", default=None, help="PNG path (default: FILE with .png)")
    parser.add_argument("--title", default=None)


def plot(path: str | Path, out: str | Path | None = None, title: str | None = None) -> Path:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    try:
        d = np.load(path)
    except ValueError:
        raise ValueError("not an .npz file (nctf record and nctf demo write them)") from None
    files = getattr(d, "files", None)
    if files is None:
        raise ValueError("a single .npy array, not a telemetry record (nctf record, nctf demo)")
    missing = [k for k in ("t", "xr", "x", "e", "i") if k not in files]
    if missing:
        hint = " (an open-loop record of nctf design --record: its figure is nctf design's)" if "x_m" in files else ""
        raise ValueError(f"not a telemetry record: no {', '.join(missing)} (it has {', '.join(sorted(files))}){hint}")
    t = d["t"] - d["t"][0]
    out = Path(out) if out else Path(path).with_suffix(".png")
    fig, ax = plt.subplots(3, 1, sharex=True, figsize=(8, 8))
    ax[0].plot(t, d["xr"] * 1e3, label="reference xr", lw=1)
    ax[0].plot(t, d["x"] * 1e3, label="position x", lw=1)
    ax[0].set_ylabel("position [mm]")
    ax[0].legend(loc="best")
    ax[1].plot(t, d["e"] * 1e9, lw=0.8)
    ax[1].set_ylabel("error xr - x [nm]")
    e_abs = np.abs(d["e"])
    if e_abs.size and np.max(e_abs) > 0:
        ax[1].set_yscale("symlog", linthresh=100.0)
    ax[2].plot(t, d["i"], lw=0.8)
    ax[2].set_ylabel("current [A]")
    ax[2].set_xlabel("time [s]")
    gaps = int(d["gaps"]) if "gaps" in d else 0
    fig.suptitle((title or Path(path).name) + f"  (lost batches: {gaps})")
    for a in ax:
        a.grid(True, alpha=0.3)
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def run(args: argparse.Namespace) -> int:
    try:
        print(plot(args.file, args.out, args.title))
    except (OSError, ValueError, KeyError) as exc:     # missing, not an .npz, not a record
        print(f"nctf plot: {args.file}: {exc}", file=sys.stderr)
        return 2
    return 0
