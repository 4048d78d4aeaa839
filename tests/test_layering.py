"""runtime/ and interfaces/ install without the training stack: importing every module of them
loads no torch, gymnasium, pandas or matplotlib."""

from __future__ import annotations

import json
import subprocess
import sys

FORBIDDEN = ("torch", "gymnasium", "pandas", "matplotlib")

PROBE = r"""
import importlib, json, pkgutil, sys
import runtime, interfaces
failed, names = {}, []
for pkg in (runtime, interfaces):
    for info in pkgutil.walk_packages(pkg.__path__, pkg.__name__ + "."):
        if info.name.endswith(".__main__"):
            continue  # importing it would run the program
        names.append(info.name)
        try:
            importlib.import_module(info.name)
        except Exception as exc:  # a module that cannot even import is a failure too
            failed[info.name] = f"{type(exc).__name__}: {exc}"
loaded = sorted({m.split(".")[0] for m in sys.modules} & set(json.loads(sys.argv[1])))
print(json.dumps({"modules": names, "failed": failed, "loaded": loaded}))
"""


def test_runtime_and_interfaces_import_no_training_stack():
    out = subprocess.run([sys.executable, "-c", PROBE, json.dumps(FORBIDDEN)], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert "runtime.reward" in result["modules"] and "runtime.data.events" in result["modules"]
    assert result["failed"] == {}
    assert result["loaded"] == [], f"runtime/interfaces pulled in {result['loaded']}"
