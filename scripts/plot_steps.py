#!/usr/bin/env python3
"""Plots step responses recorded by step_response.py, one line per CSV, ground truth only.

    scripts/plot_steps.py OUT.svg LABEL=steps.csv [LABEL=steps.csv ...]

Two panels: forward speed after the 1 m/s step (and the stop), yaw rate after the 0.6 rad/s
step (and the stop), each against the time since the step. Needs matplotlib.
"""

import csv
import sys

# --help before matplotlib's import: the header is readable where matplotlib is not installed.
if sys.argv[1:2] in (["-h"], ["--help"]):
    print(__doc__)
    sys.exit(0)

import matplotlib  # noqa: E402

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402


def load(path):
    rows = [r for r in csv.DictReader(open(path)) if r["source"] == "truth"]
    if not rows:
        rows = list(csv.DictReader(open(path)))
    return rows


def series(rows, phases, col):
    pts = [r for r in rows if r["phase"] in phases]
    if not pts:
        return [], []
    t0 = float(pts[0]["t_s"])
    return [float(r["t_s"]) - t0 for r in pts], [float(r[col]) for r in pts]


def main():
    if len(sys.argv) < 3:
        sys.exit(__doc__)
    out = sys.argv[1]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.8))
    for arg in sys.argv[2:]:
        label, path = arg.split("=", 1)
        rows = load(path)
        t, v = series(rows, ("vx_step", "vx_stop"), "vx_fwd")
        a.plot(t, v, label=label)
        t, v = series(rows, ("yaw_step", "yaw_stop"), "yaw_rate")
        b.plot(t, v, label=label)
    a.plot([0, 4, 4, 8], [1, 1, 0, 0], "k--", lw=0.8, label="command")
    b.plot([0, 3, 3, 6], [0.6, 0.6, 0, 0], "k--", lw=0.8, label="command")
    a.set(title="forward speed, 1 m/s step then stop", xlabel="s", ylabel="m/s (truth)")
    b.set(title="yaw rate, 0.6 rad/s step then stop", xlabel="s", ylabel="rad/s (truth)")
    for ax in (a, b):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out)
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
