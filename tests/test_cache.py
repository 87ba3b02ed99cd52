"""Voxel cache: cache-voxels writes it (atomically, resumably), the readers use it, stale caches are refused."""
from __future__ import annotations

import json

import numpy as np
import pytest

from ematch_jax.cli import main
from ematch_jax.errors import DataError
from test_dsec import write_tiny_dsec  # the tiny DSEC-format fixture writer


@pytest.fixture(scope="module")
def root(tmp_path_factory):
    r = tmp_path_factory.mktemp("dsec_cache")
    write_tiny_dsec(r, train=("seq_a", "seq_b"), test=("seq_t",),
                    splits={"flow": {"val": ["seq_b"]}, "disparity": {"val": ["seq_b"]}})
    return r


@pytest.mark.quick
def test_cache_roundtrip_resume_and_readers(root, tmp_path, capsys):
    from ematch_jax.data.dsec import DSECDisparity, DSECFlow

    out = tmp_path / "cache"
    assert main(["cache-voxels", "--data", str(root), "--task", "both", "--split", "train", "--out", str(out),
                 "--bins", "5", "--no-progress"]) == 0
    assert "7 samples written" in capsys.readouterr().out  # 3 flow + 4 disparity of seq_a
    head = json.loads((out / "flow" / "cache.json").read_text())
    assert {k: v for k, v in head.items() if k != "sources"} == \
        {"format": 2, "task": "flow", "bins": 5, "dt_us": 100_000, "dtype": "float32"}
    assert sorted(head["sources"]) == ["train/seq_a"]
    files = sorted(p.name for p in (out / "flow" / "train" / "seq_a").iterdir())
    assert files == ["000000.gt.npy", "000000.npy", "000001.gt.npy", "000001.npy", "000002.gt.npy", "000002.npy"]
    assert not list(out.rglob("*.tmp*"))
    # the cached samples are the raw ones, exactly (float32)
    for cls, key in ((DSECFlow, "flow"), (DSECDisparity, "disparity")):
        raw, cached = cls(root, "train", bins=5), cls(root, "train", bins=5, cache_dir=out)
        assert cached.cache is not None and len(raw) == len(cached)
        for i in range(len(raw)):
            a, b = raw[i], cached[i]
            assert sorted(a) == sorted(b)
            for k in ("v0", "v1", key, "valid"):
                assert b[k].dtype == a[k].dtype
                np.testing.assert_array_equal(a[k], b[k], err_msg=f"{cls.__name__}[{i}] {k}")
            assert b["sequence"] == a["sequence"] and b["t_us" if key == "disparity" else "t_from_us"] == \
                a["t_us" if key == "disparity" else "t_from_us"]
    # a second run resumes: nothing to do; then val and test join the same cache
    assert main(["cache-voxels", "--data", str(root), "--task", "flow", "--out", str(out), "--bins", "5",
                 "--no-progress"]) == 0
    assert "0 samples written, 3 already cached" in capsys.readouterr().out
    (out / "flow" / "train" / "seq_a" / "000001.npy").unlink()  # an interrupted run
    assert main(["cache-voxels", "--data", str(root), "--task", "flow", "--split", "all", "--out", str(out),
                 "--bins", "5", "--no-progress"]) == 0
    assert "7 samples written, 2 already cached" in capsys.readouterr().out  # 1 train + 3 val + 3 test
    test = DSECFlow(root, "test", bins=5, cache_dir=out)
    np.testing.assert_array_equal(test[2]["v1"], DSECFlow(root, "test", bins=5)[2]["v1"])
    assert "flow" not in test[2] and int(test[2]["file_index"]) == 20
    # a sample missing from the cache falls back to the event files
    (out / "flow" / "train" / "seq_b" / "000000.npy").unlink()
    np.testing.assert_array_equal(DSECFlow(root, "val", bins=5, cache_dir=out)[0]["v0"],
                                  DSECFlow(root, "val", bins=5)[0]["v0"])


@pytest.mark.quick
def test_float16_and_invalidation(root, tmp_path, capsys):
    from ematch_jax.data.dsec import DSECFlow

    out = tmp_path / "c16"
    assert main(["cache-voxels", "--data", str(root), "--task", "flow", "--out", str(out), "--bins", "5",
                 "--dtype", "float16", "--no-progress"]) == 0
    raw, c16 = DSECFlow(root, "train", bins=5), DSECFlow(root, "train", bins=5, cache_dir=out)
    a, b = raw[1], c16[1]
    assert b["v0"].dtype == np.float32
    np.testing.assert_allclose(b["v0"], a["v0"], rtol=2**-11, atol=1e-7)
    np.testing.assert_array_equal(b["flow"], a["flow"])  # ground truth stays exact
    # readers refuse a cache built with other settings; the builder replaces it
    with pytest.raises(DataError, match=r"cache was built with bins=5 but bins=15 is asked for"):
        DSECFlow(root, "train", bins=15, cache_dir=out)
    with pytest.raises(DataError, match=r"built with dt_us=100000 but dt_us=50000"):
        DSECFlow(root, "train", bins=5, dt_us=50_000, cache_dir=out)
    with pytest.raises(DataError, match="no flow voxel cache here"):
        DSECFlow(root, "train", bins=5, cache_dir=tmp_path / "empty")
    stale = out / "flow" / "train" / "seq_a" / "000000.npy"
    assert main(["cache-voxels", "--data", str(root), "--task", "flow", "--out", str(out), "--bins", "7",
                 "--no-progress"]) == 0
    assert "3 samples written, 0 already cached" in capsys.readouterr().out
    assert np.load(stale).shape[-1] == 7 and np.load(stale).dtype == np.float32
    assert DSECFlow(root, "train", bins=7, cache_dir=out)[0]["v0"].shape[-1] == 7
    # a corrupt cache file is an error naming it
    stale.write_bytes(b"garbage")
    with pytest.raises(DataError, match="000000.npy: corrupt cache file"):
        DSECFlow(root, "train", bins=7, cache_dir=out)[0]
    # CLI: a missing data folder is a clear error, not a traceback
    assert main(["cache-voxels", "--data", str(tmp_path / "nope"), "--task", "flow", "--out", str(out),
                 "--no-progress"]) == 1
    assert "data directory not found" in capsys.readouterr().err


@pytest.mark.quick
def test_cache_of_other_data_is_refused(root, tmp_path, capsys):
    """A cache made from another dataset (or from this one before its events or ground truth changed) is refused
    by the readers, naming the sequence; the builder remakes only the sequences whose data changed."""
    import shutil

    from ematch_jax.data.dsec import DSECDisparity, DSECFlow
    from ematch_jax.data.gt_png import write_flow_png
    from test_dsec import random_events, write_events_h5

    out = tmp_path / "cache"
    assert main(["cache-voxels", "--data", str(root), "--task", "both", "--split", "train", "--out", str(out),
                 "--bins", "5", "--no-progress"]) == 0
    moved = tmp_path / "moved"  # the same data elsewhere: the cache still serves it
    shutil.copytree(root, moved)
    assert DSECFlow(moved, "train", bins=5, cache_dir=out).cache is not None
    other = tmp_path / "other"  # same names, other recording and labels
    write_tiny_dsec(other, train=("seq_a", "seq_b"), test=("seq_t",),
                    splits={"flow": {"val": ["seq_b"]}, "disparity": {"val": ["seq_b"]}})
    write_events_h5(other / "train_events" / "seq_a" / "events" / "right" / "events.h5", *random_events(99))
    write_flow_png(other / "train_optical_flow" / "seq_a" / "flow" / "forward" / "000004.png", np.ones((16, 24, 2)))
    for cls in (DSECFlow, DSECDisparity):
        with pytest.raises(DataError, match=r"cache.json: the cached samples of train/seq_a were made from other data"):
            cls(other, "train", bins=5, cache_dir=out)
    # the ground truth alone changed: refused too (eval would score against the old labels)
    write_flow_png(moved / "train_optical_flow" / "seq_a" / "flow" / "forward" / "000004.png", np.ones((16, 24, 2)))
    with pytest.raises(DataError, match=r"train/seq_a were made from other data than .*moved"):
        DSECFlow(moved, "train", bins=5, cache_dir=out)
    # the builder replaces the changed sequence; the fresh cache reads exactly the new data
    assert main(["cache-voxels", "--data", str(other), "--task", "disparity", "--out", str(out), "--bins", "5",
                 "--no-progress"]) == 0
    assert "4 samples written, 0 already cached" in capsys.readouterr().out
    fresh, raw = DSECDisparity(other, "train", bins=5, cache_dir=out), DSECDisparity(other, "train", bins=5)
    np.testing.assert_array_equal(fresh[1]["v1"], raw[1]["v1"])
    np.testing.assert_array_equal(fresh[1]["disparity"], raw[1]["disparity"])
    # a cache of the earlier format (no fingerprints) is not used
    head = out / "flow" / "cache.json"
    head.write_text(json.dumps(dict(json.loads(head.read_text()), format=1)))
    with pytest.raises(DataError, match="cache was built with format=1 but format=2"):
        DSECFlow(root, "train", bins=5, cache_dir=out)


@pytest.mark.quick
def test_unknown_sequence_is_an_error(root, tmp_path, capsys):
    out = tmp_path / "cache"
    assert main(["cache-voxels", "--data", str(root), "--task", "both", "--split", "all", "--out", str(out),
                 "--sequences", "seq_a", "seq_x", "--no-progress"]) == 1
    err = capsys.readouterr().err
    assert "no sequence seq_x in the both all split(s) (there: seq_a, seq_b, seq_t)" in err
    assert not out.exists()
    assert main(["cache-voxels", "--data", str(root), "--task", "flow", "--split", "all", "--out", str(out),
                 "--sequences", "seq_t", "--bins", "5", "--no-progress"]) == 0  # a name in one split of several
    assert "3 samples written" in capsys.readouterr().out


@pytest.mark.quick
def test_cache_files_are_parsed_one_at_a_time(tmp_path, monkeypatch):
    """The loader's prefetch threads read cache files at once; ``np.load`` parses their headers with ``ast``, which
    CPython 3.11 cannot do in two threads at once (python/cpython#106905: a SystemError that stopped a training
    run here): ``VoxelCache`` loads one file at a time, and every thread gets its arrays."""
    import threading

    import numpy as np

    from ematch_jax.data import cache as cache_mod

    paths = []
    for i in range(8):
        p = tmp_path / f"{i}.npy"
        np.save(p, np.full((2, 4, 4, 3), i, np.float32))
        paths.append(p)
    real_load, inside, most = np.load, [0], [0]
    guard = threading.Lock()

    def watched_load(*a, **k):
        with guard:
            inside[0] += 1
            most[0] = max(most[0], inside[0])
        try:
            threading.Event().wait(0.001)  # widen the window two unguarded loads would share
            return real_load(*a, **k)
        finally:
            with guard:
                inside[0] -= 1

    monkeypatch.setattr(cache_mod.np, "load", watched_load)
    got, errors = [], []

    def work(k):
        try:
            for j in range(40):
                got.append(float(cache_mod.VoxelCache._load(paths[(j + k) % 8])[0, 0, 0, 0]) == (j + k) % 8)
        except Exception as e:  # noqa: BLE001 - collected and asserted below
            errors.append(e)

    threads = [threading.Thread(target=work, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors and len(got) == 160 and all(got)
    assert most[0] == 1
