"""DSEC reader: exact windows, rectification, samples, splits, timestamp files and clear errors.

The fixtures are tiny DSEC-format folders written here with h5py + hdf5plugin (``write_tiny_dsec``).
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from ematch_jax.errors import DataError

H, W = 16, 24
T_OFFSET = 7_000_000_123
DURATION_US = 650_000


def write_events_h5(path: Path, x, y, t, p, t_offset: int = T_OFFSET, *, drop: str | None = None) -> None:
    """A DSEC ``events.h5`` (Blosc/ZSTD like DSEC's); ``drop`` leaves one dataset out."""
    import h5py
    import hdf5plugin

    path.parent.mkdir(parents=True, exist_ok=True)
    n_ms = int(t[-1]) // 1000 + 2 if len(t) else 1
    ms_to_idx = np.searchsorted(t, np.arange(n_ms) * 1000, side="left").astype(np.uint64)
    comp = hdf5plugin.Blosc(cname="zstd", clevel=1, shuffle=hdf5plugin.Blosc.SHUFFLE)
    with h5py.File(path, "w") as f:
        data = {"events/x": np.asarray(x, np.uint16), "events/y": np.asarray(y, np.uint16),
                "events/t": np.asarray(t, np.uint32), "events/p": np.asarray(p, np.uint8),
                "ms_to_idx": ms_to_idx}
        for k, v in data.items():
            if k != drop:
                f.create_dataset(k, data=v, chunks=(max(1, min(len(v), 4096)),), **comp)
        if drop != "t_offset":
            f.create_dataset("t_offset", data=np.int64(t_offset))


def write_rectify_h5(path: Path, rmap: np.ndarray) -> None:
    import h5py

    path.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(path, "w") as f:
        f.create_dataset("rectify_map", data=np.asarray(rmap, np.float32))


def rectify_map(shift=(0.3, -0.6)) -> np.ndarray:
    yy, xx = np.mgrid[0:H, 0:W].astype(np.float32)
    return np.stack([xx + shift[0], yy + shift[1]], axis=-1)


def random_events(seed: int, n: int = 6000):
    rng = np.random.default_rng(seed)
    t = np.sort(rng.integers(0, DURATION_US, n))
    t[:3] = [0, 0, 1]  # several events per microsecond, as in DSEC
    t[100:110] = t[100]
    return rng.integers(0, W, n), rng.integers(0, H, n), t, rng.integers(0, 2, n)


def write_tiny_dsec(root: Path, train=("seq_a", "seq_b"), test=("seq_t",), splits: dict | None = None) -> dict:
    """Tiny DSEC-format folder: per sequence left/right events, flow (3 maps) and disparity (4 maps)."""
    from ematch_jax.data.gt_png import write_disparity_png, write_flow_png

    facts = {}
    rng = np.random.default_rng(0)
    for k, seq in enumerate(list(train) + list(test)):
        split = "train" if seq in train else "test"
        ev = {}
        for c, cam in enumerate(("left", "right")):
            e = random_events(10 * k + c)
            d = root / f"{split}_events" / seq / "events" / cam
            write_events_h5(d / "events.h5", *e)
            write_rectify_h5(d / "rectify_map.h5", rectify_map((0.3 + c, -0.6)))
            ev[cam] = e
        flow_rows = [(T_OFFSET + 150_321 + 100_000 * i, T_OFFSET + 250_321 + 100_000 * i) for i in range(3)]
        disp_rows = [T_OFFSET + 120_007 + 100_000 * i for i in range(4)]
        facts[seq] = {"events": ev, "flow_rows": flow_rows, "disp_rows": disp_rows, "flow": [], "disp": []}
        if split == "train":
            fd = root / "train_optical_flow" / seq / "flow"
            for i in range(3):  # names step by 2, and 000010 sorts after 000008 numerically
                flow = np.round(rng.normal(0, 3, (H, W, 2)) * 128) / 128
                valid = rng.random((H, W)) > 0.3
                write_flow_png(fd / "forward" / f"{4 + 3 * i * 2:06d}.png", flow, valid)
                facts[seq]["flow"].append((flow.astype(np.float32), valid, 4 + 6 * i))
            (fd / "forward_timestamps.txt").write_text(
                "# from_timestamp_us, to_timestamp_us\n" + "".join(f"{a}, {b}\n" for a, b in flow_rows))
            dd = root / "train_disparity" / seq / "disparity"
            for i in range(4):
                disp = np.round(rng.uniform(0, 20, (H, W)) * 256) / 256 * (rng.random((H, W)) > 0.4)
                write_disparity_png(dd / "event" / f"{2 * i:06d}.png", disp)
                facts[seq]["disp"].append(disp.astype(np.float32))
            (dd / "timestamps.txt").write_text("".join(f"{t}\n" for t in disp_rows))
        else:
            (root / "test_forward_optical_flow_timestamps").mkdir(parents=True, exist_ok=True)
            (root / "test_disparity_timestamps").mkdir(parents=True, exist_ok=True)
            (root / "test_forward_optical_flow_timestamps" / f"{seq}.csv").write_text(
                "from_timestamp_us, to_timestamp_us, file_index\n"
                + "".join(f"{a}, {b}, {10 * i}\n" for i, (a, b) in enumerate(flow_rows)))
            (root / "test_disparity_timestamps" / f"{seq}.csv").write_text(
                "timestamp_us, file_index\n" + "".join(f"{t}, {20 * i}\n" for i, t in enumerate(disp_rows)))
    if splits is not None:
        (root / "ematch_splits.json").write_text(json.dumps(splits))
    return facts


def brute_force(events, t0, t1, rmap, t_offset=T_OFFSET):
    """Reference window: every event in [t0, t1), rectified, inside the frame."""
    x, y, t, p = events
    tg = t.astype(np.int64) + t_offset
    m = (tg >= t0) & (tg < t1)
    r = rmap[y[m], x[m]]
    inside = (r[:, 0] >= 0) & (r[:, 0] < W) & (r[:, 1] >= 0) & (r[:, 1] < H)
    return {"x": r[inside, 0], "y": r[inside, 1], "t": tg[m][inside], "p": np.where(p[m][inside] > 0, 1, -1)}


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    root = tmp_path_factory.mktemp("dsec")
    facts = write_tiny_dsec(root, splits={"flow": {"val": ["seq_b"]}, "disparity": {"val": ["seq_b"]}})
    return root, facts


# ----------------------------------------------------------------------------- events.h5
@pytest.mark.quick
def test_read_events_exact_windows(tiny):
    from ematch_jax.data.dsec import EventSlicer, read_events, read_rectify_map

    root, facts = tiny
    d = root / "train_events" / "seq_a" / "events" / "left"
    rmap = read_rectify_map(d / "rectify_map.h5")
    assert rmap.shape == (H, W, 2) and rmap.dtype == np.float32
    ev = facts["seq_a"]["events"]["left"]
    s = EventSlicer(d / "events.h5", rectify_map=rmap)
    assert s.t_offset == T_OFFSET and s.num_events == len(ev[0])
    t_events = ev[2] + T_OFFSET
    # windows on and off millisecond boundaries, on event times, at the very start, empty ones
    edges = [(T_OFFSET, T_OFFSET + 1), (T_OFFSET + 1000, T_OFFSET + 2000), (T_OFFSET + 123_456, T_OFFSET + 223_456),
             (int(t_events[100]), int(t_events[100]) + 1), (int(t_events[100]), int(t_events[111])),
             (T_OFFSET + 5, T_OFFSET + 5), (T_OFFSET + 599_999, T_OFFSET + 650_000)]
    for t0, t1 in edges:
        got = s.read(t0, t1)
        ref = brute_force(ev, t0, t1, rmap)
        assert got["x"].dtype == np.float32 and got["t"].dtype == np.int64 and got["p"].dtype == np.int8
        for k in "xytp":
            np.testing.assert_array_equal(got[k], ref[k], err_msg=f"{k} of [{t0}, {t1})")
        assert np.all((got["t"] >= t0) & (got["t"] < t1))
    # some events fall outside the frame after rectification (y shifted by -0.6) and are dropped
    raw = s.read(T_OFFSET, T_OFFSET + DURATION_US, rectify=False)
    assert len(raw["x"]) == len(ev[0]) > len(s.read(T_OFFSET, T_OFFSET + DURATION_US)["x"])
    # the one-shot function, with a map path
    got = read_events(d / "events.h5", T_OFFSET + 1000, T_OFFSET + 9000, rectify_map=d / "rectify_map.h5")
    np.testing.assert_array_equal(got["t"], brute_force(ev, T_OFFSET + 1000, T_OFFSET + 9000, rmap)["t"])
    # a window reaching past the end is clipped to the recording
    tail = s.read(T_OFFSET + 640_000, T_OFFSET + 10_000_000)
    np.testing.assert_array_equal(tail["t"], brute_force(ev, T_OFFSET + 640_000, T_OFFSET + 10**7, rmap)["t"])


@pytest.mark.quick
def test_events_errors(tmp_path, tiny):
    from ematch_jax.data.dsec import EventSlicer, read_events, read_rectify_map

    root, _ = tiny
    good = root / "train_events" / "seq_a" / "events" / "left" / "events.h5"
    with pytest.raises(DataError, match="missing.h5: file not found"):
        read_events(tmp_path / "missing.h5", 0, 1)
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"this is not hdf5" * 10)
    with pytest.raises(DataError, match="junk.h5: not a readable HDF5"):
        EventSlicer(junk)
    e = random_events(3, 300)
    for key in ("ms_to_idx", "events/p", "t_offset"):
        f = tmp_path / f"no_{key.replace('/', '_')}.h5"
        write_events_h5(f, *e, drop=key)
        with pytest.raises(DataError, match=f"{f.name}: missing dataset '{key}'"):
            EventSlicer(f)
    with pytest.raises(DataError, match="outside the recording"):
        read_events(good, T_OFFSET + 10**9, T_OFFSET + 10**9 + 100_000)
    with pytest.raises(DataError, match="outside the recording"):
        read_events(good, 0, 100_000)  # forgot t_offset
    with pytest.raises(DataError, match="before its start"):
        read_events(good, T_OFFSET + 2000, T_OFFSET + 1000)
    # a rectify map that does not fit the events, and a broken map file
    small = tmp_path / "small_map.h5"
    write_rectify_h5(small, np.zeros((4, 4, 2)))
    with pytest.raises(DataError, match="do not fit the 4x4 rectify map"):
        read_events(good, T_OFFSET, T_OFFSET + 100_000, rectify_map=small)
    badmap = tmp_path / "badmap.h5"
    write_rectify_h5(badmap, np.zeros((4, 4, 3)))
    with pytest.raises(DataError, match="badmap.h5: 'rectify_map' has shape"):
        read_rectify_map(badmap)


# ----------------------------------------------------------------------------- timestamp files
@pytest.mark.quick
def test_timestamp_files(tmp_path):
    from ematch_jax.data.dsec import read_disparity_timestamps, read_flow_timestamps, read_test_csv

    f = tmp_path / "forward_timestamps.txt"
    f.write_text("# from_timestamp_us, to_timestamp_us\n49599300523, 49599400524\n49599400524, 49599500523\n")
    np.testing.assert_array_equal(read_flow_timestamps(f), [[49599300523, 49599400524], [49599400524, 49599500523]])
    assert read_flow_timestamps(f).dtype == np.int64
    d = tmp_path / "timestamps.txt"
    d.write_text("100\n200\n\n300\n")
    np.testing.assert_array_equal(read_disparity_timestamps(d), [100, 200, 300])
    c = tmp_path / "seq.csv"
    c.write_text("from_timestamp_us, to_timestamp_us, file_index\n10, 20, 0\n30, 40, 10\n")
    np.testing.assert_array_equal(read_test_csv(c, "flow"), [[10, 20, 0], [30, 40, 10]])
    c2 = tmp_path / "d.csv"
    c2.write_text("timestamp_us, file_index\n10, 0\n30, 20\n")
    np.testing.assert_array_equal(read_test_csv(c2, "disparity"), [[10, 0], [30, 20]])
    for text, msg in [("# h\n1, x\n", r"forward_timestamps.txt:2: 'x' is not a number"),
                      ("# h\n5, 4\n", "to_timestamp 4 <= from_timestamp 5"),
                      ("# h\n5\n", "expected 2 comma-separated values"),
                      ("# only a header\n", "no timestamp rows"),
                      ("# h\n1, 2.5\n", "not an integer"),
                      ("# h\n10, 20\n5, 30\n", "not strictly increasing")]:
        f.write_text(text)
        with pytest.raises(DataError, match=msg):
            read_flow_timestamps(f)
    with pytest.raises(DataError, match="nope.txt: file not found"):
        read_disparity_timestamps(tmp_path / "nope.txt")


# ----------------------------------------------------------------------------- samples
@pytest.mark.quick
def test_flow_samples(tiny):
    from ematch_jax.data.dsec import DSECFlow, read_rectify_map
    from ematch_jax.data.voxel import voxel_grid_numpy

    root, facts = tiny
    ds = DSECFlow(root, "train")
    assert ds.sequences == ["seq_a"] and len(ds) == 3
    rmap = read_rectify_map(root / "train_events" / "seq_a" / "events" / "left" / "rectify_map.h5")
    for i in (0, 2):
        item = ds[i]
        assert item["v0"].shape == item["v1"].shape == (H, W, 15) and item["v0"].dtype == np.float32
        assert item["flow"].shape == (H, W, 2) and item["flow"].dtype == np.float32 and item["valid"].dtype == bool
        t_from, t_to = facts["seq_a"]["flow_rows"][i]
        assert item["sequence"] == "seq_a" and int(item["index"]) == i
        assert int(item["t_from_us"]) == t_from and int(item["t_to_us"]) == t_to
        flow, valid, name = facts["seq_a"]["flow"][i]
        assert int(item["file_index"]) == name  # k-th row <-> k-th PNG in numeric order
        np.testing.assert_array_equal(item["valid"], valid)
        np.testing.assert_array_equal(item["flow"][valid], flow[valid])
        for key, t1 in (("v0", t_from), ("v1", t_to)):
            e = brute_force(facts["seq_a"]["events"]["left"], t1 - 100_000, t1, rmap)
            ref = voxel_grid_numpy(e["x"], e["y"], e["t"], e["p"], bins=15, height=H, width=W)
            np.testing.assert_allclose(item[key], ref, atol=2e-5)
            assert np.count_nonzero(item[key]) > 100
    assert ds[-1]["index"] == 2
    with pytest.raises(IndexError):
        ds[3]
    assert DSECFlow(root, "val").sequences == ["seq_b"]
    assert len(DSECFlow(root, "train", sequences=["seq_a", "seq_b"], bins=5)) == 6
    assert DSECFlow(root, "train", bins=5, dt_us=50_000)[0]["v0"].shape == (H, W, 5)


@pytest.mark.quick
def test_disparity_and_test_samples(tiny):
    from ematch_jax.data.dsec import DSECDisparity, DSECFlow, read_rectify_map
    from ematch_jax.data.voxel import voxel_grid_numpy

    root, facts = tiny
    ds = DSECDisparity(root, "train", bins=5)
    assert len(ds) == 4
    item = ds[1]
    t = facts["seq_a"]["disp_rows"][1]
    assert int(item["t_us"]) == t and item["disparity"].shape == (H, W)
    np.testing.assert_array_equal(item["disparity"], facts["seq_a"]["disp"][1])
    np.testing.assert_array_equal(item["valid"], facts["seq_a"]["disp"][1] > 0)
    for key, cam in (("v0", "left"), ("v1", "right")):
        rmap = read_rectify_map(root / "train_events" / "seq_a" / "events" / cam / "rectify_map.h5")
        e = brute_force(facts["seq_a"]["events"][cam], t - 100_000, t, rmap)
        ref = voxel_grid_numpy(e["x"], e["y"], e["t"], e["p"], bins=5, height=H, width=W)
        np.testing.assert_allclose(item[key], ref, atol=2e-5)
    # test split: CSV timestamps, file_index, no ground truth
    tf = DSECFlow(root, "test", bins=5)
    assert tf.sequences == ["seq_t"] and len(tf) == 3
    it = tf[1]
    assert "flow" not in it and "valid" not in it and int(it["file_index"]) == 10
    assert int(it["t_from_us"]) == facts["seq_t"]["flow_rows"][1][0] and it["v0"].shape == (H, W, 5)
    td = DSECDisparity(root, "test", bins=5)
    assert len(td) == 4 and int(td[3]["file_index"]) == 60 and "disparity" not in td[3]


@pytest.mark.quick
def test_splits_and_sequence_names(tmp_path, tiny):
    from ematch_jax.data.dsec import DEFAULT_VAL, DSECFlow, list_sequences

    root, _ = tiny
    assert list_sequences(root, "flow", "train") == ["seq_a"]
    assert list_sequences(root, "disparity", "val") == ["seq_b"]
    assert list_sequences(root, "flow", "test") == ["seq_t"]
    with pytest.raises(DataError, match="no flow training sequence"):
        DSECFlow(root, "train", sequences=["nope"])
    # without ematch_splits.json: DSEC's names -> the documented default; unknown names -> every 5th
    dsec = tmp_path / "dsec_names"
    names = ["thun_00_a", "zurich_city_09_a", "zurich_city_11_b", "zurich_city_02_a"]
    other = tmp_path / "other"
    for r, ns in ((dsec, names), (other, [f"s{i:02d}" for i in range(11)])):
        for n in ns:
            (r / "train_optical_flow" / n).mkdir(parents=True)
            (r / "train_events" / n).mkdir(parents=True)
    assert list_sequences(dsec, "flow", "val") == sorted(DEFAULT_VAL["flow"])
    assert list_sequences(dsec, "flow", "train") == ["thun_00_a", "zurich_city_02_a"]
    assert list_sequences(other, "flow", "val") == ["s04", "s09"]
    assert len(list_sequences(other, "flow", "train")) == 9
    assert set(DEFAULT_VAL["flow"]) <= set(DEFAULT_VAL["disparity"])
    (other / "ematch_splits.json").write_text('{"flow": {"val": "s01"}}')
    with pytest.raises(DataError, match="ematch_splits.json"):
        list_sequences(other, "flow", "val")
    with pytest.raises(DataError, match="data directory not found"):
        list_sequences(tmp_path / "nothing", "flow", "train")


@pytest.mark.quick
def test_dataset_errors(tmp_path):
    from ematch_jax.data.dsec import DSECDisparity, DSECFlow

    root = tmp_path / "d"
    write_tiny_dsec(root, train=("seq_a",), test=())
    fd = root / "train_optical_flow" / "seq_a" / "flow"
    (fd / "forward" / "000004.png").unlink()
    with pytest.raises(DataError, match="2 flow PNGs in forward/ but 3 rows"):
        DSECFlow(root, "train")
    ts = root / "train_disparity" / "seq_a" / "disparity" / "timestamps.txt"
    ts.write_text("12\nabc\n")
    with pytest.raises(DataError, match="timestamps.txt:2: 'abc' is not a number"):
        DSECDisparity(root, "train")
    ts.write_text("".join(f"{T_OFFSET + 10**9 + i}\n" for i in range(4)))  # after the recording
    ds = DSECDisparity(root, "train")
    with pytest.raises(DataError, match="outside the recording"):
        ds[0]
    (root / "train_events" / "seq_a" / "events" / "right" / "events.h5").unlink()
    ts.write_text("".join(f"{T_OFFSET + 200_000 + i}\n" for i in range(4)))
    with pytest.raises(DataError, match="right/events.h5: file not found"):
        DSECDisparity(root, "train")[0]


@pytest.mark.quick
def test_sequence_without_events_is_named(tmp_path):
    """Labels (or test timestamps) of a sequence whose events folder is missing: an error naming the sequence,
    for both tasks and the test split, not a sequence dropped without a word."""
    import shutil

    from ematch_jax.data.dsec import DSECDisparity, DSECFlow, list_sequences

    root = tmp_path / "d"
    write_tiny_dsec(root, splits={"flow": {"val": ["seq_b"]}, "disparity": {"val": ["seq_b"]}})
    shutil.rmtree(root / "train_events" / "seq_b")
    for task, cls in (("flow", DSECFlow), ("disparity", DSECDisparity)):
        with pytest.raises(DataError, match=r"train_events: no event folder for 1 sequence\(s\) that have "
                                            rf"{task} ground truth .*: seq_b"):
            cls(root, "train")
    shutil.rmtree(root / "test_events" / "seq_t")
    with pytest.raises(DataError, match=r"test_events: no event folder .* flow test timestamps .*: seq_t"):
        list_sequences(root, "flow", "test")



@pytest.mark.quick
def test_stale_index_and_unsorted_times(tmp_path):
    """A monotonic but stale ``ms_to_idx`` and unsorted ``events/t`` are errors naming the file, not wrong windows."""
    import h5py

    from ematch_jax.data.dsec import read_events

    x, y, t, p = random_events(5, 3000)
    good = tmp_path / "good.h5"
    write_events_h5(good, x, y, t, p)
    t0, t1 = T_OFFSET + 200_000, T_OFFSET + 300_000
    ref = brute_force((x, y, t, p), t0, t1, rectify_map())
    np.testing.assert_array_equal(read_events(good, t0, t1, rectify_map=rectify_map())["t"], ref["t"])

    stale = tmp_path / "stale.h5"  # the index of an earlier cut of the recording: shifted by 40 events
    write_events_h5(stale, x, y, t, p)
    with h5py.File(stale, "r+") as f:
        m = f["ms_to_idx"][()]
        f["ms_to_idx"][...] = np.minimum(m + 40, len(t)).astype(np.uint64)
    with pytest.raises(DataError, match=r"stale.h5: 'ms_to_idx' does not match 'events/t'"):
        read_events(stale, t0, t1)

    shuffled = tmp_path / "unsorted.h5"
    t_bad = t.copy()
    i = int(np.searchsorted(t, 250_000))
    t_bad[i], t_bad[i + 5] = t_bad[i + 5] + 1, t_bad[i] - 1
    write_events_h5(shuffled, x, y, t_bad, p)
    with pytest.raises(DataError, match=r"unsorted.h5: 'events/t' is not sorted \(event \d+ at"):
        read_events(shuffled, t0, t1)


@pytest.mark.quick
def test_without_hdf5plugin(tmp_path):
    """Without hdf5plugin an uncompressed events.h5 reads, and a Blosc-compressed one names its missing filter."""
    import subprocess
    import sys

    import h5py

    x, y, t, p = random_events(6, 500)
    compressed = tmp_path / "blosc.h5"
    write_events_h5(compressed, x, y, t, p)
    plain = tmp_path / "plain.h5"
    with h5py.File(plain, "w") as f:
        for k, v in {"events/x": x.astype(np.uint16), "events/y": y.astype(np.uint16), "events/t": t.astype(np.uint32),
                     "events/p": p.astype(np.uint8),
                     "ms_to_idx": np.searchsorted(t, np.arange(t[-1] // 1000 + 2) * 1000).astype(np.uint64)}.items():
            f.create_dataset(k, data=v)
        f.create_dataset("t_offset", data=np.int64(T_OFFSET))
    code = (
        "import sys; sys.modules['hdf5plugin'] = None\n"  # import hdf5plugin -> ImportError
        "from ematch_jax.data.events_h5 import read_events\n"
        "from ematch_jax.errors import DataError\n"
        f"ev = read_events({str(plain)!r}, {T_OFFSET}, {T_OFFSET + 100_000})\n"
        "print('plain', len(ev['t']))\n"
        "try:\n"
        f"    read_events({str(compressed)!r}, {T_OFFSET}, {T_OFFSET + 100_000})\n"
        "except DataError as e:\n"
        "    print('error', e)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    n = int(((t >= 0) & (t < 100_000)).sum())
    assert f"plain {n}" in out.stdout
    assert "blosc.h5: 'events/t' is compressed with the HDF5 filter blosc (id 32001), which is not available" \
        in out.stdout, out.stdout


@pytest.mark.quick
def test_ground_truth_of_the_wrong_size(tmp_path, tiny):
    """A ground-truth PNG whose size is not the sequence's frame: an error naming the PNG, when read and when
    cached (nothing is cached from it), not a traceback later in training."""
    import shutil

    from ematch_jax.data.cache import build_cache
    from ematch_jax.data.dsec import DSECDisparity, DSECFlow
    from ematch_jax.data.gt_png import write_disparity_png, write_flow_png

    root = tmp_path / "d"
    shutil.copytree(tiny[0], root)
    flow_png = root / "train_optical_flow" / "seq_a" / "flow" / "forward" / "000010.png"
    write_flow_png(flow_png, np.zeros((H, W + 8, 2)))
    disp_png = root / "train_disparity" / "seq_a" / "disparity" / "event" / "000002.png"
    write_disparity_png(disp_png, np.ones((H - 4, W)))
    flow, disp = DSECFlow(root, "train", sequences=["seq_a"]), DSECDisparity(root, "train", sequences=["seq_a"])
    assert flow.ground_truth(0)["flow"].shape == (H, W, 2)  # the intact ones still read
    with pytest.raises(DataError, match=rf"000010.png: ground truth is {W + 8}x{H} but the sequence's frame is {W}x{H}"):
        flow[1]
    with pytest.raises(DataError, match=rf"000002.png: ground truth is {W}x{H - 4} but the sequence's frame is {W}x{H}"):
        build_cache(disp, tmp_path / "cache", progress=False, log=None)
    assert not list((tmp_path / "cache").rglob("000001.gt.npy"))
