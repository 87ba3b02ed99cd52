"""The experiment scripts: baselines' event images and OpenCV matchers, each study end to end at a
minuscule budget on tiny synthetic data, and the benchmarks through their one entry (``benchmarks.py``)."""
from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import numpy as np
import pytest

EXP = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXP))

import baselines  # noqa: E402
import benchmarks  # noqa: E402
from ematch_jax.eval import baselines as classical  # noqa: E402

HAVE_CV2 = importlib.util.find_spec("cv2") is not None


def _sparse_voxels(rng, h, w, bins=15, density=0.1):
    return ((rng.random((h, w, bins)) < density) * rng.normal(0, 1, (h, w, bins))).astype(np.float32)


@pytest.mark.quick
def test_event_images():
    v = np.zeros((2, 3, 4), np.float32)
    v[0, 0, 1] = -2.0
    v[0, 0, 3] = 1.0
    v[1, 2, 0] = 0.5
    np.testing.assert_allclose(classical.event_count_image(v), [[3, 0, 0], [0, 0, 0.5]])
    ts = classical.time_surface(v, tau_bins=2.0)
    np.testing.assert_allclose(ts, [[1.0, 0, 0], [0, 0, np.exp(-1.5)]], rtol=1e-6)
    u8 = classical.to_uint8(np.array([[0.0, 1.0], [2.0, 4.0]]), percentile=100)
    assert u8.dtype == np.uint8 and u8.tolist() == [[0, 64], [128, 255]]
    assert classical.to_uint8(np.zeros((2, 2))).max() == 0


@pytest.mark.quick
def test_fill_invalid_rows():
    d = np.array([[0, 5, 0, 7, 0], [0, 0, 0, 0, 0], [1, 0, 0, 0, 0]], np.float32)
    valid = d > 0
    out = classical.fill_invalid_rows(d, valid)
    np.testing.assert_allclose(out, [[5, 5, 5, 7, 7], [5, 5, 5, 5, 5], [1, 1, 1, 1, 1]])


@pytest.mark.quick
def test_opencv_baselines_recover_known_shifts():
    from conftest import need_cv2

    need_cv2()
    rng = np.random.default_rng(0)
    h, w = 64, 96
    big = _sparse_voxels(rng, h + 20, w + 20)
    left, right = big[:h, 10:10 + w], big[:h, 15:15 + w]  # right view sees x - 5: disparity 5
    for rep in ("event count", "time surface"):
        d = classical.sgbm_disparity(rep)(left[None], right[None])[0]
        assert d.shape == (h, w) and np.all(np.isfinite(d))
        assert np.mean(np.abs(d[:, 20:] - 5) < 1) > 0.9
    v0, v1 = big[10:10 + h, 10:10 + w], big[8:8 + h, 7:7 + w]  # content moves by (+3, +2)
    for fn in (classical.dis_flow("event count"), classical.farneback_flow("event count")):
        f = fn(v0[None], v1[None])[0]
        assert f.shape == (h, w, 2)
        np.testing.assert_allclose(np.median(f[10:-10, 10:-10], axis=(0, 1)), [3, 2], atol=0.3)


# --------------------------------------------------------------------------------------------------
# the scripts end to end on tiny synthetic data
# --------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from ematch_jax.synth.dataset import write_dataset

    root = tmp_path_factory.mktemp("synth") / "data"
    write_dataset(root, sequences=2, seed=3, height=64, width=96, duration_s=0.6, test_sequences=1)
    return root


def test_baselines_end_to_end(tiny_data, tmp_path):
    import json

    from ematch_jax.data.dsec import DSECDisparity, DSECFlow

    out = tmp_path / "baselines"
    assert baselines.main(["--data", str(tiny_data), "--split", "val", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "baselines.json").read_text())
    md = (out / "baselines.md").read_text()
    assert "| method | EPE | 1PE | 2PE | 3PE | AE |" in md and "| method | MAE | 1PE | 2PE | RMSE |" in md
    flow_rows = {r["name"]: r for r in doc["tasks"]["flow"]["rows"]}
    disp_rows = doc["tasks"]["disparity"]["rows"]
    # zero flow's EPE is the mean ground-truth magnitude over valid pixels (pooled)
    ds = DSECFlow(tiny_data, "val")
    mags = np.concatenate([np.linalg.norm(it["flow"], axis=-1)[it["valid"]] for it in (ds[i] for i in range(len(ds)))])
    epe = flow_rows["zero flow"]["result"]["overall"]["pooled"]["EPE"]
    np.testing.assert_allclose(epe, mags.mean(), rtol=1e-5)
    # the oracle constant is the split's own median: its MAE is no worse than the train median's
    names = [r["name"] for r in disp_rows]
    assert any(n.startswith("best constant (train") for n in names), names
    oracle = next(r for r in disp_rows if r.get("oracle"))
    train_c = next(r for r in disp_rows if r["name"].startswith("best constant (train"))
    mae = lambda r: r["result"]["overall"]["pooled"]["MAE"]  # noqa: E731
    assert mae(oracle) <= mae(train_c) + 1e-9
    dd = DSECDisparity(tiny_data, "val")
    vals = np.concatenate([it["disparity"][it["valid"]] for it in (dd[i] for i in range(len(dd)))])
    np.testing.assert_allclose(mae(oracle), np.abs(vals - oracle["value"]).mean(), rtol=1e-5)
    if HAVE_CV2:
        assert {"DIS (event count)", "DIS (time surface)", "Farneback (event count)"} <= set(flow_rows)
        sgbm = next(r for r in disp_rows if r["name"] == "SGBM (event count)")
        assert np.isfinite(mae(sgbm))
    else:
        assert any("cv2 not installed" in n for n in doc["notes"])


def test_generalisation_transforms_and_study(tiny_data, tmp_path):
    """The wrapper reproduces the reader's voxels for 'original' and thins the events otherwise; the
    study runs a real (freshly initialised, flow-only, reduced tiny) model directory end to end."""
    import json

    from flax import nnx

    import generalisation as gen
    from ematch_jax.io.model_dir import save_model
    from ematch_jax.data.dsec import DSECDisparity, DSECFlow
    from ematch_jax.model import EMatch, get_config

    for cls in (DSECFlow, DSECDisparity):
        base = cls(tiny_data, "val")
        ref = base[1]
        same = gen.EventTransformDataset(base, gen.condition_transform("original"))[1]
        np.testing.assert_array_equal(same["v0"], ref["v0"])
        np.testing.assert_array_equal(same["v1"], ref["v1"])
        key = "flow" if cls is DSECFlow else "disparity"
        np.testing.assert_array_equal(same[key], ref[key])
        if cls is DSECDisparity:
            continue  # same code path; thinning is checked on flow (saves voxel compiles)
        for cond in ("dt/10", "1/16 events"):
            thin = gen.EventTransformDataset(base, gen.condition_transform(cond, base.dt_us))[1]
            assert 0 < np.count_nonzero(thin["v0"]) < np.count_nonzero(ref["v0"])
            np.testing.assert_array_equal(thin["valid"], ref["valid"])
    with pytest.raises(ValueError, match="unknown condition"):
        gen.condition_transform("dt*3")

    # a small graph keeps the compile short; the study does not depend on the architecture
    cfg = get_config("tiny", tasks=("flow",), use_sca=False, use_refinement=False)
    model_dir = tmp_path / "model"
    save_model(model_dir, cfg, nnx.state(EMatch(cfg, rngs=nnx.Rngs(0))))
    out = tmp_path / "gen"
    assert gen.main(["--data", str(tiny_data), "--split", "val", "--checkpoint", f"tiny={model_dir}",
                     "--max-samples", "2", "--out", str(out), "--quiet"]) == 0
    doc = json.loads((out / "generalisation.json").read_text())
    assert [(r["checkpoint"], r["task"], r["condition"]) for r in doc["results"]] == [
        ("tiny", "flow", c) for c in gen.CONDITIONS]
    epes = [r["result"]["overall"]["pooled"]["EPE"] for r in doc["results"]]
    assert all(np.isfinite(epes)) and len(set(epes)) == 3  # the inputs really differ
    assert (out / "generalisation.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "tiny / dt/10" in (out / "generalisation.md").read_text()


def test_ablations_end_to_end(tiny_data, tmp_path, monkeypatch, capsys):
    """Every variant's training command is accepted by the real train CLI and sets its switch; the
    study (training stubbed by a freshly initialised export of the variant's config, evaluation by a
    zero predictor, to stay within seconds) writes its table and resumes from per-variant results."""
    import json

    from flax import nnx

    import ablations
    from ematch_jax.eval import evaluation
    from ematch_jax.io.model_dir import save_model
    from ematch_jax.cli import main as cli_main
    from ematch_jax.model import EMatch, get_config
    from ematch_jax.train.recipes import parse_value

    for name, (_, overrides) in ablations.VARIANTS.items():
        cmd = ablations.train_command(tiny_data, tmp_path / name, overrides, steps=2, recipe="tiny",
                                      extra_sets=list(ablations.BASE_SETS), batch_size=2)
        assert cli_main(cmd[3:] + ["--print-config"]) == 0
        printed = json.loads(capsys.readouterr().out)
        for k, v in overrides.items():
            assert printed["model"][k] == v, (name, k)
        assert printed["train"]["steps"] == 2 and printed["train"]["val_every"] == 0

    trained = []

    def fake_train(cmd, log_path):
        workdir = Path(cmd[cmd.index("--workdir") + 1])
        sets = dict(s.split("=", 1) for s in (cmd[i + 1] for i, a in enumerate(cmd) if a == "--set"))
        model = {k[6:]: parse_value(v) for k, v in sets.items() if k.startswith("model.")}
        cfg = get_config("tiny", **model)
        save_model(workdir / "export" / "last", cfg, nnx.state(EMatch(cfg, rngs=nnx.Rngs(0))))
        log_path.write_text("stub\n")
        trained.append(workdir.parent.name)
        return 0

    class _Cfg:
        bins = 15

    def fake_predictor(model_dir, task, x64=False):
        zero = evaluation.zero_flow_predictor() if task == "flow" else evaluation.constant_disparity_predictor(1.0)
        return zero, type("P", (), {"cfg": _Cfg})()

    import ematch_jax.train.trainer as trainer

    monkeypatch.setattr(trainer, "setup_compile_cache", lambda path: None)  # no global cache from a test
    monkeypatch.setattr(ablations, "train_variant", fake_train)
    monkeypatch.setattr(evaluation, "checkpoint_predictor", fake_predictor)
    args = ["--data", str(tiny_data), "--out", str(tmp_path / "abl"), "--variants", "baseline,wo_sca",
            "--steps", "1", "--quiet"]
    assert ablations.main(args) == 0
    doc = json.loads((tmp_path / "abl" / "ablations.json").read_text())
    rows = {r["name"]: r for r in doc["rows"]}
    assert list(rows) == ["baseline", "wo_sca"] and trained == ["baseline", "wo_sca"]
    assert rows["wo_sca"]["params"] < rows["baseline"]["params"]
    assert "--set" in rows["wo_sca"]["command"] and "model.use_sca=false" in rows["wo_sca"]["command"]
    md = (tmp_path / "abl" / "ablations.md").read_text()
    assert "| Baseline |" in md and "| w/o SCA |" in md and "flow EPE" in md
    # a rerun reuses the finished variants
    assert ablations.main(args) == 0 and trained == ["baseline", "wo_sca"]
    with pytest.raises(SystemExit):
        ablations.main(["--out", str(tmp_path / "x"), "--variants", "wo_everything"])


@pytest.mark.quick
def test_the_shelf_one_benchmark_entry_and_studies_that_import_the_installed_package(capsys):
    """Every module of bench/ is a subcommand of benchmarks.py (which lists them); no script edits sys.path; every
    script's docstring opens with the one-line question it answers."""
    import ast

    modules = {p.stem for p in (EXP / "bench").glob("*.py") if p.stem not in ("__init__", "common")}
    assert {m for m, _ in benchmarks.COMMANDS.values()} == modules
    assert benchmarks.main(["--help"]) == 0
    listed = capsys.readouterr().out
    assert all(f"  {name} " in listed for name in benchmarks.COMMANDS)
    assert benchmarks.main(["no-such-bench"]) == 2
    for path in sorted(EXP.rglob("*.py")):
        text = path.read_text()
        assert "sys.path" not in text, path
        if path.parent == EXP and path.stem not in ("report",):
            first = ast.get_docstring(ast.parse(text)).splitlines()[0]
            assert first.endswith("?"), (path.name, first)


@pytest.mark.quick
def test_bench_steal_fraction():
    from bench import common as _bench

    assert _bench.steal_fraction((10, 1000), (30, 1400)) == 0.05  # 20 of 400 jiffies stolen
    assert _bench.steal_fraction(None, (30, 1400)) is None
    assert _bench.steal_fraction((10, 1000), (10, 1000)) is None  # no time passed: no share
    reading = _bench.host_cpu_jiffies()
    if Path("/proc/stat").exists():
        steal, total = reading
        assert 0 <= steal <= total
    else:
        assert reading is None


@pytest.mark.quick
def test_bench_conv_grad_quick(capsys):
    """The weight-gradient micro-benchmark runs its smoke shapes and reports every path it timed."""
    import json

    assert benchmarks.main(["conv-grad", "--quick"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "conv_weight_grad" and len(out["shapes"]) == len(benchmarks.module("conv-grad").QUICK)
    for row in out["shapes"]:
        assert row["xla_ms"] > 0 and row["gflop"] > 0
        if out["native_available"]:
            assert row["native_ms"] > 0 and row["native_gflops_per_s"] > 0
        else:
            assert out["native_unavailable_reason"]
    assert "taps_ms" in out["shapes"][0] and "taps_ms" not in out["shapes"][1]  # stride 1, stride 2


@pytest.mark.quick
def test_bench_winograd_quick(capsys):
    """The Winograd micro-benchmark times every variant of its smoke shape and says what ``cpu_ops()`` chooses
    (or says why it cannot run)."""
    import json

    assert benchmarks.main(["winograd", "--quick"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "winograd"
    if "skipped" in out:
        assert "unavailable" in out["skipped"]
        return
    (row,) = out["shapes"]
    for part in ("forward", "input_grad", "kernel_grad", "layer_vjp"):
        assert row[f"{part}_direct_ms"] > 0 and row[f"{part}_winograd_ms"] > 0 and row[f"{part}_speedup"] > 0
    assert row["cpu_ops_choose"] == {"forward_and_input_grad": "direct", "kernel_grad": "direct"}  # 16x24: too few pixels


@pytest.mark.quick
def test_bench_dense_quick(capsys):
    """The dense micro-benchmark runs its smoke shapes and reports XLA's and the kernel's times."""
    import json

    assert benchmarks.main(["dense", "--quick"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["benchmark"] == "dense" and len(out["shapes"]) == len(benchmarks.module("dense").QUICK)
    for row in out["shapes"]:
        assert row["xla_input_grad_ms"] > 0 and row["xla_forward_ms"] > 0 and row["gflop"] > 0
        if out["native_available"]:
            assert row["native_input_grad_ms"] > 0 and row["native_forward_ms"] > 0
            assert row["native_input_grad_speedup"] > 0
        else:
            assert out["native_unavailable_reason"]


def test_bench_model_quick_probes_the_peak_around_every_run(capsys):
    """``benchmarks.py model``'s smoke run (tiny model): per task the runs, the matmul speed probed around each, and
    the ratio as the median of the runs' own ratios."""
    import json

    assert benchmarks.main(["model", "--quick", "--preset", "tiny", "--tasks", "flow"]) == 0
    out = json.loads(capsys.readouterr().out)
    e = out["tasks"]["flow"]
    assert len(e["times_s"]) == 2 and len(e["matmul_gflops_per_s_around_runs"]) == 2
    assert all(g > 0 for g in e["matmul_gflops_per_s_around_runs"]) and out["matmul_fp32"]["flops_per_s"] > 0
    per_run = e["time_over_flops_over_peak_per_run"]
    assert len(per_run) == 2 and e["time_over_flops_over_peak"] == pytest.approx(float(np.median(per_run)), rel=1e-3)
    for t, g, r in zip(e["times_s"], e["matmul_gflops_per_s_around_runs"], per_run):
        assert r == pytest.approx(t * g * 1e9 / (e["gflops"] * 1e9), rel=2e-2)  # GFLOP/s rounded to 0.1
    assert e["time_over_flops_over_start_peak"] > 0


@pytest.mark.quick
def test_timed_between_probes_and_adjacent_ratio():
    """The benchmarks' peak probes: one before the first run and one after each; a run's ratio is its time
    against the mean of the probes either side, and the headline is the median of the runs' ratios."""
    from bench import common as _bench

    readings = iter([100.0, 300.0, 200.0, 200.0])  # FLOP/s: a fast spell in the middle
    clock = {"runs": 0}

    def run():
        clock["runs"] += 1

    timed = _bench.timed_between_probes(run, 3, lambda: next(readings))
    assert clock["runs"] == 3 and len(timed["times_s"]) == 3
    assert timed["probes_flops_per_s"] == [100.0, 300.0, 200.0, 200.0]
    assert timed["peak_around_run_flops_per_s"] == [200.0, 250.0, 200.0]
    fake = dict(timed, times_s=[2.0, 2.0, 3.0])
    r = _bench.ratio_to_adjacent_peak(400.0, fake)  # 400 FLOPs: 2 s at 200 FLOP/s is 1x, at 250 1.25x
    assert r["per_run"] == [1.0, 1.25, 1.5] and r["median"] == 1.25


@pytest.mark.slow
def test_benchmarks_quick_writes_the_performance_page(tmp_path):
    """benchmarks.py performance --quick (tiny model, 64x96, 2 rounds; two of its five rows, for time: the inference rows run
    bench_model's forward, whose quick run is tested above) in its own process:
    one JSON object on stdout with every row timed in both ematch-jax columns (cpu_ops where the kernels run),
    and the page with the machine, the table and the command that wrote it."""
    import json
    import subprocess

    page = tmp_path / "perf.md"
    proc = subprocess.run([sys.executable, str(EXP / "benchmarks.py"), "performance", "--quick", "--out", str(page),
                           "--rows", "voxels,train_disparity"],
                          capture_output=True, text=True, timeout=1200, cwd=EXP.parent)
    assert proc.returncode == 0, proc.stderr[-4000:]
    doc = json.loads(proc.stdout)
    assert doc["benchmark"] == "performance" and doc["quick"] and doc["rounds"] == 2
    columns = ["xla"] + (["cpu_ops"] if doc["machine"]["native_kernels"] else [])
    assert set(doc["rows"]) == {"voxels", "train_disparity"}
    for key, row in doc["rows"].items():
        for col in columns:
            assert len(row[col]["times_s"]) == 2, (key, col)
            assert 0 < row[col]["min_s"] <= row[col]["median_s"] <= row[col]["max_s"], (key, col)
        assert row["release"] is None  # no --release-src
    md = page.read_text()
    assert "python experiments/benchmarks.py performance --quick --out" in md and doc["machine"]["cpu"] in md
    for row in doc["rows"].values():
        assert f"| {row['label']} |" in md
    for label in ("voxel grid", "train step 64x96, disparity", "`cpu_ops()`", "XLA `Ops()`",
                  "jax / jaxlib"):
        assert label in md, label


@pytest.mark.quick
def test_memory_table_on_the_performance_page():
    """``benchmarks.py memory``'s rows: one table line per (mode, crop), a column per (ops, remat), peak RSS with
    XLA's temporary bytes; inference has no remat column; the page writer puts the table and its command under Memory."""
    from bench import memory, performance

    def row(mode, crop, ops, remat, peak, temp):
        return {"mode": mode, "crop": crop, "ops": ops, "remat": remat, "task": "flow", "batch": 1, "malloc_kept": True,
                "peak_rss_gb": peak, "memory_analysis": {"temp_gb": temp}}

    rows = [row("train", "288x384", "cpu", "false", 7.13, 5.31), row("train", "288x384", "cpu", "auto", 3.58, 1.54),
            row("infer", "480x640", "cpu", "false", 2.5, 1.0), {"error": "boom", "argv": []}]
    lines = memory.table(rows)
    assert lines[0].count("|") == 4 and "remat=false" in lines[0] and "remat=auto" in lines[0]
    assert lines[2] == "| train step 288x384, flow, batch 1 | 7.13 GB (5.31) | 3.58 GB (1.54) |"
    assert lines[3] == "| inference 480x640, flow, batch 1 | 2.50 GB (1.00) | - |"
    assert memory.table([{"error": "boom"}]) == []
    # the release measured in the same run: the last column, and each of our cells its ratio to it
    release = {"mode": "train", "crop": "288x384", "ops": "release", "remat": "-", "task": "flow", "batch": 1,
               "peak_rss_gb": 7.16}
    with_release = memory.table(rows + [release])
    assert with_release[0].endswith("| release (PyTorch) |")
    assert with_release[2] == "| train step 288x384, flow, batch 1 | 7.13 GB (5.31); 1.00x | 3.58 GB (1.54); 0.50x | 7.16 GB |"
    assert with_release[3] == "| inference 480x640, flow, batch 1 | 2.50 GB (1.00) | - | not measured |"
    args = ["--mode", "train", "--crop", "64x64", "--ops", "xla", "--remat", "auto", "--task", "flow", "--preset",
            "tiny", "--batch", "1", "--isa", "avx2", "--calls", "8", "--malloc", "kept"]
    parsed = memory.variants(type("A", (), dict(train="64x64", infer="none", ops="xla", remat="auto", malloc="kept",
                                                task="flow", preset="tiny", batch=1, isa="avx2", calls=8)))
    assert parsed == [args]
    doc = {"machine": {"cpu": "x", "cores": 2, "jax": "0", "jaxlib": "0", "backend": "cpu", "date": "d"},
           "release": None, "command": "c", "rounds": 1, "sizes": {"preset": "tiny", "voxel_calls": 1}, "rows": {},
           "memory": {"rows": rows, "command": "python experiments/benchmarks.py memory"}}
    md = performance.page(doc)
    assert "## Memory" in md and lines[2] in md and "`python experiments/benchmarks.py memory`" in md


@pytest.mark.quick
def test_performance_page_remat_column_times_the_train_rows_only():
    """``performance --remat auto``: a third column, ``cpu_ops()`` with ``model.remat=auto``, filled on the train
    rows and '-' on inference; the machine table says when ``--isa`` picked a set below the CPU's best."""
    from bench import performance

    t = {"median_s": 2.0, "min_s": 1.5, "max_s": 2.5}
    doc = {"machine": {"cpu": "x", "cores": 2, "jax": "0", "jaxlib": "0", "backend": "cpu", "date": "d",
                       "instruction_set": "avx2", "cpu_best_instruction_set": "avx512f"},
           "release": None, "command": "c", "rounds": 1, "sizes": {"preset": "paper", "voxel_calls": 1},
           "variants": ["cpu_ops", "xla", "cpu_ops_remat"],
           "rows": {"infer_flow": {"label": "inference", "cpu_ops": t, "xla": t, "cpu_ops_remat": None},
                    "train_flow": {"label": "train step", "cpu_ops": t, "xla": t, "cpu_ops_remat": t}}}
    md = performance.page(doc)
    assert "| inference | 2.00 s (1.50-2.50) | 2.00 s (1.50-2.50) | - |" in md
    assert "| train step | 2.00 s (1.50-2.50) | 2.00 s (1.50-2.50) | 2.00 s (1.50-2.50) |" in md
    assert "`model.remat=auto`" in md and "avx2 (`--isa avx2`; this CPU also runs avx512f)" in md
