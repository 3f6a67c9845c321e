"""Test-session settings: the CLI's on-disk compilation cache stays off (tests write only under tmp_path)."""

import os

os.environ.setdefault("MPSJAX_COMPILE_CACHE", "none")
