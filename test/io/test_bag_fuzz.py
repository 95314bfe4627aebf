"""Damaged bags: truncated, flipped bytes, zeroed blocks, in every format the reader takes. Each one reads (what
survives) or raises BagError with a message; no other exception, no hang."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

SCRIPT = textwrap.dedent('''
    import json, random, shutil, sys
    from pathlib import Path
    import numpy as np
    from wing_inspection.io.bag import BagError, BagReader, BagWriter
    from wing_inspection.io.convert import numpy_to_image

    root = Path(sys.argv[1])
    rng = np.random.default_rng(0)
    good = {}
    for fmt, name in (("mcap", "f.mcap"), ("db3", "f_db3"), ("bag", "f.bag")):
        path = root / name
        with BagWriter(path, fmt=fmt) as w:
            for k in range(12):
                img = rng.integers(0, 255, (24, 32, 3), dtype=np.uint8)
                w.write("/drone1/camera/image_raw", "sensor_msgs/msg/Image",
                        numpy_to_image(img, "rgb8", w.kit, stamp_ns=(k + 1) * 10**8, frame_id="cam"), (k + 1) * 10**8)
        # the file the damage goes into: the storage file inside a ROS 2 bag folder, or the ROS 1 bag
        good[fmt] = path if path.is_file() else next(p for p in path.iterdir() if p.suffix in (".mcap", ".db3"))

    def damage(data, kind, r):
        b = bytearray(data)
        if kind == "truncate":
            return bytes(b[: r.randrange(0, len(b))])
        if kind == "cut_flip":   # a recorder killed mid-write, and a bad byte where the schemas and channels are
            b = b[: r.randrange(min(200, len(b)), len(b))]
            for _ in range(r.randrange(1, 5)):
                i = r.randrange(min(400, len(b))); b[i] ^= 1 << r.randrange(8)
            return bytes(b)
        if kind == "flip":
            for _ in range(r.randrange(1, 8)):
                i = r.randrange(len(b)); b[i] ^= 1 << r.randrange(8)
            return bytes(b)
        i = r.randrange(len(b)); n = r.randrange(1, 512)
        b[i:i + n] = bytes(len(b[i:i + n]))
        return bytes(b)

    r = random.Random(1)
    counts = {"read": 0, "bag_error": 0, "other": []}
    for case in range(int(sys.argv[2])):
        fmt = ("mcap", "db3", "bag")[case % 3]
        kind = ("truncate", "flip", "zero", "cut_flip")[(case // 3) % 4]
        src = good[fmt]
        work = root / f"case{case}"
        if fmt != "bag":
            shutil.copytree(src.parent, work)
            target = work / src.name
            open_path = work if case % 2 else target   # the bag folder, or its storage file alone
        else:
            work.mkdir()
            target = open_path = work / src.name
            shutil.copy(src, target)
        target.write_bytes(damage(src.read_bytes(), kind, r))
        try:
            with BagReader(open_path) as reader:
                n = sum(1 for _ in reader.messages())
                reader.topics()
            counts["read"] += 1
        except BagError as err:
            assert str(err), "a BagError without a message"
            counts["bag_error"] += 1
        except Exception as err:
            counts["other"].append(f"{fmt} {kind} case {case}: {type(err).__name__}: {err}")
        shutil.rmtree(work, ignore_errors=True)
    print(json.dumps(counts))
''')


def test_every_damaged_bag_reads_or_raises_bag_error(tmp_path):
    cases = 360
    # a subprocess, so that a hang shows as the guard's timeout instead of a stuck suite
    proc = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path), str(cases)], capture_output=True, text=True,
                          timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    counts = json.loads(proc.stdout.strip().splitlines()[-1])
    assert not counts["other"], counts["other"][:10]
    assert counts["read"] + counts["bag_error"] == cases
    assert counts["read"] > 20 and counts["bag_error"] > 20, counts   # both outcomes occur: the damage is real
