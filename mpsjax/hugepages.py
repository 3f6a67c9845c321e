"""Transparent huge pages for XLA's buffers on Linux: the `mpsjax` command restarts itself once with glibc's
`glibc.malloc.hugetlb=1` tunable (glibc reads it only at start) for a model of at least AUTO_FROM particle slots,
or always with MPSJAX_HUGE_PAGES=1; MPSJAX_HUGE_PAGES=0 turns it off. Scripts restart only on MPSJAX_HUGE_PAGES=1.

XLA's CPU runtime allocates a step's buffers (hundreds of MB at 10^5-10^6 particles) afresh at every call of a
compiled program, and glibc returns blocks that large to the kernel when they are freed, so every call touches
them page by page again: 12.4 million page faults and about a minute in the kernel for a 3.5-minute timing of
the Fig. 8a tanks. With the tunable, malloc asks for 2 MiB pages where the kernel's transparent-huge-page mode is
`madvise`, the faults fall 28-fold and a step of the 411k- and 877k-particle tanks takes 0.85x as long (single-step
calls 0.51x; 0.74-0.93x at 48k and 100k). Small models lose: the 5 mm dam break (8 904 particles) ran 1.12x slower
(`benchmarks/results/huge_pages_2026-12-24/runs.md`); the threshold is measured in
`benchmarks/results/huge_pages_auto_2026-12-24/runs.md`."""

from __future__ import annotations

import os
import platform
import sys
from pathlib import Path

TUNABLE = "glibc.malloc.hugetlb=1"
SWITCH = "MPSJAX_HUGE_PAGES"  # 1: restart with huge pages; unset or auto: from AUTO_FROM slots; else never
AUTO_FROM = 30_000  # particle slots from which the mpsjax command asks for huge pages unasked
THP_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")


def thp_mode() -> str | None:
    """The kernel's transparent-huge-page mode ('always', 'madvise', 'never'), None where there is none."""
    try:
        text = THP_MODE.read_text()
    except OSError:
        return None
    chosen = [w[1:-1] for w in text.split() if w.startswith("[") and w.endswith("]")]
    return chosen[0] if chosen else None


def _glibc_has_tunable() -> bool:
    """glibc 2.35 or later (the first with glibc.malloc.hugetlb)."""
    name, version = platform.libc_ver()
    if name != "glibc":
        return False
    try:
        major, minor = (int(v) for v in version.split(".")[:2])
    except ValueError:
        return False
    return (major, minor) >= (2, 35)


def wanted(environ: dict | None = None, particles: int | None = None) -> bool:
    """Whether to restart: asked for (MPSJAX_HUGE_PAGES=1) or, with the switch unset or `auto`, a model of at least
    AUTO_FROM particle slots; not done yet (the tunable not set); and it can work (Linux, glibc >= 2.35, the
    kernel in madvise mode; under `always` it gives large buffers huge pages unasked). MPSJAX_HUGE_PAGES=0: never."""
    env = os.environ if environ is None else environ
    switch = env.get(SWITCH, "").strip().lower()
    asked = switch == "1" or (switch in ("", "auto") and particles is not None and particles >= AUTO_FROM)
    if not asked or TUNABLE in env.get("GLIBC_TUNABLES", ""):
        return False
    return sys.platform.startswith("linux") and _glibc_has_tunable() and thp_mode() == "madvise"


def restart_environment(environ: dict | None = None) -> dict:
    """The environment of the restarted process: the tunable added to GLIBC_TUNABLES."""
    env = dict(os.environ if environ is None else environ)
    env["GLIBC_TUNABLES"] = ":".join(t for t in (env.get("GLIBC_TUNABLES", ""), TUNABLE) if t)
    return env


def restart_with_huge_pages(particles: int | None = None) -> None:
    """Replace this process by the same command with huge pages on where `wanted` (for a model of `particles`
    slots, if given); otherwise return. Call it before anything worth keeping has been done: first thing in a
    script's entry point, or once the case is read and before it is built (the `mpsjax` command)."""
    if not wanted(particles=particles):
        return
    argv = list(getattr(sys, "orig_argv", [sys.executable, *sys.argv]))
    sys.stdout.flush()
    sys.stderr.flush()
    os.execve(sys.executable, [sys.executable, *argv[1:]], restart_environment())


def describe() -> dict:
    """What a timing record should say about memory: the kernel's THP mode and whether malloc asks for huge pages."""
    return {"thp_mode": thp_mode(), "malloc_huge_pages": TUNABLE in os.environ.get("GLIBC_TUNABLES", "")}
