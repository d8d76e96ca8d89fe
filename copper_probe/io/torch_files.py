"""The one way the toolkit opens a torch file: without executing anything in it.

``torch.load(weights_only=True)`` with an explicit allow-list of plain-data globals
(numpy scalars and dtypes, which training bookkeeping often holds; numpy 2 moved
``numpy.core`` to ``numpy._core`` and files pickled under either name load), memory-
mapped where torch's zip format allows it so that tensors page in only when used.
Anything that needs another global is refused with a message naming it.
"""

from __future__ import annotations

import contextlib
import importlib
import pickle
import re
import zipfile
from pathlib import Path

import torch

from copper_probe.errors import UserInputError


def plain_data_globals() -> list[object]:
    """The globals a plain-data torch file may need beyond torch's default set."""
    try:
        import numpy as np
    except ImportError:  # numpy is optional for torch; without it there is nothing to admit
        return []
    found: list[object] = [np.dtype]
    scalar = None
    for module_name in ("numpy._core.multiarray", "numpy.core.multiarray"):
        with contextlib.suppress(ImportError, AttributeError):
            scalar = importlib.import_module(module_name).scalar
            break
    if scalar is not None:
        found += [(scalar, "numpy._core.multiarray.scalar"), (scalar, "numpy.core.multiarray.scalar")]
    dtypes = getattr(np, "dtypes", None)
    found += [
        getattr(dtypes, name)
        for name in ("Float64DType", "Float32DType", "Float16DType", "Int64DType", "Int32DType", "BoolDType")
        if hasattr(dtypes, name)
    ]
    return found


def safe_torch_load(path: Path, what: str, *, resave: str, legacy: bool = True) -> object:
    """Load the torch file ``path`` (a ``what``) without executing code.

    Args:
        resave: how to re-save the file as plain data, for the refusal's message.
        legacy: also accept torch's pre-zip format (loaded without mmap); False: only zip files.

    Raises:
        UserInputError: the file is missing, truncated, not a torch file, or needs a Python
            global outside the allow-list (the message names it).
    """
    if not path.is_file():
        raise UserInputError(f"{what} not found: expected a file at {path}; check the path")
    with torch.serialization.safe_globals(plain_data_globals()):
        try:
            try:
                return torch.load(path, map_location="cpu", weights_only=True, mmap=True)
            except RuntimeError as err:
                # Only torch's zip format can be memory-mapped; the legacy format loads plainly.
                if not legacy or "mmap can only be used" not in str(err):
                    raise
                return torch.load(path, map_location="cpu", weights_only=True)
        except pickle.UnpicklingError as err:
            named = re.search(r"GLOBAL ([\w.]+)", str(err))
            needs = f"the Python global {named.group(1)}" if named else "Python objects outside the allow-list"
            raise UserInputError(
                f"{what} {path} is not plain tensor data: it needs {needs}, which safe loading refuses (it could "
                f"run code); in an environment you trust, re-save it holding only tensors, dicts, lists and numbers, "
                f"e.g. {resave}"
            ) from None
        except (RuntimeError, EOFError, zipfile.BadZipFile, OSError, ValueError) as err:
            detail = str(err).strip().splitlines()[0][:120] if str(err).strip() else "no detail"
            raise UserInputError(
                f"{what} {path} could not be read as a torch checkpoint ({type(err).__name__}: {detail}); the file "
                "is truncated or of another format (a legacy-format file: re-save it with torch.save): download "
                "or copy it again"
            ) from None
