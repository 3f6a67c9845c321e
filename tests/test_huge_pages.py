"""On request (MPSJAX_HUGE_PAGES=1), or for a large model from the `mpsjax` command, the command-line tools restart
once with glibc's huge-page tunable (`mpsjax.hugepages`)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from mpsjax import hugepages
from mpsjax.config import load_config
from mpsjax.geometry import build_tank, estimated_count
from mpsjax.model import build_model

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


# an `mpsjax` command line (argv[3:]) on the default case (8 904 slots) from a process that says whether it is the
# restarted one; the run or sweep itself is replaced by a stub that reports it was reached
CLI_PROBE = """
import json, os, sys
import mpsjax.simulate, mpsjax.sweep
from mpsjax import cli, hugepages
if hugepages.TUNABLE in os.environ.get("GLIBC_TUNABLES", ""):
    print(json.dumps("restarted"))
    sys.exit(0)
hugepages.AUTO_FROM = int(sys.argv[1])
def stub(*args, **kwargs):
    print(json.dumps("not restarted"))
    sys.exit(0)
mpsjax.simulate.run = mpsjax.sweep.sweep = stub
cli.main(["--compile-cache", "none", *sys.argv[3:]], restart=sys.argv[2] == "1")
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


def test_auto_asks_for_huge_pages_from_auto_from_slots_and_the_switch_decides_over_it():
    able = hugepages.wanted({hugepages.SWITCH: "1"})  # what this machine allows
    for switch in ({}, {hugepages.SWITCH: "auto"}, {hugepages.SWITCH: " AUTO "}):
        assert not hugepages.wanted(switch, particles=hugepages.AUTO_FROM - 1)
        assert not hugepages.wanted(switch)  # no model size: only the switch asks
        assert hugepages.wanted(switch, particles=hugepages.AUTO_FROM) == able
    assert not hugepages.wanted({hugepages.SWITCH: "0"}, particles=10 * hugepages.AUTO_FROM)
    assert hugepages.wanted({hugepages.SWITCH: "1"}, particles=1) == able


def _cli(auto_from: int, restart: str, *command: str, env: dict | None = None) -> str:
    out = subprocess.run([sys.executable, "-c", CLI_PROBE, str(auto_from), restart, *command],
                         env=_clean_env(**(env or {})), capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_the_run_command_restarts_for_a_model_above_the_threshold_and_only_from_the_command(tmp_path):
    run = ("run", "--quiet", "--out", str(tmp_path / "out"))
    able = hugepages.wanted({hugepages.SWITCH: "1"})
    assert _cli(8904, "1", *run) == ("restarted" if able else "not restarted")  # 8 904 slots: at the threshold
    assert _cli(8905, "1", *run) == "not restarted"
    assert _cli(1, "0", *run) == "not restarted"  # cli.main called from another program: never


def test_a_vmapped_sweep_counts_the_slots_of_all_its_members_and_a_mapped_one_those_of_one(tmp_path):
    def sweep(form: str, devices: int = 1) -> str:
        return _cli(3 * 8904, "1", "sweep", "--quiet", "--param", "time.dt=0.0001,0.0002,0.00025",
                    "--vectorize", form, "--out", str(tmp_path / form),
                    env={"XLA_FLAGS": f"--xla_force_host_platform_device_count={devices}"})

    able = hugepages.wanted({hugepages.SWITCH: "1"})
    assert sweep("vmap") == ("restarted" if able else "not restarted")  # three members' buffers at once
    assert sweep("map") == "not restarted"  # one member's at a time
    assert sweep("auto") == "not restarted"  # auto on one CPU device: map
    assert sweep("auto", devices=2) == ("restarted" if able else "not restarted")  # auto over two: vmap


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


@pytest.mark.parametrize("sets", [[], ["particle_spacing=0.01"], ["tank.wall_layers=2", "fluid.blocks=[[0.0,0.0,0.6,"
                                                                   "0.3],[1.0,0.0,1.61,0.1]]"],
                                  ["fluid.blocks=[[0.0025,0.0025,0.6025,0.3025]]"]])  # block edges on cell centres
def test_the_slot_estimate_is_the_length_of_the_built_tank(sets):
    cfg = load_config(None, sets)
    assert estimated_count(cfg) == len(build_tank(cfg)[1])


def test_the_slot_estimate_of_a_multires_model_is_within_a_tenth_of_its_slots():
    cfg = load_config(Path(__file__).parents[1] / "configs" / "dam_break_lobovsky_multires.yaml", [])
    model, state, _ = build_model(cfg)
    assert abs(estimated_count(cfg) - state.position.shape[0]) < 0.1 * state.position.shape[0]


def test_the_command_help_names_the_threshold_and_the_switch(capsys):
    from mpsjax import cli

    with pytest.raises(SystemExit):
        cli.main(["--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert f"at least {hugepages.AUTO_FROM} particle slots" in text and f"{hugepages.SWITCH}=0 turns that off" in text
