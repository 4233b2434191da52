"""Data shipped inside the package: the bundled demo scene of ``coplan demo``.

``resources/demo/`` is a tiny V2X-Seq TFD folder (one simulated 10 s fragment in the exact
TFD layout, its HD map, the infrastructure's intentions ``intentions/<split>/<scene>.npz``,
``manifest.json`` naming the scene and its current frame, ``NOTICE.md`` saying how it was
made)::

    from coplan.resources import demo_root, demo_sample, demo_scene
    root = demo_root()                         # Path of the bundled TFD folder
    scene = demo_scene()                       # Scene at the manifest's frame, intentions attached
    sample = demo_sample()                     # the Sample (scene + the ego's ground-truth quintic plan)

``build_demo.py`` (``python -m coplan.resources.build_demo``) rebuilds the folder from a
simulated dataset.
"""
from __future__ import annotations

import json
from importlib import resources
from pathlib import Path

from coplan.errors import CoplanError

__all__ = ["demo_root", "demo_manifest", "demo_sample", "demo_scene"]

DEMO_FOLDER = "demo"


def demo_root() -> Path:
    """The bundled demo TFD folder (a real directory of the installed package)."""
    root = resources.files(__name__) / DEMO_FOLDER
    path = Path(str(root))
    if not (path / "manifest.json").is_file():
        raise CoplanError(f"{path}: the bundled demo data is missing from this installation "
                          f"(package data not installed?)")
    return path


def demo_manifest() -> dict:
    """The demo's ``manifest.json``: scene id, split, current raw frame, provenance of the data."""
    return json.loads((demo_root() / "manifest.json").read_text())


def demo_sample(*, intentions: bool = True):
    """The demo ``Sample`` (``coplan.data.samples.Sample``) at the manifest's current frame.

    ``intentions``: fill ``scene.infra_prediction`` from the bundled intentions (infrastructure
    ids mapped to fused track ids, ``coplan.data.intentions.attach_intentions``).
    """
    import dataclasses

    from coplan.data import TFDDataset, build_samples, segment_map
    from coplan.data.intentions import attach_intentions, read_intentions

    m = demo_manifest()
    root = demo_root()
    ds = TFDDataset(root)
    fragment = ds.load(m["scene"], m["split"])
    built = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)))
    hits = [s for s in built.samples if s.frame == m["frame"]]
    if not hits:
        raise CoplanError(f"{root}: scene {m['scene']} gives no sample at frame {m['frame']} "
                          f"({[s.reason for s in built.skipped]})")
    sample = hits[0]
    if intentions:
        ids, xy = read_intentions(root, m["split"], m["scene"])[m["frame"]]
        sample = dataclasses.replace(sample, scene=attach_intentions(sample.scene, ids, xy))
    return sample


def demo_scene(*, intentions: bool = True):
    """The demo ``Scene`` (global frame, 16 history steps at 0.2 s, ground-truth future)."""
    return demo_sample(intentions=intentions).scene
