"""Throughput of message <-> numpy conversion and bag reading for 12 MP images.

Prints MB/s and ratios against a peer in the same run: for conversion, the naive way (numpy array
assigned to the rclpy field / ``np.array(msg.data)`` copy); for bag reading, reading the file bytes.
Usage: .venv/bin/python bench/bench_io.py [--frames 10]
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time
from pathlib import Path

import numpy as np

from wing_inspection.io.bag import BagReader, BagWriter
from wing_inspection.io.convert import image_to_numpy, numpy_to_image
from wing_inspection.io.kit import RclpyKit, RosbagsKit
from wing_inspection.io.typestore import typestore


def timed(fn, repeat: int = 5) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--frames", type=int, default=10)
    args = ap.parse_args()
    img = np.random.default_rng(0).integers(0, 256, (3000, 4000, 3), dtype=np.uint8)
    mb = img.nbytes / 1e6
    rclpy_kit, bag_kit = RclpyKit(), RosbagsKit(typestore())
    from sensor_msgs.msg import Image

    print(f"12 MP rgb8 image: {mb:.1f} MB")
    t_ours = timed(lambda: numpy_to_image(img, "rgb8", rclpy_kit))

    def naive():
        m = Image(height=3000, width=4000, encoding="rgb8", step=12000)
        m.data = img.reshape(-1).tolist()  # what many ports of cv_bridge end up doing
    t_naive = timed(naive, repeat=1)
    print(f"numpy -> rclpy Image    : {t_ours*1e3:7.1f} ms  {mb/t_ours:8.0f} MB/s   naive list assign "
          f"{t_naive*1e3:7.1f} ms  ratio {t_naive/t_ours:5.1f}x")
    msg = numpy_to_image(img, "rgb8", rclpy_kit)
    t_view = timed(lambda: image_to_numpy(msg))
    t_copy = timed(lambda: np.array(msg.data, dtype=np.uint8))
    print(f"rclpy Image -> numpy    : {t_view*1e3:7.3f} ms  (zero-copy view)  np.array copy "
          f"{t_copy*1e3:7.1f} ms  ratio {t_copy/max(t_view,1e-9):8.0f}x")
    t_bag = timed(lambda: numpy_to_image(img, "rgb8", bag_kit))
    bmsg = numpy_to_image(img, "rgb8", bag_kit)
    assert np.shares_memory(image_to_numpy(bmsg), img)
    print(f"numpy -> rosbags Image  : {t_bag*1e3:7.3f} ms  (view, no copy)")

    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "bench"
        with BagWriter(path) as w:
            for k in range(args.frames):
                w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                        numpy_to_image(img, "rgb8", w.kit, stamp_ns=k), k)
        f = next(path.glob("*.mcap"))
        size = f.stat().st_size / 1e6
        os.sync()
        t_file = timed(lambda: f.read_bytes(), repeat=3)

        def read_all():
            with BagReader(path) as r:
                for m in r.messages():
                    image_to_numpy(m.msg)
        t_read = timed(read_all, repeat=3)

        def read_rgb():
            with BagReader(path) as r:
                for _ in r.images("/drone1/camera/image_raw"):
                    pass
        t_rgb = timed(read_rgb, repeat=3)
    print(f"bag read ({args.frames} x 12 MP mcap, {size:.0f} MB): {size/t_read:7.0f} MB/s "
          f"({args.frames/t_read:.1f} fps); decoded to RGB {size/t_rgb:7.0f} MB/s; "
          f"plain file read {size/t_file:7.0f} MB/s, ratio {t_read/t_file:4.2f}x")


if __name__ == "__main__":
    main()
