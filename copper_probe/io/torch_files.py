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
import warnings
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


def _storage_itemsize(global_name: str) -> int | None:
    """Bytes per element of a pickled storage class (``torch FloatStorage``), None if unknown."""
    module, _, name = global_name.replace(".", " ").rpartition(" ")
    cls = getattr(torch, name, None) if module.split(" ")[0] == "torch" and name.endswith("Storage") else None
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the typed storage classes are deprecated, their dtypes are not
        dtype = getattr(cls, "dtype", None)
    return dtype.itemsize if isinstance(dtype, torch.dtype) else None


def storage_records(pkl: bytes) -> list[tuple[str, str, int]]:
    """(storage class, record key, element count) of every storage a torch pickle references.

    The pickle is only parsed (``pickletools.genops``), never run: the stack is tracked
    through each opcode's declared effect, and the values of the few opcodes that build
    persistent ids (strings, ints, globals, tuples, memo) are kept.
    """
    import pickletools

    mark = pickletools.markobject
    stack: list[object] = []
    marks: list[int] = []
    memo: dict[int, object] = {}
    found: list[tuple[str, str, int]] = []
    for op, arg, _ in pickletools.genops(pkl):
        name = op.name
        if name == "MARK":
            marks.append(len(stack))
            continue
        if name in ("BINPUT", "LONG_BINPUT", "PUT"):
            memo[int(arg)] = stack[-1] if stack else None
            continue
        if name == "MEMOIZE":
            memo[len(memo)] = stack[-1] if stack else None
            continue
        if name in ("BINGET", "LONG_BINGET", "GET"):
            stack.append(memo.get(int(arg)))
            continue
        if name == "GLOBAL":
            stack.append(("global", str(arg)))
            continue
        if name == "STACK_GLOBAL":
            attr, module = stack.pop(), stack.pop()
            stack.append(("global", f"{module} {attr}"))
            continue
        if name == "TUPLE":
            start = marks.pop()
            value = tuple(stack[start:])
            del stack[start:]
            stack.append(value)
            continue
        if name in ("TUPLE1", "TUPLE2", "TUPLE3"):
            n = int(name[-1])
            value = tuple(stack[-n:])
            del stack[-n:]
            stack.append(value)
            continue
        if name == "BINPERSID":
            pid = stack.pop()
            if isinstance(pid, tuple) and len(pid) == 5 and pid[0] == "storage":
                _, cls, key, _, numel = pid
                if isinstance(cls, tuple) and isinstance(key, str) and isinstance(numel, int):
                    found.append((str(cls[1]), key, numel))
            stack.append(None)
            continue
        # Any other opcode: pop and push as declared (a mark pops everything down to the last MARK).
        before = op.stack_before
        if mark in before:
            start = marks.pop() if marks else 0
            del stack[start:]
        else:
            n = len(before)
            if n:
                del stack[-n:]
        if op.arg is not None and len(op.stack_after) == 1 and not before:
            stack.append(arg)  # a literal: its value
        else:
            stack.extend([None] * len(op.stack_after))
    return found


def check_storage_records(path: Path, what: str) -> None:
    """Every tensor storage of a torch zip file has exactly the bytes its pickle declares.

    A memory-mapped load does not check this itself: a record cut short would read the
    bytes of the records after it as tensor data.
    """
    with zipfile.ZipFile(path) as zf:
        infos = {i.filename: i for i in zf.infolist()}
        pkl_name = next((n for n in infos if n.endswith("/data.pkl") and n.count("/") == 1), None)
        if pkl_name is None:
            return  # not torch's zip layout: torch.load reports it
        prefix = pkl_name[: -len("data.pkl")]
        records = storage_records(zf.read(pkl_name))
    for cls, key, numel in records:
        itemsize = _storage_itemsize(cls)
        info = infos.get(f"{prefix}data/{key}")
        if itemsize is None or info is None:
            continue  # an unknown storage class or a missing record: torch.load refuses it by name
        if info.file_size != numel * itemsize:
            raise UserInputError(
                f"{what} {path}: tensor storage '{key}' holds {info.file_size} bytes where its header declares "
                f"{numel * itemsize} ({numel} x {itemsize}); the file is truncated or damaged: download or copy it again"
            )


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
    if zipfile.is_zipfile(path):
        try:
            check_storage_records(path, what)
        except UserInputError:
            raise
        except (zipfile.BadZipFile, EOFError, OSError, ValueError, IndexError, KeyError) as err:
            raise UserInputError(
                f"{what} {path} could not be read as a torch checkpoint ({type(err).__name__}: {str(err)[:120]}); "
                "the file is truncated or damaged: download or copy it again"
            ) from None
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
