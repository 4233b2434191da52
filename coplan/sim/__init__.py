"""Simulator: SUMO intersection traffic seen through vehicle and infrastructure sensors.

- ``networks``: parametrised intersections built with SUMO's netconvert (or any .net.xml);
- ``netmap``: SUMO network -> V2X-Seq HD-map model;
- ``traffic``: demand, per-driver parameters, the recorded run (``GroundTruth`` + lights),
  scene cutting with a different AV and a conflicting TARGET_AGENT per scene;
- ``cosim``: the ego in closed loop (a planner callback drives it) and the reactivity
  measurement;
- ``sensors`` / ``v2x``: the sensor models and the V2X link; ``truth``: the ground truth;
- ``dataset``: all of it written as a V2X-Seq TFD folder (``coplan simulate``);
- ``online``: the planner's Scene built online from the co-simulation's truth (same path as the data);
- ``closed_loop``: closed-loop episodes (replanning, held plans, SUMO look-ahead intentions),
  behind ``coplan benchmark closed-loop``.
"""
