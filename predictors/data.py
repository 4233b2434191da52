"""Samples of one or more TFD roots for training and evaluation, with the infrastructure's intentions.

    data = SampleSet(["/data/sim_a", "/data/sim_b"], "train", workers=2)   # preprocessed into the cache
    sample = data[0]                       # coplan.data.Sample; scene.infra_prediction from intentions/
    noisy = SampleSet(roots, "val", link=V2XLinkConfig(delay=0.5, position_noise=0.2), seed=0)

Without ``link`` the fragments come from the sample cache (``coplan.data.cache.preprocess``:
built once, reused while config, source files and code are unchanged). With ``link``, what
the infrastructure shares is perturbed before fusion, as a V2X link would
(``coplan.data.v2x.apply_link`` on each fragment's infrastructure table: delay, position
noise), so the samples are built on the fly, deterministically per ``seed``.

Intentions: a simulated root holds ``intentions/<split>/<scene>.npz`` (the infrastructure's
predictions of the others at each current frame, ``coplan.sim.dataset``). When present they
are attached to each sample's ``scene.infra_prediction`` (named by fused track ids). With a
delay ``d`` the sample at frame ``f`` receives the intentions made at ``f - d / raw_dt``
(stale content, stamped as current); samples whose delayed intentions predate the stored
ones (the first ``d`` seconds of current frames) are left out, and ``SampleSet.dropped``
counts them. Real V2X-Seq roots have no intentions: ``infra_prediction`` stays None.

The V2X-Seq benchmark (``predictors.metrics``, protocol ``"v2x-seq"``) takes one sample per
fragment, at raw frame 49, with its TARGET_AGENT's 10 Hz ground truth:

    bench = SampleSet(roots, ("train", "val")).v2x_seq_samples()    # V2XSeqSamples
    bench.not_scored                       # [(scene, reason)]: fragments without that sample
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
from coplan.data.intentions import attach_intentions, read_intentions
from coplan.data.samples import FragmentSamples, Sample, Skipped, SkipReason
from coplan.data.tfd import bad_scene_record
from coplan.data.v2x import V2XLinkConfig, apply_link, apply_link_to_prediction
from coplan.errors import ConfigError, DataFormatError, LayoutError
from coplan.types import Prediction, Tag
from predictors.metrics import V2XSeqSample, V2XSeqSamples, v2x_seq_current_frame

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

    A scene whose files do not read is left out and recorded in ``bad_scenes`` (file, line,
    field, message; ``coplan.data.tfd.bad_scene_record``) with a warning.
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
        self._corrupt: list[tuple[str, list[Skipped]]] = []  # (scene, why) of fragments with no usable sample
        self.bad_scenes: list[dict] = []  # scenes whose files do not read (``bad_scene_record``), left out
        self._maps: dict[tuple[str, str], object] = {}  # (root, intersect id) -> segmented map (perturbed runs)
        self._intentions: dict[tuple[int, str], dict] = {}
        self._use_intentions = intentions
        splits = [split] if isinstance(split, str) else list(split)
        for r, root in enumerate(self.roots):
            ds = TFDDataset(root, reader=config.reader)
            for sp in splits:
                if sp not in ds.splits:
                    log.info("%s has no %s split", root, sp)
                    continue
                ids = ds.scene_ids(sp, require_infrastructure=False)[:limit]
                if link is None:
                    cache = _cache_for(Path(root), cache_dir)
                    report = preprocess(root, sp, cache_dir=cache, config=config, workers=workers,
                                        progress=progress, limit=limit)
                    self.bad_scenes += report.bad_scenes
                    bad = {b["scene"] for b in report.bad_scenes}
                    frags = [(sid, load_samples(cache, sp, sid)) for sid in ids if sid not in bad]
                else:
                    frags = []
                    for k, sid in enumerate(ids):
                        try:
                            frags.append((sid, self._perturbed(ds, sid, sp, k)))
                        except (DataFormatError, LayoutError) as exc:
                            log.warning("bad scene %s/%s: %s", sp, sid, exc)
                            self.bad_scenes.append(bad_scene_record(sp, sid, exc))
                for sid, fs in frags:
                    if not fs.corrupt:
                        self._fragments.append(_Fragment(r, sp, sid, fs))
                    else:
                        self._corrupt.append((f"{root}:{sp}/{sid}", list(fs.skipped)))
        self._index = self._build_index()

    # ------------------------------------------------------------------ building
    def _perturbed(self, ds: TFDDataset, scene_id: str, split: str, k: int) -> FragmentSamples:
        fragment = ds.load(scene_id, split)
        rng = np.random.default_rng([self.seed, k, len(split)])
        infra = apply_link(fragment.infrastructure, self.link, rng)
        fragment = dataclasses.replace(fragment, infrastructure=infra)
        key = (str(ds.root), fragment.intersect_id)
        if key not in self._maps:  # segmented once per map, not once per scene
            self._maps[key] = segment_map(ds.hdmap(fragment.intersect_id), self.config.map)
        return build_samples(fragment, self._maps[key], self.config)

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

    # ------------------------------------------------------------ the benchmark
    def v2x_seq_samples(self) -> V2XSeqSamples:
        """The V2X-Seq benchmark's samples (protocol ``"v2x-seq"``): at most one per fragment.

        Each is the sample whose current frame is raw frame 49 (``observed_frames - 1``), as
        ``self[i]`` gives it (intentions and V2X link included), with its TARGET_AGENT's ground
        truth at raw frames 50..99, 10 Hz, from the vehicle file as it is
        (``FragmentSamples.raw_future(k, include_jumps=True)``; the jump check is not applied).
        Fragments without that sample (the TARGET_AGENT not observed at frame 49, a corrupt
        fragment, delayed intentions not stored) are in ``not_scored`` with the builder's reason.

        Raises:
            ConfigError: the time config cannot give the benchmark's split (``v2x_seq_current_frame``).
        """
        frame = v2x_seq_current_frame(self.config.time)
        position = {pair: i for i, pair in enumerate(self._index)}
        picks: list[tuple[int, int, int, int, str]] = []  # (sample index, fragment, spec, target row, scene)
        not_scored: list[tuple[str, str]] = []
        for f, frag in enumerate(self._fragments):
            label = f"{self.roots[frag.root]}:{frag.split}/{frag.scene_id}"
            k = next((k for k, spec in enumerate(frag.samples.specs) if spec.frame == frame), None)
            if k is None:
                not_scored.append((label, _skip_reason(frag.samples.skipped, frame)))
                continue
            if (f, k) not in position:
                not_scored.append((label, "delayed_intentions_not_stored"))
                continue
            # The scene's TARGET_AGENT row, as ``Sample.scene.target_indices[0]`` (tagged rows come first).
            agents = frag.samples.specs[k].agents
            fused = frag.samples.arrays.fused
            tags = fused.tags[agents]
            tagged = np.flatnonzero((tags >= Tag.TARGET_AGENT) & (tags <= Tag.AGENT_5) & fused.valid[agents, frame])
            if not tagged.size or tags[tagged[0]] != Tag.TARGET_AGENT:
                not_scored.append((label, SkipReason.TARGET_NOT_AT_CURRENT))
                continue
            picks.append((position[(f, k)], f, k, int(tagged[0]), label))
        not_scored += [(label, _skip_reason(skipped, frame)) for label, skipped in self._corrupt]

        def get(j: int) -> V2XSeqSample:
            i, f, k, row, label = picks[j]
            frag = self._fragments[f]
            xy, valid = frag.samples.raw_future(k, include_jumps=True)  # [n,50,2], [n,50]
            return V2XSeqSample(self[i], row, xy[row], valid[row], frag.samples.arrays.raw_dt, label)

        if not_scored:
            log.info("v2x-seq: %d of %d fragments have no sample at raw frame %d", len(not_scored),
                     len(picks) + len(not_scored), frame)
        return V2XSeqSamples(len(picks), get, not_scored)


def _skip_reason(skipped: list[Skipped], frame: int) -> str:
    """Why a fragment has no sample at raw ``frame``: the builder's reason for that frame, else for the fragment."""
    at_frame = [s.reason for s in skipped if s.frame == frame]
    whole = [s.reason for s in skipped if s.frame is None]
    return (at_frame or whole or [f"no_sample_at_frame_{frame}"])[0]


__all__ = ["SampleSet"]
