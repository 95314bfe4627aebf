"""Files of a calibration: camera_info YAML, JSON with every figure, and the paper's Fig. 9 / Fig. 10 plots.

Written into a temporary folder beside the target and moved in only when everything is written, so
a failed or refused calibration never overwrites a previous one.
"""

from __future__ import annotations

import json
import shutil
import tempfile
from pathlib import Path

import cv2
import numpy as np

from wing_inspection.core.calibration import CalibrationError, CalibrationResult
from wing_inspection.core.camera import CameraModel, intrinsics_problem

FILES = ("camera_info.yaml", "calibration.json", "per_view_errors.png", "board_poses.png")


def camera_info_yaml(cam: CameraModel, alpha: float = 0.0) -> str:
    """camera_info YAML with the keys camera_calibration writes (P from the optimal new camera matrix)."""
    if cam.distortion_model == "equidistant":
        P = cv2.fisheye.estimateNewCameraMatrixForUndistortRectify(cam.K, cam.dist[:4], (cam.width, cam.height),
                                                                   np.eye(3), balance=alpha)
    else:
        P, _ = cv2.getOptimalNewCameraMatrix(cam.K, cam.dist, (cam.width, cam.height), alpha)
    P = np.hstack([P, np.zeros((3, 1))])

    def mat(name: str, m: np.ndarray) -> str:
        m = np.atleast_2d(m)
        data = ", ".join(f"{x:.8g}" for x in m.ravel())
        return f"{name}:\n  rows: {m.shape[0]}\n  cols: {m.shape[1]}\n  data: [{data}]\n"

    return (f"image_width: {cam.width}\nimage_height: {cam.height}\ncamera_name: {cam.name}\n"
            + mat("camera_matrix", cam.K) + f"distortion_model: {cam.distortion_model}\n"
            + mat("distortion_coefficients", cam.dist.reshape(1, -1)) + mat("rectification_matrix", np.eye(3))
            + mat("projection_matrix", P))


def read_camera_info_yaml(path: str | Path) -> CameraModel:
    """CameraModel of a camera_info YAML (camera_calibration's format; ``file://`` URLs accepted)."""
    import yaml

    text_path = str(path)
    if text_path.startswith("file://"):
        text_path = text_path[len("file://"):]
    p = Path(text_path).expanduser()
    if not p.is_file():
        raise CalibrationError(f"camera_info file not found: {p}")
    try:
        doc = yaml.safe_load(p.read_text())
        K = np.array(doc["camera_matrix"]["data"], float).reshape(3, 3)
        D = np.array(doc["distortion_coefficients"]["data"], float)
        width, height = int(doc["image_width"]), int(doc["image_height"])
        model, name = doc.get("distortion_model", "plumb_bob"), doc.get("camera_name", "camera")
    except (KeyError, TypeError, ValueError, AttributeError, yaml.YAMLError) as err:
        raise CalibrationError(f"{p} is not a camera_info YAML (needs image_width, image_height, camera_matrix, "
                               f"distortion_coefficients): {err}") from err
    problem = intrinsics_problem(K, D, width, height)
    if problem:
        raise CalibrationError(f"{p}: {problem}")
    return CameraModel(width, height, K, D, model, name=name)


def plot_per_view_errors(result: CalibrationResult, path: Path) -> None:
    """Paper Fig. 10: mean reprojection error per view, the overall mean as a line; rejected views grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = [v for v in result.views if v.rms_px is not None or not v.found]
    fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(views) + 2), 3.6), dpi=110)
    xs = np.arange(len(views))
    vals = [v.rms_px or 0.0 for v in views]
    colors = ["#3572b0" if v.used else "#b0b0b0" for v in views]
    ax.bar(xs, vals, color=colors, edgecolor="black", linewidth=0.4)
    ax.axhline(result.rms_px, color="#c0392b", linestyle="--", label=f"overall RMS {result.rms_px:.3f} px")
    for x, v in zip(xs, views):
        if not v.used:
            ax.text(x, (v.rms_px or 0) + 0.01, "rejected" if v.found else "no board", rotation=90, ha="center",
                    va="bottom", fontsize=7)
    ax.set_xticks(xs, [v.name for v in views], rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("reprojection error (px, RMS)")
    ax.set_title(f"Per-view reprojection error — {result.camera.name} ({len(result.used_views)} views)")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def plot_board_poses(result: CalibrationResult, path: Path) -> None:
    """Paper Fig. 9: the boards around the camera, in the camera frame (m)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    cfg = result.config
    w, h = (cfg.board_cols - 1) * cfg.square_size_m, (cfg.board_rows - 1) * cfg.square_size_m
    quad = np.array([[0, 0, 0], [w, 0, 0], [w, h, 0], [0, h, 0], [0, 0, 0]])
    fig = plt.figure(figsize=(6.4, 5.2), dpi=110)
    ax = fig.add_subplot(projection="3d")
    cmap = plt.get_cmap("tab20")
    far = 0.0
    for k, v in enumerate(result.used_views):
        T = v.cam_from_board
        p = quad @ T[:3, :3].T + T[:3, 3]
        far = max(far, p[:, 2].max())
        # plot x right, z forward, -y up
        ax.plot(p[:, 0], p[:, 2], -p[:, 1], color=cmap(k % 20), linewidth=1.2)
        ax.text(*(p[:4].mean(0)[[0, 2]]), -p[:4].mean(0)[1], str(k + 1), fontsize=7)
    cam = result.camera
    d = 0.25 * far if far else 0.1
    corners = np.array([[0, 0], [cam.width, 0], [cam.width, cam.height], [0, cam.height], [0, 0]], float)
    rays = np.stack([(corners[:, 0] - cam.cx) / cam.fx, (corners[:, 1] - cam.cy) / cam.fy, np.ones(5)], 1) * d
    ax.plot(rays[:, 0], rays[:, 2], -rays[:, 1], color="black")
    for r in rays[:4]:
        ax.plot([0, r[0]], [0, r[2]], [0, -r[1]], color="black", linewidth=0.8)
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z forward (m)")
    ax.set_zlabel("-y up (m)")
    ax.set_title(f"Board poses around {cam.name}")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def write_calibration(result: CalibrationResult, out_dir: str | Path) -> dict[str, Path]:
    """Write :data:`FILES` into ``out_dir`` atomically (all or nothing)."""
    out_dir = Path(out_dir)
    out_dir.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=".calibration-", dir=out_dir.parent))
    try:
        (tmp / "camera_info.yaml").write_text(camera_info_yaml(result.camera))
        (tmp / "calibration.json").write_text(json.dumps(result.to_json(), indent=1) + "\n")
        plot_per_view_errors(result, tmp / "per_view_errors.png")
        plot_board_poses(result, tmp / "board_poses.png")
        out_dir.mkdir(parents=True, exist_ok=True)
        for name in FILES:
            (tmp / name).replace(out_dir / name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return {name: out_dir / name for name in FILES}
