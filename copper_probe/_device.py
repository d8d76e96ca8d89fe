"""A torch device named by a user, checked before any work."""

from __future__ import annotations

from copper_probe.errors import UserInputError


def check_device(text: str, flag: str = "--device") -> str:
    """``text`` when torch can use it; else a one-line error naming what is here."""
    import torch

    try:
        dev = torch.device(text)
    except (RuntimeError, TypeError, ValueError):
        raise UserInputError(f"{flag} {text!r} is not a torch device; pass cpu, cuda or cuda:N") from None
    if dev.type == "cuda":
        if not torch.cuda.is_available():
            raise UserInputError(
                f"{flag} {text}: torch {torch.__version__} sees no CUDA device here; pass {flag} cpu or install a "
                "CUDA build of torch on a machine with a GPU"
            )
        count = torch.cuda.device_count()
        if (dev.index or 0) >= count:
            raise UserInputError(f"{flag} {text}: torch sees {count} CUDA device(s) (cuda:0..cuda:{count - 1})")
    elif dev.type not in ("cpu", "mps", "xpu"):
        raise UserInputError(f"{flag} {text!r}: device type {dev.type!r} is not supported; pass cpu or cuda[:N]")
    elif dev.type == "mps" and not torch.backends.mps.is_available():
        raise UserInputError(f"{flag} {text}: torch sees no MPS device here; pass {flag} cpu")
    return text


def busy_note(threads: int | None = None) -> str:
    """A progress-line suffix when other work already fills the CPU cores torch's threads would use ("" otherwise).

    Torch's default threads on a busy machine oversubscribe the cores (extraction ran
    30× slower at load 4–5 on 2 cores). The thread count is not changed here: the
    numbers of some reductions depend on it, so a run stays reproducible at the
    threads it was given (``--threads``).
    """
    import os

    import torch

    try:
        load = os.getloadavg()[0]
        cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    except OSError:
        return ""
    t = torch.get_num_threads() if threads is None else threads
    if load < cores:
        return ""
    hint = "; --threads 1 may be faster" if t > 1 else ""
    return f" [busy: load {load:.1f} on {cores} cores, {t} torch thread{'s' if t != 1 else ''}{hint}]"
