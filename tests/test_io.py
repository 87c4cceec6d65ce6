"""The file helpers (paths, npfiles, resize, images, atomic): cache and dataset folders, safe .npy/.npz reading, the long-side resize rule,
image decoding and atomic writes. (Errors on real datasets: test_datasets.test_io_errors.)"""
import io as pyio
import pickle
from pathlib import Path

import cv2
import numpy as np
import pytest

from deviloc_jax import atomic, images, npfiles, paths, pixels


def test_cache_and_datasets_folders(monkeypatch, tmp_path):
    monkeypatch.setenv("DEVILOC_CACHE", str(tmp_path / "c"))
    assert paths.default_cache_dir() == tmp_path / "c"
    monkeypatch.setenv("DEVILOC_CACHE", "")
    monkeypatch.setenv("HOME", str(tmp_path))
    assert paths.default_cache_dir() == tmp_path / ".cache" / "deviloc_jax"
    monkeypatch.setenv("DEVILOC_DATASETS", str(tmp_path / "d"))
    assert paths.default_datasets_dir() == tmp_path / "d"
    monkeypatch.delenv("DEVILOC_DATASETS")
    assert paths.default_datasets_dir() == Path(paths.__file__).resolve().parents[2] / "shared" / "datasets"


@pytest.mark.parametrize("hw,size,want", [
    ((1080, 1920), 864, (486, 864)),        # 1080 * 0.45 = 486 exactly
    ((480, 640), 864, (480, 640)),          # smaller: kept
    ((5, 9), 3, (2, 3)),                    # 5/3 = 1.667 -> 2
    ((3, 8), 4, (2, 4)),                    # 1.5 -> 2 (half to even)
    ((5, 8), 4, (2, 4)),                    # 2.5 -> 2 (half to even, not up)
    ((7, 8), 4, (4, 4)),                    # 3.5 -> 4
    ((8, 5), 4, (4, 2)),                    # portrait: the long side is the height
    ((10, 10), 10, (10, 10)),               # already the size: kept
    ((1, 1000), 10, (1, 10)),               # 0.01 rounds to 0: min_side 1
])
def test_long_side_rule(hw, size, want):
    assert pixels.long_side_size(*hw, size) == want


def test_long_side_enlarge_none_and_min_side():
    assert pixels.long_side_size(300, 400, 800, enlarge=True) == (600, 800)
    assert pixels.long_side_size(300, 400, 800) == (300, 400)
    assert pixels.long_side_size(300, 400, None, enlarge=True) == (300, 400)
    assert pixels.long_side_size(1, 1000, 10, min_side=3) == (3, 10)
    assert pixels.long_side_size(2, 2, None, min_side=3) == (3, 3)
    h, w = pixels.long_side_size(1000, 10, 100)
    assert (h, w) == (100, 1) and isinstance(h, int) and isinstance(w, int)


def test_resize_scales_are_x_then_y_and_the_interpolation_follows_the_direction():
    rng = np.random.default_rng(0)
    img = rng.integers(0, 255, (300, 500, 3), np.uint8)
    out, scale = pixels.resize_long_side(img, 200)
    assert out.shape == (120, 200, 3) and scale.dtype == np.float32
    np.testing.assert_array_equal(scale, np.float32([500 / 200, 300 / 120]))
    np.testing.assert_array_equal(out, cv2.resize(img, (200, 120), interpolation=cv2.INTER_AREA))
    odd = rng.integers(0, 255, (301, 500), np.uint8)      # x and y scales differ after rounding
    out, scale = pixels.resize_long_side(odd, 200)
    assert out.shape == (120, 200)
    np.testing.assert_array_equal(scale, np.float32([2.5, 301 / 120]))
    up, s_up = pixels.resize_long_side(img, 1000)
    assert up.shape == (600, 1000, 3)
    np.testing.assert_array_equal(up, cv2.resize(img, (1000, 600), interpolation=cv2.INTER_LINEAR))
    np.testing.assert_array_equal(s_up, np.float32([0.5, 0.5]))
    kept, s_kept = pixels.resize_long_side(img, 1000, enlarge=False)
    assert kept is img and s_kept.dtype == np.float32
    np.testing.assert_array_equal(s_kept, [1, 1])
    near, _ = pixels.resize_long_side(img, 200, interpolation=cv2.INTER_NEAREST)
    np.testing.assert_array_equal(near, cv2.resize(img, (200, 120), interpolation=cv2.INTER_NEAREST))
    thin, _ = pixels.resize_long_side(np.zeros((2, 1000), np.uint8), 10, min_side=2)
    assert thin.shape == (2, 10)
    line, s_line = pixels.resize_long_side(np.zeros((1000, 3), np.uint8), 10)      # 0.03 px wide: 1 px
    assert line.shape == (10, 1)
    np.testing.assert_array_equal(s_line, np.float32([3, 100]))


def test_colour_order_and_grey_decoding(tmp_path):
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 0], bgr[..., 1], bgr[..., 2] = 10, 100, 200       # B, G, R
    cv2.imwrite(str(tmp_path / "c.png"), bgr)
    rgb = images.read_rgb(tmp_path / "c.png")
    assert rgb.flags["C_CONTIGUOUS"] and rgb.dtype == np.uint8
    np.testing.assert_array_equal(rgb[0, 0], [200, 100, 10])
    grey = images.read_grey(tmp_path / "c.png")
    assert grey.shape == (4, 6)
    np.testing.assert_array_equal(grey, cv2.imread(str(tmp_path / "c.png"), cv2.IMREAD_GRAYSCALE))
    with pytest.raises(images.ImageReadError, match="image not found"):
        images.read_grey(tmp_path / "none.png")


def test_truncation_is_judged_by_the_end_marker_near_the_end(tmp_path):
    img = np.random.default_rng(1).integers(0, 255, (64, 96, 3), np.uint8)
    _, jpg = cv2.imencode(".jpg", img)
    _, png = cv2.imencode(".png", img)
    # the JPEG end marker (2 bytes) must lie within the last 1024 bytes: 1022 bytes after it at most
    (tmp_path / "pad.jpg").write_bytes(jpg.tobytes() + b"\0" * 1022)
    assert images.read_rgb(tmp_path / "pad.jpg").shape == (64, 96, 3)
    (tmp_path / "far.jpg").write_bytes(jpg.tobytes() + b"\0" * 1023)
    with pytest.raises(images.ImageReadError, match="truncated"):
        images.read_rgb(tmp_path / "far.jpg")
    # PNG's IEND (4 bytes and a 4-byte CRC) within the last 64 bytes: 56 bytes after it at most
    (tmp_path / "pad.png").write_bytes(png.tobytes() + b"\0" * 56)
    assert images.read_rgb(tmp_path / "pad.png").shape == (64, 96, 3)
    (tmp_path / "far.png").write_bytes(png.tobytes() + b"\0" * 57)
    with pytest.raises(images.ImageReadError, match=r"far.png is truncated \(\d+ bytes"):
        images.read_rgb(tmp_path / "far.png")
    # a file that is neither JPEG nor PNG is never called truncated
    (tmp_path / "x.bmp").write_bytes(cv2.imencode(".bmp", img)[1].tobytes())
    assert images.read_rgb(tmp_path / "x.bmp").shape == (64, 96, 3)


class Plain:
    def __init__(self):
        self.a, self.b = 1, [2, 3]


class Slotted:
    __slots__ = ("x",)

    def __init__(self):
        self.x = 5


class Mapping(dict):
    pass


class Both(Plain):
    """Pickles its state as (dict, slots)."""
    __slots__ = ("x",)

    def __init__(self):
        super().__init__()
        self.x = 7


def _npy_bytes(obj, version=None) -> bytes:
    buf = pyio.BytesIO()
    arr = np.empty((), dtype=object)
    arr[()] = obj
    np.lib.format.write_array(buf, arr, version=version, allow_pickle=True)
    return buf.getvalue()


def test_object_npy_loads_data_never_code(tmp_path):
    data = {"names": ["a", "b"], "arr": np.arange(3.0), "t": (1, 2.5), "s": {1}, "o": Plain(),
            "d": Mapping(k=1)}
    (tmp_path / "o.npy").write_bytes(_npy_bytes(data))
    got = npfiles.load_pickled_npy(tmp_path / "o.npy")
    assert got["names"] == ["a", "b"] and got["t"] == (1, 2.5) and got["s"] == {1}
    np.testing.assert_array_equal(got["arr"], [0, 1, 2])
    assert isinstance(got["o"], npfiles.Record) and got["o"].a == 1 and got["o"].b == [2, 3]
    assert repr(got["o"]) == f"Record({__name__}.Plain)"
    assert got["d"].k == 1                                   # a dict subclass: its items as attributes
    (tmp_path / "s.npy").write_bytes(_npy_bytes(Slotted()))
    assert npfiles.load_pickled_npy(tmp_path / "s.npy").x == 5     # (None, slots) state
    (tmp_path / "b.npy").write_bytes(_npy_bytes(Both()))
    both = npfiles.load_pickled_npy(tmp_path / "b.npy")            # (dict, slots) state: both parts kept
    assert (both.a, both.b, both.x) == (1, [2, 3], 7)
    v2 = npfiles.load_pickled_npy(pyio.BytesIO(_npy_bytes([1, 2], version=(2, 0))), "v2")
    assert v2 == [1, 2]
    objs = np.array([np.arange(2), "x"], dtype=object)
    np.save(tmp_path / "a.npy", objs, allow_pickle=True)
    got = npfiles.load_pickled_npy(tmp_path / "a.npy")
    assert got.shape == (2,) and got[1] == "x"
    np.save(tmp_path / "f.npy", np.eye(2, dtype=np.float32))
    plain = npfiles.load_pickled_npy(tmp_path / "f.npy")
    assert plain.dtype == np.float32 and plain.shape == (2, 2)
    with pytest.raises(FileNotFoundError, match="missing file"):
        npfiles.load_pickled_npy(tmp_path / "none.npy")
    (tmp_path / "t.npy").write_bytes(b"not numpy")
    with pytest.raises(npfiles.UnsafeFileError, match=r"t.npy is not a .npy file"):
        npfiles.load_pickled_npy(tmp_path / "t.npy")
    bad = bytearray(_npy_bytes([1]))
    bad[-3:] = b"\xff\xff\xff"
    with pytest.raises(npfiles.UnsafeFileError, match="could not unpickle b.npy"):
        npfiles.load_pickled_npy(pyio.BytesIO(bytes(bad)), "b.npy")


def test_numpy_1_pickles_load_on_numpy_2(monkeypatch):
    """numpy 1.x writes numpy.core.multiarray (np.save pickles with protocol 3); numpy 2 has numpy._core,
    which the unpickler asks for (numpy.core is numpy 2's deprecated alias)."""
    arr = np.arange(4.0)
    raw = pickle.dumps(arr, protocol=3).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert b"numpy.core.multiarray" in raw
    asked = []
    real = npfiles.importlib.import_module
    monkeypatch.setattr(npfiles.importlib, "import_module", lambda name: asked.append(name) or real(name))
    got = npfiles._DataUnpickler(pyio.BytesIO(raw)).load()
    np.testing.assert_array_equal(got, arr)
    assert set(asked) == {"numpy._core.multiarray", "numpy"}
    scalar = pickle.dumps(np.float64(2.5), protocol=3).replace(b"numpy._core.multiarray", b"numpy.core.multiarray")
    assert npfiles._DataUnpickler(pyio.BytesIO(scalar)).load() == 2.5


def _global(module: str, name: str) -> bytes:
    """A protocol-3 pickle of `module.name()` (GLOBAL, EMPTY_TUPLE, NEWOBJ)."""
    return b"\x80\x03c" + module.encode() + b"\n" + name.encode() + b"\n)\x81."


def test_only_data_classes_resolve():
    """The builtin containers and OrderedDict resolve to themselves; the same names elsewhere, and
    any other builtin (eval, ...), become inert Records."""
    load = lambda raw: npfiles._DataUnpickler(pyio.BytesIO(raw)).load()
    import collections

    assert type(load(_global("builtins", "set"))) is set
    assert type(load(_global("builtins", "complex"))) is complex
    assert type(load(_global("collections", "OrderedDict"))) is collections.OrderedDict
    for module, name in (("builtins", "eval"), ("builtins", "object"), ("evil", "list"), ("evil", "OrderedDict"),
                         ("collections", "deque"), ("os", "system")):
        rec = load(_global(module, name))
        assert isinstance(rec, npfiles.Record) and rec._class == f"{module}.{name}", (module, name)
    data = {"c": complex(1, 2), "o": collections.OrderedDict(a=1), "s": {3}}
    assert load(pickle.dumps(data, protocol=3)) == data          # reduce through builtins / collections


def test_python_2_strings_are_latin1(tmp_path):
    """numpy 1 under Python 2 pickled str as bytes: read as latin-1 (as np.load does)."""
    buf = pyio.BytesIO()
    np.lib.format.write_array_header_1_0(buf, {"descr": "|O", "fortran_order": False, "shape": ()})
    buf.write(b"\x80\x02U\x02\xe9\xffq\x00.")                       # SHORT_BINSTRING of two non-ASCII bytes
    (tmp_path / "py2.npy").write_bytes(buf.getvalue())
    assert npfiles.load_pickled_npy(tmp_path / "py2.npy") == "\xe9\xff"


def test_npz_and_npy_reading(tmp_path):
    np.savez(tmp_path / "a.npz", x=np.arange(3), y=np.ones((2, 2), np.float32))
    got = npfiles.load_npz(tmp_path / "a.npz")
    assert sorted(got) == ["x", "y"] and got["y"].dtype == np.float32
    np.save(tmp_path / "b.npy", np.arange(5))
    assert list(npfiles.load_npz(tmp_path / "b.npy")) == [""]
    np.testing.assert_array_equal(npfiles.load_npz(tmp_path / "b.npy")[""], np.arange(5))
    np.save(tmp_path / "o.npy", np.array({"k": 1}, dtype=object), allow_pickle=True)
    assert npfiles.load_npz(tmp_path / "o.npy", objects=True)[""] == {"k": 1}
    with pytest.raises(npfiles.UnsafeFileError, match="o.npy: array '' holds pickled Python objects"):
        npfiles.load_npz(tmp_path / "o.npy")
    np.savez(tmp_path / "o.npz", names=np.array(["a", 1], dtype=object))
    assert list(npfiles.load_npz(tmp_path / "o.npz", objects=True)["names"]) == ["a", 1]
    with pytest.raises(npfiles.UnsafeFileError, match=r"o.npz: array 'names.npy' holds pickled Python objects; "
                                                 r"refusing to unpickle them \(they can run code\)"):
        npfiles.load_npz(tmp_path / "o.npz")
    with pytest.raises(FileNotFoundError, match="not found"):
        npfiles.load_npz(tmp_path / "none.npz")
    (tmp_path / "z.npz").write_bytes(b"PK not a zip")
    with pytest.raises(npfiles.UnsafeFileError, match="cannot read .*z.npz as npz"):
        npfiles.load_npz(tmp_path / "z.npz")
    import zipfile

    with zipfile.ZipFile(tmp_path / "j.npz", "w") as z:
        z.writestr("junk.npy", b"junk")
    with pytest.raises(npfiles.UnsafeFileError, match="j.npz: entry 'junk.npy' is not a readable .npy array"):
        npfiles.load_npz(tmp_path / "j.npz")
    bad = bytearray(_npy_bytes([1]))
    bad[-3:] = b"\xff\xff\xff"
    with zipfile.ZipFile(tmp_path / "p.npz", "w") as z:
        z.writestr("bad.npy", bytes(bad))
    with pytest.raises(npfiles.UnsafeFileError, match=r"could not unpickle .*p.npz:bad.npy"):
        npfiles.load_npz(tmp_path / "p.npz", objects=True)
    buf = pyio.BytesIO()
    np.lib.format.write_array(buf, np.arange(3), version=(2, 0))
    with zipfile.ZipFile(tmp_path / "v2.npz", "w") as z:
        z.writestr("v.npy", buf.getvalue())
        z.writestr("plain", buf.getvalue())                  # an entry not named .npy keeps its name
    got = npfiles.load_npz(tmp_path / "v2.npz")
    assert sorted(got) == ["plain", "v"]
    np.testing.assert_array_equal(got["v"], np.arange(3))


def test_atomic_writes_leave_no_half_file(tmp_path):
    target = tmp_path / "new" / "deeper" / "f.txt"
    atomic.atomic_write_text(target, "one")
    assert target.read_text() == "one"
    with pytest.raises(RuntimeError):
        with atomic.atomic_open(target) as f:
            f.write("half")
            raise RuntimeError("interrupted")
    assert target.read_text() == "one" and sorted(p.name for p in target.parent.iterdir()) == ["f.txt"]
    atomic.atomic_write_bytes(tmp_path / "b.bin", b"\x00\x01")
    assert (tmp_path / "b.bin").read_bytes() == b"\x00\x01"
    atomic.atomic_savez(tmp_path / "a.npz", x=np.arange(2))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npz")["x"], [0, 1])
    atomic.atomic_save_npy(tmp_path / "a.npy", np.eye(2))
    np.testing.assert_array_equal(np.load(tmp_path / "a.npy"), np.eye(2))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a.npy", "a.npz", "b.bin", "new"]
