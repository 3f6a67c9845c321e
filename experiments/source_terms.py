"""The report's source-term study (its Figs. 2 and 4): Lobovsky dam break, P1 pressure against Δt for the four
PPE source terms, each source one batched Δt sweep (`mpsjax.sweep`).

    python experiments/source_terms.py --l0 0.01 --out experiments/results/source_terms_l0_10mm
    python experiments/source_terms.py --l0 0.01 --out ... --plot-only   # redo figures and tables
    python experiments/source_terms.py --l0 0.005 --sources P-PND-DF --sequential --out ...  # members in turn
    python experiments/source_terms.py --l0 0.005 --sources O-PND-DF,O-PND --plot-only --out ... --with DIR2

Writes DIR/<source>/summary.csv and member result.h5 files, DIR/source_terms.csv (all rows),
DIR/source_terms.md (table), DIR/cp_p1.png (Fig. 2 style: Cp(τ) at P1, one row per O-/P- pair, one curve per
Δt) and DIR/nrmsd_dt.png (Fig. 4 style: NRMSD and the oscillation measure over τ in [3, 5] against Δt/l0).
The oscillation measure is the RMS of Cp minus its 0.1-τ moving average (metrics.oscillation_measure):
it needs no experiment and counts the spurious few-step oscillation in full.
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import time
from datetime import date
from pathlib import Path

import numpy as np

from mpsjax.config import SOURCE_TERMS
from mpsjax.io import read_result
from mpsjax.metrics import load_lobovsky_sensor1
from mpsjax.sweep import sweep

PAIRS = [("O-PND", "P-PND"), ("O-PND-DF", "P-PND-DF")]


def _run(args, out: Path) -> None:
    dts = [float(v) for v in args.dt.split(",")]
    log = {"date": date.today().isoformat(), "machine": f"{platform.machine()} {platform.processor()}".strip(),
           "l0": args.l0, "dt": dts, "end": args.end, "set": args.set, "sequential": args.sequential, "runs": {}}
    for source in args.sources.split(","):
        t0 = time.perf_counter()
        res = sweep(None, "time.dt", dts, overrides=[f"particle_spacing={args.l0}", f"time.end={args.end}",
                                                     f"pressure.source={source}", *args.set],
                    out_dir=out / source, progress=None, batched=False if args.sequential else None)
        log["runs"][source] = {"mode": res.mode, "wall_s": time.perf_counter() - t0,
                               "status": [m.status for m in res.members]}
        print(f"{source}: {res.mode} sweep of {len(dts)} members in {time.perf_counter() - t0:.0f} s; "
              + ", ".join(f"dt={m.value:g}: NRMSD {m.scores.get('nrmsd', float('nan')):.3f} "
                          f"osc {m.scores.get('oscillation', float('nan')):.4f}" for m in res.members), flush=True)
        (out / "run_log.json").write_text(json.dumps(log, indent=2))


def _rows(out: Path, sources: list[str]) -> list[dict]:
    rows = []
    for source in sources:
        path = out / source / "summary.csv"
        if not path.is_file():
            continue
        with open(path) as fh:
            for r in csv.DictReader(fh):
                r["source"] = source
                r["result_path"] = str(out / source / r["result"])
                rows.append(r)
    return rows


def _num(r: dict, k: str) -> float:
    try:
        return float(r[k])
    except (KeyError, ValueError):
        return float("nan")


def _report(out: Path, sources: list[str], l0: float, others: list[Path] = ()) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = _rows(out, sources)
    if not rows:
        raise SystemExit(f"no summaries under {out}")
    for other in others:  # other sources of the same study from earlier runs (`--with DIR`)
        rows += [r for r in _rows(Path(other), [s for s in SOURCE_TERMS if s not in sources])]
    sources = [s for s in SOURCE_TERMS if any(r["source"] == s for r in rows)]
    cols = ["source", "time.dt", "dt_over_l0", "status", "nrmsd", "nrmsd_max", "oscillation", "peak_cp",
            "peak_tau", "impact_tau", "ppe_iterations_mean", "steps", "wall_s"]
    with open(out / "source_terms.csv", "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=cols, extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
    lines = [f"l0 = {l0 * 1000:g} mm; NRMSD (range-normalised) and oscillation (RMS of Cp minus its 0.1-τ moving "
             "average) over τ in [3, 5] at P1.", "",
             "| source | Δt (s) | Δt/l0 (s/m) | NRMSD | oscillation | peak Cp | peak τ | PPE it | status |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        if r["status"] != "completed" and Path(r["result_path"]).is_file():  # say when it stopped, in tau
            a = read_result(r["result_path"]).attrs
            t_stop = _num(r, "steps") * _num(r, "time.dt")
            r["status"] = f"{r['status']} at τ = {t_stop * np.sqrt(a['g'] / a['reference_height']):.2f}"
        lines.append(f"| {r['source']} | {_num(r, 'time.dt'):.2e} | {_num(r, 'dt_over_l0'):.3f} | "
                     f"{_num(r, 'nrmsd'):.3f} | {_num(r, 'oscillation'):.4f} | {_num(r, 'peak_cp'):.2f} | "
                     f"{_num(r, 'peak_tau'):.2f} | {_num(r, 'ppe_iterations_mean'):.1f} | {r['status']} |")
    n_dt = len({r["time.dt"] for r in rows})
    lines += ["", "| source | max/min NRMSD over Δt | max/min oscillation | oscillation at smallest / largest Δt |",
              "|---|---|---|---|"]
    for source in sources:
        rs = sorted((r for r in rows if r["source"] == source), key=lambda r: _num(r, "time.dt"))
        rs = [r for r in rs if np.isfinite(_num(r, "nrmsd"))]  # members that covered the window
        e = np.array([_num(r, "nrmsd") for r in rs])
        o = np.array([_num(r, "oscillation") for r in rs])
        if len(rs) < 2:
            continue
        span = f" ({len(rs)} of {n_dt} Δt)" if len(rs) < n_dt else ""
        lines.append(f"| {source}{span} | {e.max() / e.min():.2f} | {o.max() / o.min():.2f} | "
                     f"{o[0] / o[-1]:.2f} |")
    (out / "source_terms.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))

    tau_e, cp_e = load_lobovsky_sensor1()
    present = {r["source"] for r in rows if Path(r["result_path"]).is_file()}  # curves need the result.h5
    pairs = [tuple(s for s in pair if s in present) for pair in PAIRS]
    pairs = [pair for pair in pairs if pair]  # a row per O-/P- pair that was run, a panel per source run
    width = max(len(pair) for pair in pairs)
    fig, axes = plt.subplots(len(pairs), width, figsize=(6 * width, 3.5 * len(pairs) + 0.5), sharex=True,
                             sharey=True, squeeze=False)
    for i, pair in enumerate(pairs):
        for j in range(len(pair), width):
            axes[i, j].axis("off")
        for j, source in enumerate(pair):
            ax = axes[i, j]
            ax.plot(tau_e, cp_e, color="0.55", lw=0.8, label="Lobovsky et al. (2014)")
            rs = sorted((r for r in rows if r["source"] == source and Path(r["result_path"]).is_file()),
                        key=lambda r: -_num(r, "time.dt"))
            for r in rs:
                res = read_result(r["result_path"])
                a = res.attrs
                t, p = res.probes["P1"]
                ax.plot(t * np.sqrt(a["g"] / a["reference_height"]), p / (a["rho"] * a["g"] * a["reference_height"]),
                        lw=0.7, label=f"Δt = {_num(r, 'time.dt'):.1e} s (Δt/l0 = {_num(r, 'dt_over_l0'):.3f})")
            ax.set_title(source)
            ax.set_xlim(1.5, 6.0)
            ax.set_ylim(-0.2, 3.0)
            ax.grid(alpha=0.3)
            if i == len(pairs) - 1:
                ax.set_xlabel("τ = t √(g/H)")
            if j == 0:
                ax.set_ylabel("Cp at P1")
            ax.legend(fontsize=7, loc="upper right")
    fig.suptitle(f"Lobovsky dam break, P1, l0 = {l0 * 1000:g} mm")
    fig.tight_layout()
    fig.savefig(out / "cp_p1.png", dpi=130)
    plt.close(fig)

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    for source in sources:
        rs = sorted((r for r in rows if r["source"] == source and np.isfinite(_num(r, "nrmsd"))),
                    key=lambda r: _num(r, "time.dt"))  # the members that covered the window
        x = [_num(r, "dt_over_l0") for r in rs]
        style = "--" if source.startswith("O-") else "-"
        ax1.plot(x, [_num(r, "nrmsd") for r in rs], style, marker="o", label=source)
        ax2.plot(x, [_num(r, "oscillation") for r in rs], style, marker="o", label=source)
    ticks = sorted({_num(r, "dt_over_l0") for r in rows})
    for ax, name in ((ax1, "NRMSD over τ ∈ [3, 5]"), (ax2, "oscillation measure (Cp)")):
        ax.set_xscale("log")
        ax.xaxis.set_minor_formatter(matplotlib.ticker.NullFormatter())
        ax.set_xticks(ticks, [f"{t:g}" for t in ticks])
        ax.set_xlabel("Δt / l0 (s/m)")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
    fig.suptitle(f"Lobovsky dam break, l0 = {l0 * 1000:g} mm")
    fig.tight_layout()
    fig.savefig(out / "nrmsd_dt.png", dpi=130)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--l0", type=float, default=0.01, help="particle spacing, m")
    ap.add_argument("--dt", default="5e-5,1e-4,2.5e-4,5e-4", help="comma-separated time steps, s")
    ap.add_argument("--end", type=float, default=0.9, help="simulated time, s (tau = 5 is t = 0.874 s)")
    ap.add_argument("--sources", default=",".join(SOURCE_TERMS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    ap.add_argument("--out", default="experiments/results/source_terms_l0_10mm")
    ap.add_argument("--sequential", action="store_true",
                    help="run the Δt members one after another (cheaper on a CPU: Batched sweeps in the README)")
    ap.add_argument("--plot-only", action="store_true", help="only rebuild the tables and figures")
    ap.add_argument("--with", dest="others", action="append", default=[], metavar="DIR",
                    help="add the other sources of an earlier run of the study in DIR to the tables and the "
                         "NRMSD figure (its summary.csv files; Cp curves only where its result.h5 files are)")
    args = ap.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    sources = args.sources.split(",")
    if not args.plot_only:
        _run(args, out)
    _report(out, sources, args.l0, [Path(d) for d in args.others])


if __name__ == "__main__":
    main()
