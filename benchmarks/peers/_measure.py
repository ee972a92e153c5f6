"""Run a command and write its exit code and own peak RSS (KiB) as JSON: _measure.py OUT.json CMD...

Linux counts a child's peak RSS from the process it was forked from, so a child started straight from a
big parent (the benchmark's pytest or torch process) reports the parent's size. This small process starts
the runner instead and reads the runner's own peak from wait4.
"""
import json
import os
import subprocess
import sys

out, cmd = sys.argv[1], sys.argv[2:]
proc = subprocess.Popen(cmd)
_, status, usage = os.wait4(proc.pid, 0)
rc = os.waitstatus_to_exitcode(status)
with open(out, "w") as fh:
    json.dump({"rc": rc, "maxrss_kib": usage.ru_maxrss}, fh)
sys.exit(rc if rc >= 0 else 128 - rc)
