"""experiments/gpu_check.py: its stage runner (timeouts, failures and the budget are reported, not fatal) and
its ``--smoke`` run end to end on this CPU, so that the GPU check is known to work before a GPU is at hand."""
from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

EXP = Path(__file__).resolve().parents[1] / "experiments"
sys.path.insert(0, str(EXP))

import gpu_check  # noqa: E402


@pytest.mark.quick
def test_json_from_stdout_takes_the_last_object():
    text = 'noise {not json\n{"a": 1}\nmore\n{\n "b": [1, 2]\n}\ntrailing text\n'
    assert gpu_check.json_from_stdout(text) == {"b": [1, 2]}
    assert gpu_check.json_from_stdout("no json here") is None


def test_runner_reports_failures_timeouts_and_the_budget(tmp_path):
    runner = gpu_check.Runner(budget_s=60, stage_timeout_s=30, logs=tmp_path, env=dict(os.environ))
    ok = runner.run("ok", [sys.executable, "-c", "print('{\"x\": 1}')"])
    assert ok["status"] == "ok" and gpu_check.json_from_stdout(ok["stdout"]) == {"x": 1}
    bad = runner.run("bad", [sys.executable, "-c", "import sys; print('boom', file=sys.stderr); sys.exit(3)"])
    assert bad["status"] == "failed (rc 3)" and "boom" in bad["output_tail"]
    slow = runner.run("slow", [sys.executable, "-c", "import time; time.sleep(30)"], cap=1, min_s=0.5)
    assert slow["status"].startswith("timeout after")
    missing = runner.run("missing", [str(tmp_path / "no-such-python")])
    assert missing["status"].startswith("failed")
    runner.budget_s = 0
    late = runner.run("late", [sys.executable, "-c", "pass"])
    assert late["status"] == "skipped: budget exhausted"
    assert [s["name"] for s in runner.stages] == ["ok", "bad", "slow", "missing", "late"]
    assert all(Path(s["log"]).exists() for s in runner.stages[:4])


@pytest.mark.quick
def test_plans_use_xla_ops_and_the_issue_sizes():
    full = gpu_check.plan(smoke=False)
    assert full["preset"] == "paper" and full["infer"] == (480, 640) and full["train"] == (288, 384)
    assert full["batches"] == (1, 4) and full["dtypes"] == ("float32", "bfloat16")
    assert full["tasks"] == {"infer": ("flow", "disparity"), "train": ("flow", "disparity")}
    for mode, cmd in gpu_check.ours_units(full, 4, "bfloat16"):
        assert cmd[cmd.index("--ops") + 1] == "xla" and cmd[cmd.index("--batch") + 1] == "4"
        assert "dtype=bfloat16" in cmd and "paper" in cmd
    assert all("dtype=bfloat16" not in cmd for _, cmd in gpu_check.ours_units(full, 1, "float32"))

    class Args:
        release, release_python = "/x/EMatch", sys.executable

    rel = gpu_check.release_cmd(full, Args, 4, "cuda")
    assert "--height" not in rel and rel[rel.index("--device") + 1] == "cuda" and "--batch" in rel


@pytest.mark.slow
def test_smoke_run_reports_every_row(tmp_path):
    """``gpu_check.py --smoke --out TMP`` in its own process: exit 0, one JSON object on stdout (the same as
    ``gpu_check.json``) with every row of its plan timed, the device JAX reports, the parity stage's outcome,
    the release's part skipped with its reason, and the markdown table."""
    out = tmp_path / "gc"
    proc = subprocess.run([sys.executable, str(EXP / "gpu_check.py"), "--smoke", "--out", str(out)],
                          capture_output=True, text=True, timeout=1800, cwd=EXP.parent)
    assert proc.returncode == 0, proc.stderr[-4000:]
    doc, end = json.JSONDecoder().raw_decode(proc.stdout)
    assert doc == json.loads((out / "gpu_check.json").read_text())
    md = (out / "gpu_check.md").read_text()
    assert proc.stdout[end:].strip() == md.strip()
    assert doc["smoke"] and doc["ok"], json.dumps(doc["stages"], indent=1)[-4000:]

    import jax

    assert doc["env"]["platform"] == jax.devices()[0].platform and doc["env"]["jax"] == jax.__version__
    assert doc["plan"]["ops"] == "xla" and doc["plan"]["rounds"] == 1

    # parity: the fixture-loading test passed (skipped where the fixtures are absent; CI has them)
    par = doc["parity"]
    assert set(par["tests"]) == {"test_infer_config_of_release"}
    have_fixtures = (Path(os.environ["EMATCH_FIXTURES"]) if os.environ.get("EMATCH_FIXTURES")
                     else EXP.parents[1] / "shared" / "fixtures").joinpath("official", "weights.pth").exists()
    assert par["status"] == "passed" if have_fixtures else par["status"].startswith("skipped"), par

    # the release: skipped with its reason, never silently
    rel = doc["release"]
    if importlib.util.find_spec("torch") is None:
        assert rel["status"] == "skipped: torch not installed"
    else:
        assert rel["status"] == "skipped: no --release checkout given"
    assert not any(r["impl"] == "release" for r in doc["rows"].values())

    # every row of the plan, timed once, with plausible numbers
    p = doc["plan"]
    expected = {gpu_check.row_key(mode, task, b, "ours", dt)
                for mode, tasks in p["tasks"].items() for task in tasks for b in p["batches"] for dt in p["dtypes"]}
    assert set(doc["rows"]) == expected and len(expected) == 6
    for key, row in doc["rows"].items():
        assert row["status"] == "ok" and row["rounds"] == 1 and len(row["times_s"]) == 1, (key, row)
        assert 1e-5 < row["min_s"] <= row["median_s"] <= row["max_s"] < 120, (key, row)
        assert [row["height"], row["width"]] == p[row["mode"]]
    # each bench said it ran what was asked: this device, XLA's Ops, the compute dtype
    benches = [s for s in doc["stages"] if s["name"].startswith("r1/")]
    assert len(benches) == 4 and all(s["status"] == "ok" for s in doc["stages"]), doc["stages"]
    for s in benches:
        r = s["reported"]
        assert r["ops"] == "xla" and r["dtype"] == s["name"].split("/")[-1], s
        if s["name"].startswith("r1/infer"):
            assert r["backend"] == jax.devices()[0].platform
    # the table: a line per row, the device and the parity outcome
    for mode, tasks in p["tasks"].items():
        for task in tasks:
            assert f"| {gpu_check.row_label(p, mode, task, 1)} |" in md
    assert "| row | ematch-jax float32 | ematch-jax bfloat16 | release float32 |" in md
    assert f"**{par['status']}**" in md and f"release: {rel['status']}" in md
