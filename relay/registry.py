"""Names accepted by ``relay run``: every operator and edge process, and where it lives."""

from __future__ import annotations

import importlib
from collections.abc import Callable

#: name -> "module:function"; the function takes argv and returns an exit code.
PROCESSES: dict[str, str] = {
    "router": "relay.router:main",
    "edge-camera": "edge.camera:main",
    "edge-camera-synthetic": "edge.synthetic_camera:main",
    "edge-robot": "edge.robot:main",
    "sim": "edge.sim_node:main",
    "blob-detector": "operators.blob_detector:main",
    "detection-sink": "operators.detection_sink:main",
    "controller": "operators.controller:main",
    "camera-info": "operators.camera_info:main",
    "drivable-setup": "operators.drivable_setup:main",
    "viz": "operators.viz:main",
    "codetect": "operators.codetect:main",
    "graph": "operators.graph_service:main",
    "detector": "operators.detector:main",
    "planner": "operators.planner:main",
}


class UnknownProcess(LookupError):
    pass


def resolve(name: str) -> Callable[[list[str] | None], int]:
    target = PROCESSES.get(name)
    if target is None:
        raise UnknownProcess(
            f"unknown operator or edge process {name!r}; known: {', '.join(sorted(PROCESSES))}")
    module, _, func = target.partition(":")
    return getattr(importlib.import_module(module), func)
