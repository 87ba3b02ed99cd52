"""``ematch-jax predict --recording REC --task flow [--dt 100ms] [--every 100ms] [--t0 US --t1 US] --out DIR``:
flow across a whole recording of your own camera (any format :mod:`ematch_jax.data.recordings` reads); with
``--task disparity --recording LEFT --recording-right RIGHT --calibration CAL`` the disparity of a stereo rig,
its events rectified by the maps of DSEC's ``cam_to_cam.yaml`` or an OpenCV stereo YAML
(:mod:`ematch_jax.data.calibration`), one disparity per window (``disparity.h5`` with ``t_us``, no score).

Writes into ``DIR``:

- ``flow.h5``: ``flow (N, H, W, 2)`` float32 (px from ``t_from_us`` to ``t_to_us``), ``t_from_us``, ``t_to_us``
  ``(N,)`` int64 and ``flow_warp_score (N,)`` (Stoffregen et al.'s score, > 1: the flow sharpens the events;
  :mod:`ematch_jax.eval.warp_score`), written as the windows go and renamed into place when complete;
- ``frames/NNNNNN.png`` (unless ``--no-pictures``): the reference window's events beside the flow in the
  colour wheel, with the wheel as a key;
- ``flow.mp4`` where ``imageio`` with its ffmpeg plugin is installed (the ``video`` extra), else ``flow.gif``
  (Pillow; at most :data:`GIF_MAX_FRAMES` frames, evenly spaced), unless ``--no-video``;
- ``summary.json``: the recording, the window grid, frames per second, the score's summary, the checkpoint's
  parameter hash and the ``Ops``.

The colour scale is the running maximum of the frames' 99th-percentile flow magnitudes (stable colours).
"""
from __future__ import annotations

import errno
import re
import time
from pathlib import Path

import numpy as np

from ematch_jax.errors import UserFacingError

GIF_MAX_FRAMES = 300
_UNITS = {"us": 1, "ms": 1000, "s": 1_000_000}


def parse_duration_us(text: str, name: str) -> int:
    """``'100ms'``, ``'0.1s'``, ``'100000us'`` or a bare number of milliseconds -> microseconds."""
    m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+)\s*(us|ms|s)?\s*", str(text))
    if not m:
        raise UserFacingError(f"{name} {text!r}: expected a duration such as 100ms, 0.1s or 100000us")
    value = float(m.group(1)) * _UNITS[m.group(2) or "ms"]
    if value < 1 or value != int(value):
        raise UserFacingError(f"{name} {text!r}: expected a whole number of microseconds >= 1")
    return int(value)


def frame_picture(voxels: np.ndarray, pred: np.ndarray, scale: float) -> np.ndarray:
    """``(H, 2W + gap, 3)`` uint8: the events (red ON / blue OFF on white) beside the prediction: flow
    ``(H, W, 2)`` in the colour wheel (``scale`` px at full saturation, the wheel as a key in its top-left
    corner) or disparity ``(H, W)`` in the colour map (0 to ``scale`` px)."""
    from ematch_jax.eval.viz import disparity_to_rgb, flow_to_rgb, flow_wheel_key, voxels_to_rgb

    h = pred.shape[0]
    ev = voxels_to_rgb(voxels)
    if pred.ndim == 3:
        right = flow_to_rgb(pred, max_radius=scale)
        k = max(15, min(pred.shape[:2]) // 5) | 1
        right[2:2 + k, 2:2 + k] = flow_wheel_key(k)
    else:
        right = disparity_to_rgb(pred, vmax=scale)
    gap = np.full((h, 4, 3), 255, np.uint8)
    return np.concatenate([ev, gap, right], axis=1)


class _Video:
    """MP4 through imageio's ffmpeg plugin when it is there, else an animated GIF through Pillow."""

    def __init__(self, out_dir: Path, fps: float, num_frames: int, name: str = "flow"):
        self.fps = fps
        self.writer = None
        try:
            import imageio.v2 as iio
            import imageio_ffmpeg  # noqa: F401  (the plugin's bundled ffmpeg)

            self.path = out_dir / f"{name}.mp4"
            self.tmp = out_dir / f".{name}.tmp-{id(self)}.mp4"
            self.writer = iio.get_writer(self.tmp, fps=fps, codec="libx264", macro_block_size=2,
                                         ffmpeg_log_level="error")
        except ImportError:
            self.path = out_dir / f"{name}.gif"
            self.tmp = out_dir / f".{name}.tmp-{id(self)}.gif"
            self.keep_every = max(1, -(-num_frames // GIF_MAX_FRAMES))
            self.frames: list = []
            self.count = 0

    def add(self, rgb: np.ndarray) -> None:
        if self.writer is not None:
            self.writer.append_data(rgb[: rgb.shape[0] // 2 * 2, : rgb.shape[1] // 2 * 2])
            return
        if self.count % self.keep_every == 0:
            self.frames.append(rgb)
        self.count += 1

    def close(self) -> Path | None:
        import os

        if self.writer is not None:
            self.writer.close()
        elif self.frames:
            from PIL import Image

            images = [Image.fromarray(f) for f in self.frames]
            images[0].save(self.tmp, format="GIF", save_all=True, append_images=images[1:], loop=0,
                           duration=int(1000 * self.keep_every / self.fps))
        else:
            return None
        os.replace(self.tmp, self.path)
        return self.path

    def discard(self) -> None:
        """After an error: stop the writer and remove the partial file (an earlier complete video stays)."""
        if self.writer is not None:
            try:
                self.writer.close()
            except Exception:  # noqa: BLE001 - the run's own error is the one to report
                pass
        self.tmp.unlink(missing_ok=True)


class _Outputs:
    """What a recording run writes: ``<task>.h5`` (filled as it goes, renamed into place when complete),
    ``frames/``, the video and ``summary.json`` (see the module docstring)."""

    def __init__(self, out_dir: Path, task: str, n: int, h: int, w: int, *, attrs: dict, pictures: bool,
                 video_fps: float | None, progress: bool, shown_dir: Path | None = None):
        import os

        import h5py

        from ematch_jax.io.files import check_free_space, temporary_beside

        self.out_dir, self.task, self.n, self.pictures = out_dir, task, n, pictures
        self.shown_dir = out_dir if shown_dir is None else shown_dir  # where the outputs end up (out_dir: staging)
        out_dir.mkdir(parents=True, exist_ok=True)
        self.path = out_dir / f"{task}.h5"
        self.tmp = temporary_beside(self.path)
        shape = (n, h, w, 2) if task == "flow" else (n, h, w)
        size = h5_bytes(shape)
        check_free_space(self.shown_dir / self.path.name, size, f"{task}.h5")
        self.file = h5py.File(self.tmp, "w")
        # reserve the file's blocks now: HDF5 does not survive a write that fails for want of space (it ends the
        # process with a segmentation fault), so it must never meet a full disk; a full disk now is a clean OSError
        fd = os.open(self.tmp, os.O_WRONLY)
        try:
            os.posix_fallocate(fd, 0, size)
        except OSError as e:
            if e.errno not in (errno.EOPNOTSUPP, errno.EINVAL, errno.ENOSYS):
                self.file.close()
                raise OSError(e.errno, os.strerror(e.errno), str(self.shown_dir / self.path.name)) from None
        finally:
            os.close(fd)
        self.pred = self.file.create_dataset(task, shape, np.float32, chunks=(1,) + shape[1:])
        self.times = {k: self.file.create_dataset(k, (n,), np.int64) for k in
                      (("t_from_us", "t_to_us") if task == "flow" else ("t_us",))}
        self.score = self.file.create_dataset("flow_warp_score", (n,), np.float64) if task == "flow" else None
        self.file.attrs.update(attrs)
        self.video = None
        self.video = _Video(out_dir, fps=video_fps, num_frames=n, name=task) if video_fps else None
        self.scores: list = []
        self.scale = 1.0
        self.bar = None
        if progress:
            from tqdm import tqdm

            self.bar = tqdm(total=n, desc=f"{task} [compiling]", unit="frame")
        self.start = time.perf_counter()
        self.first = None

    def add(self, k: int, times: dict, pred: np.ndarray, voxels: np.ndarray, score: float | None = None) -> None:
        from ematch_jax.eval.viz import disparity_range, flow_max_radius, save_rgb

        if self.first is None:
            self.first = time.perf_counter()
            if self.bar is not None:
                self.bar.set_description(self.task)
        self.pred[k] = pred
        for key, t in times.items():
            self.times[key][k] = t
        if self.score is not None:
            self.score[k] = score
            self.scores.append(score)
        # colour scale: the running maximum, so colours mean the same px in every frame
        if self.task == "flow":
            self.scale = max(self.scale, flow_max_radius(pred))
        else:
            self.scale = max(self.scale, disparity_range((pred, None))[1])
        if self.pictures or self.video is not None:
            pic = frame_picture(voxels, pred, self.scale)
            if self.pictures:
                save_rgb(self.out_dir / "frames" / f"{k:06d}.png", pic)
            if self.video is not None:
                self.video.add(pic)
        if self.bar is not None:
            self.bar.update(1)

    def finish(self) -> dict:
        import os

        self.file.close()
        os.replace(self.tmp, self.path)
        video = self.video.close() if self.video is not None else None
        self.video = None
        shown = self.shown_dir
        return {self.task: str(shown / self.path.name), "video": str(shown / video.name) if video else None,
                "frames": str(shown / "frames") if self.pictures else None}

    def close(self) -> None:
        """Release everything; after an error the partial files go (an earlier run's complete ones stay)."""
        if self.bar is not None:
            self.bar.close()
        if getattr(self, "file", None) is not None and self.file.id.valid:
            self.file.close()
        self.tmp.unlink(missing_ok=True)
        if self.video is not None:
            self.video.discard()

    def timing(self) -> dict:
        seconds = time.perf_counter() - self.start
        steady = time.perf_counter() - self.first if self.first is not None else seconds
        return {"seconds": round(seconds, 3),
                "frames_per_second_after_compile": round(max(self.n - 1, 1) / max(steady, 1e-9), 3)}


def h5_bytes(shape) -> int:
    """An upper bound of the bytes of a ``<task>.h5`` holding float32 predictions of ``shape`` (one chunk per
    frame, its index, the times and scores)."""
    n = int(shape[0])
    return int(np.prod(shape)) * 4 + n * (3 * 8 + 256) + (1 << 16)


#: what a recording run writes into its folder (an earlier run's folder holding only these is replaced whole)
RECORDING_OUTPUTS = ("flow.h5", "disparity.h5", "frames", "flow.mp4", "flow.gif", "disparity.mp4", "disparity.gif",
                     "summary.json")


def _sensor_size(args):
    if not args.sensor_size:
        return None
    m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", args.sensor_size)
    if not m:
        raise UserFacingError(f"--sensor-size {args.sensor_size!r}: expected WIDTHxHEIGHT, e.g. 346x260")
    return int(m.group(1)), int(m.group(2))


def run_recording(args) -> int:
    """``predict --recording``: flow (or, with ``--recording-right`` and ``--calibration``, disparity)."""
    from ematch_jax.io.files import StagedFolder

    out_dir = Path(args.out)
    if out_dir.suffix:
        raise UserFacingError(f"--out {out_dir}: with --recording, --out is a folder ({args.task}.h5, frames/, video)")
    # everything is written into a staging folder beside --out and swapped in whole when complete: a rerun never
    # mixes two runs' files, and a run that fails leaves an earlier run's folder as it was
    staged = StagedFolder(out_dir, owned=RECORDING_OUTPUTS, what="--recording output folder")
    try:
        if args.task == "disparity" or args.recording_right or args.calibration:
            rc = run_stereo(args, out_dir, staged.stage)
        else:
            rc = run_flow(args, out_dir, staged.stage)
        staged.commit()
    finally:
        staged.discard()
    return rc


#: planned windows accepted whatever the recording's number of events (above it, more windows than events is absurd)
PLAN_FREE_WINDOWS = 10_000


def check_plan(rec, num_windows: int, t0: int, t1: int, dt: int, every: int, offset: int = 0) -> None:
    """Stop at once when the plan is absurd: more windows than the recording has events (an outlier time, a tiny
    --every), saying how to bound it."""
    if num_windows <= PLAN_FREE_WINDOWS:
        return
    n = int(rec.num_events)
    if num_windows > n:
        raise UserFacingError(
            f"{rec.path}: [{t0 - offset}, {t1 - offset}) us (the recording's last event is at "
            f"{rec.t_end_us - 1 - offset} us) plans {num_windows} windows of {dt} us every {every} us, more than "
            f"its {n} events (an outlier timestamp?); bound the run with --t0/--t1 or a larger --every")


def memory_bytes() -> int:
    """This machine's physical memory (bytes), or 64 GiB where it cannot be read."""
    import os

    try:
        return int(os.sysconf("SC_PAGE_SIZE")) * int(os.sysconf("SC_PHYS_PAGES"))
    except (ValueError, OSError, AttributeError):
        return 64 << 30


def check_lag_memory(where, grid, h: int, w: int, bins: int, *, batch: int) -> None:
    """Stop at once when the windows a flow spans (``dt / every`` of them are held, each its voxels and
    features) cannot fit in half of the memory."""
    per_window = h * w * bins * 4 * 3  # voxels, padded voxels and (at most as large) features
    need = (grid.lag + batch) * per_window
    budget = memory_bytes() // 2
    if need > budget:
        raise UserFacingError(
            f"{where}: --dt {grid.dt_us} us with --every {grid.every_us} us holds {grid.lag} windows of {w}x{h} in "
            f"memory at once (about {need / 2**30:.1f} GiB, more than half of this machine's "
            f"{2 * budget / 2**30:.0f} GiB); use a larger --every or a shorter --dt")


def _open_flow_recording(args):
    """The recording of ``predict --recording`` (flow); a DSEC ``events.h5`` with the ``rectify_map.h5`` beside it
    (its size and rectification), else with ``--sensor-size``, else refused (it holds no sensor size)."""
    from ematch_jax.data.recordings import detect_format, open_recording

    size = _sensor_size(args)
    rmap = None
    if detect_format(args.recording) == "h5":
        beside = Path(args.recording).with_name("rectify_map.h5")
        if beside.is_file():
            from ematch_jax.data.events_h5 import read_rectify_map

            rmap = read_rectify_map(beside)
            map_size = (rmap.shape[1], rmap.shape[0])
            if size is not None and tuple(size) != map_size:
                raise UserFacingError(f"--sensor-size {size[0]}x{size[1]}: the rectify map beside {args.recording} "
                                      f"({beside}) is {map_size[0]}x{map_size[1]}")
            size = None
        elif size is None:
            raise UserFacingError(f"{args.recording}: a DSEC events.h5 does not hold its sensor size: put its "
                                  f"rectify_map.h5 beside it (as DSEC does) or give --sensor-size WxH")
    rec = open_recording(args.recording, sensor_size=size, rectify_map=rmap)
    rec.rectify_map_path = Path(args.recording).with_name("rectify_map.h5") if rmap is not None else None
    return rec


def run_flow(args, out_dir: Path, stage: Path | None = None) -> int:
    from ematch_jax.cli.options import ops_from_args
    from ematch_jax.data.dsec import voxelize_events
    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.eval.stream import StreamPredictor, WindowGrid
    from ematch_jax.eval.warp_score import DEFINITION, flow_warp_score, json_score, summarize_scores
    from ematch_jax.io.files import write_json_atomic

    dt = parse_duration_us(args.dt, "--dt")
    every = parse_duration_us(args.every, "--every") if args.every else dt
    rec = _open_flow_recording(args)
    with rec:
        # --t0/--t1 are on the file's clock; a DSEC events.h5 gives times on the ground-truth clock (file time +
        # t_offset), so they are moved onto it, and the outputs' times moved back
        offset = int(getattr(rec, "t_offset_us", 0))
        t0 = rec.t_start_us if args.t0 is None else int(args.t0) + offset
        t1 = rec.t_end_us if args.t1 is None else int(args.t1) + offset
        grid = WindowGrid(t0, t1, dt, every)
        if grid.num_pairs < 1:
            raise UserFacingError(f"{args.recording}: [{t0 - offset}, {t1 - offset}) us holds {grid.num_windows} "
                                  f"window(s) of {dt} us every {every} us; a flow needs {grid.lag + 1}")
        check_plan(rec, grid.num_windows, t0, t1, dt, every, offset)
        predictor = Predictor.from_checkpoint(args.checkpoint, x64=args.x64, ops=ops_from_args(args))
        bins, (w, h) = int(predictor.cfg.bins), rec.sensor_size
        check_lag_memory(args.recording, grid, h, w, bins, batch=args.batch_size or 4)
        stream = StreamPredictor(predictor, batch=args.batch_size or 4, reuse=not args.no_reuse)

        def windows():
            for j in range(grid.num_windows):
                events = rec.events_between(*grid.window(j))
                yield events, voxelize_events(events, bins=bins, height=h, width=w)

        n = grid.num_pairs
        outputs = _Outputs(stage or out_dir, "flow", n, h, w, pictures=not args.no_pictures, shown_dir=out_dir,
                           video_fps=None if args.no_video else 1e6 / every, progress=not args.no_progress,
                           attrs={"recording": str(args.recording), "checkpoint": str(args.checkpoint),
                                  "dt_us": dt, "every_us": every, "score": DEFINITION})
        try:
            for k, frame in enumerate(stream.run(grid, windows())):
                s = flow_warp_score(frame.events, frame.flow, t_ref_us=frame.t_from_us, flow_dt_us=dt)
                outputs.add(k, {"t_from_us": frame.t_from_us - offset, "t_to_us": frame.t_to_us - offset}, frame.flow,
                            frame.voxels, s)
            written = outputs.finish()
        finally:
            outputs.close()
    summary = {
        "recording": str(args.recording), "format": rec.format, "sensor_size": [w, h],
        **({"t_offset_us": offset, "rectify_map": str(rec.rectify_map_path) if rec.rectify_map_path else None,
            "clock": "the file's (events/t); add t_offset_us for DSEC's ground-truth clock"}
           if rec.format == "dsec-h5" else {}),
        "t0_us": t0 - offset, "t1_us": t1 - offset, "dt_us": dt, "every_us": every, "frames": n, **outputs.timing(),
        "feature_reuse": stream.reuse, "batch": stream.batch,
        "flow_warp_score": {**summarize_scores([json_score(s) for s in outputs.scores]), "definition": DEFINITION},
        "checkpoint": str(args.checkpoint), "checkpoint_parameters": predictor.fingerprint(),
        "ops": predictor.model.ops.describe(), "outputs": written,
    }
    write_json_atomic((stage or out_dir) / "summary.json", summary)
    fws = summary["flow_warp_score"]["mean"]
    print(f"predict: {n} flows of {w}x{h} from {args.recording} -> {out_dir} in {summary['seconds']:.1f} s "
          f"({summary['frames_per_second_after_compile']} frames/s after compiling); flow-warp score mean "
          f"{fws if fws is None else round(fws, 3)}")
    return 0


def _rectified(events: dict, rmap: np.ndarray, rect_size: tuple[int, int], where: str) -> dict:
    """Raw events -> rectified ones inside the ``rect_size`` ``(W, H)`` frame (DSEC's map convention)."""
    from ematch_jax.data.events_h5 import rectify_events

    xr, yr, _ = rectify_events(events["x"], events["y"], rmap, where=where)
    w, h = rect_size
    keep = (xr >= 0) & (xr < w) & (yr >= 0) & (yr < h)
    return {"x": xr[keep], "y": yr[keep], "t": events["t"][keep], "p": events["p"][keep]}


def run_stereo(args, out_dir: Path, stage: Path | None = None) -> int:
    """Disparity of a stereo rig: ``--recording`` (left) and ``--recording-right``, rectified with the maps of
    ``--calibration``; one disparity per window ``[s, s + dt)``, ``s = t0, t0 + every, ...``."""
    from ematch_jax.cli.options import ops_from_args
    from ematch_jax.data.calibration import read_stereo_calibration, rectify_map
    from ematch_jax.data.dsec import voxelize_events
    from ematch_jax.data.recordings import open_recording
    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.io.files import write_json_atomic

    if args.task != "disparity" or not (args.recording_right and args.calibration):
        raise UserFacingError("disparity from recordings needs --task disparity, --recording (left camera), "
                              "--recording-right and --calibration (DSEC cam_to_cam.yaml or OpenCV stereo YAML)")
    dt = parse_duration_us(args.dt, "--dt")
    every = parse_duration_us(args.every, "--every") if args.every else dt
    cal = read_stereo_calibration(args.calibration)
    maps = {"left": rectify_map(cal.left), "right": rectify_map(cal.right)}
    if cal.left.rect_size != cal.right.rect_size:
        raise UserFacingError(f"{args.calibration}: the rectified frames differ in size ({cal.left.rect_size} and "
                              f"{cal.right.rect_size})")
    w, h = cal.left.rect_size
    recs = {"left": open_recording(args.recording, sensor_size=cal.left.size),
            "right": open_recording(args.recording_right, sensor_size=cal.right.size)}
    try:
        for side, rec in recs.items():
            want = getattr(cal, side).size
            if tuple(rec.sensor_size) != tuple(want):
                raise UserFacingError(f"{rec.path}: sensor {rec.sensor_size[0]}x{rec.sensor_size[1]}, but the "
                                      f"calibration's {side} camera is {want[0]}x{want[1]}")
        t0 = max(r.t_start_us for r in recs.values()) if args.t0 is None else int(args.t0)
        t1 = min(r.t_end_us for r in recs.values()) if args.t1 is None else int(args.t1)
        n = max(0, (t1 - t0 - dt) // every + 1)
        if n < 1:
            raise UserFacingError(f"{args.recording}: the two recordings share no {dt} us window in [{t0}, {t1}) us")
        check_plan(recs["left"], n, t0, t1, dt, every)
        predictor = Predictor.from_checkpoint(args.checkpoint, x64=args.x64, ops=ops_from_args(args))
        if "disparity" not in predictor.tasks:
            raise UserFacingError(f"{args.checkpoint}: this model has no disparity head")
        bins, batch = int(predictor.cfg.bins), args.batch_size or 4
        outputs = _Outputs(stage or out_dir, "disparity", n, h, w, pictures=not args.no_pictures, shown_dir=out_dir,
                           video_fps=None if args.no_video else 1e6 / every, progress=not args.no_progress,
                           attrs={"recording": str(args.recording), "recording_right": str(args.recording_right),
                                  "calibration": str(args.calibration), "checkpoint": str(args.checkpoint),
                                  "dt_us": dt, "every_us": every})
        try:
            for first in range(0, n, batch):
                js = list(range(first, min(first + batch, n)))
                vox = {side: [] for side in recs}
                for j in js:
                    s = t0 + j * every
                    for side, rec in recs.items():
                        ev = _rectified(rec.events_between(s, s + dt), maps[side], (w, h), str(rec.path))
                        vox[side].append(voxelize_events(ev, bins=bins, height=h, width=w))
                pad = [vox[side] + [vox[side][-1]] * (batch - len(js)) for side in ("left", "right")]
                disp = predictor(np.stack(pad[0]), np.stack(pad[1]), task="disparity")["disparity"]
                for i, j in enumerate(js):
                    outputs.add(j, {"t_us": t0 + j * every + dt}, disp[i], vox["left"][i])
            written = outputs.finish()
        finally:
            outputs.close()
    finally:
        for rec in recs.values():
            rec.close()
    summary = {"recording": str(args.recording), "recording_right": str(args.recording_right),
               "calibration": str(args.calibration), "rectified_size": [w, h], "t0_us": t0, "t1_us": t1,
               "dt_us": dt, "every_us": every, "frames": n, **outputs.timing(), "batch": batch,
               "checkpoint": str(args.checkpoint), "checkpoint_parameters": predictor.fingerprint(),
               "ops": predictor.model.ops.describe(), "outputs": written}
    write_json_atomic((stage or out_dir) / "summary.json", summary)
    print(f"predict: {n} disparities of {w}x{h} from {args.recording} + {args.recording_right} -> {out_dir} in "
          f"{summary['seconds']:.1f} s")
    return 0
