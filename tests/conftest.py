"""Test-session settings. The CLI's on-disk compilation cache stays off (tests write only under temporary folders);
instead the session keeps jax's persistent cache in a fresh temporary folder, removed at exit, so that the many
tests that build the same small case compile each program once (the cache keys on the program, not on the
Python closure that traced it). The pytest-xdist workers share the folder: the process that loads this file
first (the controller, or a plain run) makes it and hands it on through the environment. Set
MPSJAX_TEST_COMPILE_CACHE=none to compile every test from scratch."""

import atexit
import os
import shutil
import tempfile

import jax

os.environ.setdefault("MPSJAX_COMPILE_CACHE", "none")

_SHARED = "MPSJAX_TEST_COMPILE_CACHE_DIR"
if os.environ.get("MPSJAX_TEST_COMPILE_CACHE", "").strip().lower() not in ("none", "off"):
    if not os.path.isdir(os.environ.get(_SHARED, "")):
        os.environ[_SHARED] = tempfile.mkdtemp(prefix="mpsjax-test-xla-")
        atexit.register(shutil.rmtree, os.environ[_SHARED], ignore_errors=True)
    jax.config.update("jax_compilation_cache_dir", os.environ[_SHARED])
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.2)
