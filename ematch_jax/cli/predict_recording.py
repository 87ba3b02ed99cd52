"""``ematch-jax predict --recording REC --task flow [--dt 100ms] [--every 100ms] [--t0 US --t1 US] --out DIR``:
flow across a whole recording of your own camera (any format :mod:`ematch_jax.data.recordings` reads).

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


def frame_picture(voxels: np.ndarray, flow: np.ndarray, max_radius: float) -> np.ndarray:
    """``(H, 2W + gap, 3)`` uint8: the events (red ON / blue OFF on white) beside the flow colours, wheel key
    in the flow's top-left corner."""
    from ematch_jax.eval.viz import flow_to_rgb, flow_wheel_key, voxels_to_rgb

    h, w = flow.shape[:2]
    ev = voxels_to_rgb(voxels)
    fl = flow_to_rgb(flow, max_radius=max_radius)
    k = max(15, min(h, w) // 5) | 1
    fl[2:2 + k, 2:2 + k] = flow_wheel_key(k)
    gap = np.full((h, 4, 3), 255, np.uint8)
    return np.concatenate([ev, gap, fl], axis=1)


class _Video:
    """MP4 through imageio's ffmpeg plugin when it is there, else an animated GIF through Pillow."""

    def __init__(self, out_dir: Path, fps: float, num_frames: int):
        self.fps = fps
        self.writer = None
        try:
            import imageio.v2 as iio
            import imageio_ffmpeg  # noqa: F401  (the plugin's bundled ffmpeg)

            self.path = out_dir / "flow.mp4"
            self.tmp = out_dir / f".flow.tmp-{id(self)}.mp4"
            self.writer = iio.get_writer(self.tmp, fps=fps, codec="libx264", macro_block_size=2,
                                         ffmpeg_log_level="error")
        except ImportError:
            self.path = out_dir / "flow.gif"
            self.tmp = out_dir / f".flow.tmp-{id(self)}.gif"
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


def run_recording(args) -> int:
    import os

    import h5py

    from ematch_jax.cli.options import ops_from_args
    from ematch_jax.data.dsec import voxelize_events
    from ematch_jax.data.recordings import open_recording
    from ematch_jax.eval.predictor import Predictor
    from ematch_jax.eval.stream import StreamPredictor, WindowGrid
    from ematch_jax.eval.viz import flow_max_radius, save_rgb
    from ematch_jax.eval.warp_score import DEFINITION, flow_warp_score, json_score, summarize_scores
    from ematch_jax.io.files import temporary_beside, write_json_atomic

    if args.task != "flow":
        raise UserFacingError("--recording predicts flow (--task flow); disparity needs the two cameras of a "
                              "stereo rig in DSEC's layout (--data or --events-h5 with --events-h5-right)")
    out_dir = Path(args.out)
    if out_dir.suffix:
        raise UserFacingError(f"--out {out_dir}: with --recording, --out is a folder (flow.h5, frames/, video)")
    dt = parse_duration_us(args.dt, "--dt")
    every = parse_duration_us(args.every, "--every") if args.every else dt
    sensor = None
    if args.sensor_size:
        m = re.fullmatch(r"\s*(\d+)\s*[xX]\s*(\d+)\s*", args.sensor_size)
        if not m:
            raise UserFacingError(f"--sensor-size {args.sensor_size!r}: expected WIDTHxHEIGHT, e.g. 346x260")
        sensor = (int(m.group(1)), int(m.group(2)))
    rec = open_recording(args.recording, sensor_size=sensor)
    with rec:
        t0 = rec.t_start_us if args.t0 is None else int(args.t0)
        t1 = rec.t_end_us if args.t1 is None else int(args.t1)
        grid = WindowGrid(t0, t1, dt, every)
        if grid.num_pairs < 1:
            raise UserFacingError(f"{args.recording}: [{t0}, {t1}) us holds {grid.num_windows} window(s) of {dt} us "
                                  f"every {every} us; a flow needs {grid.lag + 1}")
        predictor = Predictor.from_checkpoint(args.checkpoint, x64=args.x64, ops=ops_from_args(args))
        bins, (w, h) = int(predictor.cfg.bins), rec.sensor_size
        stream = StreamPredictor(predictor, batch=args.batch_size or 4, reuse=not args.no_reuse)

        def windows():
            for j in range(grid.num_windows):
                a, b = grid.window(j)
                events = rec.events_between(a, b)
                yield events, voxelize_events(events, bins=bins, height=h, width=w)

        out_dir.mkdir(parents=True, exist_ok=True)
        h5_path = out_dir / "flow.h5"
        h5_tmp = temporary_beside(h5_path)
        n = grid.num_pairs
        video = None if args.no_video else _Video(out_dir, fps=1e6 / every, num_frames=n)
        bar = None
        if not args.no_progress:
            from tqdm import tqdm

            bar = tqdm(total=n, desc="flow [compiling]", unit="frame")
        scores, radius = [], 1.0
        start = time.perf_counter()
        first = None
        try:
            with h5py.File(h5_tmp, "w") as f:
                dflow = f.create_dataset("flow", (n, h, w, 2), np.float32, chunks=(1, h, w, 2))
                dfrom = f.create_dataset("t_from_us", (n,), np.int64)
                dto = f.create_dataset("t_to_us", (n,), np.int64)
                dscore = f.create_dataset("flow_warp_score", (n,), np.float64)
                f.attrs.update({"recording": str(args.recording), "checkpoint": str(args.checkpoint),
                                "dt_us": dt, "every_us": every, "score": DEFINITION})
                for k, frame in enumerate(stream.run(grid, windows())):
                    if first is None:
                        first = time.perf_counter()
                        if bar is not None:
                            bar.set_description("flow")
                    s = flow_warp_score(frame.events, frame.flow, t_ref_us=frame.t_from_us, flow_dt_us=dt)
                    dflow[k], dfrom[k], dto[k], dscore[k] = frame.flow, frame.t_from_us, frame.t_to_us, s
                    scores.append(s)
                    radius = max(radius, flow_max_radius(frame.flow))
                    if not args.no_pictures or video is not None:
                        pic = frame_picture(frame.voxels, frame.flow, radius)
                        if not args.no_pictures:
                            save_rgb(out_dir / "frames" / f"{k:06d}.png", pic)
                        if video is not None:
                            video.add(pic)
                    if bar is not None:
                        bar.update(1)
            os.replace(h5_tmp, h5_path)
        finally:
            if bar is not None:
                bar.close()
            h5_tmp.unlink(missing_ok=True)
        video_path = video.close() if video is not None else None
    seconds = time.perf_counter() - start
    steady = time.perf_counter() - first if first is not None else seconds
    summary = {
        "recording": str(args.recording), "format": rec.format, "sensor_size": [w, h],
        "t0_us": t0, "t1_us": t1, "dt_us": dt, "every_us": every, "frames": n,
        "seconds": round(seconds, 3), "frames_per_second_after_compile": round(max(n - 1, 1) / max(steady, 1e-9), 3),
        "feature_reuse": stream.reuse, "batch": stream.batch,
        "flow_warp_score": {**summarize_scores([json_score(s) for s in scores]), "definition": DEFINITION},
        "checkpoint": str(args.checkpoint), "checkpoint_parameters": predictor.fingerprint(),
        "ops": predictor.model.ops.describe(),
        "outputs": {"flow": str(h5_path), "video": str(video_path) if video_path else None,
                    "frames": None if args.no_pictures else str(out_dir / "frames")},
    }
    write_json_atomic(out_dir / "summary.json", summary)
    fws = summary["flow_warp_score"]
    print(f"predict: {n} flows of {w}x{h} from {args.recording} -> {out_dir} in {seconds:.1f} s "
          f"({summary['frames_per_second_after_compile']} frames/s after compiling); flow-warp score mean "
          f"{fws['mean'] if fws['mean'] is None else round(fws['mean'], 3)}")
    return 0
