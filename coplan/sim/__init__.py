"""Simulator: SUMO intersection traffic seen through vehicle and infrastructure sensors.

- ``networks``: parametrised intersections built with SUMO's netconvert (or any .net.xml);
- ``netmap``: SUMO network -> V2X-Seq HD-map model;
- ``traffic``: demand, per-driver parameters, the ego's ``EgoSpec``, the recorded run
  (``GroundTruth`` + lights), scene cutting with a different AV and a conflicting
  TARGET_AGENT per scene;
- ``cosim``: the ego in closed loop (a planner callback drives it) and the reactivity
  measurement;
- ``truth``: the ground truth (``AgentTracks`` plus the ego, routes, collisions);
  ``sensors``: the sensor models; ``intentions``: the infrastructure's intentions made from
  the truth. The V2X link (``coplan.data.v2x``), the stored intentions
  (``coplan.data.intentions``) and the argument checks (``coplan.data.checks``) are the data
  layer's, which the simulator builds on;
- ``dataset``: all of it written as a V2X-Seq TFD folder (``coplan simulate``);
- ``commonroad``: CommonRoad recordings seen through the ego's sensor and fused into scenes;
- ``online``: the planner's Scene built online from the co-simulation's truth (same path as the data);
- ``closed_loop``: closed-loop episodes (replanning, held plans, SUMO look-ahead intentions),
  behind ``coplan benchmark closed-loop``.
"""
