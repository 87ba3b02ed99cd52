"""A stereo rig's calibration -> rectify maps for its two event cameras (DSEC's ``rectify_map.h5`` convention).

``read_stereo_calibration(path) -> StereoCalibration`` reads

* DSEC's ``cam_to_cam.yaml``: the event cameras ``cam0`` (left) and ``cam3`` (right) under ``intrinsics``
  (``camera_matrix [fx, fy, cx, cy]``, ``distortion_coeffs``, ``distortion_model`` radtan or equidistant,
  ``resolution [W, H]``), their rectified versions ``camRect0`` / ``camRect3`` and ``extrinsics.R_rect0`` /
  ``R_rect3``;
* OpenCV's stereo YAML (``cv2.FileStorage``, as written after ``cv2.stereoRectify``): ``K1, D1, K2, D2, R1,
  R2, P1, P2`` and the size as ``image_size`` / ``width``, ``height`` (optional ``fisheye: 1``).

:func:`rectify_map` gives ``(H, W, 2)`` float32: the rectified ``(x, y)`` of each raw pixel ``[y, x]``, computed
by OpenCV's ``undistortPoints`` (``cv2.fisheye`` for equidistant), i.e. ``K_rect . R_rect . undistort(K^-1 p)``;
events are then rectified with :func:`ematch_jax.data.events_h5.rectify_events`. OpenCV is needed here only
(``opencv-python-headless``, in the ``recordings`` extra).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ematch_jax.errors import DataError

__all__ = ["CameraCalibration", "StereoCalibration", "read_stereo_calibration", "rectify_map"]


@dataclass(frozen=True)
class CameraCalibration:
    """One camera: raw ``K (3, 3)``, ``distortion`` coefficients, ``model`` (``radtan`` / ``equidistant``),
    raw ``size (W, H)``, rectifying rotation ``R (3, 3)``, rectified ``K_rect (3, 3)``, ``rect_size (W, H)``."""

    K: np.ndarray
    distortion: np.ndarray
    model: str
    size: tuple[int, int]
    R: np.ndarray
    K_rect: np.ndarray
    rect_size: tuple[int, int]


@dataclass(frozen=True)
class StereoCalibration:
    """The two event cameras of a rig and the file they came from."""

    left: CameraCalibration
    right: CameraCalibration
    path: str


def _matrix(fx_fy_cx_cy, where: str) -> np.ndarray:
    v = np.asarray(fx_fy_cx_cy, np.float64).reshape(-1)
    if v.size != 4:
        raise DataError(f"{where}: camera_matrix must be [fx, fy, cx, cy], got {v.size} values")
    return np.array([[v[0], 0, v[2]], [0, v[1], v[3]], [0, 0, 1]], np.float64)


def _size(value, where: str) -> tuple[int, int]:
    v = [int(x) for x in np.asarray(value).reshape(-1)]
    if len(v) != 2 or min(v) < 1:
        raise DataError(f"{where}: resolution must be [width, height], got {v}")
    return v[0], v[1]


def _dsec_camera(doc: dict, raw: str, rect: str, rot: str, path: Path) -> CameraCalibration:
    try:
        intr, extr = doc["intrinsics"], doc["extrinsics"]
        c, r = intr[raw], intr[rect]
        model = str(c.get("distortion_model", "radtan")).lower()
        if model not in ("radtan", "plumb_bob", "equidistant", "fisheye"):
            raise DataError(f"{path}: {raw} has distortion_model {model!r}; radtan or equidistant expected")
        return CameraCalibration(
            K=_matrix(c["camera_matrix"], f"{path}: intrinsics.{raw}"),
            distortion=np.asarray(c.get("distortion_coeffs", []), np.float64).reshape(-1),
            model="equidistant" if model in ("equidistant", "fisheye") else "radtan",
            size=_size(c["resolution"], f"{path}: intrinsics.{raw}"),
            R=np.asarray(extr[rot], np.float64).reshape(3, 3),
            K_rect=_matrix(r["camera_matrix"], f"{path}: intrinsics.{rect}"),
            rect_size=_size(r["resolution"], f"{path}: intrinsics.{rect}"))
    except KeyError as e:
        raise DataError(f"{path}: no {e.args[0]!r} in this cam_to_cam.yaml (DSEC's layout: intrinsics.cam0/cam3/"
                        f"camRect0/camRect3, extrinsics.R_rect0/R_rect3)") from None
    except (TypeError, ValueError) as e:
        raise DataError(f"{path}: malformed calibration ({e})") from None


def _opencv_stereo(path: Path) -> StereoCalibration:
    import cv2

    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except (cv2.error, SystemError) as e:  # a parse error arrives as SystemError wrapping cv2.error
        cause = e.__cause__ or e.__context__ or e
        detail = " ".join(str(cause).split())[-200:]
        raise DataError(f"{path}: not a readable OpenCV YAML file ({detail})") from None
    if not fs.isOpened():
        raise DataError(f"{path}: not a readable OpenCV YAML file")
    try:
        def mat(name):
            node = fs.getNode(name)
            if node.empty():
                raise DataError(f"{path}: no {name} in this OpenCV stereo file (K1, D1, K2, D2, R1, R2, P1, P2)")
            return np.asarray(node.mat(), np.float64)

        size_node = fs.getNode("image_size")
        if not size_node.empty():
            vals = ([size_node.at(i).real() for i in range(size_node.size())] if size_node.isSeq()
                    else size_node.mat().reshape(-1))
            size = _size(vals, f"{path}: image_size")
        else:
            w, h = fs.getNode("width"), fs.getNode("height")
            if w.empty() or h.empty():
                raise DataError(f"{path}: no image_size (or width and height) in this OpenCV stereo file")
            size = (int(w.real()), int(h.real()))
        fisheye = not fs.getNode("fisheye").empty() and int(fs.getNode("fisheye").real()) == 1
        model = "equidistant" if fisheye else "radtan"
        cams = [CameraCalibration(K=mat(f"K{i}"), distortion=mat(f"D{i}").reshape(-1), model=model, size=size,
                                  R=mat(f"R{i}").reshape(3, 3), K_rect=mat(f"P{i}")[:3, :3], rect_size=size)
                for i in (1, 2)]
    except cv2.error as e:
        raise DataError(f"{path}: malformed OpenCV stereo file ({' '.join(str(e.err).split())[:200]})") from None
    finally:
        fs.release()
    return _checked(StereoCalibration(cams[0], cams[1], str(path)),
                    {"left": ("K1", "P1", "R1"), "right": ("K2", "P2", "R2")})


def read_stereo_calibration(path) -> StereoCalibration:
    """DSEC's ``cam_to_cam.yaml`` or an OpenCV stereo YAML (``%YAML:1.0`` header) -> :class:`StereoCalibration`."""
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: calibration file not found")
    head = path.read_bytes()[:64]
    if head.lstrip().startswith(b"%YAML:1.0") or b"opencv-matrix" in path.read_bytes()[:4096]:
        _need_cv2(path)
        return _opencv_stereo(path)
    import yaml

    try:
        doc = yaml.safe_load(path.read_text())
    except (yaml.YAMLError, UnicodeDecodeError) as e:
        raise DataError(f"{path}: not a readable YAML file ({str(e).splitlines()[0]})") from None
    if not isinstance(doc, dict):
        raise DataError(f"{path}: expected DSEC's cam_to_cam.yaml (a mapping with intrinsics and extrinsics)")
    return _checked(StereoCalibration(_dsec_camera(doc, "cam0", "camRect0", "R_rect0", path),
                                      _dsec_camera(doc, "cam3", "camRect3", "R_rect3", path), str(path)),
                    {"left": ("cam0", "camRect0", "R_rect0"), "right": ("cam3", "camRect3", "R_rect3")})


def _checked(cal: StereoCalibration, names: dict) -> StereoCalibration:
    """Each camera's matrices must be finite, its focal lengths positive and its rectifying ``R`` a rotation
    (zeros or a focal length of 0 give an all-NaN rectify map: every event dropped, disparities of empty grids)."""
    for side in ("left", "right"):
        cam, (raw, rect, rot) = getattr(cal, side), names[side]
        for what, m in ((raw, cam.K), (rect, cam.K_rect), (rot, cam.R), (f"{raw} distortion", cam.distortion)):
            if not np.isfinite(m).all():
                raise DataError(f"{cal.path}: {what} holds non-finite values")
        for what, k in ((raw, cam.K), (rect, cam.K_rect)):
            if not (k[0, 0] > 0 and k[1, 1] > 0):
                raise DataError(f"{cal.path}: {what} has focal lengths fx={k[0, 0]:g}, fy={k[1, 1]:g}; they must be "
                                f"positive")
        err = float(np.abs(cam.R @ cam.R.T - np.eye(3)).max())
        if err > 1e-2 or np.linalg.det(cam.R) <= 0:
            raise DataError(f"{cal.path}: {rot} is not a rotation (R R^T differs from the identity by up to "
                            f"{err:.3g}, det {np.linalg.det(cam.R):.3g})")
    return cal


def _need_cv2(where) -> None:
    try:
        import cv2  # noqa: F401
    except ImportError:
        raise DataError(f"{where}: rectifying from a calibration needs OpenCV (pip install opencv-python-headless, "
                        f"or the recordings extra)") from None


def rectify_map(cam: CameraCalibration) -> np.ndarray:
    """``(H, W, 2)`` float32 (raw size): rectified ``(x, y)`` in the ``K_rect`` frame of each raw pixel ``[y, x]``."""
    _need_cv2(cam)
    import cv2

    w, h = cam.size
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float64)
    pts = np.stack([xx.ravel(), yy.ravel()], axis=-1)[:, None, :]
    if cam.model == "equidistant":
        d = np.zeros(4) if cam.distortion.size == 0 else cam.distortion[:4]
        out = cv2.fisheye.undistortPoints(pts, cam.K, d, R=cam.R, P=cam.K_rect)
    else:
        d = cam.distortion if cam.distortion.size else np.zeros(4)
        criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-12)  # converged, not 5 iterations
        if hasattr(cv2, "undistortPointsIter"):  # OpenCV 4
            out = cv2.undistortPointsIter(pts, cam.K, d, cam.R, cam.K_rect, criteria)
        else:  # OpenCV 5 takes the criteria in undistortPoints
            out = cv2.undistortPoints(pts, cam.K, d, R=cam.R, P=cam.K_rect, criteria=criteria)
    return out.reshape(h, w, 2).astype(np.float32)
