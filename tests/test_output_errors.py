"""Unwritable outputs and full disks: one line naming the path, found before any computing."""
from __future__ import annotations

import errno
import os

import pytest

from ematch_jax.cli import main
from ematch_jax.errors import UserFacingError


@pytest.mark.quick
def test_unwritable_output_is_found_before_computing(tmp_path, capsys):
    """The output's folder is a file: refused at once (the checkpoint, which does not exist, is never read)."""
    blocker = tmp_path / "a_file"
    blocker.write_text("x")
    for argv in (["predict", "--checkpoint", str(tmp_path / "nope"), "--task", "flow", "--voxels", "in.npz",
                  "--out", str(blocker / "sub" / "out.npz")],
                 ["eval", "--checkpoint", str(tmp_path / "nope"), "--data", str(tmp_path), "--split", "val",
                  "--task", "flow", "--out", str(blocker / "m.json")],
                 ["synth", str(blocker / "data")]):
        assert main(argv) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"cannot write the output: {blocker} is a file, not a folder" in err[0], err


@pytest.mark.quick
def test_read_only_and_full(tmp_path, monkeypatch, capsys):
    from ematch_jax.io import files

    out = tmp_path / "ro" / "out.npz"
    out.parent.mkdir()
    real_access = os.access
    monkeypatch.setattr(files.os, "access", lambda p, mode: False if str(p) == str(out.parent) else real_access(p, mode))
    with pytest.raises(UserFacingError, match=rf"out.npz: cannot write the output: {out.parent} is not writable"):
        files.check_writable(out)
    monkeypatch.setattr(files.os, "access", real_access)
    monkeypatch.setattr(files.shutil, "disk_usage", lambda p: type("U", (), {"free": 4096})())
    with pytest.raises(UserFacingError, match=r"no space left on the device of .* \(4096 bytes free\)"):
        files.check_writable(out)


@pytest.mark.quick
def test_full_disk_while_writing_is_one_line(tmp_path, monkeypatch, capsys):
    """ENOSPC / EROFS / EACCES raised while a command runs (also wrapped by a library) end in one line."""
    import ematch_jax.cli.synth as synth

    for code, reason in ((errno.ENOSPC, "no space left on device"), (errno.EROFS, "read-only file system"),
                         (errno.EACCES, "permission denied")):
        def run(args, code=code):
            try:
                raise OSError(code, os.strerror(code), str(tmp_path / "data" / "events.h5"))
            except OSError as e:
                raise RuntimeError("a library's wrapper") from e

        monkeypatch.setattr(synth, "run", run)
        assert main(["synth", str(tmp_path / "data")]) == 1
        err = capsys.readouterr().err.strip().splitlines()
        assert err == [f"ematch-jax synth: error: {tmp_path / 'data' / 'events.h5'}: {reason}"], err
    monkeypatch.setattr(synth, "run", lambda args: 1 / 0)  # any other error keeps its traceback
    with pytest.raises(ZeroDivisionError):
        main(["synth", str(tmp_path / "data")])
