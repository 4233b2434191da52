"""Samples of one or more TFD roots for training and evaluation, with the infrastructure's intentions.

    data = SampleSet(["/data/sim_a", "/data/sim_b"], "train", workers=2)   # preprocessed into the cache
    sample = data[0]                       # coplan.data.Sample; scene.infra_prediction from intentions/
    noisy = SampleSet(roots, "val", link=V2XLinkConfig(delay=0.5, position_noise=0.2), seed=0)

Without ``link`` the fragments come from the sample cache (``coplan.data.cache.preprocess``:
built once, reused while config, source files and code are unchanged). With ``link``, what
the infrastructure shares is perturbed before fusion, as a V2X link would
(``coplan.sim.v2x.apply_link`` on each fragment's infrastructure table: delay, position
noise), so the samples are built on the fly, deterministically per ``seed``.

Intentions: a simulated root holds ``intentions/<split>/<scene>.npz`` (the infrastructure's
predictions of the others at each current frame, ``coplan.sim.dataset``). When present they
are attached to each sample's ``scene.infra_prediction`` (named by fused track ids). With a
delay ``d`` the sample at frame ``f`` receives the intentions made at ``f - d / raw_dt``
(stale content, stamped as current); samples whose delayed intentions predate the stored
ones (the first ``d`` seconds of current frames) are left out, and ``SampleSet.dropped``
counts them. Real V2X-Seq roots have no intentions: ``infra_prediction`` stays None.
"""
from __future__ import annotations

import dataclasses
import hashlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from coplan.config import SampleConfig
from coplan.data import TFDDataset, build_samples, segment_map
from coplan.data.cache import load_samples, preprocess
from coplan.data.samples import FragmentSamples, Sample
from coplan.errors import ConfigError
from coplan.sim.dataset import read_intentions
from coplan.sim.intentions import attach_intentions
from coplan.sim.v2x import V2XLinkConfig, apply_link, apply_link_to_prediction
from coplan.types import Prediction

log = logging.getLogger(__name__)


def _cache_for(root: Path, cache_dir: str | Path | None) -> Path:
    """The cache folder of ``root`` (one per root, so roots with equal scene ids never collide)."""
    if cache_dir is None:
        return root / ".coplan-cache"
    digest = hashlib.sha1(str(root.resolve()).encode()).hexdigest()[:8]
    return Path(cache_dir) / f"{root.name}-{digest}"


@dataclass(frozen=True)
class _Fragment:
    root: int  # index into SampleSet.roots
    split: str
    scene_id: str
    samples: FragmentSamples


class SampleSet:
    """Indexable samples of ``split`` over ``roots`` (``len``, ``[i]`` -> ``Sample``), see the module doc.

    Args:
        roots:     TFD roots (each with ``cooperative-vehicle-infrastructure/`` and ``maps/``).
        split:     "train", "val" or "test_obs", or several (held-out data: every split); a root
                   without a split contributes nothing for it.
        cache_dir: where the sample caches go: ``<cache_dir>/<root name>-<hash of its path>/`` per
                   root; default ``<root>/.coplan-cache`` (inside each root).
        workers:   preprocessing processes.
        link:      perturb what the infrastructure shares (delay [s], position noise [m]); None: as recorded.
        seed:      seeds the link's noise (per fragment: ``seed`` + fragment index).
        intentions: attach stored intentions when the root has them.
        limit:     at most this many fragments per root (quick looks).
        config:    sample building (time base, fusion, crop).
    """

    def __init__(self, roots: Sequence[str | Path] | str | Path, split: str | Sequence[str], *, cache_dir: str | Path | None = None,
                 workers: int = 1, link: V2XLinkConfig | None = None, seed: int = 0, intentions: bool = True,
                 limit: int | None = None, config: SampleConfig = SampleConfig(), progress: bool = False):
        roots = [roots] if isinstance(roots, (str, Path)) else list(roots)
        if not roots:
            raise ConfigError("SampleSet needs at least one data root")
        self.roots = [Path(r) for r in roots]
        self.split, self.link, self.seed, self.config = split, link, int(seed), config
        self.dropped = 0  # samples left out because their delayed intentions are not stored
        self._fragments: list[_Fragment] = []
        self._intentions: dict[tuple[int, str], dict] = {}
        self._use_intentions = intentions
        splits = [split] if isinstance(split, str) else list(split)
        for r, root in enumerate(self.roots):
            ds = TFDDataset(root)
            for sp in splits:
                if sp not in ds.splits:
                    log.info("%s has no %s split", root, sp)
                    continue
                ids = ds.scene_ids(sp)[:limit]
                if link is None:
                    cache = _cache_for(Path(root), cache_dir)
                    preprocess(root, sp, cache_dir=cache, config=config, workers=workers, progress=progress,
                               limit=limit)
                    frags = [(sid, load_samples(cache, sp, sid)) for sid in ids]
                else:
                    frags = [(sid, self._perturbed(ds, sid, sp, k)) for k, sid in enumerate(ids)]
                for sid, fs in frags:
                    if not fs.corrupt:
                        self._fragments.append(_Fragment(r, sp, sid, fs))
        self._index = self._build_index()

    # ------------------------------------------------------------------ building
    def _perturbed(self, ds: TFDDataset, scene_id: str, split: str, k: int) -> FragmentSamples:
        fragment = ds.load(scene_id, split)
        rng = np.random.default_rng([self.seed, k, len(split)])
        infra = apply_link(fragment.infrastructure, self.link, rng)
        fragment = dataclasses.replace(fragment, infrastructure=infra)
        return build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)), self.config)

    def _delay_frames(self) -> int:
        if self.link is None:
            return 0
        return int(round(self.link.delay / self.config.time.raw_dt))

    def _stored_intentions(self, frag: _Fragment) -> dict | None:
        if not self._use_intentions:
            return None
        key = (frag.root, frag.scene_id)
        if key not in self._intentions:
            path = self.roots[frag.root] / "intentions" / frag.split / f"{frag.scene_id}.npz"
            self._intentions[key] = read_intentions(self.roots[frag.root], frag.split, frag.scene_id) \
                if path.exists() else None
        return self._intentions[key]

    def _build_index(self) -> list[tuple[int, int]]:
        index = []
        shift = self._delay_frames()
        for f, frag in enumerate(self._fragments):
            stored = self._stored_intentions(frag)
            for i, spec in enumerate(frag.samples.specs):
                if stored is not None and shift and (spec.frame - shift) not in stored:
                    self.dropped += 1
                    continue
                index.append((f, i))
        return index

    # ------------------------------------------------------------------ access
    def __len__(self) -> int:
        return len(self._index)

    @property
    def num_fragments(self) -> int:
        return len(self._fragments)

    @property
    def has_intentions(self) -> bool:
        return any(self._stored_intentions(f) is not None for f in self._fragments[:1])

    def fragment_of(self, i: int) -> tuple[Path, str]:
        """(root, scene id) of sample ``i``."""
        frag = self._fragments[self._index[i][0]]
        return self.roots[frag.root], frag.scene_id

    def key(self, i: int) -> tuple[str, str, int]:
        """(root, scene id, current raw frame) of sample ``i``, without building it."""
        f, k = self._index[i]
        frag = self._fragments[f]
        return str(self.roots[frag.root]), frag.scene_id, int(frag.samples.specs[k].frame)

    def __getitem__(self, i: int) -> Sample:
        if not -len(self) <= i < len(self):
            raise IndexError(f"sample {i} outside [0, {len(self)})")
        f, k = self._index[i]
        frag = self._fragments[f]
        sample = frag.samples.sample(k)
        stored = self._stored_intentions(frag)
        if stored is None:
            return sample
        ids, xy = stored[sample.frame - self._delay_frames()]
        scene = attach_intentions(sample.scene, ids, xy, dt=self.config.time.dt)
        if self.link is not None and self.link.position_noise > 0 and scene.infra_prediction is not None:
            rng = np.random.default_rng([self.seed, f, k, 1])
            noisy = apply_link_to_prediction(scene.infra_prediction, dataclasses.replace(self.link, delay=0.0), rng)
            scene = dataclasses.replace(scene, infra_prediction=Prediction(
                noisy.trajectories, noisy.probabilities, noisy.agent_ids, noisy.dt, scene.timestamp))
        return dataclasses.replace(sample, scene=scene)

    def __iter__(self):
        return (self[i] for i in range(len(self)))


__all__ = ["SampleSet"]
