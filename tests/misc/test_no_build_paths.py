"""Nothing the project ships or commits names a path of the machine that built it."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# Absolute paths of build machines: /work/..., /tmp/..., /root/..., /home/<user>/..., /Users/<user>/...
BUILD_PATH = re.compile(r"(?<![\w.$-])/(?:work|tmp|root|home|Users)/[\w.-]")


def _committed() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files", "-z"], cwd=ROOT, capture_output=True, check=True).stdout
        files = [ROOT / p for p in out.decode().split("\0") if p]
    except (OSError, subprocess.CalledProcessError):
        files = [p for p in ROOT.rglob("*") if p.is_file() and ".git" not in p.parts]
    package = [p for p in (ROOT / "copper_probe").rglob("*") if p.is_file() and "__pycache__" not in p.parts]
    return sorted(set(files) | set(package))


def test_no_committed_or_shipped_file_names_a_build_machine_path():
    offenders = []
    for path in _committed():
        if path == Path(__file__).resolve() or not path.is_file():
            continue
        data = path.read_bytes()
        if b"\0" in data[:8192] or path.suffix in (".safetensors", ".npz", ".png", ".parquet", ".mp4", ".rrd"):
            # Binary files: check the readable strings (safetensors headers are JSON).
            text = data[:65536].decode("latin-1")
        else:
            text = data.decode("utf-8", errors="replace")
        for m in BUILD_PATH.finditer(text):
            line = text.count("\n", 0, m.start()) + 1
            offenders.append(f"{path.relative_to(ROOT)}:{line}: {text[m.start():m.start() + 60].splitlines()[0]}")
    assert not offenders, "build-machine paths:\n" + "\n".join(offenders[:40])


def test_the_pattern_catches_what_it_should():
    assert BUILD_PATH.search('"path": "/work/scratch/train_ds"')
    assert BUILD_PATH.search("--out /tmp/copper-probe-demo")
    assert not BUILD_PATH.search("$SCRATCH/lerobot044 and copper_probe/assets/variants/full")
    assert not BUILD_PATH.search("https://example.org/work/x")
