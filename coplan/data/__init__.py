"""The data path: V2X-Seq TFD files -> validated tables -> cooperative fusion -> samples -> cache.

The usual entry points::

    from coplan.data import TFDDataset, segment_map, build_samples
    ds = TFDDataset(root)
    fragment = ds.load(ds.scene_ids("train")[0], "train")
    samples = build_samples(fragment, segment_map(ds.hdmap(fragment.intersect_id)))

CommonRoad scenarios (optional extra ``commonroad``) are read onto the raw grid by
``coplan.data.commonroad`` (``recorded_scenario``); seen through the ego's sensor model and
fused, they become cooperative scenes in ``coplan.sim.commonroad``::

    from coplan.sim.commonroad import scenario_to_scene
    scene = scenario_to_scene("USA_Lanker-1_1_T-1.xml")

The V2X link (``coplan.data.v2x``) and the infrastructure's stored intentions
(``coplan.data.intentions``) apply to recorded and simulated data alike.
"""
from coplan.data.cache import load_samples, preprocess
from coplan.data.commonroad import recorded_scenario
from coplan.data.fusion import FusionResult, fuse
from coplan.data.hdmap import HDMap, Lane, read_hdmap, write_hdmap
from coplan.data.mapfeatures import crop_map, segment_map
from coplan.data.samples import FragmentSamples, Sample, build_samples
from coplan.data.tfd import Fragment, TFDDataset, read_traffic_light_csv, read_trajectory_csv, write_fragment

__all__ = [
    "Fragment", "FragmentSamples", "FusionResult", "HDMap", "Lane", "Sample", "TFDDataset", "build_samples",
    "crop_map", "fuse", "load_samples", "preprocess", "read_hdmap", "read_traffic_light_csv", "read_trajectory_csv",
    "recorded_scenario", "segment_map", "write_fragment", "write_hdmap",
]
