"""The README's shell blocks are a script: every command a user would run exits 0.

Each ```bash block of README.md is run in order, in one fresh temporary folder with a
fresh HOME and cache, on tiny inputs made here under the names the README uses:
``FEATURES.npz``, ``a.npz`` / ``b.safetensors`` (feature files), ``DS`` / ``DS2``
(simulated LeRobot datasets), ``robotwin/policy.pt`` (a tiny checkpoint in the
released layout) and ``Copper-Policy/`` (a stand-in of the released code). Install
lines and the test command itself are left out. What this machine lacks is swapped
for its stand-in with the same flags (``--device cuda`` runs on ``cpu``). A command
that serves (``--serve``, ``explore``) must come up, then stop cleanly on Ctrl-C.
"""

from __future__ import annotations

import os
import re
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
README = ROOT / "README.md"
SERVING = re.compile(r"serving on http|explorer on http")
# What this machine lacks, and the stand-in that runs with the same flags: no GPU (the cpu), and not the
# released V-JEPA 2.1 and umT5 weights that a real checkpoint's verify finds under pretrained_weights/ (the
# tiny stand-in's own pixel source and word-table embeddings).
STAND_INS = (("--device cuda", "--device cpu"),
             ("verify ckpt/ ", "verify ckpt/ --world-encoder pixels --text-embeddings ckpt/text_embeddings.safetensors "))

pytestmark = pytest.mark.slow


# A guard against a command that hangs, not a speed check (benchmarks measure speed): the demo's ten
# minutes on an idle machine become over 15 on a slow or shared one, and must not fail the suite there.
COMMAND_LIMIT_S = 2400


def readme_commands(text: str) -> list[tuple[int, str]]:
    """(README line, command) of every runnable command in the ```bash blocks, in order."""
    out: list[tuple[int, str]] = []
    in_block = False
    pending, start = "", 0
    for number, line in enumerate(text.splitlines(), start=1):
        if line.startswith("```"):
            in_block = line.strip() == "```bash" and not in_block
            continue
        if not in_block:
            continue
        if not pending:
            start = number
        if line.rstrip().endswith("\\"):
            pending += line.rstrip()[:-1] + " "
            continue
        command = _strip_comment(pending + line).strip()
        pending = ""
        parts = [p.strip() for p in command.split("&&")]
        parts = [p for p in parts if p and not p.startswith(("pip install", "python -m pip install"))]
        if any(p.startswith(("python -m pytest", "pytest")) for p in parts):
            continue  # the test command: this suite itself
        if parts:
            out.append((start, " && ".join(parts)))
    return out


def _strip_comment(line: str) -> str:
    # A comment starts at " #" outside quotes.
    quote = None
    for i, ch in enumerate(line):
        if ch in "\"'" and quote in (None, ch):
            quote = None if quote == ch else ch
        elif ch == "#" and quote is None and (i == 0 or line[i - 1] == " "):
            return line[:i]
    return line


def test_the_readme_has_no_placeholders_left():
    """What a user copies must run as written: no [optional] flags, no ellipses."""
    for number, command in readme_commands(README.read_text(encoding="utf-8")):
        assert "[" not in command and "…" not in command and "..." not in command, (number, command)


def _make_inputs(work: Path) -> None:
    """The tiny inputs the README's commands name."""
    sys.path.insert(0, str(ROOT / "tests" / "models"))
    from copper_ckpt_helpers import write_reference

    from copper_probe.data.sim.generate import SimulateConfig, write_simulated_dataset
    from copper_probe.io.features import save_feature_file
    from copper_probe.io.synthetic import SyntheticSpec, synthetic_table

    table = synthetic_table(SyntheticSpec())
    save_feature_file(table, work / "FEATURES.npz")
    save_feature_file(table, work / "a.npz")
    save_feature_file(table, work / "b.safetensors")
    sizes = (("cam_high", 32, 48), ("cam_left_wrist", 16, 32), ("cam_right_wrist", 16, 32))
    for name, seed in (("DS", 0), ("DS2", 1)):
        write_simulated_dataset(work / name, SimulateConfig(("lift_cube", "touch_green"), 3, seed=seed, frames=36,
                                                            image_sizes=sizes, masks=True), progress=False)  # fmt: skip
    # The released policy.pt stand-in: a tiny model written in the release's payload layout by
    # `copper-probe convert` (which carries the tiny config, so every command reads it as it is).
    from copper_probe.cli import main as cli

    (work / "robotwin").mkdir()
    assert cli(["init", "--preset", "tiny-robotwin", str(work / ".tiny"), "--seed", "1"]) == 0
    assert cli(["convert", str(work / ".tiny"), str(work / "robotwin" / "policy.pt")]) == 0
    write_reference(work / "Copper-Policy")


def _run(command: str, work: Path, env: dict[str, str], number: int) -> None:
    for lacking, stand_in in STAND_INS:
        command = command.replace(lacking, stand_in)
    args = shlex.split(command)
    serving = "--serve" in args or (len(args) > 1 and args[1] == "explore")
    if not serving:
        # Its own session, so a command that runs past the limit is stopped with everything it started.
        proc = subprocess.Popen(command, shell=True, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                                text=True, start_new_session=True)  # fmt: skip
        try:
            out, err = proc.communicate(timeout=COMMAND_LIMIT_S)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            out, err = proc.communicate()
            raise AssertionError(f"README line {number}: {command} ran past {COMMAND_LIMIT_S} s\n{out[-3000:]}\n{err[-3000:]}") from None
        assert proc.returncode == 0, f"README line {number}: {command}\n{out[-3000:]}\n{err[-3000:]}"
        return
    proc = subprocess.Popen(args, cwd=work, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            start_new_session=True)  # fmt: skip
    seen: list[str] = []
    # Drain the output on a thread the whole time: a server blocked on a full pipe could never stop.
    reader = threading.Thread(target=lambda: seen.extend(iter(proc.stdout.readline, "")), daemon=True)
    reader.start()
    deadline = time.monotonic() + 300
    try:
        while not any(SERVING.search(s) for s in list(seen)) and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert any(SERVING.search(s) for s in seen), f"README line {number}: {command} never served:\n{''.join(seen)}"
        time.sleep(2)
        # Ctrl-C for the explorer, SIGTERM (what a service manager sends) for the rerun server: both stop cleanly.
        sig = signal.SIGTERM if "--serve" in args else signal.SIGINT
        proc.send_signal(sig)
        code = proc.wait(timeout=60)
        assert code == 0, f"README line {number}: {command} exited {code} on {sig.name}:\n{''.join(seen)}"
        time.sleep(1)
        with pytest.raises(ProcessLookupError):
            os.killpg(proc.pid, 0)  # nothing it started (the rerun server) is left running
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)


def test_every_readme_command_exits_0(tmp_path):
    commands = readme_commands(README.read_text(encoding="utf-8"))
    assert len(commands) >= 20
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if not k.startswith("COPPER_PROBE")}
    env.update(HOME=str(tmp_path / "home"), XDG_CACHE_HOME=str(tmp_path / "cache"), MUJOCO_GL="egl",
               RERUN_ANALYTICS="0", HF_HUB_OFFLINE="1", PATH=f"{Path(sys.executable).parent}:{env.get('PATH', '')}")
    _make_inputs(work)
    for number, command in commands:
        _run(command, work, env, number)


def test_ci_installs_what_the_readme_says_a_fresh_machine_needs():
    """The README's install-and-test line is what .ci/run runs."""
    text = README.read_text(encoding="utf-8")
    line = next(ln for ln in text.splitlines() if "pip install" in ln and "pytest" in ln)
    ci = (ROOT / ".ci" / "run").read_text(encoding="utf-8")
    for part in (p.strip() for p in line.split("&&")):
        command = part.removeprefix("python -m ")
        assert command.replace("pip install ", "pip install -q ") in ci or command in ci, (part, ci)
