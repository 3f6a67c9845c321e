"""On request (MPSJAX_HUGE_PAGES=1) the command-line tools restart once with glibc's huge-page tunable
(`mpsjax.hugepages`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from mpsjax import hugepages

PROBE = """
import json, os, sys
from mpsjax.hugepages import restart_with_huge_pages
restart_with_huge_pages()
print(json.dumps({"argv": sys.argv[1:], "tunables": os.environ.get("GLIBC_TUNABLES", ""),
                  "switch": os.environ.get("MPSJAX_HUGE_PAGES")}))
"""

# a 256 MiB buffer from malloc, written and freed ten times, as XLA does with a step's buffers at every call (not
# numpy's: numpy asks for huge pages itself)
FAULTS = """
import ctypes, resource
libc = ctypes.CDLL(None)
libc.malloc.restype = ctypes.c_void_p
libc.free.argtypes = [ctypes.c_void_p]
before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
for _ in range(10):
    a = libc.malloc(256 * 2**20)
    ctypes.memset(a, 1, 256 * 2**20)
    libc.free(a)
print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
"""


def _clean_env(**extra) -> dict:
    env = {k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", hugepages.SWITCH)}
    env.update(extra)
    return env


def _probe(env: dict, *args: str) -> dict:
    out = subprocess.run([sys.executable, "-c", PROBE, *args], env=env, capture_output=True, text=True, check=True)
    return json.loads(out.stdout)


def test_the_restart_environment_adds_the_tunable_to_those_set():
    env = hugepages.restart_environment({"GLIBC_TUNABLES": "glibc.malloc.arena_max=2", "PATH": "/bin"})
    assert env["GLIBC_TUNABLES"] == "glibc.malloc.arena_max=2:glibc.malloc.hugetlb=1" and env["PATH"] == "/bin"
    assert hugepages.restart_environment({})["GLIBC_TUNABLES"] == "glibc.malloc.hugetlb=1"


@pytest.mark.parametrize("env", [{}, {hugepages.SWITCH: "0"}, {hugepages.SWITCH: "yes"},
                                 {hugepages.SWITCH: "1", "GLIBC_TUNABLES": "glibc.malloc.hugetlb=1"}])
def test_no_restart_unless_asked_for_and_not_done_yet(env):
    assert not hugepages.wanted(env)


def test_a_script_asked_for_huge_pages_restarts_once_with_its_arguments_where_the_kernel_is_in_madvise_mode():
    on = _clean_env(**{hugepages.SWITCH: "1"})
    got = _probe(on, "--out", "a b")
    assert got["argv"] == ["--out", "a b"] and got["switch"] == "1"
    assert got["tunables"] == (hugepages.TUNABLE if hugepages.wanted(on) else "")
    off = _probe(_clean_env())
    assert off["tunables"] == "" and off["switch"] is None


@pytest.mark.skipif(not hugepages.wanted(_clean_env(**{hugepages.SWITCH: "1"})),
                    reason="needs Linux, glibc >= 2.35 and THP in madvise mode")
def test_huge_pages_cut_the_page_faults_of_a_large_buffer_allocated_again_and_again():
    def faults(env):
        out = subprocess.run([sys.executable, "-c", FAULTS], env=env, capture_output=True, text=True, check=True)
        return int(out.stdout)

    plain, huge = faults(_clean_env()), faults(_clean_env(GLIBC_TUNABLES=hugepages.TUNABLE))
    assert plain > 500_000  # 4 KiB pages: 65 536 faults per pass
    assert huge < plain / 10, (plain, huge)
