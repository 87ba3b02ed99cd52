"""The torch-free ``.pth`` reader: the official fixture and hand-built files (no torch anywhere)."""
from __future__ import annotations

import pickle
import struct
import zipfile

import numpy as np
import pytest

from ematch_jax.errors import CheckpointError
from ematch_jax.io.torch_pth import load_object, load_state_dict
from tests.conftest import official_fixture

# ----------------------------------------------------------------------------------- a tiny writer
# Emits the same opcodes as torch.save's pickler (protocol 2) for dicts of tensors.


class T:
    """A tensor record: ``storage`` key into the storages given to the writer, plus its view."""

    def __init__(self, storage, size, stride=None, offset=0):
        self.storage, self.size, self.offset = storage, tuple(size), offset
        if stride is None:
            stride, acc = [], 1
            for n in reversed(self.size):
                stride.insert(0, acc)
                acc *= n
        self.stride = tuple(stride)


class _Emit:
    def __init__(self):
        self.b = bytearray(b"\x80\x02")

    def glob(self, mod, name):
        self.b += b"c" + f"{mod}\n{name}\n".encode()

    def s(self, text):
        e = text.encode()
        self.b += b"X" + struct.pack("<I", len(e)) + e

    def i(self, v):
        self.b += b"J" + struct.pack("<i", v)

    def tup(self, items):
        self.b += b"("
        for v in items:
            self.value(v)
        self.b += b"t"

    def value(self, v):
        if isinstance(v, T):
            kind, _ = self.storages[v.storage]
            self.glob("torch._utils", "_rebuild_tensor_v2")
            self.b += b"(("  # args tuple, then the persistent id tuple
            self.s("storage")
            self.glob("torch", kind)
            self.s(v.storage)
            self.s("cpu")
            self.i(self.storages[v.storage][1].size)
            self.b += b"tQ"  # TUPLE, BINPERSID
            self.i(v.offset)
            self.tup(v.size)
            self.tup(v.stride)
            self.b += b"\x89"  # requires_grad False
            self.glob("collections", "OrderedDict")
            self.b += b")R"  # OrderedDict()
            self.b += b"tR"  # args TUPLE, REDUCE
        elif isinstance(v, dict):
            self.b += b"}("
            for k, x in v.items():
                self.s(k)
                self.value(x)
            self.b += b"u"
        elif isinstance(v, str):
            self.s(v)
        elif isinstance(v, int):
            self.i(v)
        elif isinstance(v, tuple):
            self.tup(v)
        else:
            raise TypeError(v)

    def dumps(self, obj, storages):
        self.storages = storages
        self.value(obj)
        self.b += b"."
        return bytes(self.b)


def write_pth(path, obj, storages, *, top="archive", byteorder="little", drop=(), cut=None, pkl=None):
    """``storages``: key -> (torch storage class name, flat NumPy array)."""
    data = pkl if pkl is not None else _Emit().dumps(obj, storages)
    order = "<" if byteorder == "little" else ">"
    with zipfile.ZipFile(path, "w", zipfile.ZIP_STORED) as z:
        z.writestr(f"{top}/data.pkl", data)
        z.writestr(f"{top}/byteorder", byteorder)
        for key, (_, arr) in storages.items():
            if key in drop:
                continue
            raw = arr.astype(arr.dtype.newbyteorder(order)).tobytes()
            if cut and key in cut:
                raw = raw[: cut[key]]
            z.writestr(f"{top}/data/{key}", raw)
        z.writestr(f"{top}/version", "3\n")
    return path


# --------------------------------------------------------------------------------- the real fixture


@pytest.mark.quick
def test_official_fixture_weights():
    path = official_fixture("weights.pth")
    sd = load_state_dict(path)
    rows = [l.rstrip("\n").split("\t") for l in open(official_fixture("state_dict_keys.txt")) if not l.startswith("#")]
    assert len(sd) == 201 == len(rows)
    assert sum(v.size for v in sd.values()) == 9_215_368
    assert list(sd) == [r[0] for r in rows]
    for key, shape, dtype in rows:
        assert str(sd[key].shape) == shape, key
        assert dtype == "torch.float16" and sd[key].dtype == np.float16
        assert sd[key].flags.c_contiguous
    assert all(np.isfinite(v).all() for v in sd.values())
    assert np.abs(sd["backbone.conv1.weight"]).max() > 0  # real values, not zeros
    obj = load_object(path)
    assert obj["step"] == 0 and set(obj) == {"model", "step"}


# ------------------------------------------------------------------------------------- hand-built


@pytest.mark.quick
def test_views_offsets_dtypes_and_wrappers(tmp_path):
    import ml_dtypes

    base = np.arange(20, dtype=np.float32) * 0.5
    storages = {
        "0": ("FloatStorage", base),
        "1": ("DoubleStorage", np.linspace(-1, 1, 6)),
        "2": ("LongStorage", np.array([3, -4, 2**40], np.int64)),
        "3": ("BFloat16Storage", np.array([1.5, -2.0, 3.25], ml_dtypes.bfloat16)),
        "4": ("HalfStorage", np.array([0.1, 65504.0], np.float16)),
        "5": ("IntStorage", np.array([7, 8, 9, 10], np.int32)),
    }
    sd = {
        "module.a": T("0", (4, 5)),
        # transposed view into the same storage, starting at element 2: element [i, j] = base[2 + i + 4 j]
        "module.b": T("0", (4, 3), stride=(1, 4), offset=2),
        "module.c": T("1", (2, 3)),
        "module.d": T("2", (3,)),
        "module.e": T("3", (3,)),
        "module.f": T("4", (2,)),
        "module.g": T("5", (2, 1), offset=1),
    }
    expect_b = np.array([[base[2 + i + 4 * j] for j in range(3)] for i in range(4)])
    for wrap, top, order in [
        (lambda d: d, "archive", "little"),
        (lambda d: {"model": d, "step": 12}, "my_ckpt_name", "big"),
        (lambda d: {"state_dict": d, "epoch": 3}, "x", "little"),
    ]:
        path = write_pth(tmp_path / f"{top}.pth", wrap(sd), storages, top=top, byteorder=order)
        out = load_state_dict(path)
        assert list(out) == list("abcdefg")  # module. stripped, order kept
        np.testing.assert_array_equal(out["a"], base.reshape(4, 5))
        np.testing.assert_array_equal(out["b"], expect_b)
        assert out["b"].flags.c_contiguous and out["b"].flags.writeable
        np.testing.assert_array_equal(out["c"], np.linspace(-1, 1, 6).reshape(2, 3))
        assert out["c"].dtype == np.float64
        np.testing.assert_array_equal(out["d"], [3, -4, 2**40])
        assert out["e"].dtype == ml_dtypes.bfloat16
        np.testing.assert_array_equal(out["e"].astype(np.float32), [1.5, -2.0, 3.25])
        assert out["f"].dtype == np.float16 and out["f"][1] == 65504.0
        np.testing.assert_array_equal(out["g"], [[8], [9]])
        assert all(v.dtype.isnative for v in out.values())


def _small(tmp_path, name="t.pth", **kw):
    storages = {"0": ("FloatStorage", np.arange(6, dtype=np.float32))}
    return write_pth(tmp_path / name, {"w": T("0", (2, 3))}, storages, **kw)


@pytest.mark.quick
@pytest.mark.parametrize(
    "make, message",
    [
        (lambda p: _raw(p, b"hello, not a checkpoint"), "not a PyTorch checkpoint"),
        (lambda p: _raw(p, b""), "empty"),
        (lambda p: _raw(p, b"PK\x03\x04garbage"), "zip"),
        (lambda p: _zip_without_pkl(p), "no data.pkl"),
        (lambda p: _small(p.parent, p.name, cut={"0": 10}), "truncated"),
        (lambda p: _small(p.parent, p.name, drop=("0",)), "missing"),
        (lambda p: _small(p.parent, p.name, pkl=_Emit().dumps({"w": T("0", (2, 3))}, {"0": ("FloatStorage", np.zeros(6))})[:40]), "corrupt"),
        (lambda p: _small(p.parent, p.name, pkl=_evil_pickle()), "unsupported pickled class os.system"),
        (lambda p: _small(p.parent, p.name, pkl=_Emit().dumps({"w": T("0", (3, 3))}, {"0": ("FloatStorage", np.zeros(6))})), "runs past"),
        (lambda p: _small(p.parent, p.name, pkl=_Emit().dumps({"step": 3}, {})), "no tensors"),
    ],
)
def test_bad_files_raise_checkpoint_error(tmp_path, make, message):
    path = make(tmp_path / "bad.pth")
    with pytest.raises(CheckpointError) as e:
        load_state_dict(path)
    assert str(path) in str(e.value) and message in str(e.value)


@pytest.mark.quick
def test_missing_file(tmp_path):
    with pytest.raises(CheckpointError, match="no such file"):
        load_state_dict(tmp_path / "nope.pth")
    with pytest.raises(CheckpointError, match="is a folder, expected a .pth file"):
        load_state_dict(tmp_path)


def _raw(path, data):
    path.write_bytes(data)
    return path


def _zip_without_pkl(path):
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("archive/data/0", b"\0" * 8)
    return path


def _evil_pickle():
    # os.system("touch PWNED") -- must be refused before it could run
    return b"\x80\x02cos\nsystem\nX\x0b\x00\x00\x00touch PWNEDq\x00\x85R."


@pytest.mark.quick
def test_evil_pickle_is_never_executed(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = _small(tmp_path, pkl=_evil_pickle())
    with pytest.raises(CheckpointError):
        load_object(path)
    assert not (tmp_path / "PWNED").exists()


@pytest.mark.quick
def test_legacy_format(tmp_path):
    """The pre-zip ``torch.save`` layout: magic, protocol, sys info, object, keys, raw storages."""
    data = np.arange(12, dtype=np.float32) - 3.0
    # object pickle: {"model": {"w": tensor(storage '7', (3, 2), stride (1, 3), offset 1)}}; the
    # legacy persistent id carries a sixth field (view metadata, None here)
    e = _Emit()
    e.storages = {"7": ("FloatStorage", data)}
    e.b += b"}("
    e.s("model")
    e.b += b"}("
    e.s("w")
    e.glob("torch._utils", "_rebuild_tensor_v2")
    e.b += b"(("
    e.s("storage")
    e.glob("torch", "FloatStorage")
    e.s("7")
    e.s("cpu")
    e.i(12)
    e.b += b"N"
    e.b += b"tQ"
    e.i(1)
    e.tup((3, 2))
    e.tup((1, 3))
    e.b += b"\x89"
    e.glob("collections", "OrderedDict")
    e.b += b")RtRuu."
    blob = (
        pickle.dumps(0x1950A86A20F9469CFC6C, protocol=2)
        + pickle.dumps(1001, protocol=2)
        + pickle.dumps({"protocol_version": 1001, "little_endian": True, "type_sizes": {"int": 4}}, protocol=2)
        + bytes(e.b)
        + pickle.dumps(["7"], protocol=2)
        + struct.pack("<q", 12)
        + data.tobytes()
    )
    path = tmp_path / "legacy.pth"
    path.write_bytes(blob)
    sd = load_state_dict(path)
    np.testing.assert_array_equal(sd["w"], np.array([[data[1 + i + 3 * j] for j in range(2)] for i in range(3)]))
    path.write_bytes(blob[:-8])
    with pytest.raises(CheckpointError, match="truncated"):
        load_state_dict(path)


@pytest.mark.quick
def test_numpy_scalars_and_plain_containers(tmp_path):
    """Training checkpoints carry NumPy scalars and plain containers beside the tensors."""
    extra = {"step": np.int64(5), "lr": np.float32(0.5), "hist": [1, 2.5, "x"], "flags": (True, None)}
    path = write_pth(tmp_path / "meta.pth", None, {}, pkl=pickle.dumps(extra, protocol=2))
    obj = load_object(path)
    assert obj["step"] == 5 and obj["step"].dtype == np.int64
    assert obj["lr"] == np.float32(0.5) and obj["hist"] == [1, 2.5, "x"] and obj["flags"] == (True, None)
