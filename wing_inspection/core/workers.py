"""Where the offline path's per-image and per-pair work runs: in this process, or as tasks on Ray.

Feature extraction (per image), matching (per pair) and part segmentation (per image) are independent of each
other, so :class:`RayWorkers` spreads them over a pool of Ray actors, each holding its own networks (loaded once
per actor). ``address`` empty starts a local Ray with ``workers`` CPUs and no set-up (stopped when the pool
closes); ``auto`` or ``ray://HOST:10001`` joins a running cluster (``ray start --head`` on one machine,
``ray start --address HEAD:6379`` on the others, wing_inspection installed on each). Results come back in input
order and are the same computations as the serial path; only the process they run in differs.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from typing import Any

from wing_inspection.errors import WingInspectionError


class WorkersError(WingInspectionError):
    """Ray could not be started or reached."""


@dataclass(frozen=True)
class WorkersConfig:
    """Where ``inspect`` runs its per-image and per-pair work."""

    workers: int = field(default=0, metadata={
        "help": "Ray actors for features, matches and segmentation (0: everything in this process)"})
    address: str = field(default="", metadata={
        "help": "Ray cluster to join ('auto', 'ray://HOST:10001'); empty: a local Ray with `workers` CPUs"})

    @property
    def enabled(self) -> bool:
        return self.workers > 0 or bool(self.address)


def _check_reachable(address: str, where: str, timeout_s: float = 5.0) -> None:
    """A TCP connection to ``HOST:PORT`` (or ``ray://HOST:PORT``) within ``timeout_s``, else :class:`WorkersError`."""
    import socket

    hostport = address.split("://", 1)[-1]
    host, _, port = hostport.rpartition(":")
    if not host or not port.isdigit():
        raise WorkersError(f"Ray address {address!r}: expected HOST:PORT, ray://HOST:PORT or auto")
    try:
        with socket.create_connection((host, int(port)), timeout=timeout_s):
            pass
    except OSError as err:
        raise WorkersError(f"cannot start or reach {where}: {err} (is `ray start --head` running there?)") from err


class _Worker:
    """One Ray actor: the feature network, the matcher and the part segmenter, each made on first use."""

    def __init__(self, feature_cfg: Any, seg_cfg: Any, threads: int) -> None:
        import torch

        torch.set_num_threads(max(1, threads))
        self.feature_cfg, self.seg_cfg = feature_cfg, seg_cfg
        self.extractor = self.segmenter = None

    def extract(self, image, mask):
        from wing_inspection.core.features import make_extractor

        if self.extractor is None:
            self.extractor = make_extractor(self.feature_cfg)
        return self.extractor.extract(image, mask)

    def match(self, f0, f1):
        from wing_inspection.core.matching import match_features

        return match_features(f0, f1, self.feature_cfg)

    def segment(self, image):
        from wing_inspection.core.segmentation import PartSegmenter

        if self.segmenter is None:
            self.segmenter = PartSegmenter(self.seg_cfg)
        return self.segmenter.segment(image).label

    def pid(self) -> int:
        return os.getpid()


class RayWorkers:
    """A pool of Ray actors (see the module doc); use as a context manager, or call :meth:`close`."""

    def __init__(self, cfg: WorkersConfig, feature_cfg: Any = None, seg_cfg: Any = None) -> None:
        try:
            import ray
        except ImportError as err:   # pragma: no cover - ray is a dependency
            raise WorkersError(f"Ray is not installed ({err}): pip install ray") from err
        self.ray = ray
        self._started = False
        if not ray.is_initialized():
            kwargs = dict(include_dashboard=False, log_to_driver=False, configure_logging=False)
            where = f"the Ray cluster at {cfg.address}" if cfg.address else "a local Ray"
            if cfg.address and cfg.address != "auto":
                _check_reachable(cfg.address, where)   # Ray itself retries an absent head for minutes
            try:
                if cfg.address:
                    ray.init(address=cfg.address, **kwargs)
                else:
                    ray.init(num_cpus=max(1, cfg.workers), **kwargs)
            except (Exception, SystemExit) as err:  # noqa: BLE001 - Ray's connection failures come in many types
                raise WorkersError(f"cannot start or reach {where}: {type(err).__name__}: {err}") from err
            self._started = True
        cpus = int(ray.cluster_resources().get("CPU", 1))
        n = cfg.workers or cpus
        threads = max(1, cpus // n) if not cfg.address else 1
        actor = ray.remote(num_cpus=1 if cpus >= n else cpus / n)(_Worker)
        self.actors = [actor.remote(feature_cfg, seg_cfg, threads) for _ in range(n)]
        self.size = n

    def _map(self, method: str, args: Iterable[Sequence[Any]]) -> list[Any]:
        from ray.util import ActorPool

        pool = ActorPool(self.actors)
        return list(pool.map(lambda a, v: getattr(a, method).remote(*v), list(args)))

    def extract(self, images: Sequence[Any], masks: Sequence[Any]) -> list[Any]:
        """Features of each image (with its mask or None), in order."""
        refs = [self.ray.put(im) for im in images]
        return self._map("extract", zip(refs, masks, strict=True))

    def match(self, pairs: Sequence[tuple[Any, Any]]) -> list[Any]:
        """Matches of each ``(features0, features1)`` pair, in order (each features object sent once)."""
        refs: dict[int, Any] = {}
        for f0, f1 in pairs:
            for f in (f0, f1):
                if id(f) not in refs:
                    refs[id(f)] = self.ray.put(f)
        return self._map("match", [(refs[id(f0)], refs[id(f1)]) for f0, f1 in pairs])

    def segment(self, images: Sequence[Any]) -> list[Any]:
        """The part label mask of each image, in order."""
        return self._map("segment", [(self.ray.put(im),) for im in images])

    def pids(self) -> list[int]:
        """The actors' process ids (each a process of its own)."""
        return self.ray.get([a.pid.remote() for a in self.actors])

    def close(self) -> None:
        for a in self.actors:
            self.ray.kill(a)
        self.actors = []
        if self._started:
            self.ray.shutdown()
            self._started = False

    def __enter__(self) -> RayWorkers:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
