"""Module 3's pair plans on the demo flight: pose accuracy and pair count of each plan, in one run.

The 72 demo images' features are extracted once and every pair's LightGlue matches computed once (cached), so
the plans differ only in which pairs they map: the whole-flight plan (each drone's next images plus a VLAD
retrieval over the flight's own vocabulary, what ``wing-inspect sparse --pairs sequential`` does) as the peer,
and the stream rule that feature_node and the offline pipeline share (``core/pairs.py``) at several sizes and with
the mean descriptor as signature instead of the fixed-codebook VLAD. Each plan is mapped by COLMAP's incremental
mapper with the bag's cameras; errors are against the truth poses (a mapping run varies by ~0.025 % of span
with the mapper's seed, bench_poses.py --mapper-seeds).

Usage: .venv/bin/python bench/bench_pairs.py [SIM_DIR] [--seed N ...]
  (default: the demo flight simulated into bench/out/; each --seed simulates the demo preset with that seed, so the
  trajectory jitter, the damage and the scene differ, and a summary over the flights ends the output)
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

import wing_inspection.core.sparse_pipeline as sp
from wing_inspection.core.evaluation import evaluate_poses
from wing_inspection.core.features import FeatureConfig, Features
from wing_inspection.core.pairs import StreamPairConfig, image_signature
from wing_inspection.core.poses import PoseConfig, reconstruct
from wing_inspection.pipeline import load_flight
from wing_inspection.sim.flight import SimConfig, bag_path_for, simulate_to_folder


def mean_descriptor(f: Features) -> np.ndarray:
    """The signature feature_node used before: the normalised mean of the unit descriptors."""
    if len(f) == 0:
        return np.zeros(max(f.dim, 1), np.float32)
    g = f.descriptors.mean(axis=0)
    return g / max(float(np.linalg.norm(g)), 1e-12)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("sim", nargs="?", type=Path, help="a simulated flight folder (default: bench/out/pairs_sim)")
    ap.add_argument("--seed", type=int, action="append", help="simulate the demo preset with this seed (repeatable)")
    args = ap.parse_args()
    out = Path(__file__).parent / "out"
    flights = ([(out / f"pairs_sim_seed{s}", s) for s in args.seed] if args.seed
               else [(args.sim or out / "pairs_sim", None)])
    table: dict[str, list[tuple[int, float, float, float]]] = {}
    for sim, seed in flights:
        print(f"== flight {sim}" + ("" if seed is None else f" (demo preset, seed {seed})"), flush=True)
        for name, row in run_flight(sim, seed).items():
            table.setdefault(name, []).append(row)
    if len(flights) > 1:
        print(f"== over {len(flights)} flights: median centre error / the peer's, worst ratio, median rotation")
        for name, rows in table.items():
            ratios = [r[3] for r in rows]
            print(f"{name:45s} pairs {np.median([r[0] for r in rows]):5.0f}  centre {np.median([r[1] for r in rows]):.3f} %"
                  f"  ratio median {np.median(ratios):.2f}x, worst {max(ratios):.2f}x  rotation "
                  f"{np.median([r[2] for r in rows]):.3f} deg")
    return 0


def run_flight(sim: Path, seed: int | None) -> dict[str, tuple[int, float, float, float]]:
    """Every plan on one flight: name -> (pairs, centre error % of span, rotation deg, centre error / the peer's)."""
    cfg = SimConfig.from_preset("demo") if seed is None else SimConfig.from_preset("demo", seed=seed)
    if not bag_path_for(sim, cfg.bag_format).exists():
        simulate_to_folder(cfg, sim, progress=True)
    fl = load_flight(bag_path_for(sim, cfg.bag_format))
    images = fl["images"]
    cams = {i: fl["cameras"][i.split("/")[0]] for i in images}
    truth = {t["image_id"]: np.array(t["cam_from_world"])
             for t in json.loads((sim / "truth" / "poses.json").read_text())["images"]}
    stream = {"flight": sorted(images, key=lambda i: (fl["stamps"][i], i))}
    fc = FeatureConfig()
    extractor = sp.make_extractor(fc)
    features, matches = {}, {}

    class Once:   # every plan sees the same features and, pair by pair, the same matches
        dim = extractor.dim

        def extract(self, image, mask=None):
            if id(image) not in features:
                features[id(image)] = extractor.extract(image, mask)
            return features[id(image)]

    match = sp.match_features

    def match_once(f0, f1, cfg):
        key = (id(f0), id(f1))
        if key not in matches:
            matches[key] = match(f0, f1, cfg)
        return matches[key]

    saved = sp.make_extractor, sp.match_features, sp.image_signature
    sp.make_extractor, sp.match_features = (lambda cfg: Once()), match_once
    plans = [("whole flight: window 2 + VLAD 2 (peer)", sp.PairConfig(mode="sequential", window=2, retrieval_k=2), None),
             ("stream 2 + 1, fixed-codebook VLAD (default)", sp.PairConfig.stream(StreamPairConfig(2, 1)), None),
             ("stream 2 + 2, fixed-codebook VLAD", sp.PairConfig.stream(StreamPairConfig(2, 2)), None),
             ("stream 2 + 2, mean descriptor", sp.PairConfig.stream(StreamPairConfig(2, 2)), mean_descriptor),
             ("stream 2 + 1, mean descriptor", sp.PairConfig.stream(StreamPairConfig(2, 1)), mean_descriptor),
             ("stream 2, no retrieval", sp.PairConfig.stream(StreamPairConfig(2, 0)), None)]
    peer, rows = None, {}
    for name, plan, signature in plans:
        sp.image_signature = signature or image_signature
        t0 = time.perf_counter()
        feats, pair_matches, pose_cfg = sp.matched_features(images, cams, stream, fc, PoseConfig(), plan, progress=False)
        with tempfile.TemporaryDirectory() as tmp:
            model = reconstruct(feats, pair_matches, cams, Path(tmp) / "colmap", pose_cfg, images=images)
        e = evaluate_poses(model.cam_from_world, truth, span_m=cfg.aircraft.span_m)
        peer = peer or e
        print(f"{name:45s} {len(pair_matches):4d} pairs  {e.registered}/{e.total} registered  centre "
              f"{100 * e.center_median_frac:.3f} % of span ({e.center_median_frac / peer.center_median_frac:.2f}x the "
              f"peer)  rotation {e.rotation_median_deg:.3f} deg  ({time.perf_counter() - t0:.0f} s)", flush=True)
        rows[name] = (len(pair_matches), 100 * e.center_median_frac, e.rotation_median_deg,
                      e.center_median_frac / peer.center_median_frac)
    sp.make_extractor, sp.match_features, sp.image_signature = saved
    return rows


if __name__ == "__main__":
    raise SystemExit(main())
