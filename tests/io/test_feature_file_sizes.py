"""Feature files whose headers lie about their sizes are refused before anything is allocated or decompressed."""

import io
import json
import struct
import zipfile

import numpy as np
import pytest

from copper_probe.errors import UserInputError
from copper_probe.io import features
from copper_probe.io.features import load_feature_file

N = 10


def _npy(shape, dtype, data: bytes, fortran=False) -> bytes:
    buf = io.BytesIO()
    header = {"descr": np.lib.format.dtype_to_descr(np.dtype(dtype)), "fortran_order": fortran, "shape": shape}
    np.lib.format.write_array_header_1_0(buf, header)
    return buf.getvalue() + data


def _rows(zf):
    zf.writestr("episode.npy", _npy((N,), "<i8", np.zeros(N, np.int64).tobytes()))
    zf.writestr("frame.npy", _npy((N,), "<i8", np.arange(N, dtype=np.int64).tobytes()))


@pytest.fixture
def no_data_reads(monkeypatch):
    """Fail the test if any entry's data is read."""

    def refuse(*args, **kwargs):
        raise AssertionError("an entry's data was read before its header was checked")

    monkeypatch.setattr(features, "_read_npz_entry", refuse)


@pytest.mark.parametrize("rows", [2**40, 200_000_000])  # 32 TiB and 6 GiB declared, 320 bytes present
def test_a_header_declaring_more_than_the_entry_holds_is_refused_unread(tmp_path, no_data_reads, rows):
    p = tmp_path / "huge.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("z.npy", _npy((rows, 8), "<f4", b"\0" * 320))
        _rows(zf)
    with pytest.raises(UserInputError, match=rf"key 'z' declares shape \({rows}, 8\) .* holds 320 bytes of data"):
        load_feature_file(p)


def test_a_deflate_bomb_with_mismatched_rows_is_refused_before_decompressing(tmp_path, no_data_reads):
    p = tmp_path / "bomb.npz"
    rows = 2**23  # 256 MiB of zeros that deflate to about 0.25 MiB
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        with zf.open("z.npy", "w", force_zip64=True) as fh:
            fh.write(_npy((rows, 8), "<f4", b""))
            block = b"\0" * (1 << 24)
            for _ in range(rows * 32 // len(block)):
                fh.write(block)
        _rows(zf)
    assert p.stat().st_size < 2**21
    with pytest.raises(UserInputError, match=rf"mismatched lengths \(episode {N}, frame {N}, z {rows} rows\)"):
        load_feature_file(p)


def test_arrays_larger_than_available_memory_are_refused_unread(tmp_path, monkeypatch, no_data_reads):
    p = tmp_path / "big.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("z.npy", _npy((N, 4), "<f4", b"\0" * (N * 16)))
        _rows(zf)
    monkeypatch.setattr(features, "available_memory_bytes", lambda: 100)
    with pytest.raises(UserInputError, match=r"arrays declare 0\.0 MiB but only 0\.0 MiB of memory is available"):
        load_feature_file(p)


def test_a_truncated_entry_is_named_truncated_not_pickle(tmp_path):
    p = tmp_path / "short.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("z.npy", _npy((N, 4), "<f4", b"\0" * (N * 16 - 4)))
        _rows(zf)
    with pytest.raises(UserInputError, match=r"key 'z' declares shape \(10, 4\) of <f4 \(160 bytes\) .* holds 156 bytes"):
        load_feature_file(p)


def test_an_entry_with_more_data_than_declared_is_refused(tmp_path):
    p = tmp_path / "long.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr("z.npy", _npy((N, 4), "<f4", b"\0" * (N * 16 + 8)))
        _rows(zf)
    with pytest.raises(UserInputError, match=r"holds 168 bytes of data \(truncated or forged\)"):
        load_feature_file(p)


@pytest.mark.parametrize(
    "entry, message",
    [
        (("z.bin", b"123"), r"entry 'z.bin' is not an \.npy array"),
        (("z.npy", b"not an npy header at all"), r"entry 'z.npy' is not a readable \.npy array"),
    ],
)
def test_entries_that_are_not_arrays(tmp_path, entry, message):
    p = tmp_path / "odd.npz"
    with zipfile.ZipFile(p, "w") as zf:
        zf.writestr(*entry)
        _rows(zf)
    with pytest.raises(UserInputError, match=message):
        load_feature_file(p)


def test_a_duplicated_entry_is_refused(tmp_path):
    p = tmp_path / "dup.npz"
    with zipfile.ZipFile(p, "w") as zf, pytest.warns(UserWarning, match="Duplicate name"):
        zf.writestr("z.npy", _npy((N, 1), "<f4", b"\0" * (N * 4)))
        zf.writestr("z.npy", _npy((N, 1), "<f4", b"\1" * (N * 4)))
        _rows(zf)
    with pytest.raises(UserInputError, match="entry 'z.npy' appears twice"):
        load_feature_file(p)


def test_fortran_order_big_endian_and_deflated_entries_read_exactly(tmp_path):
    z = np.arange(N * 3, dtype=">f8").reshape(N, 3)
    p = tmp_path / "ok.npz"
    with zipfile.ZipFile(p, "w", compression=zipfile.ZIP_DEFLATED) as zf:
        zf.writestr("z.npy", _npy((N, 3), ">f8", np.asfortranarray(z).tobytes(order="F"), fortran=True))
        zf.writestr("extra.notes.npy", b"ignored and never parsed")
        _rows(zf)
    t = load_feature_file(p)
    assert np.array_equal(t.reps["z"].numpy(), z.astype(np.float64))
    assert t.num_rows == N


def test_safetensors_with_mismatched_rows_is_refused_before_copying(tmp_path, monkeypatch):
    """A sparse 6.4 GB safetensors file whose rows disagree: refused without reading a tensor."""
    big = 200_000_000 * 8 * 4
    header = {
        "z": {"dtype": "F32", "shape": [200_000_000, 8], "data_offsets": [0, big]},
        "episode": {"dtype": "I64", "shape": [N], "data_offsets": [big, big + 8 * N]},
        "frame": {"dtype": "I64", "shape": [N], "data_offsets": [big + 8 * N, big + 16 * N]},
    }
    text = json.dumps(header).encode()
    text += b" " * (-len(text) % 8)
    p = tmp_path / "sparse.safetensors"
    with open(p, "wb") as fh:
        fh.write(struct.pack("<Q", len(text)) + text)
        fh.truncate(8 + len(text) + big + 16 * N)
    with pytest.raises(UserInputError, match=rf"mismatched lengths \(episode {N}, frame {N}, z 200000000 rows\)"):
        load_feature_file(p)
